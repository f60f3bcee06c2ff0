//! Scoring the event head on whole episodes: per-event precision/recall, the confusion with
//! null, and the majority-class baseline it has to beat.

use anyhow::Result;
use burn::tensor::Device;
use serde::Serialize;

use super::data::{prepare, Mixture};
use crate::policy::net::Net;
use crate::policy::preprocess::Preprocess;
use crate::util::argmax;

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct ClassScore {
    pub name: String,
    pub support: usize,
    pub predicted: usize,
    pub precision: f64,
    pub recall: f64,
}

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct EventEval {
    /// `held_out` or `train`.
    pub split: String,
    pub frames: usize,
    /// Classes: the task's events by id, then `null`.
    pub classes: Vec<String>,
    /// `confusion[truth][predicted]` (argmax over all classes).
    pub confusion: Vec<Vec<usize>>,
    pub per_class: Vec<ClassScore>,
    pub accuracy: f64,
    /// Mean recall over the classes present in the truth.
    pub balanced_accuracy: f64,
    /// Accuracy of always answering the most frequent true class.
    pub majority_accuracy: f64,
    /// Balanced accuracy of any constant answer (1 / classes present).
    pub majority_balanced_accuracy: f64,
    /// Runtime-style decisions (argmax over events, p > threshold, else null): events found /
    /// event frames, and event decisions on null frames.
    pub gated_event_recall: f64,
    pub gated_false_alarms: usize,
}

pub fn score(
    split: &str,
    classes: Vec<String>,
    truth: &[usize],
    probs: &[Vec<f32>],
    threshold: f32,
) -> EventEval {
    let c = classes.len();
    let null = c - 1;
    let mut confusion = vec![vec![0usize; c]; c];
    let mut gated_hits = 0usize;
    let mut event_frames = 0usize;
    let mut false_alarms = 0usize;
    for (t, p) in truth.iter().zip(probs) {
        let pred = argmax(&p[..c]).unwrap_or(null);
        confusion[*t][pred] += 1;
        let best = argmax(&p[..null]);
        let gated = best.filter(|&k| p[k] > threshold);
        if *t != null {
            event_frames += 1;
            gated_hits += (gated == Some(*t)) as usize;
        } else if gated.is_some() {
            false_alarms += 1;
        }
    }
    let n = truth.len();
    let mut per_class = Vec::with_capacity(c);
    let mut recalls = Vec::new();
    for k in 0..c {
        let support: usize = confusion[k].iter().sum();
        let predicted: usize = (0..c).map(|r| confusion[r][k]).sum();
        let tp = confusion[k][k];
        let precision = if predicted > 0 {
            tp as f64 / predicted as f64
        } else {
            0.0
        };
        let recall = if support > 0 {
            tp as f64 / support as f64
        } else {
            0.0
        };
        if support > 0 {
            recalls.push(recall);
        }
        per_class.push(ClassScore {
            name: classes[k].clone(),
            support,
            predicted,
            precision,
            recall,
        });
    }
    let correct: usize = (0..c).map(|k| confusion[k][k]).sum();
    let majority = per_class.iter().map(|s| s.support).max().unwrap_or(0);
    let present = recalls.len().max(1);
    EventEval {
        split: split.to_string(),
        frames: n,
        classes,
        confusion,
        per_class,
        accuracy: if n > 0 {
            correct as f64 / n as f64
        } else {
            0.0
        },
        balanced_accuracy: recalls.iter().sum::<f64>() / present as f64,
        majority_accuracy: if n > 0 {
            majority as f64 / n as f64
        } else {
            0.0
        },
        majority_balanced_accuracy: 1.0 / present as f64,
        gated_event_recall: if event_frames > 0 {
            gated_hits as f64 / event_frames as f64
        } else {
            0.0
        },
        gated_false_alarms: false_alarms,
    }
}

/// Runs the event head over every `stride`-th frame of the chosen episodes.
#[allow(clippy::too_many_arguments)]
pub fn evaluate(
    net: &Net,
    pre: &Preprocess,
    mix: &Mixture,
    episodes: &[(usize, usize)],
    stride: usize,
    batch_size: usize,
    split: &str,
    classes: Vec<String>,
    threshold: f32,
    device: &Device,
) -> Result<EventEval> {
    let null = classes.len() - 1;
    let mut truth = Vec::new();
    let mut probs = Vec::new();
    for &(s, e) in episodes {
        let plans = mix.eval_plans(s, e, stride);
        for chunk in plans.chunks(batch_size.max(1)) {
            let tagged: Vec<(usize, crate::samples::SamplePlan)> =
                chunk.iter().map(|p| (s, p.clone())).collect();
            let batch = mix.load(0, tagged)?;
            let prep = prepare(pre, &batch)?;
            let p = net.event_probs(&prep.inputs, device)?;
            let [b, c] = p.dims();
            let v = p
                .into_data()
                .convert::<f32>()
                .try_into_vec::<f32>()
                .map_err(|e| anyhow::anyhow!("{e:?}"))?;
            for i in 0..b {
                probs.push(v[i * c..(i + 1) * c].to_vec());
                let l = prep.labels[i];
                truth.push(if l < 0 { null } else { l as usize });
            }
        }
    }
    Ok(score(split, classes, &truth, &probs, threshold))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scores_a_hand_made_confusion() {
        let classes = vec!["a".to_string(), "b".to_string(), "null".to_string()];
        // truth: a a b null null null ; predictions: a null b a null null
        let truth = [0, 0, 1, 2, 2, 2];
        let p = |k: usize, conf: f32| {
            let mut v = vec![(1.0 - conf) / 2.0; 3];
            v[k] = conf;
            v
        };
        let probs = vec![
            p(0, 0.9),
            p(2, 0.9),
            p(1, 0.7),
            p(0, 0.85),
            p(2, 0.9),
            p(2, 0.6),
        ];
        let e = score("x", classes, &truth, &probs, 0.8);
        assert_eq!(
            e.confusion,
            vec![vec![1, 0, 1], vec![0, 1, 0], vec![1, 0, 2]]
        );
        assert!((e.accuracy - 4.0 / 6.0).abs() < 1e-12);
        assert!(
            (e.per_class[0].precision - 0.5).abs() < 1e-12
                && (e.per_class[0].recall - 0.5).abs() < 1e-12
        );
        assert!((e.balanced_accuracy - (0.5 + 1.0 + 2.0 / 3.0) / 3.0).abs() < 1e-12);
        assert!((e.majority_accuracy - 0.5).abs() < 1e-12);
        // gated: frame 0 (a, 0.9 > 0.8) hit; frame 2 (b at 0.7) missed; frame 3 false alarm
        assert!((e.gated_event_recall - 1.0 / 3.0).abs() < 1e-12);
        assert_eq!(e.gated_false_alarms, 1);
    }
}
