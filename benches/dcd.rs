//! DCD extraction on the robot's real workload: the 320x240 whole frame and its 160x120
//! centre, on noisy camera-like frames (golden pinknoise and corridor, and corridor with
//! ±10 additive noise). `warm` reuses the extractor as perception does (L*u*v* cache filled
//! by earlier frames); `cold` clears the cache before every call; `fresh_noise` cycles
//! through 16 frames with independent ±10 noise, so the cache only helps across frames.
//!
//! Run: `cargo bench --bench dcd`

use criterion::{criterion_group, criterion_main, Criterion};
use odbot::vision::dcd::{DcdExtractor, DcdParams};
use odbot::vision::{Region, RgbImage};
use std::hint::black_box;

const GOLDEN: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/mpeg7-golden/");

fn load(name: &str) -> RgbImage {
    RgbImage::open(std::path::Path::new(&format!("{GOLDEN}{name}.png"))).expect("golden png")
}

fn noisy(base: &RgbImage, seed: u64, amp: i32) -> RgbImage {
    let mut s = seed | 1;
    let mut data = base.data().to_vec();
    for v in data.iter_mut() {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        let n = (s % (2 * amp as u64 + 1)) as i32 - amp;
        *v = (*v as i32 + n).clamp(0, 255) as u8;
    }
    RgbImage::new(base.width(), base.height(), data).expect("same size")
}

/// The robot's reference case: the simulator's reference camera frame.
fn scene() -> RgbImage {
    odbot::sim::render::reference_camera_frame()
}

/// The robot's per-frame DCD work on the rendered scene and on pinknoise: whole, centre, both
/// as two calls, and both through the shared `extract_frame`, with spatial coherency on (the
/// XM default) and off (what perception uses).
fn robot(c: &mut Criterion) {
    let mut g = c.benchmark_group("robot");
    for (name, img) in [("scene", scene()), ("pinknoise", load("pinknoise_320x240"))] {
        let whole = img.view();
        let centre = img.crop(Region::Center.rect(img.width(), img.height()));
        for sc in [true, false] {
            let tag = if sc { "sc" } else { "nosc" };
            let mut ex = DcdExtractor::new(DcdParams {
                spatial_coherency: sc,
                ..DcdParams::default()
            });
            g.bench_function(format!("{name}/{tag}/whole"), |b| {
                b.iter(|| black_box(ex.extract(black_box(&whole))))
            });
            g.bench_function(format!("{name}/{tag}/centre"), |b| {
                b.iter(|| black_box(ex.extract(black_box(&centre))))
            });
            g.bench_function(format!("{name}/{tag}/whole+centre"), |b| {
                b.iter(|| {
                    black_box((
                        ex.extract(black_box(&whole)),
                        ex.extract(black_box(&centre)),
                    ))
                })
            });
            let rect = Region::Center.rect(img.width(), img.height());
            g.bench_function(format!("{name}/{tag}/frame"), |b| {
                b.iter(|| black_box(ex.extract_frame(black_box(&whole), rect)))
            });
        }
    }
    g.finish();
}

fn bench(c: &mut Criterion) {
    let corridor = load("corridor_320x240");
    let frames = [
        ("pinknoise", load("pinknoise_320x240")),
        ("corridor", corridor.clone()),
        ("corridor_noise10", noisy(&corridor, 7, 10)),
    ];
    let mut g = c.benchmark_group("dcd");
    for (name, img) in &frames {
        for reg in [Region::Whole, Region::Center] {
            let view = img.crop(reg.rect(img.width(), img.height()));
            let mut ex = DcdExtractor::new(DcdParams::default());
            g.bench_function(format!("{name}/{reg}/warm"), |b| {
                b.iter(|| black_box(ex.extract(black_box(&view))))
            });
            g.bench_function(format!("{name}/{reg}/cold"), |b| {
                b.iter(|| {
                    ex.clear_cache();
                    black_box(ex.extract(black_box(&view)))
                })
            });
        }
    }
    let noise_frames: Vec<RgbImage> = (0..16).map(|i| noisy(&corridor, 100 + i, 10)).collect();
    for reg in [Region::Whole, Region::Center] {
        let mut ex = DcdExtractor::new(DcdParams::default());
        let mut i = 0;
        g.bench_function(format!("corridor_fresh_noise10/{reg}"), |b| {
            b.iter(|| {
                let img = &noise_frames[i % noise_frames.len()];
                i += 1;
                black_box(ex.extract(&img.crop(reg.rect(img.width(), img.height()))))
            })
        });
    }
    g.finish();
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(30).warm_up_time(std::time::Duration::from_millis(500)).measurement_time(std::time::Duration::from_secs(2));
    targets = robot, bench
}
criterion_main!(benches);
