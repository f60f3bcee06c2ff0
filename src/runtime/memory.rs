//! The memory loop's text side (the authors' clients in losterberg3/unimem-vla-openpi: examples/xarm/xarm_inference.py, examples/libero/libero_inference.py): argmax over the
//! task's events (null excluded), accepted when `p > threshold` and the id differs from the last
//! *accepted* one; the phrase joins the History.

use serde::Serialize;

use crate::label::history::HistoryFormat;
use crate::policy::bundle::EventEntry;

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Decision {
    /// Best event by probability (null excluded) and its probability.
    pub best: Option<(i64, f32)>,
    /// The accepted event id, if this call detected a new event.
    pub accepted: Option<i64>,
    /// Probability of null (the last class).
    pub p_null: f32,
}

#[derive(Debug, Clone)]
pub struct Memory {
    pub events: Vec<EventEntry>,
    pub history: HistoryFormat,
    pub threshold: f32,
    /// Head outputs before null (`C`): events are argmax-ed over these.
    pub num_events: usize,
    phrases: Vec<String>,
    accepted: Vec<i64>,
}

impl Memory {
    pub fn new(
        events: Vec<EventEntry>,
        history: HistoryFormat,
        threshold: f32,
        num_events: usize,
    ) -> Memory {
        Memory {
            events,
            history,
            threshold,
            num_events,
            phrases: Vec::new(),
            accepted: Vec::new(),
        }
    }

    pub fn reset(&mut self) {
        self.phrases.clear();
        self.accepted.clear();
    }

    /// The History string the next call sends.
    pub fn history_string(&self) -> String {
        self.history.render(&self.phrases)
    }

    pub fn accepted(&self) -> &[i64] {
        &self.accepted
    }

    /// Decides on one call's probabilities `[num_events + 1]` (null last) and updates the History.
    pub fn observe(&mut self, probs: &[f32]) -> Decision {
        let c = self.num_events.min(probs.len().saturating_sub(1));
        let best = crate::util::argmax(&probs[..c]).map(|k| (k as i64, probs[k]));
        let p_null = probs.last().copied().unwrap_or(0.0);
        let mut accepted = None;
        if let Some((id, p)) = best {
            let known = self.events.iter().find(|e| e.id == id);
            if p > self.threshold && self.accepted.last() != Some(&id) {
                if let Some(e) = known {
                    self.phrases.push(e.phrase.clone());
                    self.accepted.push(id);
                    accepted = Some(id);
                }
            }
        }
        Decision {
            best,
            accepted,
            p_null,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mem() -> Memory {
        let ev = |id: i64, n: &str| EventEntry {
            id,
            name: n.into(),
            phrase: format!("did {n}"),
        };
        Memory::new(
            vec![ev(0, "a"), ev(1, "b"), ev(3, "d")],
            HistoryFormat::default(),
            0.8,
            4,
        )
    }

    fn p(k: usize, v: f32) -> Vec<f32> {
        let mut x = vec![(1.0 - v) / 4.0; 5];
        x[k] = v;
        x
    }

    #[test]
    fn gating_and_dedup_follow_the_reference() {
        let mut m = mem();
        assert_eq!(m.history_string(), "History: none");
        // A, null, A adds A once
        assert_eq!(m.observe(&p(0, 0.9)).accepted, Some(0));
        assert_eq!(m.observe(&p(4, 0.9)).accepted, None);
        assert_eq!(m.observe(&p(0, 0.95)).accepted, None);
        assert_eq!(m.history_string(), "History: did a");
        // strictly above the threshold
        assert_eq!(m.observe(&p(1, 0.8)).accepted, None);
        // A, B, A adds all three
        assert_eq!(m.observe(&p(1, 0.81)).accepted, Some(1));
        assert_eq!(m.observe(&p(0, 0.9)).accepted, Some(0));
        assert_eq!(m.history_string(), "History: did a, did b, did a");
        // null never wins the argmax, even when it is the largest probability
        let d = m.observe(&[0.05, 0.02, 0.01, 0.02, 0.9]);
        assert_eq!(d.best.unwrap().0, 0);
        assert_eq!(d.accepted, None);
        // an id without a vocabulary entry (a gap) is never accepted
        assert_eq!(m.observe(&p(2, 0.99)).accepted, None);
        assert_eq!(m.observe(&p(3, 0.99)).accepted, Some(3));
        m.reset();
        assert_eq!(m.history_string(), "History: none");
        assert!(m.accepted().is_empty());
    }
}
