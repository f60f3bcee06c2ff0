//! Plateaus, apexes and settling: where a motion stops.

use super::span;

/// Fully-closed plateau after a close crossing `c`: `p = max(sig[c .. c+len))`, then the first
/// `i >= c` with `sig[i] >= p - tol`. Falls back to `c` when the window holds only NaN.
/// `None` when `c` is past the end.
pub fn plateau(sig: &[f64], c: usize, len: usize, tol: f64) -> Option<usize> {
    let n = sig.len();
    if c >= n {
        return None;
    }
    let end = (c + len.max(1)).min(n);
    let p = sig[c..end]
        .iter()
        .copied()
        .filter(|v| !v.is_nan())
        .fold(f64::NEG_INFINITY, f64::max);
    if p == f64::NEG_INFINITY {
        return Some(c);
    }
    (c..n).find(|&i| sig[i] >= p - tol).or(Some(c))
}

/// Lift apex strictly inside `(start, end)`: the first `i` with `v[i] < 0` after some earlier
/// frame in the range had `v > 0`.
pub fn lift_apex(v: &[f64], start: usize, end: usize) -> Option<usize> {
    let (a, b) = span(v.len(), start + 1, end)?;
    let mut rising = false;
    for i in a..b {
        if rising && v[i] < 0.0 {
            return Some(i);
        }
        if v[i] > 0.0 {
            rising = true;
        }
    }
    None
}

/// First `i > start` with `|v[i]| <= tol`.
pub fn settle(v: &[f64], start: usize, tol: f64) -> Option<usize> {
    let (a, b) = span(v.len(), start + 1, v.len())?;
    (a..b).find(|&i| v[i].abs() <= tol)
}

/// First `i > after` with `|sig[i] - sig[0]| <= tol`.
pub fn return_to_start(sig: &[f64], after: usize, tol: f64) -> Option<usize> {
    let s0 = *sig.first()?;
    let (a, b) = span(sig.len(), after + 1, sig.len())?;
    (a..b).find(|&i| (sig[i] - s0).abs() <= tol)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plateau_finds_first_near_max() {
        let g = [0.0, 0.3, 0.5, 0.795, 0.8, 0.8];
        assert_eq!(plateau(&g, 1, 60, 0.01), Some(3));
        assert_eq!(plateau(&g, 1, 2, 0.01), Some(2)); // window [1,3): max 0.5
                                                      // ties: first frame at the plateau wins
        assert_eq!(plateau(&[0.0, 0.8, 0.8], 1, 60, 0.0), Some(1));
    }

    #[test]
    fn plateau_edges() {
        let g = [0.0, 0.1, 0.9];
        assert_eq!(plateau(&g, 2, 60, 0.01), Some(2)); // last frame
        assert_eq!(plateau(&g, 0, 60, 0.01), Some(2)); // first frame as crossing
        assert_eq!(plateau(&g, 3, 60, 0.01), None); // past the end
        assert_eq!(plateau(&[f64::NAN, f64::NAN], 0, 60, 0.01), Some(0)); // fallback
        assert_eq!(plateau(&[0.2, f64::NAN, 0.5], 0, 60, 0.01), Some(2));
    }

    #[test]
    fn apex_after_rise() {
        let v = [0.0, 1.0, 1.0, 0.0, -1.0, -1.0];
        assert_eq!(lift_apex(&v, 0, 6), Some(4));
        assert_eq!(lift_apex(&v, 0, 4), None); // end is exclusive
                                               // a fall before any rise does not count
        assert_eq!(lift_apex(&[0.0, -1.0, 1.0, -1.0], 0, 4), Some(3));
        assert_eq!(lift_apex(&v, 5, 6), None); // empty range
        assert_eq!(lift_apex(&v, 9, 3), None);
        assert_eq!(lift_apex(&[0.0, 1.0, f64::NAN, -1.0], 0, 4), Some(3));
    }

    #[test]
    fn settle_and_return() {
        let v = [0.0, 1.0, 1e-7, 0.0];
        assert_eq!(settle(&v, 0, 1e-6), Some(2)); // strictly after start
        assert_eq!(settle(&v, 2, 1e-6), Some(3)); // last frame
        assert_eq!(settle(&v, 3, 1e-6), None);
        assert_eq!(settle(&[0.0, f64::NAN], 0, 1e-6), None);
        let y = [1.0, 1.5, 2.0, 1.01];
        assert_eq!(return_to_start(&y, 0, 0.02), Some(3));
        assert_eq!(return_to_start(&y, 3, 0.02), None);
        assert_eq!(return_to_start(&[], 0, 0.02), None);
    }
}
