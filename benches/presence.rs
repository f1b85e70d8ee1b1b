//! Criterion benchmark of `presence` throughput: a 320x240 Y4M video (the synthetic training
//! video C, 4:4:4, held in memory) decoded and turned into per-frame obstacle presence, single
//! thread, with each built-in model in one group (`robust`, the default, conditions the frame
//! first; `thesis` describes the raw frame), so their ratio is measured in one run.
//! Throughput is reported in frames per second.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use odbot::perception::pipeline::Perception;
use odbot::synth::{self, SynthKind};
use odbot::video::y4m::{WriteChroma, Y4mWriter};
use odbot::video::{FrameRate, VideoSource};
use std::hint::black_box;

fn video_bytes() -> (Vec<u8>, u64) {
    let mut out = Vec::new();
    let rate = FrameRate::new(30, 1).expect("rate");
    let mut n = 0;
    {
        let mut w = Y4mWriter::new(&mut out, "bench.y4m", 320, 240, WriteChroma::C444, rate)
            .expect("writer");
        for f in synth::generate(SynthKind::C) {
            w.write_frame(&f.image).expect("frame");
            n += 1;
        }
        w.finish().expect("finish");
    }
    (out, n)
}

fn presence_throughput(c: &mut Criterion) {
    let (bytes, frames) = video_bytes();
    let mut g = c.benchmark_group("presence");
    g.sample_size(10);
    g.throughput(Throughput::Elements(frames));
    for name in ["robust", "thesis"] {
        let model = odbot::perception::model::builtin_by_name(name)
            .expect("a built-in name")
            .expect("built-in model");
        g.bench_function(format!("y4m_320x240_decode_to_presence/{name}"), |b| {
            b.iter(|| {
                let mut p = Perception::new(&model, None, None).expect("model");
                let src = VideoSource::y4m(std::io::Cursor::new(bytes.clone()), "bench.y4m")
                    .expect("y4m");
                let mut sum = 0.0;
                for f in src {
                    let f = f.expect("frame");
                    sum += p.process(&f.image).expect("features").presence;
                }
                black_box(sum)
            })
        });
    }
    g.finish();
}

/// What the robot computes per frame with its defaults (the `robust` model, the side
/// presences its `freer_side` policy reads): centre and sides, on both DCD paths and on one,
/// two and three threads, in one group so the ratios come from one run. Frames: video C's,
/// in turn (the first is the reference).
///
/// Run: `cargo bench --bench presence -- robot_frame`
fn robot_frame(c: &mut Criterion) {
    use odbot::vision::dcd::fast::DcdPath;
    let frames: Vec<_> = synth::generate(SynthKind::C).map(|f| f.image).collect();
    let model = odbot::perception::model::builtin_by_name("robust")
        .expect("a built-in name")
        .expect("built-in model");
    let mut g = c.benchmark_group("robot_frame");
    for path in [DcdPath::Exact, DcdPath::Fast] {
        for threads in [1, 2, 3] {
            let mut p = Perception::with_dcd_path(&model, None, None, Some(path)).expect("model");
            p.enable_sides();
            p.set_threads(threads);
            p.process(&frames[0]).expect("reference");
            let mut i = 0;
            g.bench_function(format!("{}/threads_{threads}", path.name()), |b| {
                b.iter(|| {
                    i = i % (frames.len() - 1) + 1;
                    let f = &frames[i];
                    let centre = p.process(f).expect("features").presence;
                    let sides = p
                        .process_sides(f)
                        .expect("sides on")
                        .expect("side features");
                    black_box(centre + sides.left + sides.right)
                })
            });
        }
    }
    g.finish();
}

criterion_group!(benches, presence_throughput, robot_frame);
criterion_main!(benches);
