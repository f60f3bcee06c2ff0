//! Scoring a checkpoint on whole episodes: the event head (per-event precision/recall, the
//! confusion with null, and the majority-class baseline it has to beat) and the action head (the
//! sampled chunk against the demonstration, and the constant answer it has to beat).

use anyhow::Result;
use burn::tensor::Device;
use serde::Serialize;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::data::{prepare, Mixture};
use crate::model::flow::sample_noise;
use crate::policy::net::Net;
use crate::policy::preprocess::Preprocess;
use crate::samples::rng::hash3;
use crate::util::argmax;
use crate::util::tensor_io::host_f32;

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
    /// The action head on the same frames.
    pub actions: ActionEval,
}

/// Sampled action chunks (the runtime's Euler integration from seeded noise) against the
/// demonstrated ones, in the model's normalised space and over the real action dimensions only.
/// The baseline is the best constant answer: the mean of the scored chunks per step and dimension,
/// so `r2 <= 0` means the head has learned nothing a constant would not give, and a head that
/// ignores the images scores low wherever the demonstration depends on where things are.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct ActionEval {
    pub frames: usize,
    /// Mean squared error over every step of the chunk and every real dimension.
    pub mse: f64,
    /// The same for the mean chunk (the constant baseline).
    pub baseline_mse: f64,
    /// `1 - mse / baseline_mse`.
    pub r2: f64,
    /// R² of the chunk's first step, per real dimension (the step executed first).
    pub first_step_r2: Vec<f64>,
}

/// Scores `predicted` against `truth`, both `frames × horizon × dim` row-major (`dim` real
/// dimensions).
pub fn score_actions(predicted: &[f32], truth: &[f32], horizon: usize, dim: usize) -> ActionEval {
    let w = horizon * dim;
    let n = truth.len().checked_div(w).unwrap_or(0);
    let mut mean = vec![0f64; w];
    for row in truth.chunks(w) {
        for (m, &x) in mean.iter_mut().zip(row) {
            *m += x as f64 / n as f64;
        }
    }
    let (mut sse, mut sst) = (0f64, 0f64);
    let (mut sse1, mut sst1) = (vec![0f64; dim], vec![0f64; dim]);
    for (p, t) in predicted.chunks(w).zip(truth.chunks(w)) {
        for k in 0..w {
            let (e, d) = (p[k] as f64 - t[k] as f64, t[k] as f64 - mean[k]);
            sse += e * e;
            sst += d * d;
            if k < dim {
                sse1[k] += e * e;
                sst1[k] += d * d;
            }
        }
    }
    let r2 = |e: f64, t: f64| if t > 0.0 { 1.0 - e / t } else { 0.0 };
    let cells = (n * w).max(1) as f64;
    ActionEval {
        frames: n,
        mse: sse / cells,
        baseline_mse: sst / cells,
        r2: r2(sse, sst),
        first_step_r2: sse1.iter().zip(&sst1).map(|(&e, &t)| r2(e, t)).collect(),
    }
}

pub fn score(
    split: &str,
    classes: Vec<String>,
    truth: &[usize],
    probs: &[Vec<f32>],
    threshold: f32,
    actions: ActionEval,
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
        actions,
    }
}

/// Runs the policy (events and a sampled action chunk, noise seeded by the frame) over every
/// `stride`-th frame of the chosen episodes.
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
    let (mut pred_actions, mut true_actions) = (Vec::new(), Vec::new());
    let cfg = &net.pi05.cfg;
    let (ah, ad) = (cfg.action_horizon, cfg.expert.action_dim);
    let real = pre.norm.actions.q01.len();
    for &(s, e) in episodes {
        let plans = mix.eval_plans(s, e, stride);
        for chunk in plans.chunks(batch_size.max(1)) {
            let tagged: Vec<(usize, crate::samples::SamplePlan)> =
                chunk.iter().map(|p| (s, p.clone())).collect();
            let batch = mix.load(0, tagged)?;
            let prep = prepare(pre, &batch)?;
            let b = prep.labels.len();
            let mut rng = ChaCha8Rng::seed_from_u64(hash3(s as u64, e as u64, chunk[0].t as u64));
            let noise = sample_noise(&mut rng, [b, ah, ad], device);
            let (a, p) = net.infer(&prep.inputs, noise, device)?;
            let a = host_f32(a, "sampled actions")?;
            for (row_p, row_t) in a.chunks(ad).zip(prep.actions.chunks(ad)) {
                pred_actions.extend_from_slice(&row_p[..real]);
                true_actions.extend_from_slice(&row_t[..real]);
            }
            let [_, c] = p.dims();
            let v = host_f32(p, "event probabilities")?;
            for i in 0..b {
                probs.push(v[i * c..(i + 1) * c].to_vec());
                let l = prep.labels[i];
                truth.push(if l < 0 { null } else { l as usize });
            }
        }
    }
    let actions = score_actions(&pred_actions, &true_actions, ah, real);
    Ok(score(split, classes, &truth, &probs, threshold, actions))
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
        let e = score(
            "x",
            classes,
            &truth,
            &probs,
            0.8,
            score_actions(&[], &[], 1, 1),
        );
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

    #[test]
    fn scores_actions_against_the_constant_answer() {
        // 3 frames x 2 steps x 2 dims; truth per frame, dim 0 varies, dim 1 is constant
        let truth = [
            0.0, 1.0, 0.0, 1.0, //
            1.0, 1.0, 1.0, 1.0, //
            2.0, 1.0, 2.0, 1.0,
        ];
        let exact = score_actions(&truth, &truth, 2, 2);
        assert_eq!(exact.mse, 0.0);
        assert!((exact.r2 - 1.0).abs() < 1e-12);
        // the mean chunk is the baseline itself: r2 = 0
        let mean = [1.0f32, 1.0, 1.0, 1.0].repeat(3);
        let m = score_actions(&mean, &truth, 2, 2);
        assert!((m.mse - m.baseline_mse).abs() < 1e-12 && m.r2.abs() < 1e-12);
        // baseline: dim 0 deviations 1, 0, 1 at both steps over 12 cells
        assert!((m.baseline_mse - 4.0 / 12.0).abs() < 1e-12);
        // a head off by 0.5 on dim 0's first step only
        let mut off = truth;
        off[0] += 0.5;
        let o = score_actions(&off, &truth, 2, 2);
        assert!((o.mse - 0.25 / 12.0).abs() < 1e-12);
        assert!((o.first_step_r2[0] - (1.0 - 0.25 / 2.0)).abs() < 1e-12);
        // a dimension that never varies scores 0, not NaN
        assert_eq!(o.first_step_r2[1], 0.0);
    }
}
