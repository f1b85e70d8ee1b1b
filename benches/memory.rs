//! The machine, not the code: load latency by working-set size (a pointer chase over one
//! random cycle, so every load waits for the one before and no prefetcher can guess it) and a
//! chain of dependent integer steps (shift, xor, multiply) as the compute control. The DCD's
//! per-frame data (about 4.7 MB) lives beyond the 1 MiB L2 of the development machine, so how
//! fast the shared last level answers decides its time; run this beside the descriptor
//! benches to read their numbers.
//!
//! Each iteration makes 1000 dependent steps: the time per iteration in microseconds is the
//! time per step in nanoseconds.
//!
//! Run: `cargo bench --bench memory`

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use std::hint::black_box;

const STEPS: usize = 1000;

/// A single random cycle through `n` slots (Sattolo's algorithm; xorshift, fixed seed).
fn cycle(n: usize) -> Vec<usize> {
    let mut next: Vec<usize> = (0..n).collect();
    let mut s = 0x9E37_79B9_7F4A_7C15u64;
    for i in (1..n).rev() {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        let j = (s % i as u64) as usize;
        next.swap(i, j);
    }
    next
}

fn chase(c: &mut Criterion) {
    let mut g = c.benchmark_group("memory/chase");
    for kib in [16usize, 256, 1024, 2048, 4096, 16384] {
        let next = cycle(kib * 1024 / std::mem::size_of::<usize>());
        let mut at = 0usize;
        g.bench_function(BenchmarkId::from_parameter(format!("{kib}KiB")), |b| {
            b.iter(|| {
                for _ in 0..STEPS {
                    at = next[at];
                }
                black_box(at)
            })
        });
    }
    g.finish();
}

fn compute(c: &mut Criterion) {
    let mut x = 1u64;
    c.bench_function("memory/alu_xorshift_multiply", |b| {
        b.iter(|| {
            for _ in 0..STEPS {
                // Shift, xor, multiply: five cycles per step on a core at full clock, and
                // nothing the compiler can fold across steps.
                x = (x ^ (x >> 29)).wrapping_mul(6_364_136_223_846_793_005);
            }
            x
        })
    });
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(30).warm_up_time(std::time::Duration::from_millis(500)).measurement_time(std::time::Duration::from_secs(2));
    targets = chase, compute
}
criterion_main!(benches);
