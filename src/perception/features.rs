//! The five-element feature vector of thesis Table 5, computed from one frame against the
//! reference frame (the first frame of a session, or a later obstacle-free frame when the
//! reference is refreshed):
//!
//! | index | name | definition |
//! | --- | --- | --- |
//! | 0 | `dcd_ref` | DCD matching distance, centre region vs reference centre |
//! | 1 | `dcd_whole` | DCD matching distance, centre region vs whole frame |
//! | 2 | `htd_ref` | HTD matching distance (option `n`), centre vs reference centre |
//! | 3 | `ehd_ref` | EHD matching distance (150 bins), centre vs reference centre |
//! | 4 | `ehd_amount` | amount of edges in the centre: sum of its 80 reconstructed local bins |
//!
//! The values are raw matching distances (the scaling to the network's input range belongs to
//! the model). The DCD variant, the HTD mode and the frame conditioning are [`FeatureSettings`],
//! recorded in every model file so a model is only ever fed features computed the way it was
//! trained.
//!
//! Feature sets, by the name model files carry: `senlet2006-table5` is Table 5 on the raw frame
//! (the thesis); a `+half` and/or `+gain` suffix means the same five values on the frame after
//! [`super::condition`] halved its resolution and/or normalised its gain. A further `+scd`
//! suffix replaces the colour group (features 0 and 1) by the Scalable Colour Descriptor: the
//! L1 distance of the 256-coefficient SCDs, centre vs reference centre and centre vs whole
//! frame (the thesis' future work item 1 and section 5.4.1.6, "SCD in the place of DCD"). It
//! is a choice of training (`odbot train --features senlet2006-table5+scd`, the report's SCD
//! variant); without it no SCD is computed, so every existing model's features are the
//! same values as before.

use super::condition::{Conditioner, Conditioning};
use crate::par::run_parts;
use crate::vision::dcd::fast::DcdPath;
use crate::vision::htd::{HtdError, HtdMode};
use crate::vision::scd::{self, NumCoeffs, ScalableColor, ScdExtractor};
use crate::vision::{dcd, ehd, htd, Region, RgbImage};
use thiserror::Error;

/// Names of the five features, in vector order (CSV columns, model inputs).
pub const FEATURE_NAMES: [&str; 5] = ["dcd_ref", "dcd_whole", "htd_ref", "ehd_ref", "ehd_amount"];

/// How the descriptors behind the features are computed. Model files record these by name
/// ([`FeatureSettings::htd_mode_name`], [`FeatureSettings::dcd_variant_name`], and
/// `descriptors.extra["dcd_path"]` when the DCD path is not `exact`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FeatureSettings {
    /// HTD mode; `resample` describes the whole 160x120 centre (the XM mode refuses it).
    pub htd_mode: HtdMode,
    /// DCD matching with the variance term (XM default when both carry variance) or without.
    pub dcd_variance: bool,
    /// What is done to the frame before it is described.
    pub conditioning: Conditioning,
    /// Which DCD extractor: the exact (conformance) one or the fast histogram clustering.
    pub dcd_path: DcdPath,
    /// Which descriptor the colour group (features 0 and 1) is computed from.
    pub colour: ColourDescriptor,
}

/// The colour descriptor behind features 0 and 1.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum ColourDescriptor {
    /// The thesis' choice: Dominant Colour (Table 5).
    #[default]
    Dcd,
    /// Scalable Colour, 256 coefficients, XM L1 matching (feature-set suffix `+scd`).
    Scd,
}

/// Name of the thesis' feature vector definition (Table 5 on the raw frame), stored in model
/// files: a model only runs on features computed the way it was trained.
pub const FEATURE_SET: &str = "senlet2006-table5";
/// Feature-set suffix: the frame is described at half resolution.
const HALF_SUFFIX: &str = "+half";
/// Feature-set suffix: the frame's gain is normalised before it is described.
const GAIN_SUFFIX: &str = "+gain";
/// Feature-set suffix: the colour group is SCD instead of DCD.
const SCD_SUFFIX: &str = "+scd";
/// Coefficients of the SCDs the `+scd` colour features compare: all of them, the XM's most
/// detailed form (fewer would only truncate the same histogram's Haar transform).
const SCD_COEFFS: NumCoeffs = NumCoeffs::C256;

impl FeatureSettings {
    /// The feature set's name as model files store it: [`FEATURE_SET`] plus one suffix per
    /// conditioning step.
    pub fn feature_set_name(&self) -> String {
        let mut name = FEATURE_SET.to_string();
        if self.conditioning.half_resolution {
            name.push_str(HALF_SUFFIX);
        }
        if self.conditioning.normalize_gain {
            name.push_str(GAIN_SUFFIX);
        }
        if self.colour == ColourDescriptor::Scd {
            name.push_str(SCD_SUFFIX);
        }
        name
    }

    /// The conditioning and colour descriptor a feature-set name asks for (suffixes in the
    /// order `+half`, `+gain`, `+scd`); `None` for a name this build does not compute.
    pub fn parse_feature_set(feature_set: &str) -> Option<(Conditioning, ColourDescriptor)> {
        let mut rest = feature_set.strip_prefix(FEATURE_SET)?;
        let mut c = Conditioning::NONE;
        if let Some(r) = rest.strip_prefix(HALF_SUFFIX) {
            c.half_resolution = true;
            rest = r;
        }
        if let Some(r) = rest.strip_prefix(GAIN_SUFFIX) {
            c.normalize_gain = true;
            rest = r;
        }
        let mut colour = ColourDescriptor::Dcd;
        if let Some(r) = rest.strip_prefix(SCD_SUFFIX) {
            colour = ColourDescriptor::Scd;
            rest = r;
        }
        rest.is_empty().then_some((c, colour))
    }

    /// The conditioning a feature-set name asks for; `None` for a name this build does not
    /// compute.
    pub fn conditioning_of(feature_set: &str) -> Option<Conditioning> {
        Self::parse_feature_set(feature_set).map(|(c, _)| c)
    }

    /// The HTD mode as model files name it.
    pub fn htd_mode_name(&self) -> &'static str {
        match self.htd_mode {
            HtdMode::Xm => "xm",
            HtdMode::Resample => "resample",
        }
    }

    /// The DCD matching variant as model files name it.
    pub fn dcd_variant_name(&self) -> &'static str {
        if self.dcd_variance {
            "variance"
        } else {
            "plain"
        }
    }

    /// Reads the settings back from a model's names; `None` for names this code does not know.
    pub fn from_names(htd_mode: &str, dcd_variant: &str) -> Option<Self> {
        let htd_mode = match htd_mode {
            "xm" => HtdMode::Xm,
            "resample" => HtdMode::Resample,
            _ => return None,
        };
        let dcd_variance = match dcd_variant {
            "plain" => false,
            "variance" => true,
            _ => return None,
        };
        Some(Self {
            htd_mode,
            dcd_variance,
            conditioning: Conditioning::NONE,
            dcd_path: DcdPath::Exact,
            colour: ColourDescriptor::Dcd,
        })
    }
}

impl Default for FeatureSettings {
    fn default() -> Self {
        Self {
            htd_mode: HtdMode::Resample,
            dcd_variance: false,
            conditioning: Conditioning::NONE,
            dcd_path: DcdPath::Exact,
            colour: ColourDescriptor::Dcd,
        }
    }
}

/// Why a frame's features could not be computed.
#[derive(Debug, Error, PartialEq, Eq)]
pub enum FeatureError {
    #[error("HTD of the centre region: {0}")]
    Htd(#[from] HtdError),
    #[error("frame is {got_w}x{got_h} but the reference frame is {ref_w}x{ref_h}")]
    SizeChanged {
        got_w: usize,
        got_h: usize,
        ref_w: usize,
        ref_h: usize,
    },
}

/// The descriptors of one frame that the features need.
#[derive(Clone, Debug)]
pub struct FrameDescriptors {
    pub width: usize,
    pub height: usize,
    pub centre_dcd: dcd::DominantColor,
    pub whole_dcd: dcd::DominantColor,
    pub centre_htd: htd::HomogeneousTexture,
    pub centre_ehd: ehd::EdgeHistogram,
    /// The centre's and the whole frame's SCDs, only for the `+scd` colour features.
    pub scd: Option<(ScalableColor, ScalableColor)>,
}

/// The feature vector of one frame.
pub type Features = [f64; 5];

/// The descriptors of one region, borrowed.
#[derive(Clone, Copy, Debug)]
pub struct RegionView<'a> {
    pub dcd: &'a dcd::DominantColor,
    pub htd: &'a htd::HomogeneousTexture,
    pub ehd: &'a ehd::EdgeHistogram,
}

/// Table 5 for one region: DCD against the reference's same region, DCD against the whole
/// frame, HTD and EHD against the reference's same region, and the amount of edges. The
/// centre region's vector is the network's input; the side regions use the same rule.
pub fn region_features(
    cur: RegionView,
    reference: RegionView,
    whole_dcd: &dcd::DominantColor,
    settings: &FeatureSettings,
) -> Features {
    let m = dcd::DcdMatch {
        variance: settings.dcd_variance,
        spatial_coherency: false,
    };
    [
        dcd::distance(cur.dcd, reference.dcd, m),
        dcd::distance(cur.dcd, whole_dcd, m),
        htd::distance(cur.htd, reference.htd, htd::HtdMatch::default()),
        ehd::distance(cur.ehd, reference.ehd),
        cur.ehd.amount(),
    ]
}

/// The three extractors (with their scratch buffers) the Table 5 features read, set up as
/// the features use them; shared by the centre features and the side regions.
pub(crate) struct Extractors {
    pub(crate) dcd: dcd::fast::PathDcd,
    pub(crate) htd: htd::HtdExtractor,
    pub(crate) ehd: ehd::EhdExtractor,
    /// Only for the `+scd` colour features.
    pub(crate) scd: Option<ScdExtractor>,
}

impl Extractors {
    pub(crate) fn new(settings: FeatureSettings) -> Self {
        Self {
            // The features match DCDs without spatial coherency, so none is computed. A
            // half-resolution frame has a quarter of the pixels and far fewer colours: a
            // quarter of the L*u*v* cache (1 MiB) holds them (the values are exact either way).
            dcd: dcd::fast::PathDcd::with_cache_bits(
                settings.dcd_path,
                if settings.conditioning.half_resolution {
                    dcd::CACHE_BITS - 2
                } else {
                    dcd::CACHE_BITS
                },
            ),
            htd: htd::HtdExtractor::new(settings.htd_mode),
            ehd: ehd::EhdExtractor::new(),
            scd: (settings.colour == ColourDescriptor::Scd).then(ScdExtractor::new),
        }
    }
}

/// Computes descriptors and features frame after frame, holding the reference frame's
/// descriptors and the extractors' scratch buffers.
pub struct FeatureExtractor {
    settings: FeatureSettings,
    conditioner: Conditioner,
    x: Extractors,
    reference: Option<FrameDescriptors>,
    /// Threads one frame's descriptors may use ([`FeatureExtractor::set_threads`]).
    threads: usize,
}

/// Most threads one frame's descriptors are split over: the centre's DCDs, the centre's
/// texture and edges, and the side regions (the parts of `FeatureExtractor::describe_with`).
pub const MAX_FRAME_PARTS: usize = 3;

impl FeatureExtractor {
    pub fn new(settings: FeatureSettings) -> Self {
        Self {
            settings,
            conditioner: Conditioner::new(settings.conditioning),
            x: Extractors::new(settings),
            reference: None,
            threads: 1,
        }
    }

    pub fn settings(&self) -> FeatureSettings {
        self.settings
    }

    /// Lets one frame's descriptors run on up to `threads` threads (1, the default, is all on
    /// the caller's thread; more than [`MAX_FRAME_PARTS`] adds nothing). The values do not
    /// depend on it: each part has its own extractor, and the parts are joined before the
    /// features are computed. Worth it where one frame's latency counts (the daemon);
    /// callers that already run many sequences in parallel keep 1.
    pub fn set_threads(&mut self, threads: usize) {
        self.threads = threads.max(1);
    }

    pub fn threads(&self) -> usize {
        self.threads
    }

    /// The frame the last [`FeatureExtractor::describe`] described, when conditioning changed
    /// it (`None` without conditioning: then it is the frame given).
    pub fn last_conditioned(&self) -> Option<&RgbImage> {
        self.conditioner.last()
    }

    /// Describes a frame (the per-frame descriptor set: DCD centre and whole, HTD and EHD
    /// centre), after the settings' conditioning. Sizes in the result are the camera frame's.
    pub fn describe(&mut self, frame: &RgbImage) -> Result<FrameDescriptors, FeatureError> {
        self.describe_with(frame, None)
    }

    /// [`FeatureExtractor::describe`], running `beside` on the same conditioned frame (the
    /// side regions' descriptors) as one more part, split over [`FeatureExtractor::threads`]
    /// threads: the centre's two DCDs (one grouping of the frame's colours), the centre's
    /// HTD and EHD, and `beside`. With two threads the centre runs beside `beside` (or,
    /// without it, the DCDs beside the texture); with three, each part has its own.
    pub(crate) fn describe_with(
        &mut self,
        frame: &RgbImage,
        beside: Option<&mut (dyn FnMut(&RgbImage) + Send)>,
    ) -> Result<FrameDescriptors, FeatureError> {
        let (w, h) = (frame.width(), frame.height());
        let threads = self.threads;
        let Extractors { dcd, htd, ehd, scd } = &mut self.x;
        let img = self.conditioner.apply(frame);
        let centre_rect = Region::Center.rect(img.width(), img.height());
        let centre = img.crop(centre_rect);
        let (mut dcds, mut texture) = (None, None);
        // The SCDs run with the DCDs (the colour part); without `+scd` there is nothing to do.
        let mut scds = None;
        {
            let mut dcd_part = || {
                dcds = Some(dcd.extract_frame(&img.view(), centre_rect));
                if let Some(x) = scd.as_mut() {
                    scds = Some((x.extract(&centre), x.extract(&img.view())));
                }
            };
            let mut texture_part = || texture = Some((htd.extract(&centre), ehd.extract(&centre)));
            let side_part = beside.map(|f| move || f(img));
            match (threads, side_part) {
                (1, side_part) => {
                    dcd_part();
                    texture_part();
                    if let Some(mut p) = side_part {
                        p();
                    }
                }
                (_, None) => run_parts(dcd_part, vec![Box::new(texture_part)]),
                (2, Some(p)) => run_parts(
                    || {
                        dcd_part();
                        texture_part();
                    },
                    vec![Box::new(p)],
                ),
                (_, Some(p)) => run_parts(dcd_part, vec![Box::new(texture_part), Box::new(p)]),
            }
        }
        match (dcds, texture) {
            (Some((whole_dcd, centre_dcd)), Some((Ok(centre_htd), centre_ehd))) => {
                Ok(FrameDescriptors {
                    width: w,
                    height: h,
                    centre_htd,
                    centre_dcd,
                    whole_dcd,
                    centre_ehd,
                    scd: scds,
                })
            }
            (_, Some((Err(e), _))) => Err(e.into()),
            // `run_parts` returns only after every part ran.
            _ => unreachable!("every part of the frame ran"),
        }
    }

    /// The reference frame's descriptors, if one is set.
    pub fn reference(&self) -> Option<&FrameDescriptors> {
        self.reference.as_ref()
    }

    /// Makes `d` the reference (the first frame, or an obstacle-free frame when refreshing).
    pub fn set_reference(&mut self, d: FrameDescriptors) {
        self.reference = Some(d);
    }

    /// Forgets the reference; the next frame becomes it.
    pub fn clear_reference(&mut self) {
        self.reference = None;
    }

    /// Features of a described frame against the reference; the first frame described becomes
    /// the reference (its reference distances are then 0).
    pub fn features_of(&mut self, d: &FrameDescriptors) -> Result<Features, FeatureError> {
        let reference = self.reference.get_or_insert_with(|| d.clone());
        if (reference.width, reference.height) != (d.width, d.height) {
            return Err(FeatureError::SizeChanged {
                got_w: d.width,
                got_h: d.height,
                ref_w: reference.width,
                ref_h: reference.height,
            });
        }
        let mut f = region_features(
            RegionView {
                dcd: &d.centre_dcd,
                htd: &d.centre_htd,
                ehd: &d.centre_ehd,
            },
            RegionView {
                dcd: &reference.centre_dcd,
                htd: &reference.centre_htd,
                ehd: &reference.centre_ehd,
            },
            &d.whole_dcd,
            &self.settings,
        );
        if self.settings.colour == ColourDescriptor::Scd {
            // Both frames were described with the same settings, so both carry SCDs.
            if let (Some((centre, whole)), Some((ref_centre, _))) = (&d.scd, &reference.scd) {
                f[0] = scd::distance(centre, ref_centre, SCD_COEFFS);
                f[1] = scd::distance(centre, whole, SCD_COEFFS);
            }
        }
        Ok(f)
    }

    /// Describes a frame and returns its features.
    pub fn features(&mut self, img: &RgbImage) -> Result<Features, FeatureError> {
        let d = self.describe(img)?;
        self.features_of(&d)
    }
}

/// A centred moving average over `window` frames (odd), the "smoothed feature vector" of the
/// thesis' figures 53, 57, ...; at the ends the window shrinks to what exists.
pub fn smooth(series: &[f64], window: usize) -> Vec<f64> {
    let half = window / 2;
    (0..series.len())
        .map(|i| {
            let lo = i.saturating_sub(half);
            let hi = (i + half + 1).min(series.len());
            series[lo..hi].iter().sum::<f64>() / (hi - lo) as f64
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn feature_set_names_round_trip_and_unknown_ones_are_refused() {
        for (half_resolution, normalize_gain) in
            [(false, false), (true, false), (false, true), (true, true)]
        {
            let s = FeatureSettings {
                conditioning: Conditioning {
                    half_resolution,
                    normalize_gain,
                },
                ..FeatureSettings::default()
            };
            let name = s.feature_set_name();
            assert_eq!(
                FeatureSettings::conditioning_of(&name),
                Some(s.conditioning),
                "{name}"
            );
        }
        assert_eq!(FeatureSettings::default().feature_set_name(), FEATURE_SET);
        let scd = FeatureSettings {
            colour: ColourDescriptor::Scd,
            conditioning: Conditioning {
                half_resolution: true,
                normalize_gain: false,
            },
            ..FeatureSettings::default()
        };
        assert_eq!(scd.feature_set_name(), "senlet2006-table5+half+scd");
        assert_eq!(
            FeatureSettings::parse_feature_set(&scd.feature_set_name()),
            Some((scd.conditioning, ColourDescriptor::Scd))
        );
        for bad in [
            "table5",
            "senlet2006-table5+gain+half",
            "senlet2006-table5+half+half",
            "senlet2006-table5+blur",
            "senlet2006-table5+scd+half",
        ] {
            assert_eq!(FeatureSettings::conditioning_of(bad), None, "{bad}");
        }
    }

    #[test]
    fn scd_colour_features_replace_only_the_colour_group() {
        let frame = |side: usize| {
            RgbImage::from_fn(320, 240, |x, y| {
                if (160 - side / 2..160 + side / 2).contains(&x)
                    && (120 - side / 2..120 + side / 2).contains(&y)
                {
                    [40, 170, 60]
                } else if y < 120 {
                    [150, 190, 235]
                } else {
                    [130, 95, 60]
                }
            })
        };
        let run = |colour| {
            let mut fx = FeatureExtractor::new(FeatureSettings {
                colour,
                ..FeatureSettings::default()
            });
            let first = fx.features(&frame(8)).expect("reference");
            (first, fx.features(&frame(100)).expect("frame"))
        };
        let (dcd_ref, dcd) = run(ColourDescriptor::Dcd);
        let (scd_ref, scd) = run(ColourDescriptor::Scd);
        assert_eq!(
            scd_ref[0], 0.0,
            "the reference is at distance 0 from itself"
        );
        assert_eq!(dcd_ref[0], 0.0);
        assert!(scd[0] > 0.0, "a grown obstacle moves the centre's SCD");
        assert_ne!(scd[0], dcd[0]);
        assert_eq!(
            scd[2..],
            dcd[2..],
            "texture and edge features are untouched"
        );
    }

    #[test]
    fn smoothing_keeps_length_and_constant_series() {
        let s = smooth(&[1.0, 1.0, 1.0, 1.0], 5);
        assert_eq!(s, vec![1.0; 4]);
        let s = smooth(&[0.0, 3.0, 0.0], 3);
        assert_eq!(s, vec![1.5, 1.0, 1.5]);
    }
}
