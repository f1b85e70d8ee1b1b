//! Axis ranges and "nice" ticks (steps of 1, 2 or 5 times a power of ten) with their labels.
//! `scene` calls in here once per axis while laying out a panel; nothing here knows
//! about pixels except through the wanted tick count.

/// The ticks of one axis: the (possibly widened) range, the step and the tick values.
#[derive(Clone, Debug, PartialEq)]
pub struct Ticks {
    pub lo: f64,
    pub hi: f64,
    pub step: f64,
    pub values: Vec<f64>,
}

/// Upper bound on ticks per axis, so a degenerate request can never build a huge list.
const MAX_TICKS: usize = 200;

/// The step of the 1-2-5 sequence nearest to `raw` (in ratio), the rule d3 and matplotlib
/// use: rounding to the nearest rather than the next larger step keeps the tick count close
/// to the target instead of up to 2.5 times coarser.
fn nice_step(raw: f64) -> f64 {
    let mag = 10f64.powf(raw.log10().floor());
    let norm = raw / mag;
    let mult = if norm >= 50f64.sqrt() {
        10.0
    } else if norm >= 10f64.sqrt() {
        5.0
    } else if norm >= 2f64.sqrt() {
        2.0
    } else {
        1.0
    };
    mult * mag
}

/// Widens a degenerate (single value) range so it has a visible extent.
pub fn widen_degenerate(lo: f64, hi: f64) -> (f64, f64) {
    if hi > lo {
        (lo, hi)
    } else if lo == 0.0 {
        (-1.0, 1.0)
    } else {
        let d = lo.abs() * 0.1;
        (lo - d, lo + d)
    }
}

/// Ticks for the data extent `lo..=hi` with about `target` intervals. With `extend` the range
/// is rounded outwards to whole steps (auto axes); without, the range is kept and only the
/// multiples of the step inside it are ticks (fixed axes). `lo < hi`, both finite, is the
/// caller's contract; anything else yields no ticks rather than a panic.
pub fn nice_ticks(lo: f64, hi: f64, target: usize, extend: bool) -> Ticks {
    let span = hi - lo;
    if !(span.is_finite() && span > 0.0) {
        return Ticks {
            lo,
            hi,
            step: 0.0,
            values: Vec::new(),
        };
    }
    let target = target.clamp(1, MAX_TICKS / 2) as f64;
    let mut step = nice_step(span / target);
    // Guard against a step too small to advance the values in floating point.
    if step <= span * 1e-12 {
        step = span;
    }
    let (lo, hi) = if extend {
        ((lo / step).floor() * step, (hi / step).ceil() * step)
    } else {
        (lo, hi)
    };
    ticks_at_step(lo, hi, step)
}

/// The multiples of `step` inside `lo..=hi` (range kept as given). Used directly when two
/// axes must share one step, as on an equal-aspect map.
pub fn ticks_at_step(lo: f64, hi: f64, step: f64) -> Ticks {
    if !(step.is_finite() && step > 0.0 && (hi - lo).is_finite() && hi > lo) {
        return Ticks {
            lo,
            hi,
            step: 0.0,
            values: Vec::new(),
        };
    }
    let eps = step * 1e-9;
    let first = ((lo - eps) / step).ceil();
    let mut values = Vec::new();
    let mut k = first;
    while values.len() < MAX_TICKS {
        let v = k * step;
        if v > hi + eps {
            break;
        }
        // Snap to zero so "-0" never shows up as a label.
        values.push(if v.abs() < eps { 0.0 } else { v });
        k += 1.0;
    }
    Ticks {
        lo,
        hi,
        step,
        values,
    }
}

/// Number of decimals needed to tell ticks `step` apart.
fn decimals_for(step: f64) -> usize {
    if !(step.is_finite() && step > 0.0) {
        return 0;
    }
    let d = -(step.log10() + 1e-9).floor();
    d.clamp(0.0, 12.0) as usize
}

/// Formats one tick value for an axis whose ticks are `step` apart.
pub fn format_tick(value: f64, step: f64) -> String {
    let magnitude = value.abs().max(step.abs());
    if magnitude != 0.0 && !(1e-4..1e7).contains(&magnitude) {
        // Scientific notation keeps extreme axes readable.
        return format!("{value:.2e}");
    }
    let s = format!("{:.*}", decimals_for(step), value);
    if s.starts_with('-') && s[1..].chars().all(|c| c == '0' || c == '.') {
        s[1..].to_string()
    } else {
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: &[f64], b: &[f64]) -> bool {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-9)
    }

    #[test]
    fn unit_range_ticks_by_tenths_of_two() {
        let t = nice_ticks(0.0, 1.0, 5, true);
        assert!(close(&t.values, &[0.0, 0.2, 0.4, 0.6, 0.8, 1.0]), "{t:?}");
        let labels: Vec<String> = t.values.iter().map(|&v| format_tick(v, t.step)).collect();
        assert_eq!(labels, ["0.0", "0.2", "0.4", "0.6", "0.8", "1.0"]);
    }

    #[test]
    fn frame_range_rounds_out_to_twenties() {
        let t = nice_ticks(0.0, 153.0, 8, true);
        let want: Vec<f64> = (0..=8).map(|k| k as f64 * 20.0).collect();
        assert!(close(&t.values, &want), "{t:?}");
        assert_eq!((t.lo, t.hi), (0.0, 160.0));
        assert_eq!(format_tick(160.0, t.step), "160");
    }

    #[test]
    fn fixed_range_keeps_bounds() {
        let t = nice_ticks(0.05, 0.95, 5, false);
        assert_eq!((t.lo, t.hi), (0.05, 0.95));
        assert!(close(&t.values, &[0.2, 0.4, 0.6, 0.8]), "{t:?}");
    }

    #[test]
    fn negative_and_tiny_ranges() {
        let t = nice_ticks(-3.2, 4.9, 5, true);
        assert!(close(&t.values, &[-4.0, -2.0, 0.0, 2.0, 4.0, 6.0]), "{t:?}");
        assert_eq!(format_tick(-0.0, 0.1), "0.0");
        let tiny = nice_ticks(0.0, 3e-6, 3, true);
        assert!(tiny.values.len() >= 3);
        assert!(format_tick(tiny.values[1], tiny.step).contains('e'));
    }

    #[test]
    fn degenerate_inputs_do_not_panic() {
        assert!(nice_ticks(1.0, 1.0, 5, true).values.is_empty());
        assert!(nice_ticks(f64::NAN, 1.0, 5, true).values.is_empty());
        assert!(nice_ticks(-f64::MAX, f64::MAX, 5, true).values.is_empty());
        assert!(nice_ticks(0.0, 1.0, 0, true).values.len() <= MAX_TICKS);
        assert_eq!(ticks_at_step(0.0, 1e9, 1e-9).values.len(), MAX_TICKS);
        assert!(ticks_at_step(0.0, 1.0, 0.0).values.is_empty());
        assert_eq!(widen_degenerate(0.0, 0.0), (-1.0, 1.0));
        assert_eq!(widen_degenerate(2.0, 2.0), (1.8, 2.2));
    }
}
