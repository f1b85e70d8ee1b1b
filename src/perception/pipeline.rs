//! The per-frame perception stage: descriptors and features of a frame against the reference
//! frame, then the presence network. One [`Perception`] per camera stream; `odbot presence`,
//! the simulator's vision controller, the daemon and replay all run this same code.
//!
//! Reference frame: the first frame (thesis section 6.2). Optionally (off by default; the
//! thesis' future work) the reference is refreshed from a frame believed obstacle-free: after
//! `frames` consecutive frames whose presence stayed below `below`, the current frame becomes
//! the reference, so slow changes of lighting and scenery do not accumulate into presence.

use super::features::{
    ColourDescriptor, FeatureError, FeatureExtractor, FeatureSettings, Features, FrameDescriptors,
    FEATURE_SET,
};
use super::mlp::{InputMask, PresenceEstimator};
use super::model::{Model, MAX_SMOOTHING_FRAMES};
use super::sides::{SideDescriptors, SideExtractor, SidePresence};
use crate::vision::dcd::fast::DcdPath;
use crate::vision::dcd::DominantColor;
use crate::vision::RgbImage;
use thiserror::Error;

pub use super::model::RefreshPolicy;

#[derive(Debug, Error)]
pub enum PerceptionError {
    #[error("model was trained on feature set {0:?}; this build computes {FEATURE_SET:?}, optionally with the suffixes +half, +gain and +scd (in that order)")]
    FeatureSet(String),
    #[error("model names descriptor settings this build does not know: HTD mode {htd:?}, DCD variant {dcd:?}")]
    Settings { htd: String, dcd: String },
    #[error("model names DCD path {0:?}; this build knows \"exact\" and \"fast\"")]
    DcdPath(String),
}

/// The DCD path a model's features were computed with: `descriptors.extra["dcd_path"]`,
/// `exact` when absent (every model written before the fast path existed).
pub fn model_dcd_path(model: &Model) -> Result<DcdPath, PerceptionError> {
    match model.descriptors.extra.get("dcd_path") {
        None => Ok(DcdPath::Exact),
        Some(name) => DcdPath::parse(name).ok_or_else(|| PerceptionError::DcdPath(name.clone())),
    }
}

/// The result of one frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FrameResult {
    /// The raw Table 5 features.
    pub features: Features,
    /// Obstacle presence in [0, 1]: the network's output, averaged over the model's smoothing
    /// window.
    pub presence: f64,
    /// The network's output on this frame alone.
    pub raw_presence: f64,
    /// Whether this frame became the reference.
    pub new_reference: bool,
}

pub struct Perception {
    features: FeatureExtractor,
    estimator: PresenceEstimator,
    refresh: Option<RefreshPolicy>,
    clear_streak: u32,
    /// The centre's recent raw presences (the model's smoothing window).
    recent: Window,
    /// The sides' recent raw presences, left and right.
    recent_sides: [Window; 2],
    /// Side presences, when enabled ([`Perception::enable_sides`]).
    sides: Option<SideState>,
}

/// What the side presences need between frames: the extractor (with the reference's side
/// descriptors) and the last processed frame's whole-image DCD.
struct SideState {
    extractor: SideExtractor,
    last_whole: Option<DominantColor>,
    /// The last processed frame's side descriptors, when they were described beside its
    /// centre (more than one thread): taken by the next [`Perception::process_sides`].
    described: Option<Result<SideDescriptors, FeatureError>>,
}

impl Perception {
    /// Perception with `model`'s descriptor and stream settings; `zero` overrides the model's
    /// own ablation mask when given (`odbot presence --zero`), `refresh` its reference policy.
    pub fn new(
        model: &Model,
        zero: Option<InputMask>,
        refresh: Option<RefreshPolicy>,
    ) -> Result<Self, PerceptionError> {
        Self::with_dcd_path(model, zero, refresh, None)
    }

    /// [`Perception::new`] with the DCD path chosen by the caller (config
    /// `perception.dcd_path`, `--dcd-path`); `None` = the path the model records. Running a
    /// model on the other path than it was trained on is allowed, with a warning: on the test
    /// set of `tests/dcd_fast.rs` the default model keeps 99.6 % of its decisions, and its
    /// presence moves by more than 0.02 on 4.1 % of the frames (`docs/performance.md`).
    pub fn with_dcd_path(
        model: &Model,
        zero: Option<InputMask>,
        refresh: Option<RefreshPolicy>,
        dcd_path: Option<DcdPath>,
    ) -> Result<Self, PerceptionError> {
        let d = &model.descriptors;
        let trained = model_dcd_path(model)?;
        let path = dcd_path.unwrap_or(trained);
        if path != trained {
            tracing::warn!(
                "DCD path {:?} differs from the model's {:?} (features computed another way than in training)",
                path.name(),
                trained.name()
            );
        }
        let (conditioning, colour) = FeatureSettings::parse_feature_set(&d.feature_set)
            .ok_or_else(|| PerceptionError::FeatureSet(d.feature_set.clone()))?;
        let settings = FeatureSettings {
            dcd_path: path,
            conditioning,
            colour,
            ..FeatureSettings::from_names(&d.htd_mode, &d.dcd_variant).ok_or_else(|| {
                PerceptionError::Settings {
                    htd: d.htd_mode.clone(),
                    dcd: d.dcd_variant.clone(),
                }
            })?
        };
        let mut net = model.net.clone();
        if let Some(mask) = zero {
            net.mask = mask;
        }
        let window = model.stream.smoothing_frames;
        Ok(Self {
            features: FeatureExtractor::new(settings),
            estimator: PresenceEstimator::new(net),
            refresh: refresh.or(model.stream.reference_refresh),
            clear_streak: 0,
            recent: Window::new(window),
            recent_sides: [Window::new(window), Window::new(window)],
            sides: None,
        })
    }

    /// Makes [`Perception::process_sides`] available. The side reference is taken from the
    /// next frame that becomes the reference (enable before the first frame); when a
    /// reference already exists, from the first frame whose sides are processed.
    pub fn enable_sides(&mut self) {
        if self.features.settings().colour == ColourDescriptor::Scd {
            // The side regions carry DCD colour features only; an SCD model reads them on
            // another scale than it was trained on (no side presence was measured with one).
            tracing::warn!(
                "the side presences of a +scd model use DCD colour features the network was not trained on"
            );
        }
        if self.sides.is_none() {
            self.sides = Some(SideState {
                extractor: SideExtractor::new(self.features.settings()),
                last_whole: None,
                described: None,
            });
        }
    }

    pub fn sides_enabled(&self) -> bool {
        self.sides.is_some()
    }

    /// Presence of the left and right halves of the frame last given to
    /// [`Perception::process`] (pass the same frame): two more regions' descriptors, so
    /// callers ask only when their avoidance policy reads them. `None` when sides are not
    /// enabled or no frame was processed yet.
    pub fn process_sides(&mut self, img: &RgbImage) -> Option<Result<SidePresence, FeatureError>> {
        let state = self.sides.as_mut()?;
        let whole = state.last_whole.as_ref()?;
        let described = match state.described.take() {
            Some(d) => d,
            // The sides are described on the frame the centre was: the conditioned one.
            None => state
                .extractor
                .describe(self.features.last_conditioned().unwrap_or(img)),
        };
        let result = described.and_then(|d| {
            let [lf, rf] = state.extractor.features_of(&d, whole)?;
            let [wl, wr] = &mut self.recent_sides;
            Ok(SidePresence {
                left: wl.push(self.estimator.presence(&lf)),
                right: wr.push(self.estimator.presence(&rf)),
                left_features: lf,
                right_features: rf,
            })
        });
        Some(result)
    }

    /// Lets one frame's descriptors use up to `threads` threads: the centre's parts, and the
    /// side regions beside the centre when sides are enabled (then
    /// [`Perception::process`] describes the sides too, and [`Perception::process_sides`]
    /// only matches them). Same values whatever the count; see
    /// [`FeatureExtractor::set_threads`](super::features::FeatureExtractor::set_threads).
    pub fn set_threads(&mut self, threads: usize) {
        self.features.set_threads(threads);
    }

    pub fn settings(&self) -> FeatureSettings {
        self.features.settings()
    }

    /// Forgets the reference frame: the next frame becomes it.
    pub fn reset_reference(&mut self) {
        self.features.clear_reference();
        self.clear_streak = 0;
        self.recent.clear();
        self.recent_sides.iter_mut().for_each(Window::clear);
        if let Some(s) = &mut self.sides {
            s.extractor.clear_reference();
            s.last_whole = None;
            s.described = None;
        }
    }

    /// Features and presence of one frame.
    pub fn process(&mut self, img: &RgbImage) -> Result<FrameResult, FeatureError> {
        // With more than one thread the sides are described beside the centre, now.
        let beside = self.features.threads() > 1;
        let described = match self.sides.as_mut() {
            Some(s) if beside => {
                let (extractor, out) = (&mut s.extractor, &mut s.described);
                self.features.describe_with(
                    img,
                    Some(&mut |conditioned: &RgbImage| {
                        *out = Some(extractor.describe(conditioned));
                    }),
                )
            }
            Some(s) => {
                s.described = None;
                self.features.describe(img)
            }
            None => self.features.describe(img),
        }?;
        self.finish(described, Some(img))
    }

    /// A [`Describer`] with this stage's descriptor settings, the side regions included when
    /// they are enabled (enable them first): for describing frames on other threads, ahead of
    /// [`Perception::process_described`].
    pub fn describer(&self) -> Describer {
        let settings = self.features.settings();
        Describer {
            features: FeatureExtractor::new(settings),
            sides: self.sides.as_ref().map(|_| SideExtractor::new(settings)),
        }
    }

    /// [`Perception::process`] of a frame a [`Describer`] of this stage has described: the
    /// same result, since a frame's descriptors depend on the frame alone (the reference, the
    /// refresh and the smoothing window are all here). Then [`Perception::process_sides`]
    /// matches the side descriptors `d` carries; a describer made before the sides were
    /// enabled carries none, and the frame then has no side presence.
    pub fn process_described(&mut self, d: Described) -> Result<FrameResult, FeatureError> {
        let carries_sides = d.sides.is_some();
        if let Some(s) = &mut self.sides {
            s.described = d.sides;
        }
        let result = self.finish(d.centre?, None)?;
        if let Some(s) = self.sides.as_mut().filter(|_| !carries_sides) {
            s.last_whole = None;
        }
        Ok(result)
    }

    /// The part of [`Perception::process`] after the descriptors: features against the
    /// reference, the network, the window and the reference policy. `img` is the frame, when
    /// it is at hand, for describing the side reference if the sides were not described with
    /// the centre.
    fn finish(
        &mut self,
        described: FrameDescriptors,
        img: Option<&RgbImage>,
    ) -> Result<FrameResult, FeatureError> {
        let first = self.features.reference().is_none();
        let features = self.features.features_of(&described)?;
        if let Some(s) = &mut self.sides {
            s.last_whole = Some(described.whole_dcd.clone());
        }
        let raw_presence = self.estimator.presence(&features);
        let presence = self.recent.push(raw_presence);
        let mut new_reference = first;
        if let Some(policy) = self.refresh {
            if presence < policy.below {
                self.clear_streak += 1;
                if self.clear_streak >= policy.frames {
                    self.features.set_reference(described);
                    self.take_side_reference(img)?;
                    self.clear_streak = 0;
                    new_reference = true;
                }
            } else {
                self.clear_streak = 0;
            }
        }
        if first {
            self.take_side_reference(img)?;
        }
        Ok(FrameResult {
            features,
            presence,
            raw_presence,
            new_reference,
        })
    }

    /// With sides enabled, makes this frame's side descriptors the side reference: the ones
    /// described with the centre, or else `img`'s side regions (after the conditioning the
    /// centre went through). Without either, the next frame whose sides are matched becomes
    /// the side reference.
    fn take_side_reference(&mut self, img: Option<&RgbImage>) -> Result<(), FeatureError> {
        if let Some(s) = &mut self.sides {
            let d = match (&s.described, img) {
                (Some(Ok(d)), _) => d.clone(),
                (_, Some(img)) => s
                    .extractor
                    .describe(self.features.last_conditioned().unwrap_or(img))?,
                (_, None) => return Ok(()),
            };
            s.extractor.set_reference(d);
        }
        Ok(())
    }
}

/// One frame's descriptors, made by a [`Describer`] for [`Perception::process_described`].
pub struct Described {
    centre: Result<FrameDescriptors, FeatureError>,
    /// The side regions', when the describer has them.
    sides: Option<Result<SideDescriptors, FeatureError>>,
}

/// Describes frames as its [`Perception`] does, but holds none of the stream's state (no
/// reference, no window), so any number of them can describe the frames of one stream on
/// other threads, in any order: the values are the same (`odbot presence` and replay
/// describe a video's frames ahead, `perception::ahead`).
pub struct Describer {
    features: FeatureExtractor,
    sides: Option<SideExtractor>,
}

impl Describer {
    /// The frame's centre descriptors and, when the describer has them, its sides' (on the
    /// same conditioned frame; not described when the centre failed).
    pub fn describe(&mut self, img: &RgbImage) -> Described {
        let centre = self.features.describe(img);
        let sides = match (&mut self.sides, &centre) {
            (Some(s), Ok(_)) => Some(s.describe(self.features.last_conditioned().unwrap_or(img))),
            _ => None,
        };
        Described { centre, sides }
    }
}

/// The last `len` raw presences and their mean.
#[derive(Clone, Debug)]
struct Window {
    values: [f64; MAX_SMOOTHING_FRAMES as usize],
    len: usize,
    next: usize,
    filled: usize,
}

impl Window {
    /// A window of `len` frames (clamped to 1..=[`MAX_SMOOTHING_FRAMES`]; the model file
    /// loader has already refused other values).
    fn new(len: u32) -> Self {
        Self {
            values: [0.0; MAX_SMOOTHING_FRAMES as usize],
            len: (len.clamp(1, MAX_SMOOTHING_FRAMES)) as usize,
            next: 0,
            filled: 0,
        }
    }

    /// Adds a value; returns the mean of the values in the window (fewer at the start).
    fn push(&mut self, v: f64) -> f64 {
        self.values[self.next] = v;
        self.next = (self.next + 1) % self.len;
        self.filled = (self.filled + 1).min(self.len);
        self.values[..self.filled].iter().sum::<f64>() / self.filled as f64
    }

    fn clear(&mut self) {
        self.next = 0;
        self.filled = 0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::render::{
        obstacle_texture, Backdrop, Camera, ObstacleLook, Pose, Renderer, SensorEffects,
    };
    use crate::sim::texture::{default_barrel, GroundColors};

    fn frame(renderer: &Renderer, barrel_x_m: Option<f64>) -> RgbImage {
        let obstacles: Vec<ObstacleLook> = barrel_x_m
            .into_iter()
            .map(|x| ObstacleLook {
                x_m: x,
                y_m: 2.5,
                diameter_m: 0.6,
                height_m: 0.6,
                image: obstacle_texture(&default_barrel(5, [40.0, 80.0, 170.0])),
            })
            .collect();
        let mut buf = Vec::new();
        let effects = SensorEffects {
            gain: 1.0,
            noise_sigma: 2.0,
        };
        let mut rng = crate::rng::Rng::new(3);
        renderer.render_into(Pose::default(), &obstacles, effects, &mut rng, &mut buf);
        RgbImage::new(320, 240, buf).expect("rendered frame")
    }

    #[test]
    fn the_model_records_the_dcd_path_absent_means_exact_and_unknown_names_are_refused() {
        let mut model = crate::perception::model::Model::builtin().expect("built-in model");
        // The shipped model predates the fast path and must stay byte for byte: no entry.
        assert!(!model.descriptors.extra.contains_key("dcd_path"));
        assert_eq!(model_dcd_path(&model).expect("known"), DcdPath::Exact);
        let p = Perception::new(&model, None, None).expect("model");
        assert_eq!(p.settings().dcd_path, DcdPath::Exact);
        // A model trained on the fast path runs on it unless the caller chooses otherwise.
        model
            .descriptors
            .extra
            .insert("dcd_path".into(), "fast".into());
        let p = Perception::new(&model, None, None).expect("model");
        assert_eq!(p.settings().dcd_path, DcdPath::Fast);
        let p = Perception::with_dcd_path(&model, None, None, Some(DcdPath::Exact)).expect("model");
        assert_eq!(p.settings().dcd_path, DcdPath::Exact);
        model
            .descriptors
            .extra
            .insert("dcd_path".into(), "turbo".into());
        let err = Perception::new(&model, None, None)
            .err()
            .expect("unknown path refused");
        assert!(err.to_string().contains("\"turbo\""), "{err}");
    }

    #[test]
    fn side_presence_is_higher_on_the_side_the_obstacle_stands() {
        let model = crate::perception::model::Model::builtin().expect("built-in model");
        let renderer = Renderer::new(
            Camera::default(),
            Backdrop::default_with_seed(11, GroundColors::default()),
        );
        let mut p = Perception::new(&model, None, None).expect("model");
        assert!(
            p.process_sides(&frame(&renderer, None)).is_none(),
            "off by default"
        );
        p.enable_sides();
        p.process(&frame(&renderer, None)).expect("reference");
        // 0.55 m to a side at 2.5 m: the barrel (96 px wide) lies in that half of the view,
        // outside the centre region's middle.
        for (x, left_side) in [(-0.55, true), (0.55, false)] {
            let img = frame(&renderer, Some(x));
            p.process(&img).expect("features");
            let s = p.process_sides(&img).expect("enabled").expect("features");
            let (near, far) = if left_side {
                (s.left, s.right)
            } else {
                (s.right, s.left)
            };
            assert!(
                near > far + 0.2,
                "barrel at x {x}: left {} right {}",
                s.left,
                s.right
            );
        }
    }

    #[test]
    fn frames_split_over_threads_give_the_same_presences_bit_for_bit() {
        // The default model (half resolution, gain) with a reference refresh, so a new
        // reference is also taken from a frame described on several threads.
        let model = crate::perception::model::resolve("robust").expect("built-in model");
        let renderer = Renderer::new(
            Camera::default(),
            Backdrop::default_with_seed(11, GroundColors::default()),
        );
        let frames: Vec<RgbImage> = [None, Some(-0.55), Some(0.0), None, None, Some(0.55)]
            .into_iter()
            .map(|x| frame(&renderer, x))
            .collect();
        let run = |threads: usize| {
            let refresh = RefreshPolicy {
                below: 0.5,
                frames: 2,
            };
            let mut p = Perception::new(&model, None, Some(refresh)).expect("model");
            p.enable_sides();
            p.set_threads(threads);
            frames
                .iter()
                .map(|f| {
                    let r = p.process(f).expect("features");
                    let s = p.process_sides(f).expect("enabled").expect("side features");
                    (r, s)
                })
                .collect::<Vec<_>>()
        };
        let one = run(1);
        assert!(
            one.iter().skip(1).any(|(r, _)| r.new_reference),
            "a later frame became the reference"
        );
        for threads in [2, 3, 8] {
            assert_eq!(run(threads), one, "{threads} threads");
        }
    }

    #[test]
    fn presence_is_the_mean_of_the_smoothing_window_and_restarts_with_the_reference() {
        let mut model = crate::perception::model::Model::builtin().expect("built-in model");
        model.stream.smoothing_frames = 3;
        let renderer = Renderer::new(
            Camera::default(),
            Backdrop::default_with_seed(11, GroundColors::default()),
        );
        let mut p = Perception::new(&model, None, None).expect("model");
        let mut raw = Vec::new();
        for (i, x) in [None, Some(0.0), Some(0.1), Some(-0.1), Some(0.0)]
            .into_iter()
            .enumerate()
        {
            let r = p.process(&frame(&renderer, x)).expect("features");
            raw.push(r.raw_presence);
            let window = &raw[raw.len().saturating_sub(3)..];
            let mean = window.iter().sum::<f64>() / window.len() as f64;
            assert!(
                (r.presence - mean).abs() < 1e-12,
                "frame {i}: {} vs {mean}",
                r.presence
            );
        }
        assert!(
            raw[1] > raw[0] + 0.1,
            "the barrel raises the raw presence: {raw:?}"
        );
        p.reset_reference();
        let r = p.process(&frame(&renderer, None)).expect("features");
        assert_eq!(
            r.presence, r.raw_presence,
            "a new reference starts a new window"
        );
    }
}
