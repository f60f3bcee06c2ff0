//! Training data: the weighted mixture of labeled datasets, with held-out episodes removed from
//! the sampler, turned into model inputs through [`Preprocess`].

use std::sync::mpsc;
use std::sync::Arc;

use anyhow::{anyhow, bail, ensure, Context, Result};

use super::config::Resolved;
use crate::dataset::Dataset;
use crate::policy::net::HostInputs;
use crate::policy::preprocess::{Norm, Preprocess, PromptInfo, SampleIn};
use crate::samples::rng::unit_f64;
use crate::samples::{plan_at, plan_draw, Batch, Loader, SampleIndex, SamplePlan, SamplesConfig};

pub struct Source {
    pub name: String,
    pub index: Arc<SampleIndex>,
    pub loader: Arc<Loader>,
    pub weight: f64,
    /// Episodes kept out of the sampler.
    pub holdout: Vec<usize>,
}

pub struct Mixture {
    pub sources: Vec<Source>,
    cumulative: Vec<f64>,
    pub cfg: SamplesConfig,
}

/// A loaded batch: the plans (with their source) and the pixels, per source part.
pub struct MixedBatch {
    pub number: u64,
    /// (source, index of the sample in its part's batch)
    pub order: Vec<(usize, usize)>,
    pub parts: Vec<Option<Batch>>,
}

impl MixedBatch {
    pub fn len(&self) -> usize {
        self.order.len()
    }
    pub fn is_empty(&self) -> bool {
        self.order.is_empty()
    }
    pub fn plan(&self, i: usize) -> (usize, &SamplePlan) {
        let (s, j) = self.order[i];
        (
            s,
            &self.parts[s]
                .as_ref()
                .expect("part of an ordered sample")
                .plans[j],
        )
    }
    pub fn skipped_frames(&self) -> usize {
        self.parts.iter().flatten().map(|b| b.skipped_frames).sum()
    }
}

/// Zeroes the sampling weight of `holdout` episodes (they stay in the index for scoring).
fn without_episodes(mut index: SampleIndex, holdout: &[usize]) -> Result<SampleIndex> {
    for &e in holdout {
        ensure!(
            e < index.episodes.len(),
            "{}: held-out episode {e} does not exist ({} episodes)",
            index.root.display(),
            index.episodes.len()
        );
    }
    let mut acc = 0.0;
    let mut cum = Vec::with_capacity(index.cumulative.len());
    for (e, ep) in index.episodes.iter().enumerate() {
        for f in 0..ep.len {
            if !holdout.contains(&e) {
                acc += index.weight(index.offsets[e] + f);
            }
            cum.push(acc);
        }
    }
    ensure!(
        acc > 0.0,
        "{}: every episode is held out; nothing is left to train on",
        index.root.display()
    );
    index.cumulative = cum;
    Ok(index)
}

impl Mixture {
    pub fn open(res: &Resolved) -> Result<Mixture> {
        let mut sources = Vec::new();
        for d in &res.cfg.datasets {
            let root = super::config::resolve_path(&d.path, Some(&res.path));
            if !root.is_dir() {
                bail!("{}: dataset {} does not exist: label it first (`unimem label --task {} --dataset RAW --out {}`)", res.path.display(), root.display(), res.cfg.task, root.display());
            }
            let ds = Dataset::open(&root)?;
            let index = SampleIndex::load(&ds, &res.samples)
                .with_context(|| format!("{}: dataset {}", res.path.display(), root.display()))?;
            let index = Arc::new(without_episodes(index, &res.cfg.eval.holdout_episodes)?);
            let loader = Arc::new(Loader::new(
                index.clone(),
                res.samples.clone(),
                res.samples.loader.threads,
                false,
            )?);
            let name = root
                .file_name()
                .map(|s| s.to_string_lossy().to_string())
                .unwrap_or_default();
            sources.push(Source {
                name,
                index,
                loader,
                weight: d.weight,
                holdout: res.cfg.eval.holdout_episodes.clone(),
            });
        }
        let (sd, ad) = (sources[0].index.state_dim, sources[0].index.action_dim);
        for s in &sources[1..] {
            // One model serves one History format: mixing formats would train on strings the
            // runtime never renders.
            ensure!(
                s.index.history_format == sources[0].index.history_format,
                "dataset {}: its History format {:?} differs from {}'s {:?} (label both with tasks of the same `history:` settings)",
                s.name,
                s.index.history_format,
                sources[0].name,
                sources[0].index.history_format
            );
            ensure!(
                s.index.state_dim == sd && s.index.action_dim == ad,
                "dataset {}: state/action widths {}/{} differ from {}'s {sd}/{ad}",
                s.name,
                s.index.state_dim,
                s.index.action_dim,
                sources[0].name
            );
        }
        let mut cumulative = Vec::new();
        let mut acc = 0.0;
        for s in &sources {
            acc += s.weight;
            cumulative.push(acc);
        }
        Ok(Mixture {
            sources,
            cumulative,
            cfg: res.samples.clone(),
        })
    }

    pub fn state_dim(&self) -> usize {
        self.sources[0].index.state_dim
    }

    pub fn action_dim(&self) -> usize {
        self.sources[0].index.action_dim
    }

    pub fn max_cameras(&self) -> usize {
        self.sources
            .iter()
            .map(|s| s.index.cameras.len())
            .max()
            .unwrap_or(0)
    }

    /// Norm stats over the training (not held-out) frames of every source.
    pub fn norm(&self) -> Result<Norm> {
        let (mut st, mut ac) = (Vec::new(), Vec::new());
        for s in &self.sources {
            for (e, ep) in s.index.episodes.iter().enumerate() {
                if !s.holdout.contains(&e) {
                    st.extend_from_slice(&ep.state);
                    ac.extend_from_slice(&ep.actions);
                }
            }
        }
        Norm::from_rows(&st, self.state_dim(), &ac, self.action_dim())
    }

    /// The plans of batch `number` (pure function of the seed and the number).
    pub fn plans(&self, number: u64) -> Vec<(usize, SamplePlan)> {
        let b = self.cfg.loader.batch_size as u64;
        let total = *self.cumulative.last().unwrap_or(&1.0);
        (0..b)
            .map(|j| {
                let draw = number * b + j;
                let u = unit_f64(self.cfg.seed, draw, 7) * total;
                let s = self
                    .cumulative
                    .partition_point(|&c| c <= u)
                    .min(self.sources.len() - 1);
                (s, plan_draw(&self.sources[s].index, &self.cfg, draw))
            })
            .collect()
    }

    pub fn load(&self, number: u64, plans: Vec<(usize, SamplePlan)>) -> Result<MixedBatch> {
        let mut per: Vec<Vec<SamplePlan>> = vec![Vec::new(); self.sources.len()];
        let mut order = Vec::with_capacity(plans.len());
        for (s, p) in plans {
            order.push((s, per[s].len()));
            per[s].push(p);
        }
        let mut parts = Vec::with_capacity(per.len());
        for (s, ps) in per.into_iter().enumerate() {
            if ps.is_empty() {
                parts.push(None);
            } else {
                let b = self.sources[s]
                    .loader
                    .load(ps)
                    .with_context(|| format!("batch {number}, dataset {}", self.sources[s].name))?;
                parts.push(Some(b));
            }
        }
        Ok(MixedBatch {
            number,
            order,
            parts,
        })
    }

    pub fn batch(&self, number: u64) -> Result<MixedBatch> {
        self.load(number, self.plans(number))
    }

    /// Plans scoring every `stride`-th frame of episode `e` of source `s` (no dropout, no shift).
    pub fn eval_plans(&self, s: usize, e: usize, stride: usize) -> Vec<SamplePlan> {
        let mut cfg = self.cfg.clone();
        cfg.text_dropout = 0.0;
        cfg.keyframe_dropout = 0.0;
        cfg.shift_px = 0;
        let idx = &self.sources[s].index;
        (0..idx.episodes[e].len)
            .step_by(stride)
            .map(|t| plan_at(idx, &cfg, e, t, t as u64))
            .collect()
    }
}

/// Model inputs of a mixed batch, plus the normalised action targets and labels.
pub struct Prepared {
    pub inputs: HostInputs,
    pub actions: Vec<f32>,
    pub labels: Vec<i64>,
    pub prompt: PromptInfo,
}

pub fn prepare(pre: &Preprocess, batch: &MixedBatch) -> Result<Prepared> {
    let mut samples = Vec::with_capacity(batch.len());
    let mut actions = Vec::new();
    let mut labels = Vec::with_capacity(batch.len());
    for i in 0..batch.len() {
        let (s, j) = batch.order[i];
        let part = batch.parts[s]
            .as_ref()
            .ok_or_else(|| anyhow!("batch {}: missing part {s}", batch.number))?;
        let p = &part.plans[j];
        let images = (0..part.cameras)
            .map(|c| (0..part.slots).map(|t| part.image(j, c, t)).collect())
            .collect();
        samples.push(SampleIn {
            images,
            task: &p.task,
            history: p.history.as_deref(),
            state: &p.state,
        });
        actions.extend(pre.normalize_actions(&p.actions).with_context(|| {
            format!(
                "batch {}, episode {} frame {}",
                batch.number, p.episode, p.t
            )
        })?);
        labels.push(p.label);
    }
    let (inputs, prompt) = pre
        .inputs(&samples)
        .with_context(|| format!("batch {}", batch.number))?;
    Ok(Prepared {
        inputs,
        actions,
        labels,
        prompt,
    })
}

/// Loads batches `first..` on a background thread, `depth` ahead.
pub struct Prefetch {
    rx: Option<mpsc::Receiver<Result<MixedBatch>>>,
    handle: Option<std::thread::JoinHandle<()>>,
}

impl Prefetch {
    pub fn start(mix: Arc<Mixture>, first: u64, last: u64, depth: usize) -> Prefetch {
        let (tx, rx) = mpsc::sync_channel(depth.max(1));
        let handle = std::thread::spawn(move || {
            for n in first..last {
                let b = mix.batch(n);
                let stop = b.is_err();
                if tx.send(b).is_err() || stop {
                    return;
                }
            }
        });
        Prefetch {
            rx: Some(rx),
            handle: Some(handle),
        }
    }

    pub fn recv(&mut self) -> Result<MixedBatch> {
        match self.rx.as_ref().map(|r| r.recv()) {
            Some(Ok(b)) => b,
            _ => Err(anyhow!("the data loader stopped")),
        }
    }
}

impl Drop for Prefetch {
    fn drop(&mut self) {
        self.rx.take();
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}
