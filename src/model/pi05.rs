//! pi0.5: SigLIP + Gemma 2B over the prefix, the action expert over the suffix, one shared
//! attention per layer over `[prefix | suffix]` with separate weights (mixture of transformers).
//! Prefix-LM masks from `cumsum(ar_mask)`, positions `cumsum(valid) - 1`.

use anyhow::{ensure, Context, Result};
use burn::module::Module;
use burn::tensor::{Bool, Device, Int, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use super::expert::{ActionExpert, ExpertConfig};
use super::flow_time::FlowConfig;
use super::gemma::{Gemma, GemmaConfig};
use super::layers::{attention, bool_tensor3, merge_heads, Rope};
use super::siglip::{Siglip, SiglipConfig};
use super::weights::{ParamSpec, Specs, Weights};

// openpi parameter-name prefixes of the three towers: the names checkpoints are stored under.
pub const VISION_PREFIX: &str = "paligemma_with_expert.paligemma.model.vision_tower.vision_model";
pub const PROJ_PREFIX: &str = "paligemma_with_expert.paligemma.model.multi_modal_projector.linear";
pub const LLM_PREFIX: &str = "paligemma_with_expert.paligemma.model.language_model";
pub const EXPERT_PREFIX: &str = "paligemma_with_expert.gemma_expert.model";
/// Top-level projections (`action_in_proj`, `action_out_proj`, `time_mlp_in`, `time_mlp_out`).
pub const TOP_PREFIX: &str = "";

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Pi05Config {
    pub siglip: SiglipConfig,
    pub gemma: GemmaConfig,
    pub expert: ExpertConfig,
    pub action_horizon: usize,
    pub max_token_len: usize,
    pub num_cameras: usize,
    /// pi05 prompt with the discretised state; `false` = pi0 prompt format (pi05_libero).
    pub discrete_state_input: bool,
    pub flow: FlowConfig,
}

impl Pi05Config {
    /// Full-size pi05_base: So400m/14 + Gemma 2B + Gemma 300M, H = 50, 200 text tokens, 3 cameras.
    pub fn pi05_base() -> Self {
        Self {
            siglip: SiglipConfig::so400m(),
            gemma: GemmaConfig::gemma_2b(),
            expert: ExpertConfig::gemma_300m(),
            action_horizon: 50,
            max_token_len: 200,
            num_cameras: 3,
            discrete_state_input: true,
            flow: FlowConfig::default(),
        }
    }

    /// pi05_libero: H = 10, no state in the prompt.
    pub fn pi05_libero() -> Self {
        Self {
            action_horizon: 10,
            discrete_state_input: false,
            ..Self::pi05_base()
        }
    }

    /// Same structure, tiny widths: for CPU tests.
    pub fn tiny() -> Self {
        Self {
            siglip: SiglipConfig::tiny(),
            gemma: GemmaConfig::tiny(),
            expert: ExpertConfig::tiny(),
            action_horizon: 4,
            max_token_len: 12,
            num_cameras: 3,
            discrete_state_input: true,
            flow: FlowConfig::default(),
        }
    }

    /// Mid-size (same structure, ~1/8 widths, 4 layers, 56 px): parity and CPU benchmarks.
    pub fn mid() -> Self {
        Self {
            siglip: SiglipConfig {
                image_size: 56,
                patch_size: 14,
                width: 144,
                depth: 4,
                heads: 2,
                mlp_dim: 538,
                eps: 1e-6,
                proj_dim: 256,
            },
            gemma: GemmaConfig {
                width: 256,
                depth: 4,
                heads: 8,
                kv_heads: 1,
                head_dim: 32,
                mlp_dim: 2048,
                vocab: 4096,
                eps: 1e-6,
                rope_theta: 10_000.0,
            },
            expert: ExpertConfig {
                width: 128,
                depth: 4,
                heads: 8,
                kv_heads: 1,
                head_dim: 32,
                mlp_dim: 512,
                eps: 1e-6,
                action_dim: 32,
                min_period: 4e-3,
                max_period: 4.0,
            },
            action_horizon: 10,
            max_token_len: 48,
            num_cameras: 3,
            discrete_state_input: true,
            flow: FlowConfig::default(),
        }
    }

    /// Named preset: `pi05_base` (alias `pi05`), `pi05_libero`, `mid`, `tiny`.
    pub fn preset(name: &str) -> Result<Self> {
        match name {
            "pi05" | "pi05_base" => Ok(Self::pi05_base()),
            "pi05_libero" => Ok(Self::pi05_libero()),
            "mid" => Ok(Self::mid()),
            "tiny" => Ok(Self::tiny()),
            other => anyhow::bail!(
                "unknown pi0.5 preset `{other}` (known: pi05_base, pi05_libero, mid, tiny)"
            ),
        }
    }

    /// A preset name or a JSON config file.
    pub fn load(name_or_path: &str) -> Result<Self> {
        if let Ok(c) = Self::preset(name_or_path) {
            return Ok(c);
        }
        let text = std::fs::read_to_string(name_or_path)
            .with_context(|| format!("reading pi0.5 config {name_or_path}"))?;
        let cfg: Self = serde_json::from_str(&text)
            .with_context(|| format!("parsing pi0.5 config {name_or_path}"))?;
        cfg.validate()
            .with_context(|| format!("invalid pi0.5 config {name_or_path}"))?;
        Ok(cfg)
    }

    pub fn validate(&self) -> Result<()> {
        self.siglip.validate()?;
        self.gemma.validate()?;
        self.expert.validate()?;
        let (g, e) = (&self.gemma, &self.expert);
        ensure!(
            self.siglip.proj_dim == g.width,
            "siglip.proj_dim ({}) must equal gemma.width ({})",
            self.siglip.proj_dim,
            g.width
        );
        ensure!(
            g.depth == e.depth,
            "gemma and expert depth differ ({} vs {})",
            g.depth,
            e.depth
        );
        ensure!(
            g.heads == e.heads && g.kv_heads == e.kv_heads && g.head_dim == e.head_dim,
            "gemma and expert attention shapes differ (shared attention needs equal heads/kv_heads/head_dim)"
        );
        ensure!(self.action_horizon > 0, "action_horizon must be > 0");
        Ok(())
    }

    /// The prompt settings this model expects (length, state in the prompt or not).
    pub fn prompt_config(&self) -> super::prompt::PromptConfig {
        super::prompt::PromptConfig {
            max_len: self.max_token_len,
            discrete_state: self.discrete_state_input,
            ..Default::default()
        }
    }

    /// Prefix length: camera tokens + text tokens.
    pub fn prefix_len(&self) -> usize {
        self.num_cameras * self.siglip.tokens() + self.max_token_len
    }

    /// The parameter table (openpi keys, PyTorch shapes), built without allocating weights.
    pub fn specs(&self) -> Vec<ParamSpec> {
        let mut s = Specs::default();
        self.siglip.specs(VISION_PREFIX, PROJ_PREFIX, &mut s);
        self.gemma.specs(LLM_PREFIX, &mut s);
        self.expert.specs(EXPERT_PREFIX, TOP_PREFIX, &mut s);
        s.0
    }

    pub fn num_params(&self) -> usize {
        self.specs().iter().map(|s| s.numel()).sum()
    }
}

/// Model inputs for one batch.
#[derive(Clone, Debug)]
pub struct Pi05Inputs {
    /// `[B, cameras, 3, H, W]`, float in [-1, 1].
    pub images: Tensor<5>,
    /// `[B][cameras]`: false for a missing camera.
    pub image_masks: Vec<Vec<bool>>,
    /// `[B, L]` token ids.
    pub tokens: Tensor<2, Int>,
    /// `[B][L]`: true on real tokens.
    pub token_masks: Vec<Vec<bool>>,
}

/// Embedded prefix with its validity.
#[derive(Clone, Debug)]
pub struct Prefix {
    /// `[B, P, W]`.
    pub emb: Tensor<3>,
    pub valid: Vec<Vec<bool>>,
    /// Projected image tokens `[B, cameras*T, W]` (the "vision embeddings" of the trace).
    pub vision: Tensor<3>,
}

/// Per-layer post-RoPE prefix K/V (`[B, Hkv, P, Dh]`) plus what the suffix needs to attend.
#[derive(Clone, Debug)]
pub struct KvCache {
    pub kv: Vec<(Tensor<4>, Tensor<4>)>,
    pub valid: Vec<Vec<bool>>,
}

/// Outputs of a joint pass.
#[derive(Debug)]
pub struct JointOut {
    /// Prefix stream after the final norm.
    pub prefix: Option<Tensor<3>>,
    /// Suffix stream after the final adaptive norm.
    pub suffix: Option<Tensor<3>>,
    pub cache: Option<KvCache>,
    /// Prefix hidden state after each layer (when traced).
    pub prefix_hidden: Vec<Tensor<3>>,
}

/// `allowed[q][k] = cumsum(ar)[k] <= cumsum(ar)[q] && valid[q] && valid[k]` (big_vision).
pub fn make_attn_mask(valid: &[Vec<bool>], ar: &[bool]) -> Vec<Vec<Vec<bool>>> {
    let mut c = Vec::with_capacity(ar.len());
    let mut acc = 0i64;
    for &a in ar {
        acc += a as i64;
        c.push(acc);
    }
    valid
        .iter()
        .map(|v| {
            (0..v.len())
                .map(|q| (0..v.len()).map(|k| c[k] <= c[q] && v[q] && v[k]).collect())
                .collect()
        })
        .collect()
}

/// `cumsum(valid) - 1` per row.
pub fn positions(valid: &[Vec<bool>]) -> Vec<Vec<i64>> {
    valid
        .iter()
        .map(|v| {
            let mut acc = 0i64;
            v.iter()
                .map(|&b| {
                    acc += b as i64;
                    acc - 1
                })
                .collect()
        })
        .collect()
}

#[derive(Module, Debug)]
pub struct Pi05 {
    pub siglip: Siglip,
    pub gemma: Gemma,
    pub expert: ActionExpert,
    #[module(skip)]
    pub cfg: Pi05Config,
}

impl Pi05 {
    /// Builds the model from a weight map holding every key of `cfg.specs()`.
    pub fn from_weights(cfg: &Pi05Config, w: &mut Weights, device: &Device) -> Result<Self> {
        cfg.validate()?;
        Ok(Self {
            siglip: Siglip::from_weights(&cfg.siglip, VISION_PREFIX, PROJ_PREFIX, w, device)?,
            gemma: Gemma::from_weights(&cfg.gemma, LLM_PREFIX, w, device)?,
            expert: ActionExpert::from_weights(&cfg.expert, EXPERT_PREFIX, TOP_PREFIX, w, device)?,
            cfg: cfg.clone(),
        })
    }

    /// Random weights (reproducible from `seed`; see `Weights::random`).
    pub fn random(cfg: &Pi05Config, seed: u64, device: &Device) -> Result<Self> {
        cfg.validate()?;
        let mut w = Weights::random(&cfg.specs(), seed);
        Self::from_weights(cfg, &mut w, device)
    }

    /// All parameters by openpi key, f32, PyTorch layout.
    pub fn export(&self) -> Result<Weights> {
        let mut w = Weights::default();
        self.siglip.export(VISION_PREFIX, PROJ_PREFIX, &mut w)?;
        self.gemma.export(LLM_PREFIX, &mut w)?;
        self.expert.export(EXPERT_PREFIX, TOP_PREFIX, &mut w)?;
        Ok(w)
    }

    fn check_inputs(&self, inp: &Pi05Inputs) -> Result<()> {
        let [b, nc, c, h, w] = inp.images.dims();
        let [bt, l] = inp.tokens.dims();
        let s = &self.cfg.siglip;
        ensure!(bt == b, "batch mismatch: images {b}, tokens {bt}");
        ensure!(
            nc == self.cfg.num_cameras,
            "expected {} camera slots, got {nc}",
            self.cfg.num_cameras
        );
        ensure!(
            c == 3 && h == s.image_size && w == s.image_size,
            "images must be [B, {nc}, 3, {0}, {0}], got [{b}, {nc}, {c}, {h}, {w}]",
            s.image_size
        );
        ensure!(
            inp.image_masks.len() == b && inp.image_masks.iter().all(|m| m.len() == nc),
            "image_masks must be [B={b}][cameras={nc}]"
        );
        ensure!(
            inp.token_masks.len() == b && inp.token_masks.iter().all(|m| m.len() == l),
            "token_masks must be [B={b}][L={l}]"
        );
        let ids = inp
            .tokens
            .to_data()
            .convert::<i64>()
            .try_into_vec::<i64>()
            .map_err(|e| anyhow::anyhow!("reading token ids: {e:?}"))?;
        let vocab = self.cfg.gemma.vocab as i64;
        if let Some((i, id)) = ids
            .iter()
            .enumerate()
            .find(|(_, &id)| id < 0 || id >= vocab)
        {
            anyhow::bail!("token id {id} at flat index {i} is outside the vocab (size {vocab})");
        }
        Ok(())
    }

    /// Images -> SigLIP -> projector, tokens -> embedding ×√W; concatenated `[images | text]`.
    pub fn embed_prefix(&self, inp: &Pi05Inputs) -> Result<Prefix> {
        self.embed_prefix_with(inp, true)
    }

    /// `skip_masked`: camera slots masked in every sample skip SigLIP and get zero tokens. That
    /// is exact, because masked tokens are never attended to and do not advance positions.
    pub fn embed_prefix_with(&self, inp: &Pi05Inputs, skip_masked: bool) -> Result<Prefix> {
        self.check_inputs(inp)?;
        let [b, nc, c, h, w] = inp.images.dims();
        let t = self.cfg.siglip.tokens();
        let d = self.cfg.siglip.proj_dim;
        let used: Vec<usize> = (0..nc)
            .filter(|&cam| !skip_masked || inp.image_masks.iter().any(|m| m[cam]))
            .collect();
        let vision = if used.len() == nc {
            self.siglip
                .forward(inp.images.clone().reshape([b * nc, c, h, w]))
                .reshape([b, nc * t, d])
        } else {
            let device = inp.images.device();
            let mut per_cam: Vec<Tensor<3>> =
                (0..nc).map(|_| Tensor::zeros([b, t, d], &device)).collect();
            if !used.is_empty() {
                let imgs: Vec<Tensor<5>> = used
                    .iter()
                    .map(|&cam| inp.images.clone().narrow(1, cam, 1))
                    .collect();
                let n = used.len();
                let vis = self
                    .siglip
                    .forward(Tensor::cat(imgs, 1).reshape([b * n, c, h, w]))
                    .reshape([b, n, t, d]);
                for (j, &cam) in used.iter().enumerate() {
                    per_cam[cam] = vis.clone().narrow(1, j, 1).reshape([b, t, d]);
                }
            }
            Tensor::cat(per_cam, 1)
        };
        let text = self.gemma.embed_tokens(inp.tokens.clone());
        let emb = Tensor::cat(vec![vision.clone(), text], 1);
        let valid = (0..b)
            .map(|i| {
                let mut v = Vec::with_capacity(nc * t + inp.token_masks[i].len());
                for cam in 0..nc {
                    v.extend(std::iter::repeat_n(inp.image_masks[i][cam], t));
                }
                v.extend(inp.token_masks[i].iter().copied());
                v
            })
            .collect();
        Ok(Prefix { emb, valid, vision })
    }

    /// Suffix tokens `action_in_proj(x_t)` and the time condition.
    pub fn embed_suffix(&self, x_t: Tensor<3>, t: &[f32]) -> (Tensor<3>, Tensor<2>) {
        let device = x_t.device();
        (
            self.expert.action_in.forward(x_t),
            self.expert.time_cond(t, &device),
        )
    }

    /// One pass of both streams through all layers. Keys are `[cache | prefix | suffix]`,
    /// queries `[prefix | suffix]`; `mask` is `[B, Sq, Sk]`.
    #[allow(clippy::too_many_arguments)]
    pub fn joint(
        &self,
        prefix: Option<(Tensor<3>, &Rope)>,
        suffix: Option<(Tensor<3>, Tensor<2>, &Rope)>,
        mask: Tensor<3, Bool>,
        cache: Option<&KvCache>,
        want_cache: bool,
        trace: bool,
    ) -> JointOut {
        let (mut xp, rope_p) = match prefix {
            Some((x, r)) => (Some(x), Some(r)),
            None => (None, None),
        };
        let (mut xs, cond, rope_s) = match suffix {
            Some((x, c, r)) => (Some(x), Some(c), Some(r)),
            None => (None, None, None),
        };
        let sp = xp.as_ref().map_or(0, |x| x.dims()[1]);
        let ss = xs.as_ref().map_or(0, |x| x.dims()[1]);
        let mut new_cache = Vec::new();
        let mut hidden = Vec::new();
        for (l, (pl, el)) in self
            .gemma
            .layers
            .iter()
            .zip(&self.expert.layers)
            .enumerate()
        {
            let mut qs = Vec::new();
            let mut ks = Vec::new();
            let mut vs = Vec::new();
            if let Some(c) = cache {
                ks.push(c.kv[l].0.clone());
                vs.push(c.kv[l].1.clone());
            }
            if let (Some(x), Some(r)) = (&xp, rope_p) {
                let (q, k, v) = pl.block.qkv(pl.pre_attn.forward(x.clone()), r);
                if want_cache {
                    new_cache.push((k.clone(), v.clone()));
                }
                qs.push(q);
                ks.push(k);
                vs.push(v);
            }
            let mut gate_attn = None;
            if let (Some(x), Some(c), Some(r)) = (&xs, &cond, rope_s) {
                let (h, gate) = el.pre_attn.forward(x.clone(), c.clone());
                let (q, k, v) = el.block.qkv(h, r);
                gate_attn = Some(gate);
                qs.push(q);
                ks.push(k);
                vs.push(v);
            }
            let cat = |v: Vec<Tensor<4>>| {
                if v.len() == 1 {
                    v.into_iter().next().unwrap()
                } else {
                    Tensor::cat(v, 2)
                }
            };
            let a = merge_heads(attention(cat(qs), cat(ks), cat(vs), Some(mask.clone())));
            if let Some(x) = xp.take() {
                let x = x + pl.block.o.forward(a.clone().narrow(1, 0, sp));
                let x = x.clone() + pl.block.mlp(pl.pre_ffw.forward(x));
                if trace {
                    hidden.push(x.clone());
                }
                xp = Some(x);
            }
            if let (Some(x), Some(c), Some(g)) = (xs.take(), &cond, gate_attn) {
                let x = x + el.block.o.forward(a.narrow(1, sp, ss)) * g;
                let (h, g2) = el.pre_ffw.forward(x.clone(), c.clone());
                xs = Some(x + el.block.mlp(h) * g2);
            }
        }
        let prefix_out = xp.map(|x| self.gemma.norm.forward(x));
        let suffix_out = match (xs, cond) {
            (Some(x), Some(c)) => Some(self.expert.norm.forward(x, c).0),
            _ => None,
        };
        let cache_out = if want_cache && sp > 0 {
            Some(KvCache {
                kv: new_cache,
                valid: Vec::new(),
            })
        } else {
            None
        };
        JointOut {
            prefix: prefix_out,
            suffix: suffix_out,
            cache: cache_out,
            prefix_hidden: hidden,
        }
    }

    /// Uncached pass over `[prefix | suffix]` (training, and the reference for the cached path).
    /// Returns `v_t: [B, H, action_dim]` and the joint outputs.
    pub fn forward_full(
        &self,
        prefix: &Prefix,
        x_t: Tensor<3>,
        t: &[f32],
        trace: bool,
    ) -> Result<(Tensor<3>, JointOut)> {
        let device = prefix.emb.device();
        let [b, p, _] = prefix.emb.dims();
        let [bx, h, ad] = x_t.dims();
        ensure!(
            bx == b && t.len() == b,
            "batch mismatch: prefix {b}, x_t {bx}, t {}",
            t.len()
        );
        ensure!(
            h == self.cfg.action_horizon && ad == self.cfg.expert.action_dim,
            "x_t must be [B, {}, {}], got [{bx}, {h}, {ad}]",
            self.cfg.action_horizon,
            self.cfg.expert.action_dim
        );
        let valid: Vec<Vec<bool>> = prefix
            .valid
            .iter()
            .map(|v| {
                v.iter()
                    .copied()
                    .chain(std::iter::repeat_n(true, h))
                    .collect()
            })
            .collect();
        let mut ar = vec![false; p + h];
        ar[p] = true;
        let mask = bool_tensor3(&make_attn_mask(&valid, &ar), &device);
        let pos = positions(&valid);
        let pos_p: Vec<Vec<i64>> = pos.iter().map(|r| r[..p].to_vec()).collect();
        let pos_s: Vec<Vec<i64>> = pos.iter().map(|r| r[p..].to_vec()).collect();
        let hd = self.cfg.gemma.head_dim;
        let theta = self.cfg.gemma.rope_theta;
        let rope_p = Rope::new(&pos_p, hd, theta, &device);
        let rope_s = Rope::new(&pos_s, hd, theta, &device);
        let (xs, cond) = self.embed_suffix(x_t, t);
        let out = self.joint(
            Some((prefix.emb.clone(), &rope_p)),
            Some((xs, cond, &rope_s)),
            mask,
            None,
            false,
            trace,
        );
        let v = self.velocity(out.suffix.clone().context("no suffix output")?);
        Ok((v, out))
    }

    /// Prefix-only pass (prefix attends to itself bidirectionally); fills the KV cache.
    /// Without `trace`, the last layer stops after its K/V (the rest is never used by the
    /// suffix), so `prefix` is `None` then.
    pub fn prefix_pass(&self, prefix: &Prefix, trace: bool) -> JointOut {
        let device = prefix.emb.device();
        let p = prefix.emb.dims()[1];
        let mask = bool_tensor3(&make_attn_mask(&prefix.valid, &vec![false; p]), &device);
        let rope = Rope::new(
            &positions(&prefix.valid),
            self.cfg.gemma.head_dim,
            self.cfg.gemma.rope_theta,
            &device,
        );
        let mut out = if trace {
            self.joint(
                Some((prefix.emb.clone(), &rope)),
                None,
                mask,
                None,
                true,
                true,
            )
        } else {
            self.prefix_kv_only(prefix.emb.clone(), &rope, mask)
        };
        if let Some(c) = out.cache.as_mut() {
            c.valid = prefix.valid.clone();
        }
        out
    }

    /// Prefix layers up to the last layer's K/V; skips the last attention, MLP and final norm.
    fn prefix_kv_only(&self, x: Tensor<3>, rope: &Rope, mask: Tensor<3, Bool>) -> JointOut {
        let mut x = x;
        let mut kv = Vec::with_capacity(self.gemma.layers.len());
        let last = self.gemma.layers.len().saturating_sub(1);
        for (l, pl) in self.gemma.layers.iter().enumerate() {
            let (q, k, v) = pl.block.qkv(pl.pre_attn.forward(x.clone()), rope);
            kv.push((k.clone(), v.clone()));
            if l == last {
                break;
            }
            let a = merge_heads(attention(q, k, v, Some(mask.clone())));
            let y = x + pl.block.o.forward(a);
            x = y.clone() + pl.block.mlp(pl.pre_ffw.forward(y));
        }
        JointOut {
            prefix: None,
            suffix: None,
            cache: Some(KvCache {
                kv,
                valid: Vec::new(),
            }),
            prefix_hidden: Vec::new(),
        }
    }

    pub fn fill_cache(&self, prefix: &Prefix) -> KvCache {
        self.prefix_pass(prefix, false)
            .cache
            .expect("prefix pass always returns a cache")
    }

    /// Velocity at `(x_t, t)` from the expert only, attending to the cached prefix.
    pub fn denoise_step(&self, cache: &KvCache, x_t: Tensor<3>, t: &[f32]) -> Result<Tensor<3>> {
        let device = x_t.device();
        let [b, h, ad] = x_t.dims();
        ensure!(
            cache.valid.len() == b && t.len() == b,
            "batch mismatch: cache {}, x_t {b}, t {}",
            cache.valid.len(),
            t.len()
        );
        ensure!(
            h == self.cfg.action_horizon && ad == self.cfg.expert.action_dim,
            "x_t must be [B, {}, {}], got [{b}, {h}, {ad}]",
            self.cfg.action_horizon,
            self.cfg.expert.action_dim
        );
        ensure!(
            cache.kv.len() == self.cfg.gemma.depth,
            "cache has {} layers, the model {}",
            cache.kv.len(),
            self.cfg.gemma.depth
        );
        // Suffix rows see every valid prefix key and all suffix keys.
        let rows: Vec<Vec<Vec<bool>>> = cache
            .valid
            .iter()
            .map(|v| {
                let row: Vec<bool> = v
                    .iter()
                    .copied()
                    .chain(std::iter::repeat_n(true, h))
                    .collect();
                vec![row; h]
            })
            .collect();
        let mask = bool_tensor3(&rows, &device);
        let pos: Vec<Vec<i64>> = cache
            .valid
            .iter()
            .map(|v| {
                let n = v.iter().filter(|&&x| x).count() as i64;
                (0..h as i64).map(|i| n + i).collect()
            })
            .collect();
        let rope = Rope::new(
            &pos,
            self.cfg.gemma.head_dim,
            self.cfg.gemma.rope_theta,
            &device,
        );
        let (xs, cond) = self.embed_suffix(x_t, t);
        let out = self.joint(
            None,
            Some((xs, cond, &rope)),
            mask,
            Some(cache),
            false,
            false,
        );
        Ok(self.velocity(out.suffix.context("no suffix output")?))
    }

    /// `action_out_proj` of the last H suffix tokens, returned in f32.
    fn velocity(&self, suffix_out: Tensor<3>) -> Tensor<3> {
        let s = suffix_out.dims()[1];
        let h = self.cfg.action_horizon;
        super::layers::f32(
            self.expert
                .action_out
                .forward(suffix_out.narrow(1, s - h, h)),
        )
    }

    /// Dtype of the linear layers (f32 unless built with `Weights::compute`).
    pub fn compute_dtype(&self) -> burn::tensor::DType {
        self.expert.action_in.compute_dtype()
    }
}

/// Builds inputs from host arrays (`images` flattened `[B, cams, 3, H, W]`, `tokens` `[B][L]`).
pub fn inputs_from_host(
    images: Vec<f32>,
    image_shape: [usize; 5],
    image_masks: Vec<Vec<bool>>,
    tokens: &[Vec<u32>],
    token_masks: Vec<Vec<bool>>,
    device: &Device,
) -> Result<Pi05Inputs> {
    let n: usize = image_shape.iter().product();
    ensure!(
        images.len() == n,
        "images: {} values for shape {image_shape:?}",
        images.len()
    );
    let b = tokens.len();
    let l = tokens.first().map_or(0, |t| t.len());
    ensure!(
        tokens.iter().all(|t| t.len() == l),
        "token rows differ in length"
    );
    let ids: Vec<i64> = tokens
        .iter()
        .flat_map(|t| t.iter().map(|&x| x as i64))
        .collect();
    Ok(Pi05Inputs {
        images: Tensor::from_data(TensorData::new(images, image_shape), device),
        image_masks,
        tokens: Tensor::from_data(TensorData::new(ids, [b, l]), device),
        token_masks,
    })
}

/// Deterministic synthetic inputs: random images in [-1, 1], random token ids, and masks that
/// vary per sample (sample `i` drops camera `(i + 2) % cams`, and has `i` fewer text tokens).
pub fn synthetic_inputs(
    cfg: &Pi05Config,
    batch: usize,
    seed: u64,
    device: &Device,
) -> Result<Pi05Inputs> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let s = cfg.siglip.image_size;
    let nc = cfg.num_cameras;
    let shape = [batch, nc, 3, s, s];
    let images: Vec<f32> = (0..shape.iter().product::<usize>())
        .map(|_| rng.random_range(-1.0f32..1.0))
        .collect();
    let image_masks = (0..batch)
        .map(|i| (0..nc).map(|c| nc == 1 || c != (i + 2) % nc).collect())
        .collect();
    let l = cfg.max_token_len;
    let vocab = cfg.gemma.vocab.max(4) as u32;
    let mut tokens = Vec::new();
    let mut masks = Vec::new();
    for i in 0..batch {
        let real = l.saturating_sub(2 + i).max(1).min(l);
        tokens.push(
            (0..l)
                .map(|j| {
                    if j < real {
                        rng.random_range(3..vocab)
                    } else {
                        0
                    }
                })
                .collect::<Vec<u32>>(),
        );
        masks.push((0..l).map(|j| j < real).collect());
    }
    inputs_from_host(images, shape, image_masks, &tokens, masks, device)
}
