//! Bounded argmin / argmax with an optional mask.

use super::runs::Extremum;
use super::span;

/// Index of the min (or max) of `sig` over `[from, to)` among frames where `mask` holds.
/// NaN is skipped; ties give the earliest frame; `None` when nothing qualifies.
pub fn arg_extremum(
    sig: &[f64],
    from: usize,
    to: usize,
    ext: Extremum,
    mask: Option<&dyn Fn(usize) -> bool>,
) -> Option<usize> {
    let (a, b) = span(sig.len(), from, to)?;
    let mut best: Option<(usize, f64)> = None;
    for i in a..b {
        let v = sig[i];
        if v.is_nan() || mask.is_some_and(|m| !m(i)) {
            continue;
        }
        let better = match best {
            None => true,
            Some((_, bv)) => match ext {
                Extremum::Min => v < bv,
                Extremum::Max => v > bv,
            },
        };
        if better {
            best = Some((i, v));
        }
    }
    best.map(|(i, _)| i)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn argmin_argmax_ties_and_ranges() {
        let s = [3.0, 1.0, 1.0, 5.0, 5.0];
        assert_eq!(arg_extremum(&s, 0, 5, Extremum::Min, None), Some(1));
        assert_eq!(arg_extremum(&s, 0, 5, Extremum::Max, None), Some(3));
        assert_eq!(arg_extremum(&s, 2, 3, Extremum::Min, None), Some(2));
        assert_eq!(arg_extremum(&s, 4, 99, Extremum::Min, None), Some(4)); // last frame, to clamped
        assert_eq!(arg_extremum(&s, 0, 1, Extremum::Min, None), Some(0)); // first frame
        assert_eq!(arg_extremum(&s, 3, 3, Extremum::Min, None), None);
        assert_eq!(arg_extremum(&s, 6, 9, Extremum::Min, None), None);
    }

    #[test]
    fn argmin_mask_and_nan() {
        let s = [f64::NAN, 2.0, 0.0, 1.0];
        assert_eq!(arg_extremum(&s, 0, 4, Extremum::Min, None), Some(2));
        let m = |i: usize| i != 2;
        assert_eq!(arg_extremum(&s, 0, 4, Extremum::Min, Some(&m)), Some(3));
        assert_eq!(
            arg_extremum(&s, 0, 4, Extremum::Min, Some(&|_| false)),
            None
        );
        assert_eq!(arg_extremum(&[f64::NAN], 0, 1, Extremum::Max, None), None);
    }
}
