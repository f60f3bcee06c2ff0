//! Host-side model inputs: u8 frames -> [-1, 1], quantile-normalised state in the prompt with the
//! History, actions normalised and padded to the model's width. Training, evaluation, export
//! checks and the runtime all go through this one path.

use anyhow::{ensure, Result};
use serde::{Deserialize, Serialize};

use super::net::HostInputs;
use crate::model::memory_prompt::build_memory_prompt;
use crate::model::normalize::{pad_to, quantile_normalize, quantile_unnormalize, Quantiles};
use crate::model::prompt::PromptBuilder;

/// q01/q99 of state and actions (openpi's quantile normalisation).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Norm {
    pub state: Quantiles,
    pub actions: Quantiles,
}

impl Norm {
    /// Exact q01/q99 per dimension of row-major `state` (`sd` wide) and `actions` (`ad` wide),
    /// with numpy's linear interpolation (the one `unimem stats` uses).
    pub fn from_rows(state: &[f32], sd: usize, actions: &[f32], ad: usize) -> Result<Norm> {
        let q = |v: &[f32], d: usize, what: &str| -> Result<Quantiles> {
            ensure!(
                d > 0 && !v.is_empty() && v.len().is_multiple_of(d),
                "{what}: {} values do not form rows of {d}",
                v.len()
            );
            let mut q01 = Vec::with_capacity(d);
            let mut q99 = Vec::with_capacity(d);
            for k in 0..d {
                let mut col: Vec<f64> = v.iter().skip(k).step_by(d).map(|&x| x as f64).collect();
                ensure!(
                    col.iter().all(|x| x.is_finite()),
                    "{what}: dimension {k} has NaN/inf values"
                );
                col.sort_unstable_by(f64::total_cmp);
                q01.push(crate::dataset::stats::quantile_sorted(&col, 0.01) as f32);
                q99.push(crate::dataset::stats::quantile_sorted(&col, 0.99) as f32);
            }
            Ok(Quantiles { q01, q99 })
        };
        Ok(Norm {
            state: q(state, sd, "state")?,
            actions: q(actions, ad, "actions")?,
        })
    }
}

/// One sample's raw inputs.
pub struct SampleIn<'a> {
    /// Per camera, per slot (oldest first, current last): `S×S×3` u8 RGB.
    pub images: Vec<Vec<&'a [u8]>>,
    pub task: &'a str,
    /// The full History string, or `None` for no History key (video baseline).
    pub history: Option<&'a str>,
    /// Raw (unnormalised) state.
    pub state: &'a [f32],
}

pub struct Preprocess {
    pub prompt: PromptBuilder,
    pub norm: Norm,
    pub num_cameras: usize,
    pub image_size: usize,
    pub action_dim: usize,
    pub action_horizon: usize,
}

/// Prompt statistics of a batch (truncation is worth a warning).
#[derive(Debug, Default, Clone, Copy)]
pub struct PromptInfo {
    pub truncated: usize,
    pub max_tokens: usize,
}

impl Preprocess {
    pub fn inputs(&self, samples: &[SampleIn]) -> Result<(HostInputs, PromptInfo)> {
        ensure!(!samples.is_empty(), "empty batch");
        let slots = samples[0].images.first().map_or(0, |c| c.len());
        ensure!(slots > 0, "a sample has no image slots");
        let (nc, s) = (self.num_cameras, self.image_size);
        let fb = s * s * 3;
        let mut frames = vec![0f32; samples.len() * nc * slots * fb];
        let mut image_masks = Vec::with_capacity(samples.len());
        let mut tokens = Vec::with_capacity(samples.len());
        let mut token_masks = Vec::with_capacity(samples.len());
        let mut info = PromptInfo::default();
        for (b, smp) in samples.iter().enumerate() {
            ensure!(
                smp.images.len() <= nc,
                "sample {b} has {} cameras, the model {nc}",
                smp.images.len()
            );
            let mut mask = vec![false; nc];
            for (cam, cs) in smp.images.iter().enumerate() {
                ensure!(
                    cs.len() == slots,
                    "sample {b}, camera {cam}: {} slots, expected {slots}",
                    cs.len()
                );
                mask[cam] = true;
                for (t, img) in cs.iter().enumerate() {
                    ensure!(
                        img.len() == fb,
                        "sample {b}, camera {cam}, slot {t}: {} bytes, expected {s}x{s}x3",
                        img.len()
                    );
                    // HWC u8 -> CHW [-1, 1]
                    let base = ((b * nc + cam) * slots + t) * fb;
                    for y in 0..s {
                        for x in 0..s {
                            let p = (y * s + x) * 3;
                            for c in 0..3 {
                                frames[base + c * s * s + y * s + x] =
                                    img[p + c] as f32 / 127.5 - 1.0;
                            }
                        }
                    }
                }
            }
            image_masks.push(mask);
            let st = self.normalize_state(smp.state)?;
            let p = build_memory_prompt(&self.prompt, smp.task, smp.history, &st)?;
            info.truncated += p.truncated as usize;
            info.max_tokens = info.max_tokens.max(p.mask.iter().filter(|&&m| m).count());
            tokens.push(p.ids);
            token_masks.push(p.mask);
        }
        Ok((
            HostInputs {
                frames,
                batch: samples.len(),
                slots,
                image_masks,
                tokens,
                token_masks,
            },
            info,
        ))
    }

    pub fn normalize_state(&self, state: &[f32]) -> Result<Vec<f32>> {
        let n = self.norm.state.q01.len();
        ensure!(
            state.len() == n,
            "state has {} dims, the norm stats {n}",
            state.len()
        );
        let v = quantile_normalize(state, &self.norm.state.q01, &self.norm.state.q99)?;
        Ok(v.into_iter().map(|x| x.clamp(-1.0, 1.0)).collect())
    }

    /// `H×real` raw actions -> `H×action_dim` normalised and zero-padded.
    pub fn normalize_actions(&self, raw: &[f32]) -> Result<Vec<f32>> {
        let real = self.norm.actions.q01.len();
        ensure!(
            raw.len() == self.action_horizon * real,
            "{} action values, expected {} steps x {real}",
            raw.len(),
            self.action_horizon
        );
        let mut out = Vec::with_capacity(self.action_horizon * self.action_dim);
        for row in raw.chunks(real) {
            let n = quantile_normalize(row, &self.norm.actions.q01, &self.norm.actions.q99)?;
            out.extend(pad_to(&n, self.action_dim)?);
        }
        Ok(out)
    }

    /// Inverse of [`Self::normalize_actions`] for one sample: `H×action_dim` -> `H×real`.
    pub fn unnormalize_actions(&self, norm: &[f32]) -> Result<Vec<f32>> {
        let real = self.norm.actions.q01.len();
        ensure!(
            norm.len() == self.action_horizon * self.action_dim,
            "{} values, expected {}x{}",
            norm.len(),
            self.action_horizon,
            self.action_dim
        );
        let mut out = Vec::with_capacity(self.action_horizon * real);
        for row in norm.chunks(self.action_dim) {
            out.extend(quantile_unnormalize(
                &row[..real],
                &self.norm.actions.q01,
                &self.norm.actions.q99,
            )?);
        }
        Ok(out)
    }
}
