//! Gemma decoder weights (PaliGemma's Gemma 2B, used as a bidirectional prefix encoder inside
//! pi0.5): token embedding ×√width, pre-norm blocks with `(1+w)` RMSNorm, multi-query attention
//! with rotate-half RoPE, GeGLU (tanh) MLP. The joint layer loop lives in `pi05.rs`.

use anyhow::{ensure, Result};
use burn::module::{Module, Param};
use burn::tensor::{DType, Device, Int, Tensor};
use serde::{Deserialize, Serialize};

use super::layers::{cast_to, gelu_tanh, split_heads, GemmaRmsNorm, Linear, Rope};
use super::weights::{ParamKind, Specs, Weights};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GemmaConfig {
    pub width: usize,
    pub depth: usize,
    pub heads: usize,
    pub kv_heads: usize,
    pub head_dim: usize,
    pub mlp_dim: usize,
    pub vocab: usize,
    pub eps: f64,
    pub rope_theta: f64,
}

impl GemmaConfig {
    pub fn gemma_2b() -> Self {
        Self {
            width: 2048,
            depth: 18,
            heads: 8,
            kv_heads: 1,
            head_dim: 256,
            mlp_dim: 16384,
            vocab: 257_152,
            eps: 1e-6,
            rope_theta: 10_000.0,
        }
    }

    pub fn tiny() -> Self {
        Self {
            width: 64,
            depth: 2,
            heads: 8,
            kv_heads: 1,
            head_dim: 8,
            mlp_dim: 96,
            vocab: 512,
            eps: 1e-6,
            rope_theta: 10_000.0,
        }
    }

    pub fn validate(&self) -> Result<()> {
        ensure!(
            self.kv_heads > 0 && self.heads.is_multiple_of(self.kv_heads),
            "gemma: heads must be a multiple of kv_heads"
        );
        ensure!(
            self.head_dim.is_multiple_of(2),
            "gemma: head_dim must be even for RoPE"
        );
        Ok(())
    }

    /// Layer parameters shared by Gemma 2B and the expert, without the norms.
    pub fn layer_specs(&self, l: &str, s: &mut Specs) {
        let (w, hd) = (self.width, self.head_dim);
        s.linear(&format!("{l}.self_attn.q_proj"), w, self.heads * hd, false);
        s.linear(
            &format!("{l}.self_attn.k_proj"),
            w,
            self.kv_heads * hd,
            false,
        );
        s.linear(
            &format!("{l}.self_attn.v_proj"),
            w,
            self.kv_heads * hd,
            false,
        );
        s.linear(&format!("{l}.self_attn.o_proj"), self.heads * hd, w, false);
        s.linear(&format!("{l}.mlp.gate_proj"), w, self.mlp_dim, false);
        s.linear(&format!("{l}.mlp.up_proj"), w, self.mlp_dim, false);
        s.linear(&format!("{l}.mlp.down_proj"), self.mlp_dim, w, false);
    }

    /// `prefix` = `…language_model`.
    pub fn specs(&self, prefix: &str, s: &mut Specs) {
        s.push(
            format!("{prefix}.embed_tokens.weight"),
            vec![self.vocab, self.width],
            ParamKind::Embedding,
        );
        for i in 0..self.depth {
            let l = format!("{prefix}.layers.{i}");
            s.rms(&format!("{l}.input_layernorm"), self.width);
            self.layer_specs(&l, s);
            s.rms(&format!("{l}.post_attention_layernorm"), self.width);
        }
        s.rms(&format!("{prefix}.norm"), self.width);
    }
}

/// Attention projections and GeGLU MLP of one Gemma layer (either expert).
#[derive(Module, Debug)]
pub struct GemmaBlock {
    pub q: Linear,
    pub k: Linear,
    pub v: Linear,
    pub o: Linear,
    pub gate: Linear,
    pub up: Linear,
    pub down: Linear,
    pub heads: usize,
    pub kv_heads: usize,
}

impl GemmaBlock {
    pub fn from_weights(
        cfg: &GemmaConfig,
        l: &str,
        w: &mut Weights,
        device: &Device,
    ) -> Result<Self> {
        let (d, hd) = (cfg.width, cfg.head_dim);
        Ok(Self {
            q: w.linear(
                &format!("{l}.self_attn.q_proj"),
                d,
                cfg.heads * hd,
                false,
                device,
            )?,
            k: w.linear(
                &format!("{l}.self_attn.k_proj"),
                d,
                cfg.kv_heads * hd,
                false,
                device,
            )?,
            v: w.linear(
                &format!("{l}.self_attn.v_proj"),
                d,
                cfg.kv_heads * hd,
                false,
                device,
            )?,
            o: w.linear(
                &format!("{l}.self_attn.o_proj"),
                cfg.heads * hd,
                d,
                false,
                device,
            )?,
            gate: w.linear(&format!("{l}.mlp.gate_proj"), d, cfg.mlp_dim, false, device)?,
            up: w.linear(&format!("{l}.mlp.up_proj"), d, cfg.mlp_dim, false, device)?,
            down: w.linear(&format!("{l}.mlp.down_proj"), cfg.mlp_dim, d, false, device)?,
            heads: cfg.heads,
            kv_heads: cfg.kv_heads,
        })
    }

    pub fn export(&self, l: &str, w: &mut Weights) -> Result<()> {
        w.put_linear(&format!("{l}.self_attn.q_proj"), &self.q)?;
        w.put_linear(&format!("{l}.self_attn.k_proj"), &self.k)?;
        w.put_linear(&format!("{l}.self_attn.v_proj"), &self.v)?;
        w.put_linear(&format!("{l}.self_attn.o_proj"), &self.o)?;
        w.put_linear(&format!("{l}.mlp.gate_proj"), &self.gate)?;
        w.put_linear(&format!("{l}.mlp.up_proj"), &self.up)?;
        w.put_linear(&format!("{l}.mlp.down_proj"), &self.down)?;
        Ok(())
    }

    /// Normed input `[B, S, W]` -> q (RoPE'd and scaled by `head_dim^-0.5`) `[B, Hq, S, Dh]`,
    /// k (RoPE'd) and v `[B, Hkv, S, Dh]`.
    pub fn qkv(&self, h: Tensor<3>, rope: &Rope) -> (Tensor<4>, Tensor<4>, Tensor<4>) {
        let q = rope.apply(split_heads(self.q.forward(h.clone()), self.heads));
        let k = rope.apply(split_heads(self.k.forward(h.clone()), self.kv_heads));
        let v = split_heads(self.v.forward(h), self.kv_heads);
        let dh = q.dims()[3];
        (q.mul_scalar((dh as f64).powf(-0.5)), k, v)
    }

    pub fn mlp(&self, h: Tensor<3>) -> Tensor<3> {
        self.down
            .forward(gelu_tanh(self.gate.forward(h.clone())) * self.up.forward(h))
    }
}

#[derive(Module, Debug)]
pub struct GemmaLayer {
    pub pre_attn: GemmaRmsNorm,
    pub block: GemmaBlock,
    pub pre_ffw: GemmaRmsNorm,
}

#[derive(Module, Debug)]
pub struct Gemma {
    /// `[vocab, width]`, in the compute dtype or narrower (then `embed_compute` is set).
    pub embed: Param<Tensor<2>>,
    /// Dtype the looked-up rows are cast to when the table is stored narrower (bf16 table, f32
    /// compute); `None` = the table's dtype.
    #[module(skip)]
    pub embed_compute: Option<DType>,
    pub layers: Vec<GemmaLayer>,
    pub norm: GemmaRmsNorm,
    #[module(skip)]
    pub cfg: GemmaConfig,
}

impl Gemma {
    pub fn from_weights(
        cfg: &GemmaConfig,
        prefix: &str,
        w: &mut Weights,
        device: &Device,
    ) -> Result<Self> {
        cfg.validate()?;
        let (embed, embed_compute) = w.tensor_stored::<2>(
            &format!("{prefix}.embed_tokens.weight"),
            [cfg.vocab, cfg.width],
            device,
        )?;
        let embed = Param::from_tensor(embed);
        let mut layers = Vec::with_capacity(cfg.depth);
        for i in 0..cfg.depth {
            let l = format!("{prefix}.layers.{i}");
            layers.push(GemmaLayer {
                pre_attn: w.rms(&format!("{l}.input_layernorm"), cfg.width, cfg.eps, device)?,
                block: GemmaBlock::from_weights(cfg, &l, w, device)?,
                pre_ffw: w.rms(
                    &format!("{l}.post_attention_layernorm"),
                    cfg.width,
                    cfg.eps,
                    device,
                )?,
            });
        }
        let norm = w.rms(&format!("{prefix}.norm"), cfg.width, cfg.eps, device)?;
        Ok(Self {
            embed,
            embed_compute,
            layers,
            norm,
            cfg: cfg.clone(),
        })
    }

    pub fn export(&self, prefix: &str, w: &mut Weights) -> Result<()> {
        w.put(format!("{prefix}.embed_tokens.weight"), self.embed.val())?;
        for (i, l) in self.layers.iter().enumerate() {
            let k = format!("{prefix}.layers.{i}");
            w.put_rms(&format!("{k}.input_layernorm"), &l.pre_attn)?;
            l.block.export(&k, w)?;
            w.put_rms(&format!("{k}.post_attention_layernorm"), &l.pre_ffw)?;
        }
        w.put_rms(&format!("{prefix}.norm"), &self.norm)?;
        Ok(())
    }

    /// Token ids `[B, L]` -> embeddings `[B, L, W]`, multiplied by √W (once, here).
    pub fn embed_tokens(&self, ids: Tensor<2, Int>) -> Tensor<3> {
        let [b, l] = ids.dims();
        let w = self.cfg.width;
        let rows = self.embed.val().select(0, ids.reshape([b * l]));
        let rows = match self.embed_compute {
            Some(dt) => cast_to(rows, dt),
            None => rows,
        };
        rows.reshape([b, l, w]).mul_scalar((w as f32).sqrt())
    }
}
