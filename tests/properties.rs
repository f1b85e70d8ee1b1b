//! Never a NaN, never a panic: every descriptor of every region of random frames (32x32 to
//! 640x480; colour and grey; flat, few-colour, smooth and noisy) is in range, every matching
//! distance is finite and >= 0, and the distance of a descriptor to itself is 0.

use odbot::vision::{dcd, ehd, htd, scd, Region, RgbImage};
use proptest::prelude::*;

#[derive(Clone, Debug)]
enum Kind {
    Flat([u8; 3]),
    FewColours(Vec<[u8; 3]>),
    Gradient,
    Noise,
}

fn kind() -> impl Strategy<Value = Kind> {
    prop_oneof![
        any::<[u8; 3]>().prop_map(Kind::Flat),
        prop::collection::vec(any::<[u8; 3]>(), 2..5).prop_map(Kind::FewColours),
        Just(Kind::Gradient),
        Just(Kind::Noise),
    ]
}

fn frame(w: usize, h: usize, kind: &Kind, grey: bool, seed: u64) -> RgbImage {
    let mut rng = odbot::rng::Rng::new(seed);
    let mut img = RgbImage::from_fn(w, h, |x, y| match kind {
        Kind::Flat(c) => *c,
        Kind::FewColours(cs) => cs[(x * 7 / w + y * 5 / h) % cs.len()],
        Kind::Gradient => [
            (x * 255 / w) as u8,
            (y * 255 / h) as u8,
            ((x + y) % 256) as u8,
        ],
        Kind::Noise => {
            let v = rng.next_u64();
            [v as u8, (v >> 8) as u8, (v >> 16) as u8]
        }
    });
    if grey {
        for p in img.data_mut().chunks_exact_mut(3) {
            let g = p[1];
            p.copy_from_slice(&[g, g, g]);
        }
    }
    img
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, ..ProptestConfig::default() })]

    #[test]
    fn descriptors_and_distances_are_finite_non_negative_and_zero_on_self(
        w in 32usize..=640, h in 32usize..=480, kind in kind(), grey in any::<bool>(), seed in any::<u64>()
    ) {
        let img = frame(w, h, &kind, grey, seed);
        for region in Region::ALL {
            let view = img.crop(region.rect(w, h));
            let d = dcd::extract(&view, &dcd::DcdParams::default());
            prop_assert!(!d.colors.is_empty() && d.colors.len() <= 8, "{region}: {} colours", d.colors.len());
            for c in &d.colors {
                prop_assert!(c.percentage <= 31 && c.color.iter().all(|&v| v < 32));
                prop_assert!(c.variance.iter().all(|&v| v <= 1));
            }
            prop_assert!(d.spatial_coherency <= 31);
            for m in [
                dcd::DcdMatch { variance: false, spatial_coherency: false },
                dcd::DcdMatch { variance: true, spatial_coherency: false },
                dcd::DcdMatch { variance: false, spatial_coherency: true },
                dcd::DcdMatch { variance: true, spatial_coherency: true },
            ] {
                let self_d = dcd::distance(&d, &d, m);
                prop_assert!(self_d.is_finite() && self_d >= 0.0);
                prop_assert!(self_d == 0.0, "{region} {m:?}: self distance {self_d}");
            }
            let e = ehd::extract(&view);
            prop_assert!(e.bins.iter().all(|&b| b < 8));
            prop_assert!(e.amount().is_finite() && e.amount() >= 0.0);
            prop_assert_eq!(ehd::distance(&e, &e), 0.0);
            let s = scd::extract(&view);
            prop_assert_eq!(scd::distance(&s, &s, scd::NumCoeffs::C256), 0.0);
            let t = htd::extract(&view, htd::HtdMode::Resample);
            prop_assert!(t.is_ok(), "{region}: resample mode must describe every region");
            if let Ok(t) = t {
                for opts in [
                    htd::HtdMatch { rotation_invariant: false, scale_invariant: false },
                    htd::HtdMatch { rotation_invariant: true, scale_invariant: false },
                    htd::HtdMatch { rotation_invariant: false, scale_invariant: true },
                    htd::HtdMatch { rotation_invariant: true, scale_invariant: true },
                ] {
                    let self_d = htd::distance(&t, &t, opts);
                    prop_assert!(self_d.is_finite() && self_d.abs() <= 1e-9, "{region} {opts:?}: {self_d}");
                }
            }
            // Distances between two different regions are finite and non-negative.
            let other = img.crop(Region::Center.rect(w, h));
            let d2 = dcd::extract(&other, &dcd::DcdParams::default());
            for m in [dcd::DcdMatch { variance: false, spatial_coherency: false }, dcd::DcdMatch { variance: true, spatial_coherency: true }] {
                let x = dcd::distance(&d, &d2, m);
                prop_assert!(x.is_finite() && x >= 0.0, "{region}: {x}");
            }
            let x = ehd::distance(&e, &ehd::extract(&other));
            prop_assert!(x.is_finite() && x >= 0.0);
        }
    }
}
