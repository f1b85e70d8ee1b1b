//! Layout: turns a [`Figure`] into a flat list of drawing primitives in pixel coordinates.
//! Both renderers (`svg` and `raster`) consume this one list, so the SVG
//! and the PNG of a figure agree to the pixel on where every axis, tick, line and label is;
//! they only differ in how a primitive becomes output.
//!
//! The layout owns every visual decision: margins from the font metrics, nice ticks,
//! the equal-aspect widening of map panels, where legends go, the clipping of data to
//! the plot area (which also keeps far-off points from producing huge coordinates), and
//! keeping every text inside the canvas ([`keep_inside`]).

use super::font;
use super::model::{AxisRange, Color, Dash, Figure, LegendPos, Marker, Panel, Series, SeriesKind};
use super::ticks::{format_tick, nice_ticks, ticks_at_step, widen_degenerate, Ticks};
use super::PlotError;

/// Horizontal placement of a text box relative to its anchor x.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Anchor {
    Start,
    Middle,
    End,
}

/// An axis-aligned rectangle in pixels.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct PxRect {
    pub x: f64,
    pub y: f64,
    pub w: f64,
    pub h: f64,
}

impl PxRect {
    fn contains(&self, p: (f64, f64), margin: f64) -> bool {
        p.0 >= self.x - margin
            && p.0 <= self.x + self.w + margin
            && p.1 >= self.y - margin
            && p.1 <= self.y + self.h + margin
    }
}

/// One drawing operation. Colours come with an opacity 0..=1 where that can vary.
#[derive(Clone, Debug, PartialEq)]
pub(crate) enum Prim {
    Rect {
        rect: PxRect,
        fill: Option<(Color, f64)>,
        stroke: Option<(Color, f64)>,
    },
    Polyline {
        points: Vec<(f64, f64)>,
        color: Color,
        width: f64,
        dash: Dash,
    },
    Ellipse {
        cx: f64,
        cy: f64,
        rx: f64,
        ry: f64,
        fill: Option<(Color, f64)>,
        stroke: Option<(Color, f64)>,
    },
    /// Text whose glyph box has its top at `y`; `x` is placed by `anchor`. A vertical text
    /// reads bottom to top and is centred on (x, y) instead.
    Text {
        x: f64,
        y: f64,
        text: String,
        scale: u32,
        color: Color,
        anchor: Anchor,
        bold: bool,
        vertical: bool,
    },
    /// Starts clipping to a rectangle; `ClipEnd` stops it. Not nested.
    ClipBegin(PxRect),
    ClipEnd,
}

/// The laid-out figure.
#[derive(Clone, Debug)]
pub(crate) struct Scene {
    pub width: u32,
    pub height: u32,
    pub prims: Vec<Prim>,
    pub areas: Vec<PlotArea>,
}

/// Where a panel's data lands: the plot rectangle in pixels and the data ranges it shows.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PlotArea {
    pub left: f64,
    pub top: f64,
    pub width: f64,
    pub height: f64,
    pub x_range: (f64, f64),
    pub y_range: (f64, f64),
}

/// The least distance in pixels (at font scale 1) between any text and the canvas edge.
const EDGE: f64 = 4.0;

/// Coordinates further out than this are pulled in before clipping, so infinities and
/// overflow never reach the clipping arithmetic.
const FAR: f64 = 1e7;

impl PlotArea {
    /// Pixel position (x right, y down) of a data point; may lie outside the plot area.
    pub fn to_px(&self, x: f64, y: f64) -> (f64, f64) {
        let (x0, x1) = self.x_range;
        let (y0, y1) = self.y_range;
        let px = self.left + (x - x0) / (x1 - x0) * self.width;
        let py = self.top + self.height - (y - y0) / (y1 - y0) * self.height;
        (px.clamp(-FAR, FAR), py.clamp(-FAR, FAR))
    }

    fn rect(&self) -> PxRect {
        PxRect {
            x: self.left,
            y: self.top,
            w: self.width,
            h: self.height,
        }
    }

    /// Pixels per data unit on x and y.
    fn scale(&self) -> (f64, f64) {
        (
            self.width / (self.x_range.1 - self.x_range.0),
            self.height / (self.y_range.1 - self.y_range.0),
        )
    }
}

/// Font-derived lengths for one figure; `s` is the text scale of ticks and axis labels.
#[derive(Clone, Copy)]
struct Metrics {
    s: u32,
    sf: f64,
}

impl Metrics {
    fn text_h(&self, scale: u32) -> f64 {
        font::text_height(scale)
    }
    /// Cap height: what text is centred on (descenders hang below it).
    fn cap_h(&self, scale: u32) -> f64 {
        font::cap_height(scale)
    }
    fn text_w(&self, text: &str, scale: u32) -> f64 {
        font::text_width(text, scale)
    }
    fn pad(&self) -> f64 {
        10.0 * self.sf
    }
    fn tick_len(&self) -> f64 {
        3.0 * self.sf
    }
    fn title_scale(&self) -> u32 {
        self.s + 1
    }
}

/// Data extents of a panel: finite coordinates only.
#[derive(Clone, Copy, Default)]
struct Extent {
    x: Option<(f64, f64)>,
    y: Option<(f64, f64)>,
    any: bool,
}

fn grow(slot: &mut Option<(f64, f64)>, lo: f64, hi: f64) {
    *slot = Some(match *slot {
        None => (lo, hi),
        Some((a, b)) => (a.min(lo), b.max(hi)),
    });
}

fn extent(panel: &Panel) -> Extent {
    let mut e = Extent::default();
    for s in &panel.series {
        match &s.kind {
            SeriesKind::Line(pts) | SeriesKind::Points(pts, _) => {
                for &(x, y) in pts.iter().filter(|(x, y)| x.is_finite() && y.is_finite()) {
                    grow(&mut e.x, x, x);
                    grow(&mut e.y, y, y);
                    e.any = true;
                }
            }
            SeriesKind::HLine(y) if y.is_finite() => {
                grow(&mut e.y, *y, *y);
                e.any = true;
            }
            SeriesKind::VLine(x) if x.is_finite() => {
                grow(&mut e.x, *x, *x);
                e.any = true;
            }
            SeriesKind::Discs(discs) => {
                for &(x, y, r) in discs.iter().filter(|d| disc_ok(**d)) {
                    grow(&mut e.x, x - r, x + r);
                    grow(&mut e.y, y - r, y + r);
                    e.any = true;
                }
            }
            SeriesKind::HLine(_) | SeriesKind::VLine(_) => {}
        }
    }
    e
}

fn disc_ok((x, y, r): (f64, f64, f64)) -> bool {
    x.is_finite() && y.is_finite() && r.is_finite() && r >= 0.0
}

fn check_fixed(range: AxisRange, panel: usize, axis: char) -> Result<(), PlotError> {
    if let AxisRange::Fixed(lo, hi) = range {
        if !(lo.is_finite() && hi.is_finite() && lo < hi && (hi - lo).is_finite()) {
            return Err(PlotError::InvalidRange {
                panel,
                axis,
                lo,
                hi,
            });
        }
    }
    Ok(())
}

/// Ticks for one axis of `target` intervals from its setting and data extent.
fn axis_ticks(
    range: AxisRange,
    ext: Option<(f64, f64)>,
    target: usize,
    panel: usize,
    axis: char,
) -> Result<Ticks, PlotError> {
    let ticks = match range {
        AxisRange::Fixed(lo, hi) => nice_ticks(lo, hi, target, false),
        AxisRange::Auto => {
            let (lo, hi) = ext.unwrap_or((0.0, 1.0));
            let (lo, hi) = widen_degenerate(lo, hi);
            nice_ticks(lo, hi, target, true)
        }
    };
    if !(ticks.hi - ticks.lo).is_finite() || ticks.hi <= ticks.lo {
        return Err(PlotError::InvalidRange {
            panel,
            axis,
            lo: ticks.lo,
            hi: ticks.hi,
        });
    }
    Ok(ticks)
}

/// Legend box contents and size for a panel (independent of where it goes).
struct LegendBox {
    entries: Vec<usize>,
    w: f64,
    h: f64,
}

impl LegendBox {
    fn new(panel: &Panel, m: Metrics) -> Option<Self> {
        if panel.legend == LegendPos::Hidden {
            return None;
        }
        let entries: Vec<usize> = (0..panel.series.len())
            .filter(|&i| panel.series[i].shows_in_legend())
            .collect();
        if entries.is_empty() {
            return None;
        }
        let text_w = entries
            .iter()
            .map(|&i| m.text_w(&panel.series[i].label, m.s))
            .fold(0.0, f64::max);
        let n = entries.len() as f64;
        let w = Self::pad(m) * 2.0 + Self::sample_w(m) + Self::gap(m) + text_w;
        let h = Self::pad(m) * 2.0 + n * Self::row_h(m) - 4.0 * m.sf;
        Some(Self { entries, w, h })
    }
    fn pad(m: Metrics) -> f64 {
        5.0 * m.sf
    }
    fn sample_w(m: Metrics) -> f64 {
        18.0 * m.sf
    }
    fn gap(m: Metrics) -> f64 {
        5.0 * m.sf
    }
    fn row_h(m: Metrics) -> f64 {
        m.text_h(m.s) + 4.0 * m.sf
    }
}

/// Geometry of one laid-out panel.
struct PanelLayout {
    area: PlotArea,
    xt: Ticks,
    yt: Ticks,
    title_top: f64,
}

/// Figure-wide layout parameters that depend on the panels' contents.
#[derive(Clone, Copy, PartialEq)]
struct Params {
    /// Widest y tick label over all panels.
    tick_w: f64,
    /// Width reserved right of the plots for outside legends (0 when none).
    outside_w: f64,
    /// How far the last x tick label reaches past the plot's right edge.
    x_overhang: f64,
}

fn layout(
    fig: &Figure,
    panels: &[&Panel],
    exts: &[Extent],
    m: Metrics,
    p: Params,
) -> Result<Vec<PanelLayout>, PlotError> {
    let (fw, fh) = (f64::from(fig.width), f64::from(fig.height));
    let pad = m.pad();
    let mut top = pad * 0.8;
    if !fig.title.is_empty() {
        top += m.text_h(m.title_scale()) + pad * 1.5;
    }
    let any_ylabel = panels.iter().any(|p| !p.y_label.is_empty());
    let left =
        (pad + if any_ylabel {
            m.text_h(m.s) + 6.0 * m.sf
        } else {
            0.0
        } + p.tick_w
            + 3.0 * m.sf
            + m.tick_len())
        .round();
    let right = (pad + p.outside_w.max(p.x_overhang)).round();
    let plot_w = fw - left - right;
    let avail = fh - top - pad * 0.5;
    let weights: f64 = panels.iter().map(|p| p.height_weight).sum();
    let too_small = || PlotError::TooSmall {
        width: fig.width,
        height: fig.height,
        panels: panels.len(),
    };
    if plot_w < 16.0 {
        return Err(too_small());
    }
    let mut out = Vec::with_capacity(panels.len());
    let mut block_top = top;
    for (i, panel) in panels.iter().enumerate() {
        let block_h = avail * panel.height_weight / weights;
        let title_h = if panel.title.is_empty() {
            4.0 * m.sf
        } else {
            m.text_h(m.title_scale()) + 8.0 * m.sf
        };
        let bottom_h = m.tick_len()
            + 3.0 * m.sf
            + m.text_h(m.s)
            + if panel.x_label.is_empty() {
                0.0
            } else {
                6.0 * m.sf + m.text_h(m.s)
            }
            + pad * 1.2;
        let plot_top = (block_top + title_h).round();
        let plot_h = (block_top + block_h - bottom_h).round() - plot_top;
        if plot_h < 16.0 {
            return Err(too_small());
        }
        let ext = exts[i];
        let x_target = (plot_w / (55.0 * m.sf)).round().max(2.0) as usize;
        let y_target = (plot_h / (28.0 * m.sf)).round().max(2.0) as usize;
        let mut xt = axis_ticks(panel.x_range, ext.x, x_target, i, 'x')?;
        let mut yt = axis_ticks(panel.y_range, ext.y, y_target, i, 'y')?;
        if panel.equal_aspect {
            // Widen the range that has fewer units per pixel around its centre, so one unit
            // is equally long on both axes and the plot keeps the space the layout gave it.
            let ux = (xt.hi - xt.lo) / plot_w;
            let uy = (yt.hi - yt.lo) / plot_h;
            if ux > uy {
                let c = 0.5 * (yt.lo + yt.hi);
                let half = 0.5 * ux * plot_h;
                yt = axis_ticks(AxisRange::Fixed(c - half, c + half), None, y_target, i, 'y')?;
            } else if uy > ux {
                let c = 0.5 * (xt.lo + xt.hi);
                let half = 0.5 * uy * plot_w;
                xt = axis_ticks(AxisRange::Fixed(c - half, c + half), None, x_target, i, 'x')?;
            }
            // One grid step on both axes, so the grid cells of a map are squares.
            let step = xt.step.max(yt.step);
            xt = ticks_at_step(xt.lo, xt.hi, step);
            yt = ticks_at_step(yt.lo, yt.hi, step);
        }
        out.push(PanelLayout {
            area: PlotArea {
                left,
                top: plot_top,
                width: plot_w,
                height: plot_h,
                x_range: (xt.lo, xt.hi),
                y_range: (yt.lo, yt.hi),
            },
            xt,
            yt,
            title_top: block_top + 1.0 * m.sf,
        });
        block_top += block_h;
    }
    Ok(out)
}

/// Pixel samples of where a panel's data is drawn, for legend placement.
fn data_samples(panel: &Panel, area: &PlotArea) -> Vec<(f64, f64)> {
    let mut out = Vec::new();
    let step = 4.0;
    let segment = |a: (f64, f64), b: (f64, f64), out: &mut Vec<(f64, f64)>| {
        let len = ((b.0 - a.0).powi(2) + (b.1 - a.1).powi(2)).sqrt();
        let n = ((len / step).ceil() as usize).clamp(1, 4096);
        for k in 0..=n {
            let t = k as f64 / n as f64;
            out.push((a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1)));
        }
    };
    let r = area.rect();
    for s in &panel.series {
        match &s.kind {
            SeriesKind::Line(pts) => {
                for run in clipped_runs(pts, area, 0.0) {
                    for w in run.windows(2) {
                        segment(w[0], w[1], &mut out);
                    }
                }
            }
            SeriesKind::Points(pts, _) => out.extend(
                pts.iter()
                    .filter(|(x, y)| x.is_finite() && y.is_finite())
                    .map(|&(x, y)| area.to_px(x, y)),
            ),
            SeriesKind::HLine(y) if y.is_finite() => {
                let py = area.to_px(0.0, *y).1;
                segment((r.x, py), (r.x + r.w, py), &mut out);
            }
            SeriesKind::VLine(x) if x.is_finite() => {
                let px = area.to_px(*x, 0.0).0;
                segment((px, r.y), (px, r.y + r.h), &mut out);
            }
            SeriesKind::Discs(discs) => {
                let (sx, sy) = area.scale();
                for &(x, y, rad) in discs.iter().filter(|d| disc_ok(**d)) {
                    let c = area.to_px(x, y);
                    out.push(c);
                    for k in 0..12 {
                        let a = k as f64 * std::f64::consts::PI / 6.0;
                        out.push((c.0 + rad * sx * a.cos(), c.1 + rad * sy * a.sin()));
                    }
                }
            }
            SeriesKind::HLine(_) | SeriesKind::VLine(_) => {}
        }
    }
    out
}

/// Inner-corner legend rectangles in order of preference.
fn corner_rects(area: &PlotArea, w: f64, h: f64, m: Metrics) -> [(LegendPos, PxRect); 4] {
    let inset = 6.0 * m.sf;
    let r = area.rect();
    let (l, t) = ((r.x + inset).round(), (r.y + inset).round());
    let rr = (r.x + r.w - inset - w).round();
    let b = (r.y + r.h - inset - h).round();
    let at = |x, y| PxRect { x, y, w, h };
    [
        (LegendPos::TopRight, at(rr, t)),
        (LegendPos::TopLeft, at(l, t)),
        (LegendPos::BottomRight, at(rr, b)),
        (LegendPos::BottomLeft, at(l, b)),
    ]
}

/// Where the legend of a laid-out panel goes: an inner rectangle, or `None` for outside.
fn place_legend(panel: &Panel, lb: &LegendBox, area: &PlotArea, m: Metrics) -> Option<PxRect> {
    let corners = corner_rects(area, lb.w, lb.h, m);
    let pick = |pos: LegendPos| corners.iter().find(|c| c.0 == pos).map(|c| c.1);
    match panel.legend {
        LegendPos::OutsideRight | LegendPos::Hidden => None,
        LegendPos::Auto => {
            if lb.w > area.width * 0.6 || lb.h > area.height * 0.9 {
                return None;
            }
            let samples = data_samples(panel, area);
            let margin = 2.0 * m.sf;
            let mut best: Option<(usize, PxRect)> = None;
            for (_, rect) in corners {
                let hits = samples
                    .iter()
                    .filter(|&&p| rect.contains(p, margin))
                    .count();
                if best.is_none_or(|(h, _)| hits < h) {
                    best = Some((hits, rect));
                }
            }
            best.filter(|(hits, _)| *hits == 0).map(|(_, r)| r)
        }
        pos => pick(pos),
    }
}

/// Splits a polyline into finite runs in pixels, each clipped to the plot area grown by
/// `margin`. A non-finite point ends a run; a run's pieces outside the area are dropped.
fn clipped_runs(pts: &[(f64, f64)], area: &PlotArea, margin: f64) -> Vec<Vec<(f64, f64)>> {
    let r = area.rect();
    let (x0, y0, x1, y1) = (
        r.x - margin,
        r.y - margin,
        r.x + r.w + margin,
        r.y + r.h + margin,
    );
    let mut runs = Vec::new();
    let mut cur: Vec<(f64, f64)> = Vec::new();
    let mut prev: Option<(f64, f64)> = None;
    for &(x, y) in pts {
        if !(x.is_finite() && y.is_finite()) {
            if cur.len() >= 2 {
                runs.push(std::mem::take(&mut cur));
            }
            cur.clear();
            prev = None;
            continue;
        }
        let p = area.to_px(x, y);
        if let Some(q) = prev {
            match clip_segment(q, p, x0, y0, x1, y1) {
                Some((a, b)) => {
                    if cur.last() != Some(&a) {
                        if cur.len() >= 2 {
                            runs.push(std::mem::take(&mut cur));
                        }
                        cur.clear();
                        cur.push(a);
                    }
                    cur.push(b);
                }
                None => {
                    if cur.len() >= 2 {
                        runs.push(std::mem::take(&mut cur));
                    }
                    cur.clear();
                }
            }
        }
        prev = Some(p);
    }
    if cur.len() >= 2 {
        runs.push(cur);
    }
    runs
}

/// Liang-Barsky clipping of the segment a-b to the box; `None` when it misses the box.
fn clip_segment(
    a: (f64, f64),
    b: (f64, f64),
    x0: f64,
    y0: f64,
    x1: f64,
    y1: f64,
) -> Option<((f64, f64), (f64, f64))> {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let mut t0 = 0.0f64;
    let mut t1 = 1.0f64;
    for (p, q) in [
        (-dx, a.0 - x0),
        (dx, x1 - a.0),
        (-dy, a.1 - y0),
        (dy, y1 - a.1),
    ] {
        if p == 0.0 {
            if q < 0.0 {
                return None;
            }
        } else {
            let t = q / p;
            if p < 0.0 {
                t0 = t0.max(t);
            } else {
                t1 = t1.min(t);
            }
        }
    }
    if t0 > t1 {
        return None;
    }
    let at = |t: f64| {
        if t == 0.0 {
            a
        } else if t == 1.0 {
            b
        } else {
            (a.0 + t * dx, a.1 + t * dy)
        }
    };
    Some((at(t0), at(t1)))
}

/// Default colour of reference lines: dark enough to read as a rule, not as data.
const REFERENCE: Color = Color::rgb(0x55, 0x55, 0x55);

/// Resolved colours of a panel's series: explicit, else the next palette colour.
fn series_colors(panel: &Panel) -> Vec<Color> {
    let mut next = 0;
    panel
        .series
        .iter()
        .map(|s| match s.color {
            Some(c) => c,
            None if s.is_reference() => REFERENCE,
            None => {
                next += 1;
                Color::palette(next - 1)
            }
        })
        .collect()
}

/// Crisp 1-pixel lines sit on pixel centres.
fn snap(v: f64) -> f64 {
    v.floor() + 0.5
}

fn text(x: f64, y: f64, s: &str, scale: u32, color: Color, anchor: Anchor) -> Prim {
    Prim::Text {
        x,
        y,
        text: s.to_string(),
        scale,
        color,
        anchor,
        bold: false,
        vertical: false,
    }
}

fn marker_prims(
    out: &mut Vec<Prim>,
    marker: Marker,
    c: (f64, f64),
    size: f64,
    s: &Series,
    color: Color,
) {
    let r = size / 2.0;
    match marker {
        Marker::Circle => out.push(Prim::Ellipse {
            cx: c.0,
            cy: c.1,
            rx: r,
            ry: r,
            fill: Some((color, 1.0)),
            stroke: Some((Color::WHITE, 0.75)),
        }),
        Marker::Square => out.push(Prim::Rect {
            rect: PxRect {
                x: c.0 - r,
                y: c.1 - r,
                w: size,
                h: size,
            },
            fill: Some((color, 1.0)),
            stroke: None,
        }),
        Marker::Cross => {
            let w = s.width.max(1.5);
            for (dx, dy) in [(r, r), (r, -r)] {
                out.push(Prim::Polyline {
                    points: vec![(c.0 - dx, c.1 - dy), (c.0 + dx, c.1 + dy)],
                    color,
                    width: w,
                    dash: Dash::Solid,
                });
            }
        }
    }
}

fn series_prims(out: &mut Vec<Prim>, s: &Series, color: Color, area: &PlotArea, m: Metrics) {
    let r = area.rect();
    match &s.kind {
        SeriesKind::Line(pts) => {
            for run in clipped_runs(pts, area, s.width + 2.0) {
                out.push(Prim::Polyline {
                    points: run,
                    color,
                    width: s.width,
                    dash: s.dash,
                });
            }
        }
        SeriesKind::Points(pts, marker) => {
            for &(x, y) in pts.iter().filter(|(x, y)| x.is_finite() && y.is_finite()) {
                let c = area.to_px(x, y);
                if r.contains(c, 0.5) {
                    marker_prims(out, *marker, c, s.marker_size, s, color);
                }
            }
        }
        SeriesKind::HLine(y) if y.is_finite() => {
            let py = area.to_px(0.0, *y).1;
            if r.contains((r.x, py), 0.0) {
                out.push(Prim::Polyline {
                    points: vec![(r.x, py), (r.x + r.w, py)],
                    color,
                    width: s.width,
                    dash: s.dash,
                });
                if !s.label.is_empty() {
                    // The label sits just above the right end, where a threshold is read.
                    let th = m.text_h(m.s);
                    let above = py - th - 3.0 * m.sf;
                    let ty = if above < r.y + 2.0 {
                        py + 3.0 * m.sf
                    } else {
                        above
                    };
                    out.push(text(
                        r.x + r.w - 4.0 * m.sf,
                        ty.round(),
                        &s.label,
                        m.s,
                        color,
                        Anchor::End,
                    ));
                }
            }
        }
        SeriesKind::VLine(x) if x.is_finite() => {
            let px = area.to_px(*x, 0.0).0;
            if r.contains((px, r.y), 0.0) {
                out.push(Prim::Polyline {
                    points: vec![(px, r.y), (px, r.y + r.h)],
                    color,
                    width: s.width,
                    dash: s.dash,
                });
                if !s.label.is_empty() {
                    let tw = m.text_w(&s.label, m.s);
                    let (tx, anchor) = if px + 4.0 * m.sf + tw < r.x + r.w {
                        (px + 4.0 * m.sf, Anchor::Start)
                    } else {
                        (px - 4.0 * m.sf, Anchor::End)
                    };
                    out.push(text(
                        tx.round(),
                        r.y + 4.0 * m.sf,
                        &s.label,
                        m.s,
                        color,
                        anchor,
                    ));
                }
            }
        }
        SeriesKind::Discs(discs) => {
            let (sx, sy) = area.scale();
            for &(x, y, rad) in discs.iter().filter(|d| disc_ok(**d)) {
                let (cx, cy) = area.to_px(x, y);
                let (rx, ry) = ((rad * sx).min(FAR), (rad * sy).min(FAR));
                if cx + rx < r.x || cx - rx > r.x + r.w || cy + ry < r.y || cy - ry > r.y + r.h {
                    continue;
                }
                out.push(Prim::Ellipse {
                    cx,
                    cy,
                    rx,
                    ry,
                    fill: Some((color, s.fill_alpha)),
                    stroke: Some((color, s.width)),
                });
            }
        }
        SeriesKind::HLine(_) | SeriesKind::VLine(_) => {}
    }
}

fn legend_prims(
    out: &mut Vec<Prim>,
    panel: &Panel,
    colors: &[Color],
    lb: &LegendBox,
    at: PxRect,
    m: Metrics,
) {
    out.push(Prim::Rect {
        rect: PxRect {
            x: at.x + 0.5,
            y: at.y + 0.5,
            w: at.w,
            h: at.h,
        },
        fill: Some((Color::WHITE, 0.9)),
        stroke: Some((Color::LIGHT_GRAY, 1.0)),
    });
    let pad = LegendBox::pad(m);
    let sw = LegendBox::sample_w(m);
    let th = m.text_h(m.s);
    for (row, &i) in lb.entries.iter().enumerate() {
        let s = &panel.series[i];
        let color = colors[i];
        let top = at.y + pad + row as f64 * LegendBox::row_h(m);
        let cy = top + m.cap_h(m.s) / 2.0;
        let (x0, x1) = (at.x + pad, at.x + pad + sw);
        match &s.kind {
            SeriesKind::Points(_, marker) => {
                let size = s.marker_size.min(th + 2.0);
                marker_prims(out, *marker, ((x0 + x1) / 2.0, cy), size, s, color);
            }
            SeriesKind::Discs(_) => {
                let r = m.cap_h(m.s) / 2.0;
                out.push(Prim::Ellipse {
                    cx: (x0 + x1) / 2.0,
                    cy,
                    rx: r,
                    ry: r,
                    fill: Some((color, s.fill_alpha)),
                    stroke: Some((color, s.width.min(r))),
                });
            }
            SeriesKind::Line(_) | SeriesKind::HLine(_) | SeriesKind::VLine(_) => {
                out.push(Prim::Polyline {
                    points: vec![(x0, cy), (x1, cy)],
                    color,
                    width: s.width.min(th),
                    dash: s.dash,
                });
            }
        }
        out.push(text(
            x1 + LegendBox::gap(m),
            top,
            &s.label,
            m.s,
            Color::INK,
            Anchor::Start,
        ));
    }
}

fn panel_prims(
    out: &mut Vec<Prim>,
    panel: &Panel,
    pl: &PanelLayout,
    ext: &Extent,
    legend: Option<(&LegendBox, PxRect)>,
    fig_left: f64,
    m: Metrics,
) {
    let a = &pl.area;
    let r = a.rect();
    let (right, bottom) = (r.x + r.w, r.y + r.h);
    // Grid first, so data and frame draw over it.
    for &v in &pl.xt.values {
        let px = snap(a.to_px(v, 0.0).0).min(right - 0.5);
        out.push(Prim::Polyline {
            points: vec![(px, r.y), (px, bottom)],
            color: Color::GRID,
            width: 1.0,
            dash: Dash::Solid,
        });
    }
    for &v in &pl.yt.values {
        let py = snap(a.to_px(0.0, v).1).min(bottom - 0.5);
        out.push(Prim::Polyline {
            points: vec![(r.x, py), (right, py)],
            color: Color::GRID,
            width: 1.0,
            dash: Dash::Solid,
        });
    }
    let colors = series_colors(panel);
    out.push(Prim::ClipBegin(r));
    for (s, &c) in panel.series.iter().zip(&colors) {
        if !matches!(s.kind, SeriesKind::Points(..)) {
            series_prims(out, s, c, a, m);
        }
    }
    out.push(Prim::ClipEnd);
    // Markers go on top and unclipped, so a target exactly on the axis limit stays whole;
    // markers whose centre is outside the plot area are dropped instead.
    for (s, &c) in panel.series.iter().zip(&colors) {
        if matches!(s.kind, SeriesKind::Points(..)) {
            series_prims(out, s, c, a, m);
        }
    }
    out.push(Prim::Rect {
        rect: PxRect {
            x: r.x + 0.5,
            y: r.y + 0.5,
            w: r.w - 1.0,
            h: r.h - 1.0,
        },
        fill: None,
        stroke: Some((Color::INK, 1.0)),
    });
    let tl = m.tick_len();
    let th = m.text_h(m.s);
    for &v in &pl.xt.values {
        let px = snap(a.to_px(v, 0.0).0).min(right - 0.5);
        out.push(Prim::Polyline {
            points: vec![(px, bottom), (px, bottom + tl)],
            color: Color::INK,
            width: 1.0,
            dash: Dash::Solid,
        });
        let label = format_tick(v, pl.xt.step);
        out.push(text(
            px,
            bottom + tl + 3.0 * m.sf,
            &label,
            m.s,
            Color::INK,
            Anchor::Middle,
        ));
    }
    for &v in &pl.yt.values {
        let py = snap(a.to_px(0.0, v).1).min(bottom - 0.5);
        out.push(Prim::Polyline {
            points: vec![(r.x - tl, py), (r.x, py)],
            color: Color::INK,
            width: 1.0,
            dash: Dash::Solid,
        });
        let label = format_tick(v, pl.yt.step);
        let ty = (py - m.cap_h(m.s) / 2.0).round();
        out.push(text(
            r.x - tl - 3.0 * m.sf,
            ty,
            &label,
            m.s,
            Color::INK,
            Anchor::End,
        ));
    }
    if !panel.x_label.is_empty() {
        let y = bottom + tl + 3.0 * m.sf + th + 6.0 * m.sf;
        out.push(text(
            (r.x + r.w / 2.0).round(),
            y,
            &panel.x_label,
            m.s,
            Color::INK,
            Anchor::Middle,
        ));
    }
    if !panel.y_label.is_empty() {
        out.push(Prim::Text {
            x: (fig_left + th / 2.0).round(),
            y: (r.y + r.h / 2.0).round(),
            text: panel.y_label.clone(),
            scale: m.s,
            color: Color::INK,
            anchor: Anchor::Middle,
            bold: false,
            vertical: true,
        });
    }
    if !panel.title.is_empty() {
        out.push(Prim::Text {
            x: (r.x + r.w / 2.0).round(),
            y: pl.title_top.round(),
            text: panel.title.clone(),
            scale: m.title_scale(),
            color: Color::INK,
            anchor: Anchor::Middle,
            bold: true,
            vertical: false,
        });
    }
    if !ext.any {
        let y = (r.y + r.h / 2.0 - m.cap_h(m.s) / 2.0).round();
        out.push(text(
            (r.x + r.w / 2.0).round(),
            y,
            "no data",
            m.s,
            Color::GRAY,
            Anchor::Middle,
        ));
    }
    if let Some((lb, at)) = legend {
        legend_prims(out, panel, &colors, lb, at, m);
    }
}

/// The box a text primitive's ink can occupy: the advances along the line, from the tallest
/// glyph's top to the lowest descender. `None` for other primitives.
pub(crate) fn text_bounds(p: &Prim) -> Option<PxRect> {
    let Prim::Text {
        x,
        y,
        text,
        scale,
        anchor,
        vertical,
        ..
    } = p
    else {
        return None;
    };
    let len = font::text_width(text, *scale);
    let depth = font::text_height(*scale);
    let over = font::overshoot(*scale);
    Some(if *vertical {
        // Centred on (x, y), the glyph tops facing left.
        PxRect {
            x: x - depth / 2.0 - over,
            y: y - len / 2.0,
            w: depth + over,
            h: len,
        }
    } else {
        let left = match anchor {
            Anchor::Start => *x,
            Anchor::Middle => x - len / 2.0,
            Anchor::End => x - len,
        };
        PxRect {
            x: left,
            y: y - over,
            w: len,
            h: depth + over,
        }
    })
}

/// Keeps every text at least `margin` inside a `width` x `height` canvas. A text that
/// reaches past an edge (a long title centred over a narrow plot, a long y label) is moved
/// inward. One longer than the canvas allows is first set smaller, down to `min_scale` (the
/// tick labels' size; a title keeps its baseline), and only if that is not enough cut to fit
/// with an ellipsis at the end, so a figure never loses the start or end of a label without
/// saying so.
fn keep_inside(prims: &mut [Prim], width: f64, height: f64, margin: f64, min_scale: u32) {
    for p in prims.iter_mut() {
        let Prim::Text {
            y,
            text,
            scale,
            vertical,
            ..
        } = p
        else {
            continue;
        };
        let room = if *vertical { height } else { width } - 2.0 * margin;
        while font::text_width(text, *scale) > room && *scale > min_scale {
            if !*vertical {
                *y += (font::cap_height(*scale) - font::cap_height(*scale - 1)).round();
            }
            *scale -= 1;
        }
        if font::text_width(text, *scale) > room {
            let keep = (room / font::advance(*scale)).floor().max(1.0) as usize - 1;
            *text = text.chars().take(keep).chain(['\u{2026}']).collect();
        }
        let Some(b) = text_bounds(p) else {
            continue;
        };
        let Prim::Text { x, y, .. } = p else {
            continue;
        };
        // Moves [lo, lo + len] inside [margin, size - margin]; the start wins if both fail.
        let shift = |lo: f64, len: f64, size: f64| {
            if lo < margin {
                margin - lo
            } else if lo + len > size - margin {
                (size - margin - lo - len).max(margin - lo)
            } else {
                0.0
            }
        };
        // Whole pixels away from the edge, never towards it.
        let away = |d: f64| if d > 0.0 { d.ceil() } else { d.floor() };
        *x += away(shift(b.x, b.w, width));
        *y += away(shift(b.y, b.h, height));
    }
}

/// Lays out `fig` into primitives.
pub(crate) fn build(fig: &Figure) -> Result<Scene, PlotError> {
    use super::model::{MAX_FIGURE_SIDE, MIN_FIGURE_SIDE};
    let sides = MIN_FIGURE_SIDE..=MAX_FIGURE_SIDE;
    if !sides.contains(&fig.width) || !sides.contains(&fig.height) {
        return Err(PlotError::BadSize {
            width: fig.width,
            height: fig.height,
        });
    }
    let empty = Panel::new();
    let panels: Vec<&Panel> = if fig.panels.is_empty() {
        vec![&empty]
    } else {
        fig.panels.iter().collect()
    };
    for (i, p) in panels.iter().enumerate() {
        check_fixed(p.x_range, i, 'x')?;
        check_fixed(p.y_range, i, 'y')?;
    }
    let m = Metrics {
        s: fig.font_scale.clamp(1, 6),
        sf: f64::from(fig.font_scale.clamp(1, 6)),
    };
    let exts: Vec<Extent> = panels.iter().map(|p| extent(p)).collect();
    let boxes: Vec<Option<LegendBox>> = panels.iter().map(|p| LegendBox::new(p, m)).collect();
    let outside_w_of = |outside: &[bool]| {
        boxes
            .iter()
            .zip(outside)
            .filter(|(_, &o)| o)
            .filter_map(|(b, _)| b.as_ref().map(|b| b.w + 8.0 * m.sf))
            .fold(0.0, f64::max)
    };
    let mut outside: Vec<bool> = panels
        .iter()
        .zip(&boxes)
        .map(|(p, b)| b.is_some() && p.legend == LegendPos::OutsideRight)
        .collect();
    let mut params = Params {
        tick_w: m.text_w("0.0", m.s),
        outside_w: outside_w_of(&outside),
        x_overhang: 0.0,
    };
    // Tick labels size the left margin and legends may move outside, both of which change
    // the plot width and so the ticks: iterate to a fixed point. Each step only grows the
    // margins, so this settles within a few passes.
    let mut layouts = layout(fig, &panels, &exts, m, params)?;
    let mut placed: Vec<Option<PxRect>> = Vec::new();
    for _ in 0..4 {
        let tick_w = layouts
            .iter()
            .flat_map(|pl| {
                pl.yt
                    .values
                    .iter()
                    .map(|&v| m.text_w(&format_tick(v, pl.yt.step), m.s))
            })
            .fold(params.tick_w, f64::max);
        placed = panels
            .iter()
            .zip(&boxes)
            .zip(&layouts)
            .map(|((p, b), pl)| b.as_ref().and_then(|b| place_legend(p, b, &pl.area, m)))
            .collect();
        for (i, o) in outside.iter_mut().enumerate() {
            *o = *o || (boxes[i].is_some() && placed[i].is_none());
        }
        // The last x tick label is centred on the right edge of the plot.
        let x_overhang = layouts
            .iter()
            .filter_map(|pl| {
                let v = pl.xt.values.last()?;
                let px = pl.area.to_px(*v, 0.0).0;
                let half = m.text_w(&format_tick(*v, pl.xt.step), m.s) / 2.0;
                Some(px + half - (pl.area.left + pl.area.width) + 2.0 * m.sf)
            })
            .fold(params.x_overhang, f64::max);
        let next = Params {
            tick_w,
            outside_w: outside_w_of(&outside).max(params.outside_w),
            x_overhang,
        };
        if next == params {
            break;
        }
        params = next;
        layouts = layout(fig, &panels, &exts, m, params)?;
    }
    let mut prims = vec![Prim::Rect {
        rect: PxRect {
            x: 0.0,
            y: 0.0,
            w: f64::from(fig.width),
            h: f64::from(fig.height),
        },
        fill: Some((Color::WHITE, 1.0)),
        stroke: None,
    }];
    if !fig.title.is_empty() {
        prims.push(Prim::Text {
            x: (f64::from(fig.width) / 2.0).round(),
            y: (m.pad() * 0.8).round(),
            text: fig.title.clone(),
            scale: m.title_scale(),
            color: Color::INK,
            anchor: Anchor::Middle,
            bold: true,
            vertical: false,
        });
    }
    for (i, pl) in layouts.iter().enumerate() {
        let legend = boxes[i].as_ref().and_then(|b| {
            if outside[i] {
                let r = pl.area.rect();
                let at = PxRect {
                    x: (r.x + r.w + 8.0 * m.sf).round(),
                    y: r.y,
                    w: b.w,
                    h: b.h,
                };
                Some((b, at))
            } else {
                placed.get(i).copied().flatten().map(|at| (b, at))
            }
        });
        panel_prims(&mut prims, panels[i], pl, &exts[i], legend, m.pad(), m);
    }
    keep_inside(
        &mut prims,
        f64::from(fig.width),
        f64::from(fig.height),
        EDGE * m.sf,
        m.s,
    );
    Ok(Scene {
        width: fig.width,
        height: fig.height,
        prims,
        areas: layouts.iter().map(|pl| pl.area).collect(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clipping_keeps_inside_segments_exact() {
        let a = (1.0, 1.0);
        let b = (5.0, 3.0);
        assert_eq!(clip_segment(a, b, 0.0, 0.0, 10.0, 10.0), Some((a, b)));
        let (p, q) =
            clip_segment((-10.0, 5.0), (20.0, 5.0), 0.0, 0.0, 10.0, 10.0).unwrap_or_default();
        assert_eq!((p, q), ((0.0, 5.0), (10.0, 5.0)));
        assert_eq!(
            clip_segment((-5.0, -5.0), (-1.0, 20.0), 0.0, 0.0, 10.0, 10.0),
            None
        );
    }

    #[test]
    fn runs_break_at_non_finite_points() {
        let area = PlotArea {
            left: 0.0,
            top: 0.0,
            width: 100.0,
            height: 100.0,
            x_range: (0.0, 10.0),
            y_range: (0.0, 10.0),
        };
        let pts = [
            (0.0, 1.0),
            (1.0, 2.0),
            (2.0, f64::NAN),
            (3.0, 2.0),
            (4.0, 3.0),
            (5.0, 4.0),
            (f64::INFINITY, 1.0),
            (7.0, 1.0),
        ];
        let runs = clipped_runs(&pts, &area, 0.0);
        assert_eq!(runs.len(), 2);
        assert_eq!(runs[0].len(), 2);
        assert_eq!(runs[1].len(), 3);
    }
}
