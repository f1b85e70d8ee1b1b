//! The presence network end to end, as `odbot train` and the daemon use it: train at the
//! thesis' scale, save the model file, load it back, run it on hostile inputs, and reject
//! every kind of broken or foreign model file with the right error.

use std::time::Instant;

use odbot::perception::mlp::{DescriptorGroup, MlpError, INPUT_COUNT};
use odbot::perception::model::{DescriptorSettings, Model, ModelError};
use odbot::perception::train::{train_and_select, Dataset, TrainConfig};
use odbot::rng::Rng;
use serde_json::Value;

mod scratch;

/// Like the thesis' training video: obstacle width 8 to 160 px over `n` frames, presence
/// w / 160, five noisy monotone features on different scales; `curve` bends the progression.
fn thesis_like(n: usize, seed: u64, noise: f64, curve: f64) -> Dataset {
    let mut rng = Rng::new(seed);
    let mut data = Dataset::default();
    for k in 0..n {
        let s = (k as f64 / (n - 1) as f64).powf(curve);
        let p = (8.0 + 152.0 * s) / 160.0;
        let mut e = || noise * rng.normal();
        data.inputs.push([
            0.8 * p.powf(0.7) + e(),
            0.3 * p + 0.5 * e(),
            0.2 * p.sqrt() + e(),
            40.0 * p * p + 40.0 * e(),
            500.0 + 300.0 * p + 300.0 * e(),
        ]);
        data.targets.push(p);
    }
    data
}

fn settings() -> DescriptorSettings {
    DescriptorSettings {
        feature_set: "table5".to_string(),
        htd_mode: "resample".to_string(),
        dcd_variant: "xm".to_string(),
        zeroed_groups: Vec::new(),
        extra: [("note".to_string(), "test".to_string())].into(),
    }
}

fn small_model() -> Model {
    let config = TrainConfig {
        hidden_sizes: vec![4],
        restarts: 2,
        zeroed_groups: vec![DescriptorGroup::Texture],
        ..TrainConfig::thesis(99, settings())
    };
    let (model, _) = train_and_select(
        &thesis_like(80, 1, 0.01, 1.0),
        &thesis_like(50, 2, 0.01, 1.3),
        &config,
        |_| {},
    )
    .expect("trains");
    model
}

fn parameter_bits(model: &Model) -> Vec<u64> {
    let mut bits: Vec<u64> = model
        .net
        .mlp
        .layers()
        .iter()
        .flat_map(|l| {
            l.weights
                .iter()
                .flatten()
                .chain(&l.biases)
                .map(|w| w.to_bits())
                .collect::<Vec<_>>()
        })
        .collect();
    bits.extend(model.net.scaling.offset.iter().map(|v| v.to_bits()));
    bits.extend(model.net.scaling.scale.iter().map(|v| v.to_bits()));
    bits
}

#[test]
fn thesis_scale_training_is_fast_and_selects_a_good_network() {
    let train = thesis_like(153, 1, 0.01, 1.0);
    let validation = thesis_like(120, 2, 0.02, 1.4);
    let config = TrainConfig::thesis(2006, settings());
    let mut reports = 0;
    let start = Instant::now();
    let (model, report) = train_and_select(&train, &validation, &config, |p| {
        reports += 1;
        assert_eq!(p.network_count, 64);
    })
    .expect("trains");
    let elapsed = start.elapsed();
    println!("64 networks on 153 samples: {elapsed:?}");
    assert_eq!(reports, 64);
    assert_eq!(report.candidates.len(), 64);
    // The brief: well under a minute (measured 2 to 4 s in release on one core).
    assert!(elapsed.as_secs_f64() < 60.0, "{elapsed:?}");
    let p = &model.provenance;
    assert_eq!(p.hidden_sizes_tried, [3, 4, 5, 6]);
    assert_eq!(p.restarts, 16);
    assert!(p.train_mse <= 2e-4 && p.validation_mse <= 2e-3, "{p:?}");
    assert!(p.slope_similarity > 0.6, "{p:?}");
    // The chosen one had the best slope among those passing both MSE steps.
    let best_slope = report
        .candidates
        .iter()
        .filter(|c| c.passed_validation)
        .map(|c| c.slope_similarity)
        .fold(f64::MIN, f64::max);
    assert_eq!(
        report.candidates[report.selected].slope_similarity,
        best_slope
    );
}

#[test]
fn model_file_round_trips_exactly() {
    let model = small_model();
    let text = model.to_json().expect("serialises");
    let loaded = Model::from_json(&text, Some("table5")).expect("loads");
    assert_eq!(parameter_bits(&loaded), parameter_bits(&model));
    assert_eq!(loaded, model);
    assert_eq!(loaded.to_json().expect("serialises"), text);

    let path = scratch::path("model.json");
    model.save(&path).expect("saves");
    let from_disk = Model::load(&path, None).expect("loads");
    std::fs::remove_file(&path).ok();
    assert_eq!(parameter_bits(&from_disk), parameter_bits(&model));
    assert_eq!(
        from_disk.descriptors.zeroed_groups,
        [DescriptorGroup::Texture]
    );
    assert_eq!(
        from_disk.net.mask.zeroed,
        [false, false, true, false, false]
    );

    // The loaded model gives the same presence, and a number in [0, 1] on any input.
    let (mut a, mut b) = (model.net.buffers(), loaded.net.buffers());
    let x = [0.4, 0.12, 0.15, 10.0, 650.0];
    assert_eq!(
        model.net.presence(&x, &mut a).to_bits(),
        loaded.net.presence(&x, &mut b).to_bits()
    );
    for v in [
        f64::NAN,
        f64::INFINITY,
        f64::NEG_INFINITY,
        1e308,
        -1e308,
        1e-310,
    ] {
        for k in 0..INPUT_COUNT {
            let mut x = x;
            x[k] = v;
            let p = loaded.net.presence(&x, &mut b);
            assert!((0.0..=1.0).contains(&p), "input {k} = {v}: {p}");
        }
        let p = loaded.net.presence(&[v; INPUT_COUNT], &mut b);
        assert!((0.0..=1.0).contains(&p), "all inputs {v}: {p}");
    }
}

/// The model's JSON with one edit applied.
fn edited(text: &str, edit: impl FnOnce(&mut Value)) -> String {
    let mut v: Value = serde_json::from_str(text).expect("valid json");
    edit(&mut v);
    serde_json::to_string(&v).expect("serialises")
}

#[test]
fn broken_or_foreign_model_files_are_rejected_with_the_right_error() {
    let text = small_model().to_json().expect("serialises");
    let load = |t: &str| Model::from_json(t, Some("table5"));

    assert!(matches!(load(""), Err(ModelError::Malformed(_))));
    assert!(matches!(
        load(&text[..text.len() / 2]),
        Err(ModelError::Malformed(_))
    ));
    assert!(matches!(
        load("[1, 2]"),
        Err(ModelError::WrongFormat { found: None })
    ));
    let other = edited(&text, |v| v["format"] = "some-other-model".into());
    assert!(
        matches!(load(&other), Err(ModelError::WrongFormat { found: Some(f) }) if f == "some-other-model")
    );
    let v2 = edited(&text, |v| v["version"] = 2.into());
    assert!(matches!(
        load(&v2),
        Err(ModelError::UnsupportedVersion { found: Some(2) })
    ));
    let no_version = edited(&text, |v| {
        v.as_object_mut().map(|o| o.remove("version"));
    });
    assert!(matches!(
        load(&no_version),
        Err(ModelError::UnsupportedVersion { found: None })
    ));
    match Model::from_json(&text, Some("table5-with-scd")) {
        Err(ModelError::FeatureSetMismatch { expected, found }) => {
            assert_eq!(
                (expected.as_str(), found.as_str()),
                ("table5-with-scd", "table5")
            );
        }
        other => panic!("expected a feature set mismatch, got {other:?}"),
    }
    let missing = edited(&text, |v| {
        v["network"].as_object_mut().map(|o| o.remove("layers"));
    });
    assert!(matches!(load(&missing), Err(ModelError::Malformed(_))));
    let sizes = edited(&text, |v| {
        v["network"]["layer_sizes"] = serde_json::json!([5, 6, 6, 1])
    });
    assert!(matches!(load(&sizes), Err(ModelError::LayerSizes { .. })));
    let short_row = edited(&text, |v| {
        v["network"]["layers"][1]["weights"][0]
            .as_array_mut()
            .map(|r| r.pop());
    });
    assert!(matches!(
        load(&short_row),
        Err(ModelError::Network(MlpError::Shape { layer: 1, .. }))
    ));
    let huge = edited(&text, |v| {
        v["network"]["layers"][0]["weights"][2][3] = 1e7.into()
    });
    assert!(matches!(
        load(&huge),
        Err(ModelError::Network(MlpError::Parameter { layer: 0, .. }))
    ));
    // JSON has no NaN or infinity: serde_json writes them as null, or an overflowing literal.
    let null_weight = edited(&text, |v| {
        v["network"]["layers"][2]["biases"][0] = Value::Null
    });
    assert!(matches!(load(&null_weight), Err(ModelError::Malformed(_))));
    let overflow = text.replacen("\"biases\": [\n", "\"biases\": [\n1e999, ", 1);
    assert!(matches!(load(&overflow), Err(ModelError::Malformed(_))));
    let null_scale = edited(&text, |v| v["inputs"]["scale"][1] = Value::Null);
    assert!(matches!(load(&null_scale), Err(ModelError::Malformed(_))));
    let tanh = edited(&text, |v| v["network"]["activation"] = "tanh".into());
    assert!(matches!(load(&tanh), Err(ModelError::UnsupportedActivation(a)) if a == "tanh"));
    let zscore = edited(&text, |v| v["inputs"]["scaling"] = "mean-std".into());
    assert!(matches!(
        load(&zscore),
        Err(ModelError::UnsupportedScaling(_))
    ));
    let names = edited(&text, |v| v["inputs"]["names"][4] = "scd_ref".into());
    assert!(matches!(load(&names), Err(ModelError::InputNames { .. })));
    let mask = edited(&text, |v| v["inputs"]["zeroed"][0] = true.into());
    assert!(matches!(
        load(&mask),
        Err(ModelError::InconsistentMask { .. })
    ));
    let group = edited(&text, |v| {
        v["descriptors"]["zeroed_groups"] = serde_json::json!(["shape"])
    });
    assert!(matches!(load(&group), Err(ModelError::Malformed(_))));

    let missing_file = scratch::path("no-such-model.json");
    assert!(matches!(
        Model::load(&missing_file, None),
        Err(ModelError::Io { .. })
    ));
}

#[test]
fn a_model_with_non_finite_provenance_is_not_written() {
    let mut model = small_model();
    model.provenance.validation_mse = f64::NAN;
    assert!(matches!(
        model.to_json(),
        Err(ModelError::NonFiniteProvenance("validation_mse"))
    ));
}

#[test]
fn the_stream_section_round_trips_and_is_absent_for_the_thesis_rules() {
    use odbot::perception::model::{RefreshPolicy, StreamSettings};
    let thesis = small_model();
    let text = thesis.to_json().expect("serialises");
    assert!(
        !text.contains("\"stream\""),
        "the thesis' rules write no stream section, so older files stay byte-identical"
    );
    let mut robust = thesis.clone();
    robust.stream = StreamSettings {
        reference_refresh: Some(RefreshPolicy {
            below: 0.3,
            frames: 5,
        }),
        smoothing_frames: 3,
    };
    let text = robust.to_json().expect("serialises");
    let loaded = Model::from_json(&text, None).expect("loads");
    assert_eq!(loaded.stream, robust.stream);
    assert_eq!(loaded.to_json().expect("serialises"), text);

    for bad in [
        serde_json::json!({"smoothing_frames": 0}),
        serde_json::json!({"smoothing_frames": 9}),
        serde_json::json!({"smoothing_frames": 2, "reference_refresh": {"below": 1.5, "frames": 5}}),
        serde_json::json!({"smoothing_frames": 2, "reference_refresh": {"below": 0.3, "frames": 0}}),
    ] {
        let t = edited(&text, |v| v["stream"] = bad.clone());
        assert!(
            matches!(Model::from_json(&t, None), Err(ModelError::Stream(_))),
            "{bad}"
        );
    }
    let unknown = edited(&text, |v| v["stream"]["median"] = true.into());
    assert!(matches!(
        Model::from_json(&unknown, None),
        Err(ModelError::Malformed(_))
    ));
}
