//! Picking one frame from a list or relative to other frames.

/// First element strictly greater than `after`.
pub fn first_after(list: &[usize], after: usize) -> Option<usize> {
    list.iter().copied().find(|&i| i > after)
}

/// The k-th element (0-based).
pub fn nth(list: &[usize], k: usize) -> Option<usize> {
    list.get(k).copied()
}

/// `max(0, n - k)`; `None` for an empty episode.
pub fn from_end(n: usize, k: usize) -> Option<usize> {
    if n == 0 {
        None
    } else {
        Some(n.saturating_sub(k))
    }
}

/// `raw + add`, clamped into `[lo, hi]` (both inclusive). `None` when the clamp is empty.
pub fn offset_clamped(raw: i64, add: i64, lo: i64, hi: i64) -> Option<i64> {
    if lo > hi {
        return None;
    }
    Some((raw + add).clamp(lo, hi))
}

/// Activity stop before an anchor: the last `i` in `[max(after, anchor - width), anchor)` with
/// `‖(s_0[i], s_1[i], …)‖ > thr`, plus one; the anchor itself when none is active.
pub fn activity_stop(
    sigs: &[&[f64]],
    anchor: usize,
    after: usize,
    width: usize,
    thr: f64,
) -> usize {
    let lo = after.max(anchor.saturating_sub(width));
    (lo..anchor)
        .rev()
        .find(|&i| {
            sigs.iter()
                .map(|s| s.get(i).copied().unwrap_or(0.0).powi(2))
                .sum::<f64>()
                .sqrt()
                > thr
        })
        .map(|i| i + 1)
        .unwrap_or(anchor)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn selection_basics() {
        let l = [3, 7, 9];
        assert_eq!(first_after(&l, 3), Some(7)); // strictly after
        assert_eq!(first_after(&l, 0), Some(3));
        assert_eq!(first_after(&l, 9), None);
        assert_eq!(first_after(&[], 0), None);
        assert_eq!(nth(&l, 0), Some(3));
        assert_eq!(nth(&l, 2), Some(9));
        assert_eq!(nth(&l, 3), None);
        assert_eq!(from_end(100, 20), Some(80));
        assert_eq!(from_end(10, 20), Some(0));
        assert_eq!(from_end(0, 20), None);
        assert_eq!(offset_clamped(95, 30, 0, 99), Some(99));
        assert_eq!(offset_clamped(10, 30, 0, 99), Some(40));
        assert_eq!(offset_clamped(10, -30, 0, 99), Some(0));
        assert_eq!(offset_clamped(10, 30, 5, 4), None);
    }

    #[test]
    fn activity_stop_cases() {
        let a = [0.0, 0.5, 0.5, 0.0, 0.0, 0.0];
        let b = [0.0; 6];
        assert_eq!(activity_stop(&[&a, &b], 5, 0, 40, 0.01), 3);
        assert_eq!(activity_stop(&[&a, &b], 5, 3, 40, 0.01), 5); // nothing active after ref
        assert_eq!(activity_stop(&[&a, &b], 5, 0, 2, 0.01), 5); // window [3,5) inactive
        assert_eq!(activity_stop(&[&a], 0, 0, 40, 0.01), 0); // empty window
        assert_eq!(activity_stop(&[&[f64::NAN, 0.0]], 2, 0, 40, 0.01), 2); // NaN is not active
    }
}
