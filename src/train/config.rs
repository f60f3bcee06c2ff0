//! The one YAML file of a training run (configs/*.yaml; keys in docs/training.md).

use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, ensure, Context, Result};
use serde::{Deserialize, Serialize};

use crate::model::event_head::{EventHeadConfig, EventLossConfig};
use crate::model::lora::LoraConfig;
use crate::model::video::{TemporalAttn, TemporalPe, VideoConfig};
use crate::model::Pi05Config;
use crate::samples::SamplesConfig;

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct DatasetEntry {
    /// A labeled LeRobot dataset (written by `unimem label`).
    pub path: PathBuf,
    /// Mixing weight: the share of samples drawn from this dataset is weight / Σ weights.
    #[serde(default = "one")]
    pub weight: f64,
}

fn one() -> f64 {
    1.0
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct VideoSection {
    /// 0-based SigLIP layers with a temporal block; default every `temporal_every`-th layer.
    #[serde(default)]
    pub temporal_layers: Option<Vec<usize>>,
    #[serde(default = "four")]
    pub temporal_every: usize,
    #[serde(default = "default_pe")]
    pub pe: TemporalPe,
    #[serde(default = "default_attn")]
    pub attn: TemporalAttn,
}

fn four() -> usize {
    4
}
fn default_pe() -> TemporalPe {
    TemporalPe::RelativeKv
}
fn default_attn() -> TemporalAttn {
    TemporalAttn::Delta
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct HeadSection {
    #[serde(default = "head_hidden")]
    pub hidden: usize,
    #[serde(default = "head_dropout")]
    pub dropout: f64,
}

fn head_hidden() -> usize {
    512
}
fn head_dropout() -> f64 {
    0.1
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ModelSection {
    /// `tiny`, `mid`, `pi05_base`, `pi05_libero`, or a pi0.5 JSON config file.
    pub preset: String,
    #[serde(default)]
    pub max_token_len: Option<usize>,
    #[serde(default)]
    pub action_horizon: Option<usize>,
    /// Set the Gemma vocabulary to the tokenizer's size (tiny models on a real tokenizer).
    #[serde(default)]
    pub vocab_from_tokenizer: bool,
    pub tokenizer: PathBuf,
    /// Base weights (openpi keys, safetensors); `null` = random init from `init_seed`.
    #[serde(default)]
    pub base_checkpoint: Option<PathBuf>,
    #[serde(default)]
    pub init_seed: u64,
    /// Keyframe video encoder; `null` = plain SigLIP per frame (needs one slot per camera).
    #[serde(default)]
    pub video: Option<VideoSection>,
    #[serde(default = "default_head")]
    pub event_head: HeadSection,
}

fn default_head() -> HeadSection {
    HeadSection {
        hidden: head_hidden(),
        dropout: head_dropout(),
    }
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct OptimConfig {
    pub peak_lr: f64,
    pub warmup_steps: u64,
    pub decay_steps: u64,
    pub end_lr: f64,
    #[serde(default = "b1")]
    pub b1: f64,
    #[serde(default = "b2")]
    pub b2: f64,
    #[serde(default = "eps")]
    pub eps: f64,
    #[serde(default = "wd")]
    pub weight_decay: f64,
    /// Global-norm gradient clip; 0 = off.
    #[serde(default = "clip")]
    pub clip_norm: f64,
    /// The event head's learning rate is `lr × head_lr_multiplier`.
    #[serde(default = "one")]
    pub head_lr_multiplier: f64,
}

fn b1() -> f64 {
    0.9
}
fn b2() -> f64 {
    0.95
}
fn eps() -> f64 {
    1e-8
}
fn wd() -> f64 {
    1e-10
}
fn clip() -> f64 {
    1.0
}

impl Default for OptimConfig {
    /// The reference (losterberg3/unimem-vla-openpi src/openpi/training/config.py): warmup 1k, peak 2.5e-5, cosine to 2.5e-6 over 30k.
    fn default() -> Self {
        Self {
            peak_lr: 2.5e-5,
            warmup_steps: 1000,
            decay_steps: 30_000,
            end_lr: 2.5e-6,
            b1: b1(),
            b2: b2(),
            eps: eps(),
            weight_decay: wd(),
            clip_norm: clip(),
            head_lr_multiplier: 1.0,
        }
    }
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CheckpointSection {
    /// Save every N optimizer steps (and at the end); 0 = only at the end.
    pub interval: u64,
    /// Keep the newest N checkpoints (0 = all) ...
    #[serde(default)]
    pub keep: usize,
    /// ... plus every checkpoint whose step is a multiple of this (0 = none).
    #[serde(default)]
    pub keep_every: u64,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct EvalSection {
    /// Evaluate every N steps (and at the end); 0 = only at the end.
    pub interval: u64,
    /// Episodes (per dataset, by index) kept out of training and scored.
    #[serde(default)]
    pub holdout_episodes: Vec<usize>,
    /// Score every `stride`-th frame of an episode.
    #[serde(default = "eval_stride")]
    pub stride: usize,
    /// Also score this many training episodes (the first ones), to compare fit and held-out.
    #[serde(default)]
    pub train_episodes: usize,
    /// Batch size of the scoring passes.
    #[serde(default = "eval_batch")]
    pub batch_size: usize,
}

fn eval_stride() -> usize {
    4
}
fn eval_batch() -> usize {
    16
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// Where checkpoints, metrics.jsonl and plots go (relative paths: to the working directory).
    pub run_dir: PathBuf,
    pub seed: u64,
    pub datasets: Vec<DatasetEntry>,
    /// The task file (tasks/<task>.yaml) that gives the event vocabulary.
    pub task: String,
    /// Sample settings (the keys of configs/samples/*.yaml); `from: FILE` starts from a file and
    /// the other keys override it.
    pub samples: serde_norway::Value,
    pub model: ModelSection,
    /// `null` = full fine-tune (every parameter trains).
    pub lora: Option<LoraConfig>,
    #[serde(default)]
    pub loss: EventLossConfig,
    #[serde(default)]
    pub optim: OptimConfig,
    pub batch_size: usize,
    #[serde(default = "one_u")]
    pub grad_accum: usize,
    pub steps: u64,
    /// Flow-matching draws (noise, time) per sample and step. 1 is the reference's single draw in
    /// one joint pass; N > 1 runs the prefix once and the action expert N times on its KV cache,
    /// averaging the flow loss: a lower-variance action gradient for the price of expert passes.
    #[serde(default = "one_u")]
    pub flow_samples: usize,
    pub checkpoint: CheckpointSection,
    pub eval: EvalSection,
    /// Recompute activations in the backward pass instead of keeping them (less memory).
    #[serde(default)]
    pub gradient_checkpointing: bool,
    /// Stop when the loss is NaN/inf (otherwise warn and skip the update).
    #[serde(default = "yes")]
    pub stop_on_nan: bool,
    /// Decode threads of the loader (0 = one per core).
    #[serde(default)]
    pub loader_threads: usize,
}

fn one_u() -> usize {
    1
}
fn yes() -> bool {
    true
}

/// A loaded config with everything resolved: sample settings, model config, file paths.
#[derive(Clone, Debug)]
pub struct Resolved {
    pub cfg: TrainConfig,
    pub path: PathBuf,
    /// The YAML text as read (stored in checkpoints and bundles).
    pub text: String,
    pub samples: SamplesConfig,
    pub model: Pi05Config,
    pub video: Option<VideoConfig>,
    pub head: EventHeadConfig,
    /// (id, name, phrase) of the task's events, by id.
    pub vocabulary: Vec<(i64, String, String)>,
    pub tokenizer: PathBuf,
    /// Every file or folder the config named, as resolved (`key`, path), so a run can say which
    /// ones it used.
    pub files: Vec<(String, PathBuf)>,
}

/// Merges `over` into `base` (maps key by key, anything else replaced).
fn merge(base: &mut serde_norway::Value, over: serde_norway::Value) {
    use serde_norway::Value;
    match (base, over) {
        (Value::Mapping(b), Value::Mapping(o)) => {
            for (k, v) in o {
                match b.get_mut(&k) {
                    Some(slot) => merge(slot, v),
                    None => {
                        b.insert(k, v);
                    }
                }
            }
        }
        (b, o) => *b = o,
    }
}

/// Resolves a path a config names: absolute as is; else against the working directory, then
/// against the folder of the config file `config`. Never against the folder the binary was built
/// from, which would make a binary from one clone read another clone's files. A path found in
/// neither place comes back relative to the working directory, for the caller's error message.
pub fn resolve_path(p: &Path, config: Option<&Path>) -> PathBuf {
    if p.is_absolute() || p.exists() {
        return p.to_path_buf();
    }
    if let Some(dir) = config.and_then(Path::parent) {
        let beside = dir.join(p);
        if beside.exists() {
            return beside;
        }
    }
    p.to_path_buf()
}

impl TrainConfig {
    pub fn load(path: &Path) -> Result<Resolved> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("{}: cannot read the training config", path.display()))?;
        Self::parse(&text, path)
    }

    pub fn parse(text: &str, path: &Path) -> Result<Resolved> {
        let cfg: TrainConfig =
            serde_norway::from_str(text).map_err(|e| anyhow!("{}: {e}", path.display()))?;
        let at = |what: &str| format!("{}: {what}", path.display());
        ensure!(
            !cfg.datasets.is_empty(),
            "{}",
            at("`datasets` is empty: name at least one labeled dataset")
        );
        for (i, d) in cfg.datasets.iter().enumerate() {
            ensure!(
                d.weight > 0.0 && d.weight.is_finite(),
                "{}",
                at(&format!(
                    "datasets[{i}].weight must be > 0, got {}",
                    d.weight
                ))
            );
        }
        ensure!(cfg.batch_size > 0, "{}", at("batch_size must be >= 1"));
        ensure!(cfg.grad_accum > 0, "{}", at("grad_accum must be >= 1"));
        ensure!(
            (1..=64).contains(&cfg.flow_samples),
            "{}",
            at(&format!(
                "flow_samples is {}; it must be 1..=64",
                cfg.flow_samples
            ))
        );
        ensure!(cfg.steps > 0, "{}", at("steps must be >= 1"));
        ensure!(
            cfg.eval.stride > 0 && cfg.eval.batch_size > 0,
            "{}",
            at("eval.stride and eval.batch_size must be >= 1")
        );
        let o = &cfg.optim;
        ensure!(
            o.peak_lr > 0.0 && o.end_lr >= 0.0,
            "{}",
            at("optim: peak_lr must be > 0 and end_lr >= 0")
        );
        ensure!(
            o.decay_steps >= o.warmup_steps,
            "{}",
            at(&format!(
                "optim: decay_steps ({}) must be >= warmup_steps ({})",
                o.decay_steps, o.warmup_steps
            ))
        );
        ensure!(
            (0.0..1.0).contains(&o.b1) && (0.0..1.0).contains(&o.b2),
            "{}",
            at("optim: b1 and b2 must be in [0, 1)")
        );
        ensure!(
            o.clip_norm >= 0.0 && o.head_lr_multiplier >= 0.0,
            "{}",
            at("optim: clip_norm and head_lr_multiplier must be >= 0")
        );

        let mut files: Vec<(String, PathBuf)> = cfg
            .datasets
            .iter()
            .enumerate()
            .map(|(i, d)| (format!("datasets[{i}]"), resolve_path(&d.path, Some(path))))
            .collect();
        // sample settings: `from:` file, then the overrides
        let mut samples_v = cfg.samples.clone();
        let mut origin = format!("{} (samples:)", path.display());
        if let Some(from) = samples_v
            .get("from")
            .and_then(|v| v.as_str())
            .map(PathBuf::from)
        {
            let file = resolve_path(&from, Some(path));
            files.push(("samples.from".to_string(), file.clone()));
            let base_text = std::fs::read_to_string(&file).with_context(|| {
                format!(
                    "{}: samples.from: cannot read {}",
                    path.display(),
                    file.display()
                )
            })?;
            let mut base: serde_norway::Value = serde_norway::from_str(&base_text)
                .map_err(|e| anyhow!("{}: {e}", file.display()))?;
            if let serde_norway::Value::Mapping(m) = &mut samples_v {
                m.remove("from");
            }
            merge(&mut base, samples_v);
            samples_v = base;
            origin = format!(
                "{} (samples: from {} + overrides)",
                path.display(),
                file.display()
            );
        }
        if let serde_norway::Value::Mapping(m) = &mut samples_v {
            m.insert("task".into(), cfg.task.clone().into());
            m.insert("seed".into(), serde_norway::Value::Number(cfg.seed.into()));
        }
        let stext = serde_norway::to_string(&samples_v)?;
        let mut samples =
            SamplesConfig::parse(&stext, Path::new(&origin)).map_err(|e| anyhow!("{e}"))?;
        samples.loader.batch_size = cfg.batch_size;
        if cfg.loader_threads > 0 {
            samples.loader.threads = cfg.loader_threads;
        }

        // task vocabulary
        let tdir = crate::util::repo_dir("tasks");
        let task = crate::label::load_task(&tdir, &cfg.task)
            .with_context(|| format!("{}: task {:?}", path.display(), cfg.task))?;
        let mut vocabulary: Vec<(i64, String, String)> = task
            .events
            .values()
            .map(|e| (e.id, e.name.clone(), e.phrase.clone()))
            .collect();
        vocabulary.sort();
        let v2: Vec<(String, i64)> = vocabulary.iter().map(|(i, n, _)| (n.clone(), *i)).collect();
        samples
            .check_events(&v2, &task.path.display().to_string())
            .map_err(|e| anyhow!("{e}"))?;
        ensure!(
            !vocabulary.is_empty(),
            "{}: the task has no events",
            task.path.display()
        );
        for (id, name, _) in &vocabulary {
            ensure!(
                (0..64).contains(id),
                "{}: event {name:?} has id {id}; the event head needs ids in 0..64",
                task.path.display()
            );
        }
        // The head has one output per id up to the largest (LIBERO tasks share an 11-id vocabulary).
        let num_events = vocabulary
            .iter()
            .map(|(i, _, _)| *i as usize + 1)
            .max()
            .unwrap_or(0);

        // model
        let tokenizer = resolve_path(&cfg.model.tokenizer, Some(path));
        files.push(("task".to_string(), task.path.clone()));
        files.push(("model.tokenizer".to_string(), tokenizer.clone()));
        ensure!(
            tokenizer.is_file(),
            "{}",
            at(&format!(
                "model.tokenizer: no tokenizer.json at {}",
                tokenizer.display()
            ))
        );
        let mut model = Pi05Config::load(
            &resolve_path(Path::new(&cfg.model.preset), Some(path)).to_string_lossy(),
        )
        .or_else(|_| Pi05Config::load(&cfg.model.preset))
        .with_context(|| at("model.preset"))?;
        if let Some(n) = cfg.model.max_token_len {
            model.max_token_len = n;
        }
        if let Some(h) = cfg.model.action_horizon {
            model.action_horizon = h;
        }
        if cfg.model.vocab_from_tokenizer {
            let tok = tokenizers::Tokenizer::from_file(&tokenizer)
                .map_err(|e| anyhow!("{}: {e}", tokenizer.display()))?;
            model.gemma.vocab = tok.get_vocab_size(true);
        }
        model.validate().with_context(|| at("model"))?;
        let size = model.siglip.image_size as u32;
        if samples.image_size != [size, size] {
            bail!("{}", at(&format!("samples.image_size is {:?} but the model takes {size}x{size} images; set samples.image_size: [{size}, {size}]", samples.image_size)));
        }
        if samples.action_horizon != model.action_horizon {
            bail!("{}", at(&format!("samples.action_horizon ({}) differs from the model's action horizon ({}); set one of them", samples.action_horizon, model.action_horizon)));
        }
        let video = match &cfg.model.video {
            None => None,
            Some(v) => {
                let depth = model.siglip.depth;
                let layers = v
                    .temporal_layers
                    .clone()
                    .unwrap_or_else(|| VideoConfig::every(v.temporal_every, depth));
                let vc = VideoConfig {
                    temporal_layers: layers,
                    pe: v.pe,
                    attn: v.attn,
                    pe_base: 10_000.0,
                };
                vc.validate(depth).with_context(|| at("model.video"))?;
                Some(vc)
            }
        };
        if video.is_none() && samples.frames_per_camera() > 1 {
            bail!("{}", at(&format!("mode {} gives {} frames per camera but model.video is null (plain SigLIP takes one frame); add `video: {{}}` to model", samples.mode, samples.frames_per_camera())));
        }
        let head = EventHeadConfig {
            hidden: cfg.model.event_head.hidden,
            dropout: cfg.model.event_head.dropout,
            ..EventHeadConfig::reference(model.gemma.width, num_events)
        };
        head.validate().with_context(|| at("model.event_head"))?;
        if let Some(l) = &cfg.lora {
            l.validate().with_context(|| at("lora"))?;
        }
        Ok(Resolved {
            cfg,
            path: path.to_path_buf(),
            text: text.to_string(),
            samples,
            model,
            video,
            head,
            vocabulary,
            tokenizer,
            files,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paths_resolve_against_the_working_directory_then_the_config_folder() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = dir.path().join("sub/run.yaml");
        std::fs::create_dir_all(cfg.parent().unwrap()).unwrap();
        std::fs::write(dir.path().join("sub/tok.json"), "{}").unwrap();
        // Beside the config file.
        assert_eq!(
            resolve_path(Path::new("tok.json"), Some(&cfg)),
            dir.path().join("sub/tok.json")
        );
        // The working directory (tests run in the repository root) wins where both exist.
        assert_eq!(
            resolve_path(Path::new("configs/tiny-cpu.yaml"), Some(&cfg)),
            PathBuf::from("configs/tiny-cpu.yaml")
        );
        // Found nowhere: the path as given, for the caller's error; never the build clone's copy.
        assert_eq!(
            resolve_path(Path::new("nowhere/tok.json"), Some(&cfg)),
            PathBuf::from("nowhere/tok.json")
        );
        assert_eq!(
            resolve_path(Path::new("tok.json"), None),
            PathBuf::from("tok.json")
        );
    }

    #[test]
    fn a_config_lists_the_files_it_resolved() {
        let p = Path::new("configs/tiny-cpu.yaml");
        let text = std::fs::read_to_string(p).unwrap();
        let res = TrainConfig::parse(&text, p).unwrap();
        let get = |k: &str| {
            res.files
                .iter()
                .find(|(key, _)| key == k)
                .map(|(_, f)| f.clone())
        };
        assert_eq!(
            get("model.tokenizer"),
            Some(PathBuf::from(
                "configs/tokenizers/unimem-tasks.tokenizer.json"
            ))
        );
        assert_eq!(
            get("samples.from"),
            Some(PathBuf::from("configs/samples/TapScoopPour.yaml"))
        );
        assert_eq!(get("task"), Some(PathBuf::from("tasks/TapScoopPour.yaml")));
        assert_eq!(
            get("datasets[0]"),
            Some(PathBuf::from("out/labeled/xarm_tapscooppour_v21"))
        );
    }
}
