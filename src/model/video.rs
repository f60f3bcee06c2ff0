//! UniMem keyframe video encoder (paper §III-C; reference `models/siglip.py` `VideoEncoder`).
//!
//! SigLIP takes `T` frames per camera (index 0 oldest, `T-1` the current frame). Each layer in
//! `temporal_layers` first runs causal attention across frames at every patch position with
//! that layer's own LN1 and q/k/v/out weights, then the layer's usual spatial attention, then its
//! MLP. No new parameters. Only the current frame goes on (post-LN, projected).
//!
//! Two choices, each with the reference's behaviour as an option (docs/model.md, "UniMem"):
//! - [`TemporalPe`]: `RelativeKv` (default) adds `pe(i-j)` (distance from the query frame, so
//!   the current frame is at 0) to the normed key/value input only; `ResidualAbsolute` (the
//!   reference) adds `pe(T-1-i)` into the residual stream at every temporal block.
//! - [`TemporalAttn`]: `Delta` (default) writes `Σ_j p_ij (V_ij - V_ii)` (no out bias), so a
//!   frame without history is left unchanged and `T = 1` is plain SigLIP; `Plain` (the
//!   reference) writes `out(Σ_j p_ij V_ij)`.
//!
//! With `RelativeKv` a frame's states depend only on itself and older frames, never on where it
//! sits in the window, which is what makes the cache in `cache.rs` exact.

use anyhow::{bail, ensure, Result};
use burn::tensor::activation::softmax;
use burn::tensor::{Bool, Device, Int, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use super::layers::{cast_to, f32, gelu_tanh, merge_heads, split_heads, MASK_VALUE};
use super::pi05::{Pi05, Pi05Inputs, Prefix};
use super::siglip::{Siglip, SiglipLayer};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TemporalPe {
    RelativeKv,
    ResidualAbsolute,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TemporalAttn {
    Delta,
    Plain,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct VideoConfig {
    /// 0-based SigLIP layers that get a temporal block (full size: 3, 7, …, 23).
    pub temporal_layers: Vec<usize>,
    pub pe: TemporalPe,
    pub attn: TemporalAttn,
    /// `pe[p, d] = sin(p / base^(d/D))` over all D dims.
    pub pe_base: f64,
}

impl VideoConfig {
    /// Layers `l` with `(l + 1) % stride == 0`.
    pub fn every(stride: usize, depth: usize) -> Vec<usize> {
        if stride == 0 {
            return Vec::new();
        }
        (0..depth).filter(|l| (l + 1) % stride == 0).collect()
    }

    /// unimem default: every 4th layer, relative PE, delta attention (exact cache).
    pub fn unimem(depth: usize) -> Self {
        Self {
            temporal_layers: Self::every(4, depth),
            pe: TemporalPe::RelativeKv,
            attn: TemporalAttn::Delta,
            pe_base: 10_000.0,
        }
    }

    /// The reference's VideoEncoder: every 4th layer, residual absolute PE, plain attention.
    pub fn reference(depth: usize) -> Self {
        Self {
            pe: TemporalPe::ResidualAbsolute,
            attn: TemporalAttn::Plain,
            ..Self::unimem(depth)
        }
    }

    pub fn validate(&self, depth: usize) -> Result<()> {
        let mut last = None;
        for &l in &self.temporal_layers {
            ensure!(
                l < depth,
                "temporal layer {l} is outside SigLIP's {depth} layers"
            );
            ensure!(
                last.is_none_or(|p| p < l),
                "temporal_layers must be strictly increasing, got {:?}",
                self.temporal_layers
            );
            last = Some(l);
        }
        ensure!(self.pe_base > 0.0, "pe_base must be > 0");
        Ok(())
    }

    pub fn is_temporal(&self, l: usize) -> bool {
        self.temporal_layers.contains(&l)
    }
}

/// Sine table `[n, d]`: row `p` is `sin(p / base^(k/d))`, `k = 0..d` (row 0 is zero).
pub fn sine_table(n: usize, d: usize, base: f64, device: &Device) -> Tensor<2> {
    let mut v = Vec::with_capacity(n * d);
    for p in 0..n {
        for k in 0..d {
            v.push((p as f64 / base.powf(k as f64 / d as f64)).sin() as f32);
        }
    }
    Tensor::from_data(TensorData::new(v, [n, d]), device)
}

/// Patch embedding plus position embedding, `[N, 3, H, W]` -> `[N, S, D]` (as `Siglip::encode`).
pub fn embed_patches(siglip: &Siglip, images: Tensor<4>) -> Tensor<3> {
    let [n, c, h, wd] = images.dims();
    let p = siglip.cfg.patch_size;
    let (gh, gw) = (h / p, wd / p);
    let patches = images
        .reshape([n, c, gh, p, gw, p])
        .permute([0, 2, 4, 1, 3, 5])
        .reshape([n, gh * gw, c * p * p]);
    let x = siglip.patch.forward(patches) + siglip.pos.val().unsqueeze::<3>();
    match siglip.layers.first() {
        Some(l) => cast_to(x, l.q.compute_dtype()),
        None => x,
    }
}

/// The layer's spatial attention with its residual (same ops as `SiglipLayer::forward`).
pub fn spatial(l: &SiglipLayer, x: Tensor<3>) -> Tensor<3> {
    let h = l.ln1.forward(x.clone());
    let q = split_heads(l.q.forward(h.clone()), l.heads);
    let k = split_heads(l.k.forward(h.clone()), l.heads);
    let v = split_heads(l.v.forward(h), l.heads);
    let dh = q.dims()[3];
    let dt = v.dtype();
    let scores = f32(q
        .mul_scalar((dh as f64).powf(-0.5))
        .matmul(k.swap_dims(2, 3)));
    let a = merge_heads(cast_to(softmax(scores, 3), dt).matmul(v));
    x + l.o.forward(a)
}

/// The layer's MLP with its residual.
pub fn mlp(l: &SiglipLayer, x: Tensor<3>) -> Tensor<3> {
    let h = l.ln2.forward(x.clone());
    x + l.fc2.forward(gelu_tanh(l.fc1.forward(h)))
}

/// `Wk·pe(d)`, `Wv·pe(d)` for `d = 0..n` (no bias: the bias is already in `k`, `v`), `[n, D]`.
pub fn pe_kv(l: &SiglipLayer, n: usize, base: f64, device: &Device) -> (Tensor<2>, Tensor<2>) {
    let d = l.q.d_in();
    let pe = cast_to(sine_table(n, d, base, device), l.k.compute_dtype());
    (
        pe.clone().matmul(l.k.weight_compute()),
        pe.matmul(l.v.weight_compute()),
    )
}

/// Writes the temporal attention output: `out(a)` (Plain) or `a·W_out` (Delta, bias cancels).
fn temporal_out(l: &SiglipLayer, a: Tensor<3>, attn: TemporalAttn) -> Tensor<3> {
    match attn {
        TemporalAttn::Plain => l.o.forward(a),
        TemporalAttn::Delta => {
            let [m, s, d] = a.dims();
            let w = l.o.weight_compute();
            cast_to(a, w.dtype())
                .reshape([m * s, d])
                .matmul(w)
                .reshape([m, s, d])
        }
    }
}

/// Temporal block over all frames: `x: [N, T, S, D]` -> `x + temporal(x)` (full, batched).
pub fn temporal_full(l: &SiglipLayer, x: Tensor<4>, cfg: &VideoConfig) -> Tensor<4> {
    let [n, t, s, d] = x.dims();
    let device = x.device();
    let (hh, dh) = (l.heads, d / l.heads);
    let x = match cfg.pe {
        TemporalPe::ResidualAbsolute => {
            // frame i at position T-1-i: the current frame gets the zero row
            let idx: Vec<i64> = (0..t).map(|i| (t - 1 - i) as i64).collect();
            let pe = sine_table(t, d, cfg.pe_base, &device).select(
                0,
                Tensor::<1, Int>::from_data(TensorData::new(idx, [t]), &device),
            );
            x.clone() + cast_to(pe, x.dtype()).reshape([1, t, 1, d])
        }
        TemporalPe::RelativeKv => x,
    };
    let h = l.ln1.forward(x.clone().reshape([n * t, s, d]));
    let heads = |z: Tensor<3>| {
        z.reshape([n, t, s, hh, dh])
            .permute([0, 2, 3, 1, 4])
            .reshape([n * s, hh, t, dh])
    };
    let q = heads(l.q.forward(h.clone()).mul_scalar((dh as f64).powf(-0.5)));
    let k = heads(l.k.forward(h.clone()));
    let v = heads(l.v.forward(h));
    // [NS, H, T(i), T(j), dh]
    let mut kf = k.unsqueeze_dim::<5>(2).expand([n * s, hh, t, t, dh]);
    let mut vf = v
        .clone()
        .unsqueeze_dim::<5>(2)
        .expand([n * s, hh, t, t, dh]);
    if cfg.pe == TemporalPe::RelativeKv {
        let (kp, vp) = pe_kv(l, t, cfg.pe_base, &device);
        let idx: Vec<i64> = (0..t)
            .flat_map(|i| (0..t).map(move |j| if j <= i { (i - j) as i64 } else { 0 }))
            .collect();
        let idx = Tensor::<1, Int>::from_data(TensorData::new(idx, [t * t]), &device);
        let rel = |p: Tensor<2>| {
            p.select(0, idx.clone())
                .reshape([t, t, hh, dh])
                .permute([2, 0, 1, 3])
                .unsqueeze_dim::<5>(0)
        };
        kf = kf + rel(kp);
        vf = vf + rel(vp);
    }
    if cfg.attn == TemporalAttn::Delta {
        vf = vf - v.unsqueeze_dim::<5>(3);
    }
    let logits = f32((q.unsqueeze_dim::<5>(3) * kf).sum_dim(4)).reshape([n * s, hh, t, t]);
    let masked: Vec<bool> = (0..t).flat_map(|i| (0..t).map(move |j| j > i)).collect();
    let masked = Tensor::<2, Bool>::from_data(TensorData::new(masked, [t, t]), &device)
        .reshape([1, 1, t, t])
        .expand([n * s, hh, t, t]);
    let p = cast_to(softmax(logits.mask_fill(masked, MASK_VALUE), 3), vf.dtype());
    let a = (p.unsqueeze_dim::<5>(4) * vf)
        .sum_dim(3)
        .reshape([n, s, hh, t, dh])
        .permute([0, 3, 1, 2, 4])
        .reshape([n * t, s, d]);
    x + temporal_out(l, a, cfg.attn).reshape([n, t, s, d])
}

/// Past keyframes' temporal keys/values at one block: `k, v: [N, K, S, D]` (projections of
/// LN1 of the raw block input, bias included, PE not yet added), oldest first.
#[derive(Clone, Debug)]
pub struct PastKv {
    pub k: Tensor<4>,
    pub v: Tensor<4>,
}

/// LN1 projections of a raw block input `x: [N, S, D]` (what the cache keeps per keyframe).
pub fn block_kv(l: &SiglipLayer, x: Tensor<3>) -> (Tensor<3>, Tensor<3>) {
    let h = l.ln1.forward(x);
    (l.k.forward(h.clone()), l.v.forward(h))
}

/// Temporal block for the current frame only, against cached past keyframes (`RelativeKv`).
/// `x: [N, S, D]`; returns `x + temporal(x)`.
pub fn temporal_query(
    l: &SiglipLayer,
    x: Tensor<3>,
    past: Option<&PastKv>,
    cfg: &VideoConfig,
) -> Result<Tensor<3>> {
    if cfg.pe != TemporalPe::RelativeKv {
        bail!("the cached temporal block needs pe = relative_kv (with residual_absolute the cached states depend on the window position)");
    }
    let [n, s, d] = x.dims();
    let device = x.device();
    let (hh, dh) = (l.heads, d / l.heads);
    let h = l.ln1.forward(x.clone());
    let q = l.q.forward(h.clone()).mul_scalar((dh as f64).powf(-0.5));
    let kc = l.k.forward(h.clone());
    let vc = l.v.forward(h);
    let kn = past.map_or(0, |p| p.k.dims()[1]);
    let t = kn + 1;
    let mut keys = vec![kc.clone().unsqueeze_dim::<4>(1)];
    let mut vals = vec![vc.clone().unsqueeze_dim::<4>(1)];
    if let Some(p) = past {
        ensure!(
            p.k.dims() == [n, kn, s, d] && p.v.dims() == [n, kn, s, d],
            "cached keyframe K/V have shape {:?}, expected [{n}, {kn}, {s}, {d}]",
            p.k.dims()
        );
        let (kp, vp) = pe_kv(l, t, cfg.pe_base, &device);
        // past slot j (0 = oldest) is at distance K - j from the current frame
        let idx: Vec<i64> = (0..kn).map(|j| (kn - j) as i64).collect();
        let idx = Tensor::<1, Int>::from_data(TensorData::new(idx, [kn]), &device);
        let rel = |p: Tensor<2>| p.select(0, idx.clone()).reshape([1, kn, 1, d]);
        keys.insert(0, p.k.clone() + rel(kp));
        vals.insert(0, p.v.clone() + rel(vp));
    }
    let heads = |z: Tensor<4>| {
        z.reshape([n, t, s, hh, dh])
            .permute([0, 2, 3, 1, 4])
            .reshape([n * s, hh, t, dh])
    };
    let kf = heads(Tensor::cat(keys, 1));
    let mut vf = heads(Tensor::cat(vals, 1));
    if cfg.attn == TemporalAttn::Delta {
        vf = vf - vc.reshape([n * s, hh, 1, dh]);
    }
    let qh = q.reshape([n * s, hh, 1, dh]);
    let logits = f32((qh.unsqueeze_dim::<5>(3) * kf.unsqueeze_dim::<5>(2)).sum_dim(4)).reshape([
        n * s,
        hh,
        1,
        t,
    ]);
    let p = cast_to(softmax(logits, 3), vf.dtype());
    let a = (p.reshape([n * s, hh, t, 1]) * vf)
        .sum_dim(2)
        .reshape([n, s, d]);
    Ok(x + temporal_out(l, a, cfg.attn))
}

/// Full (uncached) video encode: `frames: [N, T, 3, H, W]` -> post-LN tower output of the
/// current (last) frame, `[N, S, width]` (before the projector).
pub fn encode_video(siglip: &Siglip, cfg: &VideoConfig, frames: Tensor<5>) -> Result<Tensor<3>> {
    let [n, t, c, h, w] = frames.dims();
    cfg.validate(siglip.layers.len())?;
    ensure!(t > 0, "video encoder needs at least one frame");
    let x = embed_patches(siglip, frames.reshape([n * t, c, h, w]));
    let [_, s, d] = x.dims();
    let mut x = x.reshape([n, t, s, d]);
    for (i, l) in siglip.layers.iter().enumerate() {
        if cfg.is_temporal(i) {
            x = temporal_full(l, x, cfg);
        }
        let y = mlp(l, spatial(l, x.reshape([n * t, s, d])));
        x = y.reshape([n, t, s, d]);
    }
    let cur = x.narrow(1, t - 1, 1).reshape([n, s, d]);
    Ok(siglip.post_ln.forward(cur))
}

/// Prefix from tower outputs `[B*cams, S, width]` (camera-major within a sample): projector,
/// then the same text embedding and validity as `Pi05::embed_prefix`. `inp.images` is unused.
pub fn prefix_from_tower(model: &Pi05, tower: Tensor<3>, inp: &Pi05Inputs) -> Result<Prefix> {
    let [bt, l] = inp.tokens.dims();
    let nc = model.cfg.num_cameras;
    let [m, s, _] = tower.dims();
    ensure!(
        m == bt * nc,
        "tower has {m} rows, expected batch {bt} x {nc} cameras"
    );
    ensure!(
        s == model.cfg.siglip.tokens(),
        "tower has {s} tokens per frame, expected {}",
        model.cfg.siglip.tokens()
    );
    ensure!(
        inp.image_masks.len() == bt && inp.image_masks.iter().all(|r| r.len() == nc),
        "image_masks must be [B={bt}][cameras={nc}]"
    );
    ensure!(
        inp.token_masks.len() == bt && inp.token_masks.iter().all(|r| r.len() == l),
        "token_masks must be [B={bt}][L={l}]"
    );
    let ids = inp
        .tokens
        .to_data()
        .convert::<i64>()
        .try_to_vec::<i64>()
        .map_err(|e| anyhow::anyhow!("reading token ids: {e:?}"))?;
    let vocab = model.cfg.gemma.vocab as i64;
    if let Some(id) = ids.iter().find(|&&id| id < 0 || id >= vocab) {
        bail!("token id {id} is outside the vocab (size {vocab})");
    }
    let dv = model.cfg.siglip.proj_dim;
    let vision = model.siglip.proj.forward(tower).reshape([bt, nc * s, dv]);
    let text = model.gemma.embed_tokens(inp.tokens.clone());
    let emb = Tensor::cat(vec![vision.clone(), text], 1);
    let valid = (0..bt)
        .map(|i| {
            let mut v = Vec::with_capacity(nc * s + l);
            for cam in 0..nc {
                v.extend(std::iter::repeat_n(inp.image_masks[i][cam], s));
            }
            v.extend(inp.token_masks[i].iter().copied());
            v
        })
        .collect();
    Ok(Prefix { emb, valid, vision })
}

/// Full video prefix: `frames: [B, cams, T, 3, H, W]` (last frame = current).
pub fn video_prefix(
    model: &Pi05,
    cfg: &VideoConfig,
    frames: Tensor<6>,
    inp: &Pi05Inputs,
) -> Result<Prefix> {
    let [b, nc, t, c, h, w] = frames.dims();
    let sz = model.cfg.siglip.image_size;
    ensure!(
        nc == model.cfg.num_cameras && c == 3 && h == sz && w == sz,
        "frames must be [B, {}, T, 3, {sz}, {sz}], got {:?}",
        model.cfg.num_cameras,
        frames.dims()
    );
    let tower = encode_video(&model.siglip, cfg, frames.reshape([b * nc, t, c, h, w]))?;
    prefix_from_tower(model, tower, inp)
}
