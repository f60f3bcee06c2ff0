//! UniMem on top of pi0.5: the joint loss `L = L_flow + λ·L_event` (paper Eq. 3) and inference
//! that returns the event probabilities from the same prefix pass that fills the KV cache
//! (reference `_sample_actions_core`).

use anyhow::{ensure, Context, Result};
use burn::tensor::Tensor;
use rand::Rng;

use super::event_head::{event_loss, gather_z, EventHead, EventLossConfig};
use super::flow::euler_times;
use super::pi05::{KvCache, Pi05, Pi05Inputs, Prefix};

/// Output of [`joint_loss`].
#[derive(Debug)]
pub struct JointLoss {
    /// `L_flow + λ·L_event`, scalar `[1]`.
    pub total: Tensor<1>,
    pub flow: Tensor<1>,
    /// Already multiplied by λ.
    pub event: Tensor<1>,
    /// Event logits `[B, |E|+1]` (with dropout when training).
    pub logits: Tensor<2>,
    pub v_t: Tensor<3>,
}

/// Training loss on a built prefix (single-frame [`Pi05::embed_prefix`] or the keyframe video
/// prefix of `video::video_prefix`). `labels[b]` is `-1` for null or an event id.
#[allow(clippy::too_many_arguments)]
pub fn joint_loss<R: Rng>(
    model: &Pi05,
    head: &EventHead,
    prefix: &Prefix,
    actions: Tensor<3>,
    noise: Tensor<3>,
    t: &[f32],
    labels: &[i64],
    cfg: &EventLossConfig,
    dropout_rng: Option<&mut R>,
) -> Result<JointLoss> {
    ensure!(
        actions.dims() == noise.dims(),
        "actions {:?} and noise {:?} differ in shape",
        actions.dims(),
        noise.dims()
    );
    let device = actions.device();
    let tt = Tensor::<3>::from_data(
        burn::tensor::TensorData::new(t.to_vec(), [t.len(), 1, 1]),
        &device,
    );
    let x_t = noise.clone() * tt.clone() + actions.clone() * tt.neg().add_scalar(1.0);
    let u_t = noise - actions;
    let (v_t, out) = model.forward_full(prefix, x_t, t, false)?;
    let flow = (v_t.clone() - u_t).powi_scalar(2).mean();
    // The prefix never attends to the suffix, so this equals the prefix-only pass's output.
    let z = gather_z(
        out.prefix.context("joint pass returned no prefix stream")?,
        &prefix.valid,
    )?;
    with_event_loss(head, z, flow, v_t, labels, cfg, dropout_rng)
}

/// Adds `λ·L_event` on z_t to a flow loss.
fn with_event_loss<R: Rng>(
    head: &EventHead,
    z: Tensor<2>,
    flow: Tensor<1>,
    v_t: Tensor<3>,
    labels: &[i64],
    cfg: &EventLossConfig,
    dropout_rng: Option<&mut R>,
) -> Result<JointLoss> {
    let logits = head.logits(z, dropout_rng);
    let event = event_loss(logits.clone(), labels, head.cfg.num_events, cfg)?;
    Ok(JointLoss {
        total: flow.clone() + event.clone(),
        flow,
        event,
        logits,
        v_t,
    })
}

/// [`joint_loss`] with several flow draws per sample: one traced prefix pass gives z_t (the event
/// loss) and the KV cache; the expert then runs once per draw `(noises[i], ts[i])` on that cache
/// and the flow loss is the mean over the draws. The prefix never attends to the suffix, so a
/// single draw is the same loss as the joint pass; more draws lower the variance of the action
/// head's gradient for the price of expert passes only, which are cheap next to the prefix.
#[allow(clippy::too_many_arguments)]
pub fn joint_loss_cached<R: Rng>(
    model: &Pi05,
    head: &EventHead,
    prefix: &Prefix,
    actions: Tensor<3>,
    noises: &[Tensor<3>],
    ts: &[Vec<f32>],
    labels: &[i64],
    cfg: &EventLossConfig,
    dropout_rng: Option<&mut R>,
) -> Result<JointLoss> {
    ensure!(
        !noises.is_empty() && noises.len() == ts.len(),
        "{} noise draws and {} time draws: need the same number, at least one",
        noises.len(),
        ts.len()
    );
    let device = actions.device();
    let (z, cache) = traced_prefix(model, prefix)?;
    let mut flow: Option<Tensor<1>> = None;
    let mut v_last = None;
    for (noise, t) in noises.iter().zip(ts) {
        ensure!(
            actions.dims() == noise.dims(),
            "actions {:?} and noise {:?} differ in shape",
            actions.dims(),
            noise.dims()
        );
        let tt = Tensor::<3>::from_data(
            burn::tensor::TensorData::new(t.clone(), [t.len(), 1, 1]),
            &device,
        );
        let x_t = noise.clone() * tt.clone() + actions.clone() * tt.neg().add_scalar(1.0);
        let u_t = noise.clone() - actions.clone();
        let v_t = model.denoise_step(&cache, x_t, t)?;
        let f = (v_t.clone() - u_t).powi_scalar(2).mean();
        flow = Some(match flow {
            Some(acc) => acc + f,
            None => f,
        });
        v_last = Some(v_t);
    }
    let flow = flow
        .context("no flow draw")?
        .div_scalar(noises.len() as f32);
    let v_t = v_last.context("no flow draw")?;
    with_event_loss(head, z, flow, v_t, labels, cfg, dropout_rng)
}

/// Single-frame convenience wrapper of [`joint_loss`].
#[allow(clippy::too_many_arguments)]
pub fn joint_loss_inputs<R: Rng>(
    model: &Pi05,
    head: &EventHead,
    inp: &Pi05Inputs,
    actions: Tensor<3>,
    noise: Tensor<3>,
    t: &[f32],
    labels: &[i64],
    cfg: &EventLossConfig,
    dropout_rng: Option<&mut R>,
) -> Result<JointLoss> {
    let prefix = model.embed_prefix(inp)?;
    joint_loss(
        model,
        head,
        &prefix,
        actions,
        noise,
        t,
        labels,
        cfg,
        dropout_rng,
    )
}

/// z_t (the event head's input, `[B, width]`) and the KV cache from one prefix pass. The pass is
/// traced: it runs the last layer fully, where the untraced one stops at its K/V.
pub fn traced_prefix(model: &Pi05, prefix: &Prefix) -> Result<(Tensor<2>, KvCache)> {
    let out = model.prefix_pass(prefix, true);
    let z = gather_z(
        out.prefix
            .context("prefix pass returned no prefix stream")?,
        &prefix.valid,
    )?;
    let cache = out.cache.context("prefix pass returned no KV cache")?;
    Ok((z, cache))
}

/// Actions from `noise` plus event probabilities `[B, |E|+1]`, one prefix pass for both.
pub fn sample_with_events(
    model: &Pi05,
    head: &EventHead,
    prefix: &Prefix,
    noise: Tensor<3>,
    num_steps: usize,
) -> Result<(Tensor<3>, Tensor<2>)> {
    ensure!(num_steps > 0, "num_steps must be > 0");
    let b = noise.dims()[0];
    let (z, cache) = traced_prefix(model, prefix)?;
    let probs = head.probs(z);
    let dt = -1.0f32 / num_steps as f32;
    let mut x = noise;
    for t in euler_times(num_steps) {
        let v = model.denoise_step(&cache, x.clone(), &vec![t; b])?;
        x = x + v.mul_scalar(dt);
    }
    Ok((x, probs))
}
