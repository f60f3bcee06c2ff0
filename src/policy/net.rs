//! The trained network: pi0.5 (with LoRA adapters) plus the event head, and its forward passes
//! over host batches. Shared by training, evaluation, export and the runtime.

use anyhow::{ensure, Context, Result};
use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};

use crate::model::checkpoint::{load_pi05, LoadOptions};
use crate::model::event_head::{EventHead, EventHeadConfig};
use crate::model::pi05::Prefix;
use crate::model::video::{video_prefix, VideoConfig};
use crate::model::{Pi05, Pi05Config, Pi05Inputs};

/// Module-path prefix of the head's parameters (for the head learning-rate multiplier).
pub const HEAD_PATH: &str = "head.";

#[derive(Module, Debug)]
pub struct Net {
    pub pi05: Pi05,
    pub head: EventHead,
    #[module(skip)]
    pub video: Option<VideoConfig>,
}

/// Host-side inputs of one batch, in the model's layout.
#[derive(Debug, Clone)]
pub struct HostInputs {
    /// `[B, cameras, T, 3, S, S]` in [-1, 1] (T = frames per camera; the last is the current).
    pub frames: Vec<f32>,
    pub batch: usize,
    pub slots: usize,
    pub image_masks: Vec<Vec<bool>>,
    pub tokens: Vec<Vec<u32>>,
    pub token_masks: Vec<Vec<bool>>,
}

impl HostInputs {
    /// Tokens and masks as `Pi05Inputs`, with `current` (`[B, cameras, 3, S, S]`) as the images.
    pub fn pi05_inputs(&self, current: Tensor<5>, device: &Device) -> Pi05Inputs {
        let l = self.tokens.first().map_or(0, |r| r.len());
        let ids: Vec<i64> = self
            .tokens
            .iter()
            .flat_map(|r| r.iter().map(|&x| x as i64))
            .collect();
        Pi05Inputs {
            images: current,
            image_masks: self.image_masks.clone(),
            tokens: Tensor::from_data(TensorData::new(ids, [self.tokens.len(), l]), device),
            token_masks: self.token_masks.clone(),
        }
    }
}

impl Net {
    /// Base weights from `base` (openpi safetensors) or random from `init_seed`, then LoRA, then a
    /// fresh head from `head_seed`.
    #[allow(clippy::too_many_arguments)]
    pub fn build(
        cfg: &Pi05Config,
        base: Option<&std::path::Path>,
        init_seed: u64,
        lora: Option<&crate::model::lora::LoraConfig>,
        head: &EventHeadConfig,
        head_seed: u64,
        video: Option<VideoConfig>,
        device: &Device,
    ) -> Result<Net> {
        let pi05 = match base {
            Some(p) => {
                // A full fine-tune trains every weight, so all of them are widened to f32 here.
                // With LoRA the base is frozen and stays as stored (a bf16 file: bf16, memory-
                // mapped); `apply_lora` widens only what trains (SigLIP, the projections) and
                // makes its factors f32.
                let hold = match lora {
                    Some(_) => None,
                    None => Some(burn::tensor::FloatDType::F32),
                };
                let opts = LoadOptions {
                    init_seed,
                    hold,
                    ..LoadOptions::default()
                };
                load_pi05(p, cfg, device, &opts)
                    .with_context(|| format!("loading the base checkpoint {}", p.display()))?
                    .0
            }
            None => Pi05::random(cfg, init_seed, device)?,
        };
        let pi05 = match lora {
            Some(l) => crate::model::lora::apply_lora(pi05, l)?,
            None => pi05,
        };
        let head = EventHead::init(head, head_seed, device)?;
        Ok(Net { pi05, head, video })
    }

    pub fn frames_per_camera(&self, slots: usize) -> Result<()> {
        ensure!(
            self.video.is_some() || slots == 1,
            "the model has no video encoder, so it takes one frame per camera, not {slots}"
        );
        Ok(())
    }

    /// Builds the prefix from host inputs (keyframe video encoder when configured).
    pub fn prefix(&self, h: &HostInputs, device: &Device) -> Result<Prefix> {
        let c = &self.pi05.cfg;
        let (b, nc, t, s) = (h.batch, c.num_cameras, h.slots, c.siglip.image_size);
        ensure!(
            h.frames.len() == b * nc * t * 3 * s * s,
            "frames hold {} values, expected [{b}, {nc}, {t}, 3, {s}, {s}]",
            h.frames.len()
        );
        self.frames_per_camera(t)?;
        let frames = Tensor::<6>::from_data(
            TensorData::new(h.frames.clone(), [b, nc, t, 3, s, s]),
            device,
        );
        let current = frames.clone().narrow(2, t - 1, 1).reshape([b, nc, 3, s, s]);
        let inp = h.pi05_inputs(current, device);
        match &self.video {
            Some(v) => video_prefix(&self.pi05, v, frames, &inp),
            None => self.pi05.embed_prefix(&inp),
        }
    }

    /// Actions `[B, H, action_dim]` (normalised) and event probabilities `[B, |E|+1]`.
    pub fn infer(
        &self,
        h: &HostInputs,
        noise: Tensor<3>,
        device: &Device,
    ) -> Result<(Tensor<3>, Tensor<2>)> {
        let prefix = self.prefix(h, device)?;
        crate::model::unimem::sample_with_events(
            &self.pi05,
            &self.head,
            &prefix,
            noise,
            self.pi05.cfg.flow.num_steps,
        )
    }

    /// Event probabilities only (one prefix pass).
    pub fn event_probs(&self, h: &HostInputs, device: &Device) -> Result<Tensor<2>> {
        let prefix = self.prefix(h, device)?;
        let (z, _) = crate::model::unimem::traced_prefix(&self.pi05, &prefix)?;
        Ok(self.head.probs(z))
    }
}
