//! Gemma decoder weights (PaliGemma's Gemma 2B, used as a bidirectional prefix encoder inside
//! pi0.5): token embedding ×√width, pre-norm blocks with `(1+w)` RMSNorm, multi-query attention
//! with rotate-half RoPE, GeGLU (tanh) MLP. The joint layer loop lives in `pi05.rs`.
//!
//! Checkpoint key segments are spelled once, in the parameter tables below ([`Field`] rows:
//! key segment, shape, field); specs, loading, export and the LoRA map all walk them. The block
//! rows are generic over the layer holding the block ([`HasBlock`]) so that the Gemma and the
//! expert layer tables both include them, and the LoRA map reaches a layer's projections
//! through the same rows that name their keys.

use anyhow::{ensure, Result};
use burn::module::{Module, Param};
use burn::tensor::{DType, Device, Int, Tensor};
use serde::{Deserialize, Serialize};

use super::layers::{cast_to, gelu_tanh, split_heads, GemmaRmsNorm, Linear, Rope};
use super::weights::{Field, Specs, Weights};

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

    /// A block's projections (checkpoint keys under the layer), in checkpoint order; the row
    /// order is the field order [`GemmaBlock::from_fields`] destructures.
    pub fn block_fields<M: HasBlock>(&self) -> [Field<M>; 7] {
        let (w, m) = (self.width, self.mlp_dim);
        let (q, kv) = (self.heads * self.head_dim, self.kv_heads * self.head_dim);
        [
            Field::linear("self_attn.q_proj", w, q, false, |l| &l.block().q),
            Field::linear("self_attn.k_proj", w, kv, false, |l| &l.block().k),
            Field::linear("self_attn.v_proj", w, kv, false, |l| &l.block().v),
            Field::linear("self_attn.o_proj", q, w, false, |l| &l.block().o),
            Field::linear("mlp.gate_proj", w, m, false, |l| &l.block().gate),
            Field::linear("mlp.up_proj", w, m, false, |l| &l.block().up),
            Field::linear("mlp.down_proj", m, w, false, |l| &l.block().down),
        ]
    }

    /// A layer's rows: its pre-attention norm, the block, its pre-FFW norm (either expert).
    pub fn layer_fields_around<M: HasBlock>(
        &self,
        pre_attn: Field<M>,
        pre_ffw: Field<M>,
    ) -> [Field<M>; 9] {
        let [q, k, v, o, gate, up, down] = self.block_fields();
        [pre_attn, q, k, v, o, gate, up, down, pre_ffw]
    }

    fn layer_fields(&self) -> [Field<GemmaLayer>; 9] {
        let w = self.width;
        self.layer_fields_around(
            Field::rms("input_layernorm", w, |l| &l.pre_attn),
            Field::rms("post_attention_layernorm", w, |l| &l.pre_ffw),
        )
    }

    /// The rows around the layers: the token embedding (before) and the final norm (after).
    fn outer_fields(&self) -> [Field<Gemma>; 2] {
        [
            Field::embedding("embed_tokens", [self.vocab, self.width], |g| &g.embed),
            Field::rms("norm", self.width, |g| &g.norm),
        ]
    }

    /// `prefix` = `…language_model`.
    pub fn specs(&self, prefix: &str, s: &mut Specs) {
        let [embed, norm] = self.outer_fields();
        s.field(prefix, &embed);
        let layer = self.layer_fields();
        for i in 0..self.depth {
            s.fields(&layer_prefix(prefix, i), &layer);
        }
        s.field(prefix, &norm);
    }
}

/// Key prefix of layer `i` under `prefix` (the Gemma and the expert stack).
pub fn layer_prefix(prefix: &str, i: usize) -> String {
    format!("{prefix}.layers.{i}")
}

/// A layer holding a [`GemmaBlock`]: what the block rows reach the projections through.
pub trait HasBlock {
    fn block(&self) -> &GemmaBlock;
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
    /// The block from its rows ([`GemmaConfig::block_fields`]) under layer key `l`.
    pub fn from_fields<M>(
        cfg: &GemmaConfig,
        l: &str,
        fields: [Field<M>; 7],
        w: &mut Weights,
        device: &Device,
    ) -> Result<Self> {
        let [q, k, v, o, gate, up, down] = fields;
        Ok(Self {
            q: w.linear_field(l, &q, device)?,
            k: w.linear_field(l, &k, device)?,
            v: w.linear_field(l, &v, device)?,
            o: w.linear_field(l, &o, device)?,
            gate: w.linear_field(l, &gate, device)?,
            up: w.linear_field(l, &up, device)?,
            down: w.linear_field(l, &down, device)?,
            heads: cfg.heads,
            kv_heads: cfg.kv_heads,
        })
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

impl HasBlock for GemmaLayer {
    fn block(&self) -> &GemmaBlock {
        &self.block
    }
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
        let [embed, norm] = cfg.outer_fields();
        let (key, shape) = embed.embedding_key(prefix)?;
        let (embed, embed_compute) = w.tensor_stored::<2>(&key, shape, device)?;
        let embed = Param::from_tensor(embed);
        let mut layers = Vec::with_capacity(cfg.depth);
        for i in 0..cfg.depth {
            let l = layer_prefix(prefix, i);
            let [pre_attn, block @ .., pre_ffw] = cfg.layer_fields();
            layers.push(GemmaLayer {
                pre_attn: w.rms_field(&l, &pre_attn, cfg.eps, device)?,
                block: GemmaBlock::from_fields(cfg, &l, block, w, device)?,
                pre_ffw: w.rms_field(&l, &pre_ffw, cfg.eps, device)?,
            });
        }
        let norm = w.rms_field(prefix, &norm, cfg.eps, device)?;
        Ok(Self {
            embed,
            embed_compute,
            layers,
            norm,
            cfg: cfg.clone(),
        })
    }

    pub fn export(&self, prefix: &str, w: &mut Weights) -> Result<()> {
        let [embed, norm] = self.cfg.outer_fields();
        w.put_field(prefix, &embed, self)?;
        let layer = self.cfg.layer_fields();
        for (i, l) in self.layers.iter().enumerate() {
            w.put_fields(&layer_prefix(prefix, i), &layer, l)?;
        }
        w.put_field(prefix, &norm, self)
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
