//! The Gemma 300M action expert with adaptive RMSNorm time conditioning, plus the pi0.5
//! action/time projections (top-level keys in the checkpoint).
//!
//! As in `gemma.rs`, key segments are spelled once, in the parameter tables ([`Field`] rows);
//! the layer table reuses the Gemma block rows.

use anyhow::{ensure, Result};
use burn::module::Module;
use burn::tensor::activation::silu;
use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use super::gemma::{layer_prefix, GemmaBlock, GemmaConfig, HasBlock};
use super::layers::{cast_to, f32, rms_normalize, Linear};
use super::weights::{Field, Specs, Weights};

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

    /// A layer's rows: the adaptive norms' dense layers around the Gemma block rows.
    fn layer_fields(&self) -> [Field<ExpertLayer>; 9] {
        let w = self.width;
        self.as_gemma(0.0).layer_fields_around(
            Field::linear("input_layernorm.dense", w, 3 * w, true, |l| {
                &l.pre_attn.dense
            }),
            Field::linear("post_attention_layernorm.dense", w, 3 * w, true, |l| {
                &l.pre_ffw.dense
            }),
        )
    }

    /// The final adaptive norm, under the expert's prefix.
    fn norm_field(&self) -> Field<ActionExpert> {
        let w = self.width;
        Field::linear("norm.dense", w, 3 * w, true, |e| &e.norm.dense)
    }

    /// The action and time projections, under the top-level prefix.
    fn top_fields(&self) -> [Field<ActionExpert>; 4] {
        let (w, a) = (self.width, self.action_dim);
        [
            Field::linear("action_in_proj", a, w, true, |e| &e.action_in),
            Field::linear("action_out_proj", w, a, true, |e| &e.action_out),
            Field::linear("time_mlp_in", w, w, true, |e| &e.time_in),
            Field::linear("time_mlp_out", w, w, true, |e| &e.time_out),
        ]
    }

    /// `prefix` = `…gemma_expert.model`; `top` = prefix of the top-level projections (empty
    /// for openpi: they are top-level keys).
    pub fn specs(&self, prefix: &str, top: &str, s: &mut Specs) {
        let layer = self.layer_fields();
        for i in 0..self.depth {
            s.fields(&layer_prefix(prefix, i), &layer);
        }
        s.field(prefix, &self.norm_field());
        s.fields(top, &self.top_fields());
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

impl HasBlock for ExpertLayer {
    fn block(&self) -> &GemmaBlock {
        &self.block
    }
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
        let g = cfg.as_gemma(0.0);
        fn ada<M>(w: &mut Weights, l: &str, f: &Field<M>, eps: f64, d: &Device) -> Result<AdaRms> {
            Ok(AdaRms {
                dense: w.linear_field(l, f, d)?,
                eps,
            })
        }
        let mut layers = Vec::with_capacity(cfg.depth);
        for i in 0..cfg.depth {
            let l = layer_prefix(prefix, i);
            let [pre_attn, block @ .., pre_ffw] = cfg.layer_fields();
            layers.push(ExpertLayer {
                pre_attn: ada(w, &l, &pre_attn, cfg.eps, device)?,
                block: GemmaBlock::from_fields(&g, &l, block, w, device)?,
                pre_ffw: ada(w, &l, &pre_ffw, cfg.eps, device)?,
            });
        }
        let norm = ada(w, prefix, &cfg.norm_field(), cfg.eps, device)?;
        let [action_in, action_out, time_in, time_out] = cfg.top_fields();
        Ok(Self {
            layers,
            norm,
            action_in: w.linear_field(top, &action_in, device)?,
            action_out: w.linear_field(top, &action_out, device)?,
            time_in: w.linear_field(top, &time_in, device)?,
            time_out: w.linear_field(top, &time_out, device)?,
            cfg: cfg.clone(),
        })
    }

    pub fn export(&self, prefix: &str, top: &str, w: &mut Weights) -> Result<()> {
        let layer = self.cfg.layer_fields();
        for (i, l) in self.layers.iter().enumerate() {
            w.put_fields(&layer_prefix(prefix, i), &layer, l)?;
        }
        w.put_field(prefix, &self.cfg.norm_field(), self)?;
        w.put_fields(top, &self.cfg.top_fields(), self)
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
