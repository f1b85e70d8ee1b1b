//! Plots for people to look at: feature vectors and obstacle presence over video frames (the
//! figures of the thesis), and top-down maps of robot routes and obstacle discs. The offline
//! tools build a [`Figure`] of stacked [`Panel`]s holding [`Series`] and save it as SVG or
//! PNG; nothing on the robot's control path depends on this module.
//!
//! ```no_run
//! use odbot::plot::{Dash, Figure, Panel, Series};
//! let presence: Vec<f64> = (0..153).map(|i| (i as f64 / 20.0).sin().abs()).collect();
//! let fig = Figure::new(900, 400).panel(
//!     Panel::new()
//!         .title("Obstacle presence")
//!         .x_label("frame")
//!         .y_label("presence")
//!         .y_range(0.0, 1.0)
//!         .series(Series::line_y("presence", &presence))
//!         .series(Series::hline("threshold 0.55", 0.55).dash(Dash::Dashed)),
//! );
//! fig.save("presence.png")?;
//! # Ok::<(), odbot::plot::PlotError>(())
//! ```
//!
//! Layout happens once in `scene` and yields drawing primitives that the SVG writer
//! (`svg`) and the built-in rasteriser (`raster`, with the embedded DejaVu Sans Mono of
//! [`font`], drawn through `ab_glyph`) both consume, so the two formats show the same
//! picture and no system fonts are needed. No text leaves the canvas: one that would is
//! moved inside, set smaller, or as a last resort cut with an ellipsis (`scene`).
//!
//! # Why not `plotters`
//!
//! Issue 19 asked to switch to `plotters` or keep this with a measured reason; measured
//! 2026-12-18 (`docs/performance.md`, "Plot stack"), in scratch projects built with
//! `cargo build --release` that write an 800x400 line chart with a title to PNG, each next to a
//! baseline that writes a PNG with `image` alone (odbot links that already):
//!
//! - binary size: `plotters` (`bitmap_backend`, `bitmap_encoder`, `line_series`, `ab_glyph`)
//!   adds 765 KB stripped, `ab_glyph` alone 470 KB, both with the same 343 KB embedded font,
//!   so 422 KB against 127 KB of code;
//! - build: `plotters` adds 14 crates, among them a second `image` (0.24, with `png` 0.17 and
//!   `jpeg-decoder`) beside odbot's 0.25; `ab_glyph` adds 4; the clean release build takes
//!   27-29 s more CPU time with `plotters`, 5-6 s more with `ab_glyph`;
//! - output: `plotters`' bitmap backend draws 1-pixel lines without anti-aliasing, and maps,
//!   outside legends that dodge data and one layout for SVG and PNG would still be ours to
//!   write. This stack anti-aliases every shape and, since issue 19, its text.
//!
//! odbot's own release binary grew by 809 KB stripped with this change: 677 KB the two
//! embedded faces, 132 KB `ab_glyph` and the text code. So the stack stays, with `ab_glyph`
//! for the one part a crate does better: font outlines.

pub mod font;
pub mod model;
mod raster;
mod scene;
mod svg;
pub mod ticks;

#[cfg(test)]
mod tests;

pub use model::{
    AxisRange, Color, Dash, Figure, LegendPos, Marker, Panel, Series, SeriesKind, MAX_FIGURE_SIDE,
    MIN_FIGURE_SIDE,
};
pub use scene::PlotArea;

use crate::vision::RgbImage;
use std::path::Path;
use thiserror::Error;

/// Why a figure could not be rendered or saved.
#[derive(Debug, Error)]
pub enum PlotError {
    #[error(
        "figure size {width}x{height} is outside {MIN_FIGURE_SIDE}..={MAX_FIGURE_SIDE} pixels per side"
    )]
    BadSize { width: u32, height: u32 },
    #[error("figure {width}x{height} is too small to lay out {panels} panel(s)")]
    TooSmall {
        width: u32,
        height: u32,
        panels: usize,
    },
    #[error("panel {panel}: {axis} range [{lo}, {hi}] is empty or not finite")]
    InvalidRange {
        panel: usize,
        axis: char,
        lo: f64,
        hi: f64,
    },
    #[error("cannot save plot {path}: unknown extension (use .svg or .png)")]
    UnknownFormat { path: String },
    #[error("cannot write plot {path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    /// Only if an embedded font file is corrupt (a broken build); SVG output still works.
    #[error("cannot draw text in a PNG: {reason}")]
    Font { reason: String },
    #[error("cannot encode PNG{}: {reason}", path.as_deref().map(|p| format!(" {p}")).unwrap_or_default())]
    Png {
        path: Option<String>,
        reason: String,
    },
}

/// Output formats [`Figure::save`] picks from the file extension.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    Svg,
    Png,
}

impl Format {
    /// The format for `path`'s extension (case-insensitive), or a typed error naming it.
    pub fn from_path(path: &Path) -> Result<Self, PlotError> {
        let ext = path
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase);
        match ext.as_deref() {
            Some("svg") => Ok(Format::Svg),
            Some("png") => Ok(Format::Png),
            _ => Err(PlotError::UnknownFormat {
                path: path.display().to_string(),
            }),
        }
    }
}

impl Figure {
    /// Where each panel's data lands in the rendered picture, top panel first.
    pub fn plot_areas(&self) -> Result<Vec<PlotArea>, PlotError> {
        Ok(scene::build(self)?.areas)
    }

    /// The figure as an SVG document.
    pub fn to_svg(&self) -> Result<String, PlotError> {
        Ok(svg::render(&scene::build(self)?))
    }

    /// The figure rasterised to an RGB image of exactly `width` x `height` pixels.
    pub fn render(&self) -> Result<RgbImage, PlotError> {
        let scene = scene::build(self)?;
        let faces = font::faces().map_err(|reason| PlotError::Font {
            reason: reason.to_string(),
        })?;
        let (w, h) = (scene.width as usize, scene.height as usize);
        RgbImage::new(w, h, raster::render(&scene, faces)).map_err(|e| PlotError::Png {
            path: None,
            reason: e.to_string(),
        })
    }

    /// The figure as PNG file bytes.
    pub fn to_png(&self) -> Result<Vec<u8>, PlotError> {
        use image::ImageEncoder;
        let img = self.render()?;
        let mut bytes = Vec::new();
        image::codecs::png::PngEncoder::new(&mut bytes)
            .write_image(
                img.data(),
                self.width,
                self.height,
                image::ExtendedColorType::Rgb8,
            )
            .map_err(|e| PlotError::Png {
                path: None,
                reason: e.to_string(),
            })?;
        Ok(bytes)
    }

    /// Writes the figure to `path` as SVG or PNG, chosen by the extension.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<(), PlotError> {
        let path = path.as_ref();
        let bytes = match Format::from_path(path)? {
            Format::Svg => self.to_svg()?.into_bytes(),
            Format::Png => self.to_png().map_err(|e| match e {
                PlotError::Png { reason, .. } => PlotError::Png {
                    path: Some(path.display().to_string()),
                    reason,
                },
                other => other,
            })?,
        };
        std::fs::write(path, bytes).map_err(|source| PlotError::Io {
            path: path.display().to_string(),
            source,
        })
    }
}
