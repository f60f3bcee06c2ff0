//! Flow matching (openpi convention: t = 1 is noise, t = 0 is data).
//!
//! Training: `x_t = t·noise + (1−t)·a`, target `u = noise − a`, MSE; `t` from `flow_time`.
//! Sampling: Euler from t = 1 with `dt = −1/steps`, the prefix once in a KV cache.

use anyhow::{ensure, Result};
use burn::tensor::{Device, Tensor, TensorData};
use rand::Rng;

use super::pi05::{Pi05, Pi05Inputs};
use super::weights::normal;

/// Standard normal noise `[B, H, D]`.
pub fn sample_noise<R: Rng>(rng: &mut R, shape: [usize; 3], device: &Device) -> Tensor<3> {
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| normal(rng) as f32).collect();
    Tensor::from_data(TensorData::new(v, shape), device)
}

/// Per-sample `t` as a `[B, 1, 1]` tensor.
fn time_tensor(t: &[f32], device: &Device) -> Tensor<3> {
    Tensor::from_data(TensorData::new(t.to_vec(), [t.len(), 1, 1]), device)
}

/// Output of one flow-matching loss evaluation.
#[derive(Debug)]
pub struct FlowLoss {
    /// Scalar mean over batch, horizon and all action dims (openpi).
    pub loss: Tensor<1>,
    pub v_t: Tensor<3>,
    pub x_t: Tensor<3>,
}

/// Flow-matching loss for given actions, noise and times (all `[B, H, D]`, `t: [B]`).
pub fn flow_loss(
    model: &Pi05,
    inp: &Pi05Inputs,
    actions: Tensor<3>,
    noise: Tensor<3>,
    t: &[f32],
) -> Result<FlowLoss> {
    ensure!(
        actions.dims() == noise.dims(),
        "actions {:?} and noise {:?} differ in shape",
        actions.dims(),
        noise.dims()
    );
    let device = actions.device();
    let tt = time_tensor(t, &device);
    let x_t = noise.clone() * tt.clone() + actions.clone() * tt.neg().add_scalar(1.0);
    let u_t = noise - actions;
    let prefix = model.embed_prefix(inp)?;
    let (v_t, _) = model.forward_full(&prefix, x_t.clone(), t, false)?;
    let loss = (v_t.clone() - u_t).powi_scalar(2).mean();
    Ok(FlowLoss { loss, v_t, x_t })
}

/// Loss with `noise` and `t` drawn from `rng` (training).
pub fn flow_loss_sampled<R: Rng>(
    model: &Pi05,
    inp: &Pi05Inputs,
    actions: Tensor<3>,
    rng: &mut R,
) -> Result<FlowLoss> {
    let device = actions.device();
    let dims = actions.dims();
    let noise = sample_noise(rng, dims, &device);
    let t = model.cfg.flow.sample_time(rng, dims[0]);
    flow_loss(model, inp, actions, noise, &t)
}

/// Euler times visited: 1, 1 − 1/n, …, 1/n (loop while `t ≥ −dt/2`).
pub fn euler_times(num_steps: usize) -> Vec<f32> {
    let dt = -1.0f32 / num_steps as f32;
    let mut t = 1.0f32;
    let mut out = Vec::new();
    while t >= -dt / 2.0 {
        out.push(t);
        t += dt;
    }
    out
}

/// Actions from `noise` (`[B, H, D]`), prefix computed once into a KV cache.
pub fn sample_actions(
    model: &Pi05,
    inp: &Pi05Inputs,
    noise: Tensor<3>,
    num_steps: usize,
) -> Result<Tensor<3>> {
    ensure!(num_steps > 0, "num_steps must be > 0");
    let b = noise.dims()[0];
    let prefix = model.embed_prefix(inp)?;
    let cache = model.fill_cache(&prefix);
    let dt = -1.0f32 / num_steps as f32;
    let mut x = noise;
    for t in euler_times(num_steps) {
        let v = model.denoise_step(&cache, x.clone(), &vec![t; b])?;
        x = x + v.mul_scalar(dt);
    }
    Ok(x)
}

/// Same as [`sample_actions`] but re-running the full `[prefix | suffix]` pass every step.
pub fn sample_actions_uncached(
    model: &Pi05,
    inp: &Pi05Inputs,
    noise: Tensor<3>,
    num_steps: usize,
) -> Result<Tensor<3>> {
    ensure!(num_steps > 0, "num_steps must be > 0");
    let b = noise.dims()[0];
    let prefix = model.embed_prefix(inp)?;
    let dt = -1.0f32 / num_steps as f32;
    let mut x = noise;
    for t in euler_times(num_steps) {
        let (v, _) = model.forward_full(&prefix, x.clone(), &vec![t; b], false)?;
        x = x + v.mul_scalar(dt);
    }
    Ok(x)
}
