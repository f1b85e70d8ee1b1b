//! The chart model: a [`Figure`] of stacked [`Panel`]s, each holding [`Series`]. This is the
//! only part of the plotting module callers build by hand (tools that plot feature vectors,
//! obstacle presence or robot routes); the renderers read it through `scene`.
//!
//! Everything is a plain value built with chained setters, so a figure can be assembled in
//! one expression and rendered any number of times. Inputs are never trusted: non-finite data
//! points are gaps, nonsensical widths and sizes fall back to defaults, and impossible axis
//! ranges are reported by the renderers as [`super::PlotError`].

/// An opaque RGB colour.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Color {
    pub r: u8,
    pub g: u8,
    pub b: u8,
}

impl Color {
    pub const fn rgb(r: u8, g: u8, b: u8) -> Self {
        Self { r, g, b }
    }

    /// `#rrggbb`, as SVG wants it.
    pub fn hex(self) -> String {
        format!("#{:02x}{:02x}{:02x}", self.r, self.g, self.b)
    }

    pub const WHITE: Color = Color::rgb(255, 255, 255);
    pub const BLACK: Color = Color::rgb(0, 0, 0);
    /// Text and axis frame colour: softer than black, still high contrast.
    pub const INK: Color = Color::rgb(0x33, 0x33, 0x33);
    pub const GRAY: Color = Color::rgb(0x66, 0x66, 0x66);
    pub const LIGHT_GRAY: Color = Color::rgb(0xbb, 0xbb, 0xbb);
    /// Grid lines: visible on white, quiet enough not to compete with data.
    pub const GRID: Color = Color::rgb(0xe5, 0xe5, 0xe5);

    /// The Tableau 10 palette (as in matplotlib's `tab10`), chosen because its colours stay
    /// distinguishable for most colour-vision deficiencies and in greyscale print.
    pub const PALETTE: [Color; 10] = [
        Color::rgb(0x1f, 0x77, 0xb4),
        Color::rgb(0xff, 0x7f, 0x0e),
        Color::rgb(0x2c, 0xa0, 0x2c),
        Color::rgb(0xd6, 0x27, 0x28),
        Color::rgb(0x94, 0x67, 0xbd),
        Color::rgb(0x8c, 0x56, 0x4b),
        Color::rgb(0xe3, 0x77, 0xc2),
        Color::rgb(0x7f, 0x7f, 0x7f),
        Color::rgb(0xbc, 0xbd, 0x22),
        Color::rgb(0x17, 0xbe, 0xcf),
    ];

    /// The `i`-th palette colour, cycling.
    pub fn palette(i: usize) -> Color {
        Self::PALETTE[i % Self::PALETTE.len()]
    }
}

/// Stroke pattern of a line.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Dash {
    #[default]
    Solid,
    Dashed,
    Dotted,
}

impl Dash {
    /// On/off lengths in pixels for a stroke of `width`; `None` for solid. Round caps add
    /// half a width at each end of a dash, so the gaps are sized to stay visible.
    pub fn pattern(self, width: f64) -> Option<[f64; 2]> {
        match self {
            Dash::Solid => None,
            Dash::Dashed => Some([4.0 + 3.0 * width, 3.0 + 2.0 * width]),
            Dash::Dotted => Some([0.01, 2.5 * width + 1.0]),
        }
    }
}

/// Marker shape of a [`SeriesKind::Points`] series.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Marker {
    #[default]
    Circle,
    /// A diagonal cross (x), e.g. a target.
    Cross,
    Square,
}

/// What a series draws.
#[derive(Clone, Debug, PartialEq)]
pub enum SeriesKind {
    /// A polyline through the points in order; a non-finite point breaks the line.
    Line(Vec<(f64, f64)>),
    /// One marker per point.
    Points(Vec<(f64, f64)>, Marker),
    /// A horizontal reference line across the panel at this y.
    HLine(f64),
    /// A vertical reference line across the panel at this x.
    VLine(f64),
    /// Filled circles `(x, y, radius)` in data units (obstacle discs on a map).
    Discs(Vec<(f64, f64, f64)>),
}

/// One labelled, styled thing in a panel.
#[derive(Clone, Debug, PartialEq)]
pub struct Series {
    pub(crate) label: String,
    pub(crate) kind: SeriesKind,
    pub(crate) color: Option<Color>,
    pub(crate) width: f64,
    pub(crate) dash: Dash,
    pub(crate) marker_size: f64,
    pub(crate) fill_alpha: f64,
    pub(crate) in_legend: bool,
}

pub(crate) const DEFAULT_LINE_WIDTH: f64 = 1.5;
pub(crate) const DEFAULT_MARKER_SIZE: f64 = 7.0;
pub(crate) const DEFAULT_FILL_ALPHA: f64 = 0.35;

impl Series {
    fn new(label: &str, kind: SeriesKind) -> Self {
        Self {
            label: label.to_string(),
            kind,
            color: None,
            width: DEFAULT_LINE_WIDTH,
            dash: Dash::Solid,
            marker_size: DEFAULT_MARKER_SIZE,
            fill_alpha: DEFAULT_FILL_ALPHA,
            in_legend: true,
        }
    }

    /// A polyline through `points` (x, y).
    pub fn line(label: &str, points: impl IntoIterator<Item = (f64, f64)>) -> Self {
        Self::new(label, SeriesKind::Line(points.into_iter().collect()))
    }

    /// A polyline of `ys` against their index 0, 1, 2, ... (values per video frame).
    pub fn line_y(label: &str, ys: &[f64]) -> Self {
        Self::line(label, ys.iter().enumerate().map(|(i, &y)| (i as f64, y)))
    }

    /// Markers at `points`.
    pub fn points(
        label: &str,
        points: impl IntoIterator<Item = (f64, f64)>,
        marker: Marker,
    ) -> Self {
        Self::new(
            label,
            SeriesKind::Points(points.into_iter().collect(), marker),
        )
    }

    /// A horizontal reference line (a threshold). Reference lines default to dark grey and
    /// do not use up a palette colour, so the data series keep their usual colours; their
    /// label is written at the right end of the line rather than in the legend.
    pub fn hline(label: &str, y: f64) -> Self {
        Self::new(label, SeriesKind::HLine(y)).width(1.25)
    }

    /// A vertical reference line, labelled at its top.
    pub fn vline(label: &str, x: f64) -> Self {
        Self::new(label, SeriesKind::VLine(x)).width(1.25)
    }

    /// Filled circles `(x, y, radius)`, radius in data units.
    pub fn discs(label: &str, discs: impl IntoIterator<Item = (f64, f64, f64)>) -> Self {
        Self::new(label, SeriesKind::Discs(discs.into_iter().collect()))
    }

    pub fn color(mut self, color: Color) -> Self {
        self.color = Some(color);
        self
    }

    /// Stroke width in pixels; non-finite or non-positive values keep the default.
    pub fn width(mut self, width: f64) -> Self {
        if width.is_finite() && width > 0.0 {
            self.width = width.min(100.0);
        }
        self
    }

    pub fn dash(mut self, dash: Dash) -> Self {
        self.dash = dash;
        self
    }

    /// Changes the marker shape; only meaningful for a points series.
    pub fn marker(mut self, marker: Marker) -> Self {
        if let SeriesKind::Points(_, m) = &mut self.kind {
            *m = marker;
        }
        self
    }

    /// Marker size (diameter) in pixels; non-finite or non-positive values keep the default.
    pub fn marker_size(mut self, size: f64) -> Self {
        if size.is_finite() && size > 0.0 {
            self.marker_size = size.min(200.0);
        }
        self
    }

    /// Opacity of disc fills, 0..=1 (the outline stays opaque).
    pub fn fill_alpha(mut self, alpha: f64) -> Self {
        if alpha.is_finite() {
            self.fill_alpha = alpha.clamp(0.0, 1.0);
        }
        self
    }

    /// Keeps the series out of the legend.
    pub fn no_legend(mut self) -> Self {
        self.in_legend = false;
        self
    }

    pub fn label(&self) -> &str {
        &self.label
    }

    pub fn kind(&self) -> &SeriesKind {
        &self.kind
    }

    pub(crate) fn is_reference(&self) -> bool {
        matches!(self.kind, SeriesKind::HLine(_) | SeriesKind::VLine(_))
    }

    /// Reference lines carry their label next to the line instead, where it is read.
    pub(crate) fn shows_in_legend(&self) -> bool {
        self.in_legend && !self.label.is_empty() && !self.is_reference()
    }
}

/// How an axis range is chosen.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub enum AxisRange {
    /// From the data, rounded out to nice ticks.
    #[default]
    Auto,
    /// Exactly these bounds (`lo < hi`, both finite, or rendering fails with a typed error).
    Fixed(f64, f64),
}

/// Where a panel's legend goes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum LegendPos {
    /// The inner corner hiding the fewest data points; outside on the right when every
    /// corner would hide data.
    #[default]
    Auto,
    TopLeft,
    TopRight,
    BottomLeft,
    BottomRight,
    /// Right of the plot area (all panels of the figure then share the narrower width).
    OutsideRight,
    /// No legend.
    Hidden,
}

/// One subplot: axes, labels, legend and series.
#[derive(Clone, Debug, PartialEq)]
pub struct Panel {
    pub(crate) title: String,
    pub(crate) x_label: String,
    pub(crate) y_label: String,
    pub(crate) x_range: AxisRange,
    pub(crate) y_range: AxisRange,
    pub(crate) legend: LegendPos,
    pub(crate) equal_aspect: bool,
    pub(crate) height_weight: f64,
    pub(crate) series: Vec<Series>,
}

impl Default for Panel {
    fn default() -> Self {
        Self::new()
    }
}

impl Panel {
    pub fn new() -> Self {
        Self {
            title: String::new(),
            x_label: String::new(),
            y_label: String::new(),
            x_range: AxisRange::Auto,
            y_range: AxisRange::Auto,
            legend: LegendPos::Auto,
            equal_aspect: false,
            height_weight: 1.0,
            series: Vec::new(),
        }
    }

    pub fn title(mut self, title: &str) -> Self {
        self.title = title.to_string();
        self
    }

    pub fn x_label(mut self, label: &str) -> Self {
        self.x_label = label.to_string();
        self
    }

    pub fn y_label(mut self, label: &str) -> Self {
        self.y_label = label.to_string();
        self
    }

    /// Fixes the x range (see [`AxisRange::Fixed`]).
    pub fn x_range(mut self, lo: f64, hi: f64) -> Self {
        self.x_range = AxisRange::Fixed(lo, hi);
        self
    }

    /// Fixes the y range (see [`AxisRange::Fixed`]).
    pub fn y_range(mut self, lo: f64, hi: f64) -> Self {
        self.y_range = AxisRange::Fixed(lo, hi);
        self
    }

    pub fn legend(mut self, pos: LegendPos) -> Self {
        self.legend = pos;
        self
    }

    /// One data unit is the same number of pixels on both axes (a top-down map in metres).
    /// The plot area keeps its size; the shorter data range is widened around its centre.
    pub fn equal_aspect(mut self, on: bool) -> Self {
        self.equal_aspect = on;
        self
    }

    /// Share of the figure height relative to the other panels (default 1).
    pub fn height_weight(mut self, weight: f64) -> Self {
        if weight.is_finite() && weight > 0.0 {
            self.height_weight = weight.min(1e6);
        }
        self
    }

    pub fn series(mut self, series: Series) -> Self {
        self.series.push(series);
        self
    }

    /// Adds a series to a panel held by reference (building panels in a loop).
    pub fn push(&mut self, series: Series) {
        self.series.push(series);
    }

    pub fn series_list(&self) -> &[Series] {
        &self.series
    }
}

/// Smallest figure side the layout can fit an axes frame into.
pub const MIN_FIGURE_SIDE: u32 = 64;
/// Largest figure side, so a typo cannot allocate gigabytes.
pub const MAX_FIGURE_SIDE: u32 = 16384;

/// A picture of one or more panels stacked top to bottom, all as wide as the figure.
#[derive(Clone, Debug, PartialEq)]
pub struct Figure {
    pub(crate) width: u32,
    pub(crate) height: u32,
    pub(crate) title: String,
    pub(crate) font_scale: u32,
    pub(crate) panels: Vec<Panel>,
}

impl Figure {
    /// A figure of `width` x `height` pixels (the PNG size and the SVG viewport). The text
    /// scale defaults to 2 (10x14 pixel characters) from 900 pixels width, else 1.
    pub fn new(width: u32, height: u32) -> Self {
        Self {
            width,
            height,
            title: String::new(),
            font_scale: if width >= 900 { 2 } else { 1 },
            panels: Vec::new(),
        }
    }

    pub fn title(mut self, title: &str) -> Self {
        self.title = title.to_string();
        self
    }

    /// Text size of tick and axis labels in steps of 10 px per em (titles are one step
    /// larger); clamped to 1..=6.
    pub fn font_scale(mut self, scale: u32) -> Self {
        self.font_scale = scale.clamp(1, 6);
        self
    }

    pub fn panel(mut self, panel: Panel) -> Self {
        self.panels.push(panel);
        self
    }

    pub fn push(&mut self, panel: Panel) {
        self.panels.push(panel);
    }

    pub fn width(&self) -> u32 {
        self.width
    }

    pub fn height(&self) -> u32 {
        self.height
    }

    pub fn panels(&self) -> &[Panel] {
        &self.panels
    }
}
