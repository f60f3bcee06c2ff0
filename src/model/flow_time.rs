//! The flow settings and the training-time draw `t ~ Beta(α, β)·scale + offset`. Apart from
//! `flow.rs` because `Pi05Config` holds a `FlowConfig` while the flow sampler runs a `Pi05`.

use rand::Rng;
use serde::{Deserialize, Serialize};

use super::weights::normal;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FlowConfig {
    pub num_steps: usize,
    pub beta_alpha: f64,
    pub beta_beta: f64,
    pub time_scale: f64,
    pub time_offset: f64,
}

impl Default for FlowConfig {
    fn default() -> Self {
        Self {
            num_steps: 10,
            beta_alpha: 1.5,
            beta_beta: 1.0,
            time_scale: 0.999,
            time_offset: 0.001,
        }
    }
}

impl FlowConfig {
    /// One training time per sample.
    pub fn sample_time<R: Rng>(&self, rng: &mut R, batch: usize) -> Vec<f32> {
        (0..batch)
            .map(|_| {
                (sample_beta(rng, self.beta_alpha, self.beta_beta) * self.time_scale
                    + self.time_offset) as f32
            })
            .collect()
    }
}

/// Gamma(shape, 1) by Marsaglia–Tsang (with the shape < 1 boost).
fn sample_gamma<R: Rng>(rng: &mut R, shape: f64) -> f64 {
    if shape < 1.0 {
        let u: f64 = rng.random::<f64>().max(f64::MIN_POSITIVE);
        return sample_gamma(rng, shape + 1.0) * u.powf(1.0 / shape);
    }
    let d = shape - 1.0 / 3.0;
    let c = 1.0 / (9.0 * d).sqrt();
    loop {
        let x = normal(rng);
        let v = (1.0 + c * x).powi(3);
        if v <= 0.0 {
            continue;
        }
        let u: f64 = rng.random::<f64>();
        if u < 1.0 - 0.0331 * x.powi(4) || u.ln() < 0.5 * x * x + d * (1.0 - v + v.ln()) {
            return d * v;
        }
    }
}

/// Beta(a, b) as `X/(X+Y)` with X ~ Gamma(a), Y ~ Gamma(b).
pub fn sample_beta<R: Rng>(rng: &mut R, a: f64, b: f64) -> f64 {
    let x = sample_gamma(rng, a);
    let y = sample_gamma(rng, b);
    x / (x + y)
}
