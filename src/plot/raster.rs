//! The PNG renderer: a small anti-aliased rasteriser that draws a laid-out
//! `Scene` into a packed RGB buffer. [`super::Figure::render`] and
//! [`super::Figure::to_png`] call it; nothing else in the crate draws vector shapes.
//!
//! Shapes are rendered by coverage from exact distances (strokes are capsules, discs and
//! markers are distance fields), which gives smooth edges without a supersampled buffer.
//! A polyline first collects its coverage in a scratch mask and is blended once, so the
//! overlapping ends of its segments do not darken the joins of thick or translucent lines.
//! Text is drawn from the outlines of the embedded face of [`super::font`], by coverage too.

use super::font;
use super::model::{Color, Dash};
use super::scene::{Anchor, Prim, PxRect, Scene};
use ab_glyph::{point, Font, PxScale};

/// Most dash pieces drawn for one polyline; beyond that the rest is drawn solid, which
/// bounds the work for pathological inputs (millions of points with a dotted style).
const MAX_DASH_PIECES: usize = 2_000_000;

/// An RGB canvas with an optional clip rectangle.
pub(crate) struct Canvas {
    /// The face text is drawn with; without one (a test canvas) text is skipped.
    faces: Option<&'static font::Faces>,
    w: i64,
    h: i64,
    buf: Vec<u8>,
    /// Clip bounds in whole pixels: x0 <= x < x1, y0 <= y < y1.
    clip: (i64, i64, i64, i64),
}

/// Coverage of a pixel by a stroke of half-width `hw` whose centre line is `d` away.
fn stroke_cov(d: f64, hw: f64) -> f64 {
    (hw + 0.5 - d).clamp(0.0, 1.0)
}

fn dist_to_segment(p: (f64, f64), a: (f64, f64), b: (f64, f64)) -> f64 {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let len2 = dx * dx + dy * dy;
    let t = if len2 > 0.0 {
        (((p.0 - a.0) * dx + (p.1 - a.1) * dy) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let (qx, qy) = (a.0 + t * dx - p.0, a.1 + t * dy - p.1);
    (qx * qx + qy * qy).sqrt()
}

/// Cuts a polyline into the "on" pieces of a dash pattern, carrying the phase across joins.
fn dash_pieces(points: &[(f64, f64)], pattern: [f64; 2]) -> Vec<((f64, f64), (f64, f64))> {
    let mut out = Vec::new();
    let mut on = true;
    let mut left = pattern[0];
    for w in points.windows(2) {
        let (a, b) = (w[0], w[1]);
        let len = ((b.0 - a.0).powi(2) + (b.1 - a.1).powi(2)).sqrt();
        if !(len.is_finite() && len > 0.0) {
            continue;
        }
        if out.len() >= MAX_DASH_PIECES {
            out.push((a, b));
            continue;
        }
        let at = |t: f64| (a.0 + (b.0 - a.0) * t / len, a.1 + (b.1 - a.1) * t / len);
        let mut t = 0.0;
        while t < len {
            let step = left.min(len - t);
            if on {
                out.push((at(t), at(t + step)));
            }
            t += step;
            left -= step;
            if left <= 1e-9 {
                on = !on;
                left = if on { pattern[0] } else { pattern[1] };
            }
        }
    }
    out
}

impl Canvas {
    pub(crate) fn new(w: u32, h: u32) -> Self {
        let (w, h) = (i64::from(w), i64::from(h));
        Self {
            faces: None,
            w,
            h,
            buf: vec![255; (w * h * 3) as usize],
            clip: (0, 0, w, h),
        }
    }

    pub(crate) fn into_raw(self) -> Vec<u8> {
        self.buf
    }

    fn set_clip(&mut self, r: Option<PxRect>) {
        self.clip = match r {
            None => (0, 0, self.w, self.h),
            Some(r) => (
                (r.x.floor() as i64).clamp(0, self.w),
                (r.y.floor() as i64).clamp(0, self.h),
                ((r.x + r.w).ceil() as i64).clamp(0, self.w),
                ((r.y + r.h).ceil() as i64).clamp(0, self.h),
            ),
        };
    }

    /// Pixel bounds (inclusive-exclusive) covering [x0, x1] x [y0, y1], within the clip.
    fn bounds(&self, x0: f64, y0: f64, x1: f64, y1: f64) -> (i64, i64, i64, i64) {
        let (cx0, cy0, cx1, cy1) = self.clip;
        let lo = |v: f64, min: i64, max: i64| (v.floor() as i64).clamp(min, max);
        let hi = |v: f64, min: i64, max: i64| ((v.ceil() as i64).saturating_add(1)).clamp(min, max);
        (
            lo(x0, cx0, cx1),
            lo(y0, cy0, cy1),
            hi(x1, cx0, cx1),
            hi(y1, cy0, cy1),
        )
    }

    fn blend(&mut self, x: i64, y: i64, c: Color, a: f64) {
        let (cx0, cy0, cx1, cy1) = self.clip;
        if a <= 0.0 || x < cx0 || y < cy0 || x >= cx1 || y >= cy1 {
            return;
        }
        let a = a.min(1.0);
        let i = ((y * self.w + x) * 3) as usize;
        for (k, v) in [c.r, c.g, c.b].into_iter().enumerate() {
            let old = f64::from(self.buf[i + k]);
            self.buf[i + k] = (old + (f64::from(v) - old) * a).round() as u8;
        }
    }

    fn fill_rect(&mut self, r: PxRect, c: Color, a: f64) {
        // Pixels whose centres lie inside the rectangle.
        let x0 = (r.x - 0.5).ceil() as i64;
        let y0 = (r.y - 0.5).ceil() as i64;
        let x1 = (r.x + r.w - 0.5).ceil() as i64;
        let y1 = (r.y + r.h - 0.5).ceil() as i64;
        let (cx0, cy0, cx1, cy1) = self.clip;
        for y in y0.max(cy0)..y1.min(cy1) {
            for x in x0.max(cx0)..x1.min(cx1) {
                self.blend(x, y, c, a);
            }
        }
    }

    /// Draws a stroked polyline (round caps and joins) with an optional dash pattern.
    fn polyline(&mut self, points: &[(f64, f64)], c: Color, width: f64, dash: Dash) {
        if points.is_empty() {
            return;
        }
        // Hairlines are drawn one pixel wide and proportionally faint.
        let (width, alpha) = if width < 1.0 {
            (1.0, width.max(0.0))
        } else {
            (width, 1.0)
        };
        let pieces = match dash.pattern(width) {
            Some(p) => dash_pieces(points, p),
            None if points.len() == 1 => vec![(points[0], points[0])],
            None => points.windows(2).map(|w| (w[0], w[1])).collect(),
        };
        let hw = width / 2.0;
        let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
        for &(a, b) in &pieces {
            x0 = x0.min(a.0.min(b.0));
            y0 = y0.min(a.1.min(b.1));
            x1 = x1.max(a.0.max(b.0));
            y1 = y1.max(a.1.max(b.1));
        }
        if pieces.is_empty() {
            return;
        }
        let (bx0, by0, bx1, by1) =
            self.bounds(x0 - hw - 1.0, y0 - hw - 1.0, x1 + hw + 1.0, y1 + hw + 1.0);
        if bx1 <= bx0 || by1 <= by0 {
            return;
        }
        let mw = (bx1 - bx0) as usize;
        let mut mask = vec![0f32; mw * (by1 - by0) as usize];
        for &(a, b) in &pieces {
            let (sx0, sy0, sx1, sy1) = self.bounds(
                a.0.min(b.0) - hw - 1.0,
                a.1.min(b.1) - hw - 1.0,
                a.0.max(b.0) + hw + 1.0,
                a.1.max(b.1) + hw + 1.0,
            );
            for y in sy0..sy1 {
                for x in sx0..sx1 {
                    let d = dist_to_segment((x as f64 + 0.5, y as f64 + 0.5), a, b);
                    let cov = stroke_cov(d, hw) as f32;
                    let m = &mut mask[(y - by0) as usize * mw + (x - bx0) as usize];
                    *m = m.max(cov);
                }
            }
        }
        for y in by0..by1 {
            for x in bx0..bx1 {
                let cov = mask[(y - by0) as usize * mw + (x - bx0) as usize];
                if cov > 0.0 {
                    self.blend(x, y, c, f64::from(cov) * alpha);
                }
            }
        }
    }

    fn ellipse(
        &mut self,
        (cx, cy): (f64, f64),
        (rx, ry): (f64, f64),
        fill: Option<(Color, f64)>,
        stroke: Option<(Color, f64)>,
    ) {
        let (rx, ry) = (rx.max(0.0), ry.max(0.0));
        let hw = stroke.map_or(0.0, |(_, w)| w / 2.0);
        let (bx0, by0, bx1, by1) = self.bounds(
            cx - rx - hw - 1.0,
            cy - ry - hw - 1.0,
            cx + rx + hw + 1.0,
            cy + ry + hw + 1.0,
        );
        let rmin = rx.min(ry);
        for y in by0..by1 {
            for x in bx0..bx1 {
                let (dx, dy) = (x as f64 + 0.5 - cx, y as f64 + 0.5 - cy);
                // Signed distance to the outline; exact for circles, close for mild ellipses.
                let d = if rmin > 0.0 {
                    ((dx / rx).powi(2) + (dy / ry).powi(2)).sqrt() * rmin - rmin
                } else {
                    (dx * dx + dy * dy).sqrt()
                };
                if let Some((c, a)) = fill {
                    self.blend(x, y, c, (0.5 - d).clamp(0.0, 1.0) * a);
                }
                if let Some((c, w)) = stroke {
                    self.blend(x, y, c, stroke_cov(d.abs(), w / 2.0));
                }
            }
        }
    }

    /// Draws `text` from the outlines of the embedded face, each pixel blended by how much
    /// of it the glyph covers. A vertical text reads bottom to top and is centred on (x, y).
    #[allow(clippy::too_many_arguments)]
    fn text(
        &mut self,
        x: f64,
        y: f64,
        text: &str,
        scale: u32,
        c: Color,
        anchor: Anchor,
        bold: bool,
        vertical: bool,
    ) {
        let Some(faces) = self.faces else {
            return;
        };
        let face = if bold { &faces.bold } else { &faces.regular };
        // ab_glyph scales so that ascent - descent spans the given pixels; we size by em.
        let em = f64::from(face.units_per_em().unwrap_or(2048.0));
        let height = f64::from(face.height_unscaled());
        let px_scale = PxScale::from((font::size_px(scale) * height / em) as f32);
        let adv = font::advance(scale);
        let cap = font::cap_height(scale);
        let tw = font::text_width(text, scale);
        let th = font::text_height(scale);
        // Pen origin (baseline start) on whole pixels: stems and the baseline stay crisp,
        // and glyphs keep their sub-pixel advances along the line.
        let (ox, oy) = if vertical {
            // Rotated a quarter turn counter-clockwise: the line runs up, glyph tops face left.
            ((x - th / 2.0 + cap).round(), (y + tw / 2.0).round())
        } else {
            let x0 = match anchor {
                Anchor::Start => x,
                Anchor::Middle => x - tw / 2.0,
                Anchor::End => x - tw,
            };
            (x0.round(), (y + cap).round())
        };
        let (ox, oy) = (ox as i64, oy as i64);
        for (i, ch) in text.chars().enumerate() {
            let id = font::Faces::glyph_id(face, ch);
            let glyph = id.with_scale_and_position(px_scale, point((i as f64 * adv) as f32, 0.0));
            let Some(outline) = face.outline_glyph(glyph) else {
                continue; // a space
            };
            let b = outline.px_bounds();
            let (bx, by) = (b.min.x as i64, b.min.y as i64);
            outline.draw(|gx, gy, cov| {
                // (u, v): pixel along the line and down the glyph, from the pen origin.
                let (u, v) = (bx + i64::from(gx), by + i64::from(gy));
                let (px, py) = if vertical {
                    (ox + v, oy - u - 1)
                } else {
                    (ox + u, oy + v)
                };
                self.blend(px, py, c, f64::from(cov));
            });
        }
    }

    fn draw(&mut self, p: &Prim) {
        match p {
            Prim::Rect { rect, fill, stroke } => {
                if let Some((c, a)) = fill {
                    self.fill_rect(*rect, *c, *a);
                }
                if let Some((c, w)) = stroke {
                    let (x0, y0, x1, y1) = (rect.x, rect.y, rect.x + rect.w, rect.y + rect.h);
                    let ring = [(x0, y0), (x1, y0), (x1, y1), (x0, y1), (x0, y0)];
                    self.polyline(&ring, *c, *w, Dash::Solid);
                }
            }
            Prim::Polyline {
                points,
                color,
                width,
                dash,
            } => self.polyline(points, *color, *width, *dash),
            Prim::Ellipse {
                cx,
                cy,
                rx,
                ry,
                fill,
                stroke,
            } => self.ellipse((*cx, *cy), (*rx, *ry), *fill, *stroke),
            Prim::Text {
                x,
                y,
                text,
                scale,
                color,
                anchor,
                bold,
                vertical,
            } => self.text(*x, *y, text, *scale, *color, *anchor, *bold, *vertical),
            Prim::ClipBegin(r) => self.set_clip(Some(*r)),
            Prim::ClipEnd => self.set_clip(None),
        }
    }
}

/// Rasterises a scene into a packed RGB8 buffer of `scene.width * scene.height * 3` bytes,
/// its text in `faces`.
pub(crate) fn render(scene: &Scene, faces: &'static font::Faces) -> Vec<u8> {
    let mut canvas = Canvas::new(scene.width, scene.height);
    canvas.faces = Some(faces);
    for p in &scene.prims {
        canvas.draw(p);
    }
    canvas.into_raw()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dash_phase_carries_over_joins() {
        let pts = [(0.0, 0.0), (3.0, 0.0), (10.0, 0.0)];
        let pieces = dash_pieces(&pts, [2.0, 2.0]);
        // On 0-2, off 2-4, on 4-6, off 6-8, on 8-10.
        let starts: Vec<f64> = pieces.iter().map(|(a, _)| a.0).collect();
        assert_eq!(starts, [0.0, 4.0, 8.0]);
    }

    #[test]
    fn thick_line_covers_its_width() {
        let mut c = Canvas::new(20, 20);
        c.polyline(&[(2.0, 10.0), (18.0, 10.0)], Color::BLACK, 4.0, Dash::Solid);
        let px = |c: &Canvas, x: i64, y: i64| c.buf[((y * 20 + x) * 3) as usize];
        assert_eq!(px(&c, 10, 8), 0);
        assert_eq!(px(&c, 10, 11), 0);
        assert_eq!(px(&c, 10, 13), 255);
        assert_eq!(px(&c, 10, 6), 255);
    }

    #[test]
    fn clip_limits_drawing() {
        let mut c = Canvas::new(10, 10);
        c.set_clip(Some(PxRect {
            x: 0.0,
            y: 0.0,
            w: 5.0,
            h: 10.0,
        }));
        c.fill_rect(
            PxRect {
                x: 0.0,
                y: 0.0,
                w: 10.0,
                h: 10.0,
            },
            Color::BLACK,
            1.0,
        );
        assert_eq!(c.buf[(5 * 10 + 4) * 3], 0);
        assert_eq!(c.buf[(5 * 10 + 5) * 3], 255);
    }
}
