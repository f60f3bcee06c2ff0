//! Real-time chunking (Black, Galliker, Levine 2025, arXiv 2506.07339): the next chunk is
//! generated while the current one executes, as inpainting. Its first `d` actions (the inference
//! delay) are frozen to the previous chunk's, the overlap is guided toward it with a soft mask,
//! the rest is free. Guidance is ΠGDM-style: one vector-Jacobian product through the action
//! expert per Euler step (needs the model on an autodiff device; the prefix cache is reused).

use anyhow::{ensure, Result};
use burn::tensor::{Tensor, TensorData};
use serde::{Deserialize, Serialize};

use crate::model::flow::euler_times;
use crate::model::pi05::KvCache;
use crate::model::Pi05;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Schedule {
    Ones,
    Zeros,
    Linear,
    Exp,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RtcConfig {
    /// Actions executed from each chunk before switching to the next (s).
    pub execution_horizon: usize,
    pub schedule: Schedule,
    /// Cap on the guidance weight (β; 5 in Kinetix, 10 in lerobot).
    pub max_guidance_weight: f64,
}

impl Default for RtcConfig {
    fn default() -> Self {
        Self {
            execution_horizon: 10,
            schedule: Schedule::Linear,
            max_guidance_weight: 5.0,
        }
    }
}

/// Soft mask over the chunk: 1 before `start` (= d), a ramp to 0 at `end` (= H − s), 0 after.
pub fn prefix_weights(start: usize, end: usize, total: usize, schedule: Schedule) -> Vec<f32> {
    let end = end.min(total);
    let start = start.min(end);
    (0..total)
        .map(|i| {
            let w = match schedule {
                Schedule::Ones => 1.0,
                Schedule::Zeros => (i < start) as u8 as f64,
                Schedule::Linear | Schedule::Exp => {
                    if i < start {
                        1.0
                    } else if i >= end {
                        0.0
                    } else {
                        let r = ((start as f64 - 1.0 - i as f64)
                            / (end as f64 - start as f64 + 1.0)
                            + 1.0)
                            .clamp(0.0, 1.0);
                        if schedule == Schedule::Exp {
                            r * (r.exp() - 1.0) / (std::f64::consts::E - 1.0)
                        } else {
                            r
                        }
                    }
                }
            };
            w as f32
        })
        .collect()
}

/// `min(β, ((1−τ)/τ)·(τ² + (1−τ)²)/(1−τ)²)` with τ = 1 − t (openpi time: t = 1 is noise).
pub fn guidance_weight(t: f64, beta: f64) -> f64 {
    let tau = 1.0 - t;
    if tau <= 0.0 || tau >= 1.0 {
        return beta;
    }
    let w =
        ((1.0 - tau) / tau) * (tau * tau + (1.0 - tau) * (1.0 - tau)) / ((1.0 - tau) * (1.0 - tau));
    if w.is_finite() {
        w.min(beta)
    } else {
        beta
    }
}

/// Euler sampling with guidance toward `prev` (`[H × action_dim]`, normalised model space, the
/// previous chunk's leftover shifted to this chunk's indices) under `weights` (`[H]`).
/// `model` and `cache` must live on an autodiff device.
pub fn guided_sample(
    model: &Pi05,
    cache: &KvCache,
    noise: Tensor<3>,
    num_steps: usize,
    prev: &[f32],
    weights: &[f32],
    beta: f64,
) -> Result<Tensor<3>> {
    let [b, h, ad] = noise.dims();
    ensure!(
        b == 1,
        "guided sampling runs one rollout at a time (batch {b})"
    );
    ensure!(
        prev.len() == h * ad,
        "previous chunk has {} values, expected {h}x{ad}",
        prev.len()
    );
    ensure!(
        weights.len() == h,
        "{} mask weights for a horizon of {h}",
        weights.len()
    );
    ensure!(
        noise.device().is_autodiff(),
        "guided sampling needs the model on an autodiff device (load the policy with RTC enabled)"
    );
    let device = noise.device();
    let y = Tensor::<3>::from_data(TensorData::new(prev.to_vec(), [1, h, ad]), &device);
    let w = Tensor::<3>::from_data(TensorData::new(weights.to_vec(), [1, h, 1]), &device);
    let dt = -1.0f32 / num_steps as f32;
    let mut x = noise.detach();
    for t in euler_times(num_steps) {
        let xg = x.clone().detach().require_grad();
        let v = model.denoise_step(cache, xg.clone(), &[t])?;
        let x0 = xg.clone() - v.clone().mul_scalar(t);
        let err = ((y.clone() - x0.clone().detach()) * w.clone()).detach();
        let grads = (x0 * err).sum().backward();
        let g = xg
            .grad(&grads)
            .map(Tensor::from_inner)
            .unwrap_or_else(|| x.zeros_like());
        let wt = guidance_weight(t as f64, beta) as f32;
        let v = v.detach() - g.mul_scalar(wt);
        x = (x + v.mul_scalar(dt)).detach();
    }
    Ok(x)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mask_matches_the_paper_example() {
        let w = prefix_weights(2, 6, 10, Schedule::Linear);
        let want = [1.0, 1.0, 0.8, 0.6, 0.4, 0.2, 0.0, 0.0, 0.0, 0.0];
        for (a, b) in w.iter().zip(want) {
            assert!((a - b).abs() < 1e-6, "{w:?}");
        }
        assert_eq!(
            prefix_weights(2, 6, 4, Schedule::Zeros),
            vec![1.0, 1.0, 0.0, 0.0]
        );
        assert!(prefix_weights(0, 3, 3, Schedule::Ones)
            .iter()
            .all(|&x| x == 1.0));
        let e = prefix_weights(2, 6, 10, Schedule::Exp);
        assert!(e[2] < 0.8 && e[2] > 0.0 && e[0] == 1.0);
        assert_eq!(guidance_weight(1.0, 5.0), 5.0);
        assert!((guidance_weight(0.5, 100.0) - 2.0).abs() < 1e-9);
        assert!((guidance_weight(0.1, 100.0) - 0.82 / 0.09).abs() < 1e-9);
    }
}
