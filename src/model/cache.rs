//! Exact hidden-state cache for the keyframe video encoder (paper §III-C, "cache their hidden
//! states prior to the positional embeddings and layer-normalizations"; reference
//! `siglip_hidden_cache.py`).
//!
//! Per keyframe and temporal block the cache keeps the raw block input (residual stream, before
//! PE and LN1) of every stream (batch × camera), plus its LN1 key/value projections. A new frame
//! is encoded alone: at each temporal block it is the only query, and the keyframes' keys and
//! values get the sine code of their current distance (the newest keyframe is at 1), so moving
//! one slot back costs no spatial attention. With `pe = relative_kv` this equals a full
//! re-encode of `[keyframes…, current]` (see `video.rs`).
//!
//! Dropping the oldest keyframe changes the causal context of the others. `SlideMode::Recompute`
//! (default, exact) re-runs the remaining keyframes from the first temporal block on, batched,
//! from their cached raw states; `SlideMode::Keep` keeps their stale states (the reference's
//! behaviour, approximate).

use anyhow::{bail, ensure, Result};
use burn::tensor::Tensor;
use serde::{Deserialize, Serialize};

use super::siglip::Siglip;
use super::video::{
    block_kv, embed_patches, mlp, spatial, temporal_full, temporal_query, PastKv, TemporalPe,
    VideoConfig,
};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SlideMode {
    Recompute,
    Keep,
}

/// One frame's cached states, per temporal block: raw input, K and V, each `[N, S, D]`.
#[derive(Clone, Debug)]
pub struct FrameStates {
    pub raw: Vec<Tensor<3>>,
    pub k: Vec<Tensor<3>>,
    pub v: Vec<Tensor<3>>,
}

/// Result of [`KeyframeCache::encode`].
#[derive(Clone, Debug)]
pub struct Encoded {
    /// Post-LN tower output of the frame, `[N, S, width]` (feed to `video::prefix_from_tower`).
    pub tower: Tensor<3>,
    /// Its per-block states, to commit with [`KeyframeCache::add_keyframe`].
    pub states: FrameStates,
    /// Cache generation the frame was encoded against.
    generation: u64,
}

#[derive(Clone, Debug)]
pub struct KeyframeCache {
    pub cfg: VideoConfig,
    pub capacity: usize,
    pub slide: SlideMode,
    /// Keyframes, oldest first.
    frames: Vec<FrameStates>,
    /// Stacked K/V per temporal block `[N, K, S, D]` (rebuilt on change).
    past: Vec<PastKv>,
    generation: u64,
}

impl KeyframeCache {
    /// `capacity` = most keyframes kept (the paper keeps 3 past milestones: `|K| ≤ 4` frames).
    pub fn new(
        cfg: VideoConfig,
        capacity: usize,
        slide: SlideMode,
        siglip_depth: usize,
    ) -> Result<Self> {
        cfg.validate(siglip_depth)?;
        if cfg.pe != TemporalPe::RelativeKv {
            bail!("KeyframeCache needs pe = relative_kv: with residual_absolute (the reference) a keyframe's states depend on its slot, so no cache can equal the re-encode; use video::encode_video");
        }
        Ok(Self {
            cfg,
            capacity,
            slide,
            frames: Vec::new(),
            past: Vec::new(),
            generation: 0,
        })
    }

    pub fn len(&self) -> usize {
        self.frames.len()
    }

    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// Clears all keyframes (rollout start).
    pub fn reset(&mut self) {
        self.frames.clear();
        self.past.clear();
        self.generation += 1;
    }

    /// Encodes the current frame `[N, 3, H, W]` against the cached keyframes.
    pub fn encode(&self, siglip: &Siglip, frame: Tensor<4>) -> Result<Encoded> {
        let mut x = embed_patches(siglip, frame);
        let nb = self.cfg.temporal_layers.len();
        let (mut raw, mut ks, mut vs) = (
            Vec::with_capacity(nb),
            Vec::with_capacity(nb),
            Vec::with_capacity(nb),
        );
        if let Some(r) = self.frames.first().and_then(|f| f.raw.first()) {
            ensure!(
                r.dims() == x.dims(),
                "frame gives states {:?}, the cache holds {:?} (batch or camera count changed?)",
                x.dims(),
                r.dims()
            );
        }
        let mut b = 0;
        for (i, l) in siglip.layers.iter().enumerate() {
            if self.cfg.is_temporal(i) {
                let (k, v) = block_kv(l, x.clone());
                raw.push(x.clone());
                ks.push(k);
                vs.push(v);
                x = temporal_query(l, x, self.past.get(b), &self.cfg)?;
                b += 1;
            }
            x = mlp(l, spatial(l, x));
        }
        Ok(Encoded {
            tower: siglip.post_ln.forward(x),
            states: FrameStates { raw, k: ks, v: vs },
            generation: self.generation,
        })
    }

    /// Appends an encoded frame as the newest keyframe. It must have been encoded against the
    /// cache as it is now, and the cache must have room (call [`Self::drop_oldest`] first).
    pub fn add_keyframe(&mut self, enc: &Encoded) -> Result<()> {
        ensure!(
            enc.generation == self.generation,
            "frame was encoded before the cache last changed; encode it again"
        );
        ensure!(
            self.frames.len() < self.capacity,
            "keyframe cache is full ({} frames); drop_oldest first",
            self.capacity
        );
        self.frames.push(enc.states.clone());
        self.rebuild();
        Ok(())
    }

    /// Drops the oldest keyframe; with `Recompute`, re-derives the others' states exactly.
    pub fn drop_oldest(&mut self, siglip: &Siglip) -> Result<()> {
        ensure!(!self.frames.is_empty(), "keyframe cache is empty");
        self.frames.remove(0);
        if self.slide == SlideMode::Recompute
            && !self.frames.is_empty()
            && !self.cfg.temporal_layers.is_empty()
        {
            self.recompute(siglip);
        }
        self.rebuild();
        Ok(())
    }

    /// Runs the remaining keyframes as one causal clip from the first temporal block to the
    /// last, recording each block's input (the layers before are per-frame and stay valid).
    fn recompute(&mut self, siglip: &Siglip) {
        let kn = self.frames.len();
        let [n, s, d] = self.frames[0].raw[0].dims();
        let first = self.cfg.temporal_layers[0];
        let last = *self.cfg.temporal_layers.last().unwrap_or(&first);
        let stack: Vec<Tensor<4>> = self
            .frames
            .iter()
            .map(|f| f.raw[0].clone().unsqueeze_dim::<4>(1))
            .collect();
        let mut x = Tensor::cat(stack, 1); // [N, K, S, D]
        let mut fresh: Vec<FrameStates> = (0..kn)
            .map(|_| FrameStates {
                raw: Vec::new(),
                k: Vec::new(),
                v: Vec::new(),
            })
            .collect();
        for (i, l) in siglip.layers.iter().enumerate().take(last + 1).skip(first) {
            if self.cfg.is_temporal(i) {
                for (j, f) in fresh.iter_mut().enumerate() {
                    let xj = x.clone().narrow(1, j, 1).reshape([n, s, d]);
                    let (k, v) = block_kv(l, xj.clone());
                    f.raw.push(xj);
                    f.k.push(k);
                    f.v.push(v);
                }
                if i == last {
                    break;
                }
                x = temporal_full(l, x, &self.cfg);
            }
            x = mlp(l, spatial(l, x.reshape([n * kn, s, d]))).reshape([n, kn, s, d]);
        }
        self.frames = fresh;
    }

    fn rebuild(&mut self) {
        self.generation += 1;
        self.past.clear();
        if self.frames.is_empty() {
            return;
        }
        for b in 0..self.cfg.temporal_layers.len() {
            let k: Vec<Tensor<4>> = self
                .frames
                .iter()
                .map(|f| f.k[b].clone().unsqueeze_dim::<4>(1))
                .collect();
            let v: Vec<Tensor<4>> = self
                .frames
                .iter()
                .map(|f| f.v[b].clone().unsqueeze_dim::<4>(1))
                .collect();
            self.past.push(PastKv {
                k: Tensor::cat(k, 1),
                v: Tensor::cat(v, 1),
            });
        }
    }
}
