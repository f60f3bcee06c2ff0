//! The Gemma 300M action expert with adaptive RMSNorm time conditioning, plus the pi0.5
//! action/time projections (top-level keys in the checkpoint).

use anyhow::{ensure, Result};
use burn::module::Module;
use burn::tensor::activation::silu;
use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use super::gemma::{GemmaBlock, GemmaConfig};
use super::layers::{cast_to, f32, rms_normalize, Linear};
use super::weights::{Specs, Weights};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ExpertConfig {
    pub width: usize,
    pub depth: usize,
    pub heads: usize,
    pub kv_heads: usize,
    pub head_dim: usize,
    pub mlp_dim: usize,
    pub eps: f64,
    /// Model action dim (padded; 32 for pi0.5).
    pub action_dim: usize,
    /// Sin-cos time embedding periods.
    pub min_period: f64,
    pub max_period: f64,
}

impl ExpertConfig {
    pub fn gemma_300m() -> Self {
        Self {
            width: 1024,
            depth: 18,
            heads: 8,
            kv_heads: 1,
            head_dim: 256,
            mlp_dim: 4096,
            eps: 1e-6,
            action_dim: 32,
            min_period: 4e-3,
            max_period: 4.0,
        }
    }

    pub fn tiny() -> Self {
        Self {
            width: 32,
            depth: 2,
            heads: 8,
            kv_heads: 1,
            head_dim: 8,
            mlp_dim: 48,
            eps: 1e-6,
            action_dim: 8,
            min_period: 4e-3,
            max_period: 4.0,
        }
    }

    /// The same block shapes as a Gemma config (no vocabulary).
    pub fn as_gemma(&self, rope_theta: f64) -> GemmaConfig {
        GemmaConfig {
            width: self.width,
            depth: self.depth,
            heads: self.heads,
            kv_heads: self.kv_heads,
            head_dim: self.head_dim,
            mlp_dim: self.mlp_dim,
            vocab: 0,
            eps: self.eps,
            rope_theta,
        }
    }

    pub fn validate(&self) -> Result<()> {
        ensure!(
            self.width.is_multiple_of(2),
            "expert: width must be even for the sin-cos time embedding"
        );
        ensure!(
            self.kv_heads > 0 && self.heads.is_multiple_of(self.kv_heads),
            "expert: heads must be a multiple of kv_heads"
        );
        Ok(())
    }

    /// `prefix` = `…gemma_expert.model`; `top` = prefix of the top-level projections ("" for openpi).
    pub fn specs(&self, prefix: &str, top: &str, s: &mut Specs) {
        let w = self.width;
        let g = self.as_gemma(0.0);
        for i in 0..self.depth {
            let l = format!("{prefix}.layers.{i}");
            s.linear(&format!("{l}.input_layernorm.dense"), w, 3 * w, true);
            g.layer_specs(&l, s);
            s.linear(
                &format!("{l}.post_attention_layernorm.dense"),
                w,
                3 * w,
                true,
            );
        }
        s.linear(&format!("{prefix}.norm.dense"), w, 3 * w, true);
        s.linear(&format!("{top}action_in_proj"), self.action_dim, w, true);
        s.linear(&format!("{top}action_out_proj"), w, self.action_dim, true);
        s.linear(&format!("{top}time_mlp_in"), w, w, true);
        s.linear(&format!("{top}time_mlp_out"), w, w, true);
    }
}

/// Adaptive RMSNorm: `Dense(cond) -> [scale | shift | gate]`, `y = rms(x)(1+scale)+shift`.
#[derive(Module, Debug)]
pub struct AdaRms {
    pub dense: Linear,
    pub eps: f64,
}

impl AdaRms {
    /// `x: [B, S, W]`, `cond: [B, W]` -> (`y: [B, S, W]`, `gate: [B, 1, W]`).
    pub fn forward(&self, x: Tensor<3>, cond: Tensor<2>) -> (Tensor<3>, Tensor<3>) {
        let w = x.dims()[2];
        let dt = x.dtype();
        let m = self.dense.forward(cond).unsqueeze_dim::<3>(1); // [B, 1, 3W]
        let scale = f32(m.clone().narrow(2, 0, w));
        let shift = f32(m.clone().narrow(2, w, w));
        let gate = cast_to(m.narrow(2, 2 * w, w), dt);
        (
            cast_to(
                rms_normalize(x, self.eps) * scale.add_scalar(1.0) + shift,
                dt,
            ),
            gate,
        )
    }
}

#[derive(Module, Debug)]
pub struct ExpertLayer {
    pub pre_attn: AdaRms,
    pub block: GemmaBlock,
    pub pre_ffw: AdaRms,
}

#[derive(Module, Debug)]
pub struct ActionExpert {
    pub layers: Vec<ExpertLayer>,
    pub norm: AdaRms,
    pub action_in: Linear,
    pub action_out: Linear,
    pub time_in: Linear,
    pub time_out: Linear,
    #[module(skip)]
    pub cfg: ExpertConfig,
}

impl ActionExpert {
    pub fn from_weights(
        cfg: &ExpertConfig,
        prefix: &str,
        top: &str,
        w: &mut Weights,
        device: &Device,
    ) -> Result<Self> {
        cfg.validate()?;
        let d = cfg.width;
        let g = cfg.as_gemma(0.0);
        let ada = |w: &mut Weights, k: &str| -> Result<AdaRms> {
            Ok(AdaRms {
                dense: w.linear(k, d, 3 * d, true, device)?,
                eps: cfg.eps,
            })
        };
        let mut layers = Vec::with_capacity(cfg.depth);
        for i in 0..cfg.depth {
            let l = format!("{prefix}.layers.{i}");
            layers.push(ExpertLayer {
                pre_attn: ada(w, &format!("{l}.input_layernorm.dense"))?,
                block: GemmaBlock::from_weights(&g, &l, w, device)?,
                pre_ffw: ada(w, &format!("{l}.post_attention_layernorm.dense"))?,
            });
        }
        Ok(Self {
            layers,
            norm: ada(w, &format!("{prefix}.norm.dense"))?,
            action_in: w.linear(
                &format!("{top}action_in_proj"),
                cfg.action_dim,
                d,
                true,
                device,
            )?,
            action_out: w.linear(
                &format!("{top}action_out_proj"),
                d,
                cfg.action_dim,
                true,
                device,
            )?,
            time_in: w.linear(&format!("{top}time_mlp_in"), d, d, true, device)?,
            time_out: w.linear(&format!("{top}time_mlp_out"), d, d, true, device)?,
            cfg: cfg.clone(),
        })
    }

    pub fn export(&self, prefix: &str, top: &str, w: &mut Weights) -> Result<()> {
        for (i, l) in self.layers.iter().enumerate() {
            let k = format!("{prefix}.layers.{i}");
            w.put_linear(&format!("{k}.input_layernorm.dense"), &l.pre_attn.dense)?;
            l.block.export(&k, w)?;
            w.put_linear(
                &format!("{k}.post_attention_layernorm.dense"),
                &l.pre_ffw.dense,
            )?;
        }
        w.put_linear(&format!("{prefix}.norm.dense"), &self.norm.dense)?;
        w.put_linear(&format!("{top}action_in_proj"), &self.action_in)?;
        w.put_linear(&format!("{top}action_out_proj"), &self.action_out)?;
        w.put_linear(&format!("{top}time_mlp_in"), &self.time_in)?;
        w.put_linear(&format!("{top}time_mlp_out"), &self.time_out)?;
        Ok(())
    }

    /// Time condition `swish(time_mlp_out(swish(time_mlp_in(sincos(t)))))`, `[B, W]`.
    pub fn time_cond(&self, t: &[f32], device: &Device) -> Tensor<2> {
        let emb = posemb_sincos(
            t,
            self.cfg.width,
            self.cfg.min_period,
            self.cfg.max_period,
            device,
        );
        silu(self.time_out.forward(silu(self.time_in.forward(emb))))
    }
}

/// `[sin(arg) | cos(arg)]` with `arg = t·2π/period`, periods geometric from `min` to `max`
/// (`fraction = linspace(0, 1, dim/2)`); computed in f64, returned as f32 `[B, dim]`.
pub fn posemb_sincos(
    t: &[f32],
    dim: usize,
    min_period: f64,
    max_period: f64,
    device: &Device,
) -> Tensor<2> {
    let half = dim / 2;
    let mut out = Vec::with_capacity(t.len() * dim);
    for &tv in t {
        let mut sin = Vec::with_capacity(half);
        let mut cos = Vec::with_capacity(half);
        for i in 0..half {
            let frac = if half > 1 {
                i as f64 / (half - 1) as f64
            } else {
                0.0
            };
            let period = min_period * (max_period / min_period).powf(frac);
            let arg = tv as f64 * 2.0 * std::f64::consts::PI / period;
            sin.push(arg.sin() as f32);
            cos.push(arg.cos() as f32);
        }
        out.extend(sin);
        out.extend(cos);
    }
    Tensor::from_data(TensorData::new(out, [t.len(), dim]), device)
}
