//! The text face of all plots: DejaVu Sans Mono (regular and bold, `assets/fonts/`), embedded
//! so that plots render the same on a robot without fonts installed as on a desktop. `raster`
//! draws its outlines by coverage (anti-aliased); `scene` sizes text boxes with the metrics
//! here for both renderers, and the SVG renderer names the same family at the same size.
//!
//! Text is monospace on purpose: the layout measures a label as characters times one
//! advance, which holds for the PNG exactly and for an SVG viewer's monospace fallback
//! closely (they all advance about 0.6 em).
//!
//! A text `scale` (the figure's font scale, titles one more) is `scale * PX_PER_SCALE`
//! pixels per em. The text box of a label has its top at the cap height and its bottom at
//! the lowest descender of printable ASCII; [`Metrics::overshoot`] is how far round and
//! tall glyphs (`(`, `|`, `d`) reach above it.

use ab_glyph::{Font, FontRef, GlyphId};
use std::sync::OnceLock;

static REGULAR_TTF: &[u8] = include_bytes!("../../assets/fonts/DejaVuSansMono.ttf");
static BOLD_TTF: &[u8] = include_bytes!("../../assets/fonts/DejaVuSansMono-Bold.ttf");

/// Pixels per em at text scale 1: ten, so one character advances about six pixels (the
/// advance of the 5x7 bitmap font this face replaced, which the layout was tuned for).
pub const PX_PER_SCALE: f64 = 10.0;

/// What stands in for a character the face has no glyph for.
const MISSING: char = '?';

/// Face metrics in em, measured from the embedded regular face.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Metrics {
    /// Horizontal advance of every glyph.
    pub advance: f64,
    /// Height of the capitals above the baseline (of `H`).
    pub cap: f64,
    /// Depth of the lowest printable ASCII ink below the baseline.
    pub descent: f64,
    /// Height of the tallest printable ASCII ink above the cap height.
    pub overshoot: f64,
}

/// DejaVu Sans Mono 2.37's metrics, for laying out (SVG) if the embedded face does not
/// parse; a test keeps them equal to what the face measures.
const FALLBACK: Metrics = Metrics {
    advance: 1233.0 / 2048.0,
    cap: 1493.0 / 2048.0,
    descent: 483.0 / 2048.0,
    overshoot: (1638.0 - 1493.0) / 2048.0,
};

/// The two parsed faces and their metrics.
pub(crate) struct Faces {
    pub regular: FontRef<'static>,
    pub bold: FontRef<'static>,
    pub metrics: Metrics,
}

impl Faces {
    fn parse() -> Result<Self, String> {
        let parse = |name: &str, bytes: &'static [u8]| {
            FontRef::try_from_slice(bytes).map_err(|e| format!("embedded font {name}: {e}"))
        };
        let regular = parse("DejaVuSansMono.ttf", REGULAR_TTF)?;
        let bold = parse("DejaVuSansMono-Bold.ttf", BOLD_TTF)?;
        let metrics = measure(&regular).ok_or("embedded font DejaVuSansMono.ttf: no metrics")?;
        Ok(Self {
            regular,
            bold,
            metrics,
        })
    }

    /// The glyph `c` is drawn with in `face`, or the stand-in when the face lacks it.
    pub fn glyph_id(face: &FontRef<'static>, c: char) -> GlyphId {
        match face.glyph_id(c) {
            GlyphId(0) => face.glyph_id(MISSING),
            id => id,
        }
    }
}

/// Advance, cap height and the ink extremes of printable ASCII, in em.
fn measure(face: &FontRef<'static>) -> Option<Metrics> {
    let em = f64::from(face.units_per_em()?);
    let advance = f64::from(face.h_advance_unscaled(face.glyph_id('H'))) / em;
    // Outline bounds are in font units, y up from the baseline, but ab_glyph stores them
    // top-left first: `min.y` is the top of the ink and `max.y` its bottom.
    let cap = f64::from(face.outline(face.glyph_id('H'))?.bounds.min.y) / em;
    let (mut top, mut bottom) = (cap, 0.0f64);
    for c in (33u8..=126).map(char::from) {
        if let Some(o) = face.outline(face.glyph_id(c)) {
            top = top.max(f64::from(o.bounds.min.y) / em);
            bottom = bottom.min(f64::from(o.bounds.max.y) / em);
        }
    }
    Some(Metrics {
        advance,
        cap,
        descent: -bottom,
        overshoot: top - cap,
    })
}

/// The embedded faces, parsed once; an error only if an embedded file is corrupt.
pub(crate) fn faces() -> Result<&'static Faces, &'static str> {
    static FACES: OnceLock<Result<Faces, String>> = OnceLock::new();
    FACES
        .get_or_init(Faces::parse)
        .as_ref()
        .map_err(String::as_str)
}

/// The metrics text is laid out with: the embedded face's, else `FALLBACK`.
pub fn metrics() -> Metrics {
    faces().map_or(FALLBACK, |f| f.metrics)
}

/// Pixels per em of text at `scale`.
pub fn size_px(scale: u32) -> f64 {
    f64::from(scale) * PX_PER_SCALE
}

/// Horizontal advance of one character at `scale`, in pixels.
pub fn advance(scale: u32) -> f64 {
    metrics().advance * size_px(scale)
}

/// Cap height at `scale` in pixels: what a label is centred on.
pub fn cap_height(scale: u32) -> f64 {
    metrics().cap * size_px(scale)
}

/// How far tall glyphs reach above the cap height at `scale`, in pixels.
pub fn overshoot(scale: u32) -> f64 {
    metrics().overshoot * size_px(scale)
}

/// Width in pixels of `text` at `scale`: one advance per character.
pub fn text_width(text: &str, scale: u32) -> f64 {
    text.chars().count() as f64 * advance(scale)
}

/// Height in pixels of one line of text at `scale`: cap height plus descenders.
pub fn text_height(scale: u32) -> f64 {
    (metrics().cap + metrics().descent) * size_px(scale)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn embedded_faces_parse_and_match_the_fallback_metrics() {
        let faces = faces().unwrap();
        let m = faces.metrics;
        for (got, want) in [
            (m.advance, FALLBACK.advance),
            (m.cap, FALLBACK.cap),
            (m.descent, FALLBACK.descent),
            (m.overshoot, FALLBACK.overshoot),
        ] {
            assert!((got - want).abs() < 1e-9, "{m:?} vs {FALLBACK:?}");
        }
        // Bold advances exactly as regular, so bold titles measure like regular text.
        let id = faces.bold.glyph_id('W');
        let em = f64::from(faces.bold.units_per_em().unwrap_or(1.0));
        assert_eq!(f64::from(faces.bold.h_advance_unscaled(id)) / em, m.advance);
    }

    #[test]
    fn the_face_is_monospace_over_printable_ascii_and_latin1() {
        let face = &faces().unwrap().regular;
        let want = face.h_advance_unscaled(face.glyph_id('0'));
        for c in (32u8..=126).map(char::from).chain(['é', 'µ', '°', '…']) {
            let id = Faces::glyph_id(face, c);
            assert_ne!(id, GlyphId(0), "{c:?} has no glyph");
            assert_eq!(
                face.h_advance_unscaled(id),
                want,
                "{c:?} advances differently"
            );
        }
    }

    #[test]
    fn missing_glyphs_stand_in_as_question_marks() {
        let face = &faces().unwrap().regular;
        // A private-use code point no font maps.
        assert_eq!(Faces::glyph_id(face, '\u{E123}'), face.glyph_id('?'));
        assert!((text_width("é1", 2) - 2.0 * advance(2)).abs() < 1e-12);
        assert!((advance(1) - 6.02).abs() < 0.01, "{}", advance(1));
    }
}
