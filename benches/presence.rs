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

criterion_group!(benches, presence_throughput);
criterion_main!(benches);
