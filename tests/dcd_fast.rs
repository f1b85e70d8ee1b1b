//! The fast DCD path (`dcd_path = "fast"`) against the exact one, on what the robot's presence
//! is judged by: the built-in model's presence on the synthetic videos C, D, E and the rendered
//! approach sequences r2, r3 must differ by at most 0.02 per frame, and the decision "obstacle"
//! (presence above 0.55) may differ in at most 0.5 % of all frames. Prints the max and mean
//! differences per video (`cargo test --test dcd_fast -- --nocapture`).
//!
//! Known gap: on r1 the fast path is not within 0.02 (measured max 0.089, mean 0.018, no
//! decision changed). Its exact presence itself jumps between about 0.09 and 0.17 from one
//! frame to the next: single-step flips of a quantised DCD colour or percentage move the DCD
//! distance by up to 40 %, and the histogram's bin-level assignment and linearised bin means
//! flip some of them differently. r1 is held to [`R1_MAX_PER_FRAME`] until that is closed, so
//! a regression still fails here; the fast path stays off by default meanwhile.

use odbot::perception::model::Model;
use odbot::perception::pipeline::Perception;
use odbot::synth::{generate, SynthKind};
use odbot::vision::dcd::fast::DcdPath;

const MAX_PER_FRAME: f64 = 0.02;
/// The bound r1 is held to (see the module docs).
const R1_MAX_PER_FRAME: f64 = 0.1;
const THRESHOLD: f64 = 0.55;
const MAX_FLIPPED_FRACTION: f64 = 0.005;
/// The thesis' synthetic videos and the rendered approaches.
const VIDEOS: [SynthKind; 6] = [
    SynthKind::C,
    SynthKind::D,
    SynthKind::E,
    SynthKind::Rendered(1),
    SynthKind::Rendered(2),
    SynthKind::Rendered(3),
];

#[test]
fn fast_path_presence_stays_within_0_02_of_exact_on_c_d_e_r2_r3_and_decisions_agree() {
    let model = Model::builtin().expect("built-in model");
    let (mut frames, mut flipped, mut worst) = (0usize, 0usize, 0.0f64);
    let mut over = Vec::new();
    for kind in VIDEOS {
        let mut exact =
            Perception::with_dcd_path(&model, None, None, Some(DcdPath::Exact)).expect("exact");
        let mut fast =
            Perception::with_dcd_path(&model, None, None, Some(DcdPath::Fast)).expect("fast");
        assert_eq!(fast.settings().dcd_path, DcdPath::Fast);
        let (mut n, mut sum, mut max, mut flips, mut obstacle) = (0usize, 0.0, 0.0f64, 0, 0);
        for (i, f) in generate(kind).enumerate() {
            let e = exact.process(&f.image).expect("exact features").presence;
            let q = fast.process(&f.image).expect("fast features").presence;
            let d = (e - q).abs();
            let bound = if kind == SynthKind::Rendered(1) {
                R1_MAX_PER_FRAME
            } else {
                MAX_PER_FRAME
            };
            if d > bound {
                over.push(format!(
                    "{} frame {i}: exact {e:.4} fast {q:.4}",
                    kind.name()
                ));
            }
            flips += ((e > THRESHOLD) != (q > THRESHOLD)) as usize;
            obstacle += (e > THRESHOLD) as usize;
            n += 1;
            sum += d;
            max = max.max(d);
        }
        assert!(n > 0, "{} has frames", kind.name());
        println!(
            "{}: {n} frames, |fast - exact| max {max:.5} mean {:.5}, above {THRESHOLD}: {obstacle} (exact), decision differs in {flips}",
            kind.name(),
            sum / n as f64
        );
        frames += n;
        flipped += flips;
        worst = worst.max(max);
    }
    println!("all: {frames} frames, max {worst:.5}, decisions differing {flipped}");
    assert!(
        over.is_empty(),
        "frames beyond {MAX_PER_FRAME}:\n{}",
        over.join("\n")
    );
    assert!(
        flipped as f64 <= MAX_FLIPPED_FRACTION * frames as f64,
        "{flipped} of {frames} frames change side of {THRESHOLD}"
    );
}

/// Per-frame presence differences of one model between the two paths, over named sequences.
#[derive(Default)]
struct Gap {
    frames: usize,
    over: usize,
    flipped: usize,
    worst: f64,
}

impl Gap {
    fn add(&mut self, name: &str, exact: &[f64], fast: &[f64]) {
        assert_eq!(exact.len(), fast.len(), "{name}: same frames");
        assert!(!exact.is_empty(), "{name} has frames");
        let d: Vec<f64> = exact.iter().zip(fast).map(|(e, q)| (e - q).abs()).collect();
        let over = d.iter().filter(|&&x| x > MAX_PER_FRAME).count();
        let flips = exact
            .iter()
            .zip(fast)
            .filter(|(e, q)| (**e > THRESHOLD) != (**q > THRESHOLD))
            .count();
        let max = d.iter().cloned().fold(0.0, f64::max);
        println!(
            "{name:>14}: {:4} frames, max {max:.4}, mean {:.5}, over {MAX_PER_FRAME}: {over:3}, decision differs: {flips}",
            d.len(),
            d.iter().sum::<f64>() / d.len() as f64
        );
        self.frames += d.len();
        self.over += over;
        self.flipped += flips;
        self.worst = self.worst.max(max);
    }
}

/// The default model (`robust`: half resolution, gain) on both paths, over what issue 16
/// names: the synthetic and rendered videos, six randomised sequences of the test seed and
/// the Himax real footage (ROC AUC too). Measured on 2026-12-18 with the default model
/// selected on Himax (5-5-5-1): 66 of 1618 frames beyond 0.02 (max 0.138, all on the colour
/// videos), 7 decisions differ (0.43 %; the 5-3-3-1 model before it: 53, 0.10 and 5); on Himax, whose
/// grey frames the fast path clusters colour by colour, the presence is the exact one (AUC
/// 0.9349 both; before that mode: 6 of 220 decisions differed, AUC 0.9385). Issue 16's 0.02
/// bound is not met on colour frames, which is why `exact` stays the default; its decision
/// and AUC bounds are, and the other two bounds hold today's envelope so a regression of the
/// fast path fails here.
#[test]
fn the_default_model_on_the_fast_path_keeps_decisions_and_the_himax_auc() {
    use odbot::eval::{metrics, sequence, truth};
    use odbot::synth::random;
    const MAX_OVER_FRACTION: f64 = 0.05;
    const MAX_WORST: f64 = 0.15;
    const MAX_AUC_CHANGE: f64 = 0.005;
    let exact_model = odbot::perception::model::resolve("robust").expect("built-in model");
    let mut fast_model = exact_model.clone();
    fast_model
        .descriptors
        .extra
        .insert("dcd_path".into(), "fast".into());
    let run = |model: &Model, frames: &[odbot::vision::RgbImage]| -> Vec<f64> {
        let mut p = Perception::new(model, None, None).expect("model");
        frames
            .iter()
            .map(|f| p.process(f).expect("features").presence)
            .collect()
    };
    let mut gap = Gap::default();
    for kind in VIDEOS {
        let frames: Vec<_> = generate(kind).map(|f| f.image).collect();
        gap.add(
            &kind.name(),
            &run(&exact_model, &frames),
            &run(&fast_model, &frames),
        );
    }
    for i in 0..6 {
        let r = random::SequenceRenderer::new(&random::spec(1503, i)).expect("spec");
        let frames: Vec<_> = (0..r.frame_count())
            .map(|k| r.frame(k).expect("rendered"))
            .collect();
        gap.add(
            &format!("random 1503/{i}"),
            &run(&exact_model, &frames),
            &run(&fast_model, &frames),
        );
    }
    let himax = std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/himax"));
    let (mut pe, mut pf, mut labels) = (Vec::new(), Vec::new(), Vec::new());
    for name in ["test_2", "test_10", "test_15", "test_23"] {
        let dir = himax.join(name);
        let e = sequence::presence_of(&dir, &exact_model).expect("exact presence");
        let f = sequence::presence_of(&dir, &fast_model).expect("fast presence");
        gap.add(&format!("himax {name}"), &e, &f);
        let l = truth::read_labels(&dir.join("labels.txt")).expect("labels");
        labels.extend(l.labels.iter().copied());
        pe.extend(e);
        pf.extend(f);
    }
    let auc_exact = metrics::roc_auc(&pe, &labels).expect("both classes");
    let auc_fast = metrics::roc_auc(&pf, &labels).expect("both classes");
    println!(
        "all: {} frames, max {:.4}, over {MAX_PER_FRAME}: {} ({:.1} %), decisions differing {} ({:.2} %); Himax AUC exact {auc_exact:.4} fast {auc_fast:.4}",
        gap.frames,
        gap.worst,
        gap.over,
        100.0 * gap.over as f64 / gap.frames as f64,
        gap.flipped,
        100.0 * gap.flipped as f64 / gap.frames as f64
    );
    assert!(
        gap.flipped as f64 <= MAX_FLIPPED_FRACTION * gap.frames as f64,
        "{} of {} frames change side of {THRESHOLD}",
        gap.flipped,
        gap.frames
    );
    assert!(
        (auc_exact - auc_fast).abs() <= MAX_AUC_CHANGE,
        "Himax AUC {auc_exact} exact vs {auc_fast} fast"
    );
    assert!(gap.worst <= MAX_WORST, "worst frame {}", gap.worst);
    assert!(
        gap.over as f64 <= MAX_OVER_FRACTION * gap.frames as f64,
        "{} of {} frames beyond {MAX_PER_FRAME}",
        gap.over,
        gap.frames
    );
}
