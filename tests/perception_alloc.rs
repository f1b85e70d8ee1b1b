//! The per-frame forward pass allocates nothing: counted with a global allocator, in a test
//! binary of its own so that no other test's allocations are counted.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use odbot::perception::mlp::{
    InputMask, InputScaling, LayerParams, Mlp, PresenceEstimator, PresenceNet,
};

struct Counting;

static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

// SAFETY: forwards every call to the system allocator unchanged; only counts.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::SeqCst);
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn presence_allocates_nothing_per_frame() {
    let layer = |n: usize, inputs: usize| LayerParams {
        weights: (0..n)
            .map(|j| (0..inputs).map(|i| 0.1 * (i + j) as f64 - 0.3).collect())
            .collect(),
        biases: vec![0.05; n],
    };
    let mlp = Mlp::from_layers(&[layer(6, 5), layer(6, 6), layer(1, 6)]).expect("valid");
    let net = PresenceNet {
        scaling: InputScaling::identity(),
        mask: InputMask::none(),
        mlp,
    };
    let mut estimator = PresenceEstimator::new(net);
    let before = ALLOCATIONS.load(Ordering::SeqCst);
    let mut sum = 0.0;
    for k in 0..1000 {
        let v = k as f64 / 1000.0;
        sum += estimator.presence(&[v, 1.0 - v, v * v, f64::NAN, 3.0]);
    }
    let after = ALLOCATIONS.load(Ordering::SeqCst);
    assert!(sum.is_finite());
    assert_eq!(after - before, 0, "allocations during 1000 forward passes");
}
