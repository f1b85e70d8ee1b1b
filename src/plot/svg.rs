//! The SVG renderer: writes a laid-out `Scene` as hand-written SVG 1.1
//! XML. [`super::Figure::to_svg`] calls it. Text stays text (`<text>`, searchable and sharp
//! at any zoom) in DejaVu Sans Mono, the face the layout was measured with and the PNG is
//! drawn with, at the same size, so labels occupy the same boxes as in the PNG (a viewer
//! without it falls back to another monospace font of about the same advance).

use super::font;
use super::model::Color;
use super::scene::{Anchor, Prim, PxRect, Scene};
use std::fmt::Write;

/// Escapes text for XML content and attribute values. Characters XML 1.0 forbids (most
/// control characters) become `?` so the document always parses.
pub(crate) fn escape(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&apos;"),
            '\t' | '\n' | '\r' => out.push(c),
            c if (c as u32) < 0x20 || c == '\u{FFFE}' || c == '\u{FFFF}' => out.push('?'),
            c => out.push(c),
        }
    }
    out
}

/// Numbers with two decimals at most: enough for pixels, and keeps the file small.
fn n(v: f64) -> String {
    let r = (v * 100.0).round() / 100.0;
    if r == r.trunc() {
        format!("{}", r as i64)
    } else {
        let s = format!("{r:.2}");
        s.trim_end_matches('0').to_string()
    }
}

fn paint(attr: &str, c: Color, alpha: f64) -> String {
    if alpha >= 1.0 {
        format!(r#" {attr}="{}""#, c.hex())
    } else {
        format!(
            r#" {attr}="{}" {attr}-opacity="{}""#,
            c.hex(),
            n(alpha.max(0.0))
        )
    }
}

fn fill_stroke(fill: Option<(Color, f64)>, stroke: Option<(Color, f64)>) -> String {
    let mut s = match fill {
        Some((c, a)) => paint("fill", c, a),
        None => r#" fill="none""#.to_string(),
    };
    if let Some((c, w)) = stroke {
        let _ = write!(s, r#" stroke="{}" stroke-width="{}""#, c.hex(), n(w));
    }
    s
}

const FONT_FAMILY: &str = "DejaVu Sans Mono, Menlo, Consolas, monospace";

/// SVG font size (pixels per em) of text at `scale`: the PNG's.
fn font_size(scale: u32) -> f64 {
    font::size_px(scale)
}

fn rect_attrs(r: &PxRect) -> String {
    format!(
        r#"x="{}" y="{}" width="{}" height="{}""#,
        n(r.x),
        n(r.y),
        n(r.w.max(0.0)),
        n(r.h.max(0.0))
    )
}

/// Writes the scene as an SVG document.
pub(crate) fn render(scene: &Scene) -> String {
    let mut out = String::new();
    let _ = writeln!(out, r#"<?xml version="1.0" encoding="UTF-8"?>"#);
    let _ = writeln!(
        out,
        r#"<svg xmlns="http://www.w3.org/2000/svg" version="1.1" width="{w}" height="{h}" viewBox="0 0 {w} {h}" font-family="{FONT_FAMILY}">"#,
        w = scene.width,
        h = scene.height
    );
    let mut clip_id = 0usize;
    for p in &scene.prims {
        match p {
            Prim::Rect { rect, fill, stroke } => {
                let _ = writeln!(
                    out,
                    "<rect {}{}/>",
                    rect_attrs(rect),
                    fill_stroke(*fill, *stroke)
                );
            }
            Prim::Polyline {
                points,
                color,
                width,
                dash,
            } => {
                let pts: Vec<String> = points
                    .iter()
                    .map(|&(x, y)| format!("{},{}", n(x), n(y)))
                    .collect();
                let dash_attr = dash.pattern(*width).map_or(String::new(), |[on, off]| {
                    format!(r#" stroke-dasharray="{} {}""#, n(on.max(0.01)), n(off))
                });
                let _ = writeln!(
                    out,
                    r#"<polyline points="{}" fill="none" stroke="{}" stroke-width="{}" stroke-linecap="round" stroke-linejoin="round"{}/>"#,
                    pts.join(" "),
                    color.hex(),
                    n(*width),
                    dash_attr
                );
            }
            Prim::Ellipse {
                cx,
                cy,
                rx,
                ry,
                fill,
                stroke,
            } => {
                let _ = writeln!(
                    out,
                    r#"<ellipse cx="{}" cy="{}" rx="{}" ry="{}"{}/>"#,
                    n(*cx),
                    n(*cy),
                    n(rx.max(0.0)),
                    n(ry.max(0.0)),
                    fill_stroke(*fill, *stroke)
                );
            }
            Prim::Text {
                x,
                y,
                text,
                scale,
                color,
                anchor,
                bold,
                vertical,
            } => {
                let size = font_size(*scale);
                let cap = font::cap_height(*scale);
                let weight = if *bold { r#" font-weight="bold""# } else { "" };
                let (anchor_attr, bx, by, transform) = if *vertical {
                    // Centred on (x, y) like the PNG: the text box (cap top to descenders)
                    // centred on y before the quarter turn, which maps down to right.
                    (
                        "middle",
                        *x,
                        *y - font::text_height(*scale) / 2.0 + cap,
                        format!(r#" transform="rotate(-90 {} {})""#, n(*x), n(*y)),
                    )
                } else {
                    let a = match anchor {
                        Anchor::Start => "start",
                        Anchor::Middle => "middle",
                        Anchor::End => "end",
                    };
                    (a, *x, *y + cap, String::new())
                };
                let _ = writeln!(
                    out,
                    r#"<text x="{}" y="{}" font-size="{}" fill="{}" text-anchor="{}"{}{}>{}</text>"#,
                    n(bx),
                    n(by),
                    n(size),
                    color.hex(),
                    anchor_attr,
                    weight,
                    transform,
                    escape(text)
                );
            }
            Prim::ClipBegin(r) => {
                clip_id += 1;
                let _ = writeln!(
                    out,
                    r#"<clipPath id="clip{clip_id}"><rect {}/></clipPath>"#,
                    rect_attrs(r)
                );
                let _ = writeln!(out, r#"<g clip-path="url(#clip{clip_id})">"#);
            }
            Prim::ClipEnd => {
                let _ = writeln!(out, "</g>");
            }
        }
    }
    out.push_str("</svg>\n");
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn escapes_markup_and_controls() {
        assert_eq!(
            escape(r#"a<b & "c" 'd'>"#),
            "a&lt;b &amp; &quot;c&quot; &apos;d&apos;&gt;"
        );
        assert_eq!(escape("x\u{1}y"), "x?y");
    }

    #[test]
    fn numbers_are_short() {
        assert_eq!(n(3.0), "3");
        assert_eq!(n(2.5), "2.5");
        assert_eq!(n(1.234), "1.23");
        assert_eq!(n(-0.5), "-0.5");
    }
}
