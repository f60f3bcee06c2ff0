//! Closed-loop event scoring: the events a policy's memory accepted against the true events of a
//! rollout (in the robosuite sim, the env's own tracking from privileged state).

use serde::Serialize;

/// Counts of a one-to-one matching of policy events to true events, and the rates they give.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct EventMatch {
    /// Policy events matched to a true event of the same name within the tolerance.
    pub true_positives: usize,
    /// Policy events left unmatched.
    pub false_positives: usize,
    /// True events left unmatched.
    pub false_negatives: usize,
    /// tp / (tp + fp); `None` when the policy accepted no event.
    pub precision: Option<f64>,
    /// tp / (tp + fn); `None` when there was no true event.
    pub recall: Option<f64>,
}

impl EventMatch {
    pub fn from_counts(tp: usize, fp: usize, fn_: usize) -> EventMatch {
        let rate = |den: usize| (den > 0).then(|| tp as f64 / den as f64);
        EventMatch {
            true_positives: tp,
            false_positives: fp,
            false_negatives: fn_,
            precision: rate(tp + fp),
            recall: rate(tp + fn_),
        }
    }

    /// The pooled counts of `self` and `other` (micro-averaged rates).
    pub fn add(&self, other: &EventMatch) -> EventMatch {
        EventMatch::from_counts(
            self.true_positives + other.true_positives,
            self.false_positives + other.false_positives,
            self.false_negatives + other.false_negatives,
        )
    }
}

/// Matches `policy` events `(step, name)` one-to-one to `truth` events of the same name whose
/// step is within `± tolerance`. Greedy in time order: each policy event, earliest first, takes
/// the earliest unused true event that fits (which, for windows of equal width, matches as many
/// pairs as any assignment can). Each true event is used at most once, so a second detection of
/// one true event is a false positive. Names are compared exactly; the caller decides which
/// true events count (those in the policy's vocabulary).
pub fn match_events(
    policy: &[(usize, &str)],
    truth: &[(usize, &str)],
    tolerance: usize,
) -> EventMatch {
    match_events_within(policy, truth, tolerance, tolerance)
}

/// [`match_events`] with an asymmetric window: a policy event at step `s` fits a true event at
/// `t` when `t - before <= s <= t + after`. With `before`/`after` set to the task's label window
/// (e.g. UpDown's 25 back, 15 forward), a head that fires anywhere in the window it was trained on
/// counts as a hit; it fires at the window's start, so at ±2 steps it scores 0 by construction.
pub fn match_events_within(
    policy: &[(usize, &str)],
    truth: &[(usize, &str)],
    before: usize,
    after: usize,
) -> EventMatch {
    let mut pol: Vec<(usize, &str)> = policy.to_vec();
    pol.sort_by_key(|&(s, _)| s);
    let mut tru: Vec<(usize, &str)> = truth.to_vec();
    tru.sort_by_key(|&(s, _)| s);
    let mut used = vec![false; tru.len()];
    let mut tp = 0;
    for &(s, name) in &pol {
        let hit = tru
            .iter()
            .enumerate()
            .position(|(j, &(t, n))| !used[j] && n == name && s + before >= t && s <= t + after);
        if let Some(j) = hit {
            used[j] = true;
            tp += 1;
        }
    }
    EventMatch::from_counts(tp, pol.len() - tp, tru.len() - tp)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn m(p: &[(usize, &str)], t: &[(usize, &str)], tol: usize) -> (usize, usize, usize) {
        let r = match_events(p, t, tol);
        (r.true_positives, r.false_positives, r.false_negatives)
    }

    #[test]
    fn exact_hits_match() {
        let t = [(10, "grabbed box"), (20, "retracted"), (30, "placed box")];
        let r = match_events(&t, &t, 0);
        assert_eq!(
            (r.true_positives, r.false_positives, r.false_negatives),
            (3, 0, 0)
        );
        assert_eq!((r.precision, r.recall), (Some(1.0), Some(1.0)));
    }

    #[test]
    fn tolerance_is_inclusive_on_both_sides() {
        let t = [(10, "a")];
        assert_eq!(m(&[(8, "a")], &t, 2), (1, 0, 0));
        assert_eq!(m(&[(12, "a")], &t, 2), (1, 0, 0));
        assert_eq!(m(&[(7, "a")], &t, 2), (0, 1, 1));
        assert_eq!(m(&[(13, "a")], &t, 2), (0, 1, 1));
        // steps near 0 do not underflow
        assert_eq!(m(&[(0, "a")], &[(1, "a")], 2), (1, 0, 0));
        assert_eq!(m(&[(1, "a")], &[(0, "a")], 0), (0, 1, 1));
    }

    #[test]
    fn each_true_event_is_used_once() {
        // two detections of one true event: one hit, one false positive
        assert_eq!(m(&[(9, "a"), (11, "a")], &[(10, "a")], 2), (1, 1, 0));
        // repeated true events (UpDown3Times) each take their own detection
        let t = [(10, "a"), (40, "a"), (70, "a")];
        assert_eq!(m(&[(11, "a"), (69, "a")], &t, 2), (2, 0, 1));
        // earliest-first keeps both pairs where closest-first would lose one
        assert_eq!(
            m(&[(5, "a"), (8, "a")], &[(3, "a"), (6, "a")], 2),
            (2, 0, 0)
        );
    }

    #[test]
    fn names_must_agree() {
        let r = match_events(&[(10, "b")], &[(10, "a")], 5);
        assert_eq!(
            (r.true_positives, r.false_positives, r.false_negatives),
            (0, 1, 1)
        );
        assert_eq!((r.precision, r.recall), (Some(0.0), Some(0.0)));
        assert_eq!(
            m(&[(10, "a"), (11, "b")], &[(11, "a"), (10, "b")], 1),
            (2, 0, 0)
        );
    }

    #[test]
    fn order_of_the_input_does_not_matter() {
        let t = [(30, "a"), (10, "a")];
        assert_eq!(m(&[(31, "a"), (9, "a")], &t, 1), (2, 0, 0));
    }

    #[test]
    fn empty_sides_give_no_rate_where_the_denominator_is_zero() {
        let r = match_events(&[], &[], 2);
        assert_eq!(r, EventMatch::from_counts(0, 0, 0));
        assert_eq!((r.precision, r.recall), (None, None));
        // a memory that never fills: recall 0, precision undefined
        let r = match_events(&[], &[(10, "a"), (20, "b")], 2);
        assert_eq!(
            (r.false_negatives, r.precision, r.recall),
            (2, None, Some(0.0))
        );
        // detections without any truth: precision 0, recall undefined
        let r = match_events(&[(10, "a")], &[], 2);
        assert_eq!(
            (r.false_positives, r.precision, r.recall),
            (1, Some(0.0), None)
        );
    }

    #[test]
    fn pooled_counts_recompute_the_rates() {
        let a = EventMatch::from_counts(1, 1, 0);
        let b = EventMatch::from_counts(1, 0, 2);
        let s = a.add(&b);
        assert_eq!(
            (s.true_positives, s.false_positives, s.false_negatives),
            (2, 1, 2)
        );
        assert_eq!(s.precision, Some(2.0 / 3.0));
        assert_eq!(s.recall, Some(0.5));
    }

    #[test]
    fn an_asymmetric_window_takes_early_detections_only_as_far_as_it_reaches() {
        let t = [(40, "grab"), (70, "place")];
        // fired 25 and 26 steps early, 15 and 16 late
        let r = match_events_within(&[(15, "grab"), (85, "place")], &t, 25, 15);
        assert_eq!(
            (r.true_positives, r.false_positives, r.false_negatives),
            (2, 0, 0)
        );
        let r = match_events_within(&[(14, "grab"), (86, "place")], &t, 25, 15);
        assert_eq!(
            (r.true_positives, r.false_positives, r.false_negatives),
            (0, 2, 2)
        );
        // the symmetric form is the window with before = after
        assert_eq!(
            match_events(&[(38, "grab")], &t, 2),
            match_events_within(&[(38, "grab")], &t, 2, 2)
        );
        assert_eq!(match_events(&[(37, "grab")], &t, 2).true_positives, 0);
    }
}
