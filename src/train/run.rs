//! The training loop: mixed batches -> joint loss (L_flow + λ·L_event) -> AdamW, with metrics,
//! checkpoints, evaluation and a resumable, bit-identical state.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, ensure, Context, Result};
use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde_json::json;

use super::checkpoint::{self, State};
use super::config::{Resolved, TrainConfig};
use super::data::{prepare, Mixture, Prefetch};
use super::eval::{evaluate, EventEval};
use super::optim::{load_trainable, trainable_values, AdamW, GradAccum};
use crate::model::flow::sample_noise;
use crate::model::infer::Rss;
use crate::model::prompt::PromptBuilder;
use crate::model::unimem::{joint_loss, joint_loss_cached};
use crate::policy::net::{Net, HEAD_PATH};
use crate::policy::preprocess::{Norm, Preprocess};
use crate::samples::rng::hash3;
use crate::util::hash::sha256_hex;
use crate::util::tensor_io::host_f32;

/// The event confidence threshold of the reference's runtime (strict `>`).
pub const EVENT_THRESHOLD: f32 = 0.8;

#[derive(Debug, Clone, Default)]
pub struct TrainOptions {
    /// A checkpoint folder, or a run folder (its newest checkpoint).
    pub resume: Option<PathBuf>,
    /// Override the config's number of steps.
    pub steps: Option<u64>,
    /// Stop (with a checkpoint) after this many steps of this invocation, as if interrupted.
    pub stop_after: Option<u64>,
    /// Start over in a run folder that already has checkpoints.
    pub overwrite: bool,
    pub quiet: bool,
    /// `cpu` (default) or `cuda:N`.
    pub device: Option<String>,
}

#[derive(Debug, Clone)]
pub struct Summary {
    pub run_dir: PathBuf,
    pub step: u64,
    pub first_losses: Vec<f64>,
    pub last_losses: Vec<f64>,
    pub evals: Vec<EventEval>,
    pub checkpoint: PathBuf,
    pub samples_per_s: f64,
    /// Peak bytes the device allocator held (GPU backends only).
    pub peak_device_bytes: Option<u64>,
    /// Data-parallel workers (devices).
    pub workers: usize,
}

pub fn scalar(t: Tensor<1>) -> f64 {
    t.into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .ok()
        .and_then(|v| v.first().copied())
        .unwrap_or(f32::NAN) as f64
}

/// The training device (`cpu`, or `cuda:N` in CUDA builds) with autodiff.
pub fn train_device_on(spec: &str, gradient_checkpointing: bool) -> Result<Device> {
    let d = crate::model::device::parse(spec)?.autodiff();
    Ok(if gradient_checkpointing {
        d.gradient_checkpointing()
    } else {
        d
    })
}

/// The CPU training device.
pub fn train_device(gradient_checkpointing: bool) -> Device {
    let d = Device::flex().autodiff();
    if gradient_checkpointing {
        d.gradient_checkpointing()
    } else {
        d
    }
}

/// Everything a run (or an export, or a report) rebuilds from the config and optional checkpoint.
pub struct Setup {
    pub res: Resolved,
    pub mix: Arc<Mixture>,
    pub pre: Preprocess,
    pub net: Net,
    pub opt: AdamW,
    pub step: u64,
    pub classes: Vec<String>,
    pub state: State,
    /// The device the network lives on (with autodiff while training).
    pub device: Device,
}

fn preprocess(res: &Resolved, norm: Norm) -> Result<Preprocess> {
    let prompt = PromptBuilder::from_file(&res.tokenizer, res.model.prompt_config())?;
    Ok(Preprocess {
        prompt,
        norm,
        num_cameras: res.model.num_cameras,
        image_size: res.model.siglip.image_size,
        action_dim: res.model.expert.action_dim,
        action_horizon: res.model.action_horizon,
    })
}

/// The network a config describes (base weights, LoRA, fresh head), with a checkpoint's
/// trainable values when given.
fn build_net(res: &Resolved, trained: Option<&checkpoint::Loaded>, device: &Device) -> Result<Net> {
    let c = &res.cfg;
    let base = c
        .model
        .base_checkpoint
        .as_ref()
        .map(|p| super::config::resolve_path(p, Some(&res.path)));
    let net = Net::build(
        &res.model,
        base.as_deref(),
        c.model.init_seed,
        c.lora.as_ref(),
        &res.head,
        hash3(c.seed, 0, 0x4ead),
        res.video.clone(),
        device,
    )?;
    match trained {
        Some(l) => load_trainable(
            net,
            &l.trainable,
            &l.dir.join(checkpoint::TRAINABLE).display().to_string(),
        ),
        None => Ok(net),
    }
}

pub fn setup(res: Resolved, resume: Option<&checkpoint::Loaded>, device: &Device) -> Result<Setup> {
    let mix = Arc::new(Mixture::open(&res)?);
    ensure!(
        mix.max_cameras() <= res.model.num_cameras,
        "{}: the datasets have {} cameras but the model has {} camera slots",
        res.path.display(),
        mix.max_cameras(),
        res.model.num_cameras
    );
    ensure!(
        mix.action_dim() <= res.model.expert.action_dim,
        "{}: actions have {} dims, more than the model's action_dim {}",
        res.path.display(),
        mix.action_dim(),
        res.model.expert.action_dim
    );
    let norm = match resume {
        Some(l) => l.state.norm.clone(),
        None => mix.norm()?,
    };
    let pre = preprocess(&res, norm.clone())?;
    let c = &res.cfg;
    let net = build_net(&res, resume, device)?;
    let mut opt = AdamW::new(c.optim.clone());
    let mut step = 0;
    if let Some(l) = resume {
        opt.load_state(&l.optimizer, l.state.step)
            .with_context(|| format!("{}", l.dir.join(checkpoint::OPTIMIZER).display()))?;
        step = l.state.step;
    }
    let mut classes: Vec<String> = (0..res.head.num_events as i64)
        .map(|k| {
            res.vocabulary
                .iter()
                .find(|(i, _, _)| *i == k)
                .map(|(_, n, _)| n.clone())
                .unwrap_or_else(|| format!("id{k}"))
        })
        .collect();
    classes.push("null".into());
    let first = &mix.sources[0].index;
    let state = State {
        format: checkpoint::FORMAT.into(),
        unimem_version: env!("CARGO_PKG_VERSION").into(),
        step,
        next_batch: step * c.grad_accum as u64,
        seed: c.seed,
        config_path: res.path.display().to_string(),
        config_text: res.text.clone(),
        config_sha256: sha256_hex(res.text.as_bytes()),
        norm,
        vocabulary: res.vocabulary.clone(),
        cameras: first.cameras.clone(),
        history: first.history_format.clone(),
        state_dim: mix.state_dim(),
        action_dim: mix.action_dim(),
        fps: first.fps,
        files: Default::default(),
    };
    Ok(Setup {
        res,
        mix,
        pre,
        net,
        opt,
        step,
        classes,
        state,
        device: device.clone(),
    })
}

/// A checkpoint's network and state without opening its datasets (export needs nothing else).
pub struct Trained {
    pub res: Resolved,
    pub net: Net,
    pub state: State,
    pub step: u64,
}

/// Rebuilds the network of checkpoint `dir` from its stored config and trainable values.
pub fn trained_from_checkpoint(dir: &Path, device: &Device) -> Result<Trained> {
    let l = checkpoint::load(dir)?;
    let res = TrainConfig::parse(&l.state.config_text, Path::new(&l.state.config_path))
        .with_context(|| format!("{}: the stored training config", dir.display()))?;
    let net = build_net(&res, Some(&l), device)?;
    Ok(Trained {
        res,
        net,
        step: l.state.step,
        state: l.state,
    })
}

/// One micro-batch's results (gradients kept apart so they merge in a fixed order).
struct Micro {
    loss: f64,
    flow: f64,
    event: f64,
    correct: usize,
    seen: usize,
    truncated: usize,
    samples: usize,
    grads: Option<GradAccum>,
    bad: Option<String>,
    /// Resident memory after the forward and after the backward pass.
    mem: Vec<(&'static str, Option<Rss>)>,
}

/// Forward + backward of batch `number` on `net` (which lives on `device`).
fn micro_step_on(
    s: &Setup,
    net: &Net,
    batch: &super::data::MixedBatch,
    number: u64,
    device: &Device,
    shape: &dyn Fn(usize) -> [usize; 3],
) -> Result<Micro> {
    let c = &s.res.cfg;
    let prep = prepare(&s.pre, batch)?;
    let b = batch.len();
    let mut rng = ChaCha8Rng::seed_from_u64(hash3(c.seed, number, 0x7e57));
    let t = s.res.model.flow.sample_time(&mut rng, b);
    let noise = sample_noise(&mut rng, shape(b), device);
    let actions = Tensor::<3>::from_data(TensorData::new(prep.actions.clone(), shape(b)), device);
    let prefix = net.prefix(&prep.inputs, device)?;
    let out = if c.flow_samples <= 1 {
        joint_loss(
            &net.pi05,
            &net.head,
            &prefix,
            actions,
            noise,
            &t,
            &prep.labels,
            &c.loss,
            Some(&mut rng),
        )?
    } else {
        // the first draw is the single-draw run's; the others come from their own stream, so
        // that the dropout draws below stay the same
        let mut extra = ChaCha8Rng::seed_from_u64(hash3(c.seed, number, 0xf10e));
        let (mut noises, mut ts) = (vec![noise], vec![t]);
        for _ in 1..c.flow_samples {
            ts.push(s.res.model.flow.sample_time(&mut extra, b));
            noises.push(sample_noise(&mut extra, shape(b), device));
        }
        joint_loss_cached(
            &net.pi05,
            &net.head,
            &prefix,
            actions,
            &noises,
            &ts,
            &prep.labels,
            &c.loss,
            Some(&mut rng),
        )?
    };
    let after_forward = Rss::now();
    let (l, f, e) = (
        scalar(out.total.clone()),
        scalar(out.flow.clone()),
        scalar(out.event.clone()),
    );
    // event accuracy of this micro-batch (argmax over all classes)
    let logits = host_f32(out.logits.clone(), "event logits")?;
    let nc = s.classes.len();
    let mut correct = 0;
    for (i, &lab) in prep.labels.iter().enumerate() {
        let row = &logits[i * nc..(i + 1) * nc];
        let pred = crate::util::argmax(row).unwrap_or(0);
        let truth = if lab < 0 { nc - 1 } else { lab as usize };
        correct += (pred == truth) as usize;
    }
    let mut m = Micro {
        loss: l,
        flow: f,
        event: e,
        correct,
        seen: b,
        truncated: prep.prompt.truncated,
        samples: b,
        grads: None,
        bad: None,
        mem: vec![("forward", after_forward)],
    };
    if !l.is_finite() {
        let where_: Vec<String> = (0..b)
            .map(|i| {
                let (src, p) = batch.plan(i);
                format!("{}:ep{}@{}", s.mix.sources[src].name, p.episode, p.t)
            })
            .collect();
        m.bad = Some(format!(
            "step {}: loss is {l} (flow {f}, event {e}) on batch {number} [{}]",
            number / c.grad_accum as u64 + 1,
            where_.join(", ")
        ));
        return Ok(m);
    }
    let grads = out.total.backward();
    m.mem.push(("backward", Rss::now()));
    let mut acc = GradAccum::default();
    acc.add(net, &grads);
    m.grads = Some(acc);
    Ok(m)
}

/// Loads a checkpoint and the config it was trained with (the text stored in it).
pub fn from_checkpoint(dir: &Path, device: &Device) -> Result<Setup> {
    let l = checkpoint::load(dir)?;
    let res = TrainConfig::parse(&l.state.config_text, Path::new(&l.state.config_path))
        .with_context(|| format!("{}: the stored training config", dir.display()))?;
    setup(res, Some(&l), device)
}

fn episodes_for_eval(mix: &Mixture, held_out: bool, train_n: usize) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    for (s, src) in mix.sources.iter().enumerate() {
        if held_out {
            out.extend(src.holdout.iter().map(|&e| (s, e)));
        } else {
            out.extend(
                (0..src.index.episodes.len())
                    .filter(|e| !src.holdout.contains(e))
                    .take(train_n)
                    .map(|e| (s, e)),
            );
        }
    }
    out
}

/// Scores the event head on the held-out episodes and the first training episodes.
pub fn run_evals(s: &Setup) -> Result<Vec<EventEval>> {
    let e = &s.res.cfg.eval;
    let net = s.net.valid();
    let device = s.device.clone().inner();
    let mut out = Vec::new();
    for (split, held) in [("held_out", true), ("train", false)] {
        let eps = episodes_for_eval(&s.mix, held, e.train_episodes);
        if eps.is_empty() {
            continue;
        }
        out.push(evaluate(
            &net,
            &s.pre,
            &s.mix,
            &eps,
            e.stride,
            e.batch_size,
            split,
            s.classes.clone(),
            EVENT_THRESHOLD,
            &device,
        )?);
    }
    Ok(out)
}

fn rewrite_metrics(path: &Path, keep_upto: u64) -> Result<()> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok(());
    };
    let mut kept = String::new();
    for line in text.lines() {
        let v: serde_json::Value = match serde_json::from_str(line) {
            Ok(v) => v,
            Err(_) => continue, // a torn last line from an interrupted run
        };
        if v["step"].as_u64().is_some_and(|s| s <= keep_upto) {
            kept.push_str(line);
            kept.push('\n');
        }
    }
    crate::util::atomic::write_file(path, kept.as_bytes())
}

fn progress(total: u64, start: u64, quiet: bool) -> indicatif::ProgressBar {
    let pb = indicatif::ProgressBar::new(total);
    if quiet {
        pb.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    pb.set_style(
        indicatif::ProgressStyle::with_template("train [{bar:24}] {pos}/{len} {msg} eta {eta}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    pb.set_position(start);
    pb
}

pub fn print_eval(e: &EventEval) {
    eprintln!(
        "eval {}: {} frames, accuracy {:.3} (majority {:.3}), balanced accuracy {:.3} (constant answer {:.3}), gated event recall {:.3}, false alarms {}",
        e.split, e.frames, e.accuracy, e.majority_accuracy, e.balanced_accuracy, e.majority_balanced_accuracy, e.gated_event_recall, e.gated_false_alarms
    );
    for c in &e.per_class {
        eprintln!(
            "  {:<16} support {:>5}  predicted {:>5}  precision {:.3}  recall {:.3}",
            c.name, c.support, c.predicted, c.precision, c.recall
        );
    }
    let n = e.classes.len();
    let null = n - 1;
    let missed: usize = (0..null).map(|k| e.confusion[k][null]).sum();
    let alarms: usize = (0..null).map(|k| e.confusion[null][k]).sum();
    eprintln!("  confusion with null: {missed} event frame(s) called null, {alarms} null frame(s) called an event");
    let a = &e.actions;
    let dims: Vec<String> = a.first_step_r2.iter().map(|r| format!("{r:.2}")).collect();
    eprintln!(
        "  actions: mse {:.4} against {:.4} for the mean chunk, R² {:.3}; first step R² per dim [{}]",
        a.mse,
        a.baseline_mse,
        a.r2,
        dims.join(", ")
    );
}

pub fn train(res: Resolved, opts: &TrainOptions) -> Result<Summary> {
    let names: Vec<String> = match &opts.device {
        Some(d) => d
            .split(',')
            .map(|x| x.trim().to_string())
            .filter(|x| !x.is_empty())
            .collect(),
        None => vec!["cpu".into()],
    };
    ensure!(!names.is_empty(), "no training device named");
    let device = train_device_on(&names[0], res.cfg.gradient_checkpointing)?;
    // data-parallel workers: device 0 holds the model and the optimizer, the others get replicas
    let workers: Vec<Device> = names
        .iter()
        .map(|n| train_device_on(n, res.cfg.gradient_checkpointing))
        .collect::<Result<_>>()?;
    let workers_n = workers.len();
    if workers_n > 1 && !res.cfg.grad_accum.is_multiple_of(workers_n) && !opts.quiet {
        eprintln!("note: grad_accum {} is not a multiple of the {workers_n} devices; some devices idle part of each step", res.cfg.grad_accum);
    }
    let loaded = match &opts.resume {
        Some(p) => Some(checkpoint::load(&checkpoint::resolve(p)?)?),
        None => None,
    };
    if let Some(l) = &loaded {
        let have = sha256_hex(res.text.as_bytes());
        if have != l.state.config_sha256 {
            bail!(
                "{}: the config differs from the one checkpoint {} was trained with ({}); resume with that config (omit --config to use the stored copy)",
                res.path.display(),
                l.dir.display(),
                l.state.config_path
            );
        }
    }
    let run_dir = res.cfg.run_dir.clone();
    if loaded.is_none() && !checkpoint::list(&run_dir)?.is_empty() {
        if !opts.overwrite {
            bail!("{} already has checkpoints: continue it with `--resume {}`, pass --overwrite to start over, or set another run_dir", run_dir.display(), run_dir.display());
        }
        std::fs::remove_dir_all(run_dir.join("checkpoints"))?;
    }
    std::fs::create_dir_all(&run_dir).with_context(|| format!("creating {}", run_dir.display()))?;
    let mut s = setup(res, loaded.as_ref(), &device)?;
    let c = s.res.cfg.clone();
    let total = opts.steps.unwrap_or(c.steps);
    ensure!(
        s.step < total,
        "the checkpoint is at step {} already (the run has {total} steps; raise --steps to go on)",
        s.step
    );
    let metrics_path = run_dir.join("metrics.jsonl");
    if loaded.is_some() {
        rewrite_metrics(&metrics_path, s.step)?;
    } else {
        std::fs::write(&metrics_path, b"")?;
    }
    let mut metrics = std::io::BufWriter::new(
        std::fs::OpenOptions::new()
            .append(true)
            .create(true)
            .open(&metrics_path)?,
    );
    let accum = c.grad_accum as u64;
    let end = match opts.stop_after {
        Some(n) => (s.step + n).min(total),
        None => total,
    };
    let mut prefetch = Prefetch::start(s.mix.clone(), s.step * accum, end * accum, 2);
    let pb = progress(total, s.step, opts.quiet);
    let t0 = Instant::now();
    let mut samples = 0usize;
    let mut first_losses = Vec::new();
    let mut last_losses = Vec::new();
    let mut recent: std::collections::VecDeque<f64> = Default::default();
    let mut best_avg = f64::INFINITY;
    let mut warned_divergence = 0u64;
    let mut evals = Vec::new();
    let mut last_ckpt = PathBuf::new();
    let mut peak: Option<u64> = None;
    let (horizon, adim) = (s.res.model.action_horizon, s.res.model.expert.action_dim);
    let shape = move |b: usize| [b, horizon, adim];
    // What the process holds at each stage of the first step: the model built, the forward
    // pass (activations kept for the backward), the backward (gradients), the optimizer
    // (its moments). Written to metrics.jsonl and printed, because memory is what decides
    // whether a configuration fits.
    let mut mem: Vec<(&'static str, Option<Rss>)> = vec![("setup", Rss::now())];
    let first_step = s.step;
    while s.step < end {
        let mut acc = GradAccum::default();
        let (mut loss_sum, mut flow_sum, mut event_sum) = (0.0, 0.0, 0.0);
        let (mut correct, mut seen, mut truncated) = (0usize, 0usize, 0usize);
        let mut bad: Option<String> = None;
        // this step's micro-batches, then one worker per device (replicas forked from device 0)
        let mut batches = Vec::with_capacity(accum as usize);
        for m in 0..accum {
            let number = s.step * accum + m;
            let batch = prefetch
                .recv()
                .with_context(|| format!("step {}: loading batch {number}", s.step + 1))?;
            batches.push((number, batch));
        }
        let outs: Vec<Micro> = if workers.len() == 1 {
            let mut v = Vec::with_capacity(batches.len());
            for (number, batch) in &batches {
                let o = micro_step_on(&s, &s.net, batch, *number, &device, &shape)?;
                let stop = o.bad.is_some();
                v.push(o);
                if stop {
                    break;
                }
            }
            v
        } else {
            let replicas: Vec<Net> = workers.iter().map(|d| s.net.clone().fork(d)).collect();
            let sref = &s;
            let results: Vec<Result<Vec<(usize, Micro)>>> = std::thread::scope(|scope| {
                let handles: Vec<_> = replicas
                    .iter()
                    .zip(&workers)
                    .enumerate()
                    .map(|(w, (net, dev))| {
                        let batches = &batches;
                        let shape = &shape;
                        scope.spawn(move || -> Result<Vec<(usize, Micro)>> {
                            let mut v = Vec::new();
                            for (m, (number, batch)) in
                                batches.iter().enumerate().skip(w).step_by(workers_n)
                            {
                                v.push((m, micro_step_on(sref, net, batch, *number, dev, shape)?));
                            }
                            Ok(v)
                        })
                    })
                    .collect();
                handles
                    .into_iter()
                    .map(|h| {
                        h.join()
                            .unwrap_or_else(|_| Err(anyhow::anyhow!("a training worker panicked")))
                    })
                    .collect()
            });
            let mut all = Vec::new();
            for r in results {
                all.extend(r?);
            }
            all.sort_by_key(|(m, _)| *m);
            let mut v: Vec<Micro> = Vec::new();
            for (_, o) in all {
                let stop = o.bad.is_some();
                v.push(o);
                if stop {
                    break;
                }
            }
            v
        };
        // merge in micro-batch order: the same float operations as one device with accumulation
        for o in outs {
            if s.step == first_step && mem.len() == 1 {
                mem.extend(o.mem.iter().copied());
            }
            if let Some(msg) = o.bad {
                bad = Some(msg);
                break;
            }
            if let Some(g) = o.grads {
                acc.merge(g, &device);
            }
            loss_sum += o.loss;
            flow_sum += o.flow;
            event_sum += o.event;
            correct += o.correct;
            seen += o.seen;
            truncated += o.truncated;
            samples += o.samples;
        }
        if let Some(msg) = bad {
            pb.suspend(|| eprintln!("warning: {msg}"));
            if c.stop_on_nan {
                bail!("{msg}; stopping (set stop_on_nan: false to skip such batches). The last checkpoint is {}", if last_ckpt.as_os_str().is_empty() { "none".into() } else { last_ckpt.display().to_string() });
            }
            writeln!(
                metrics,
                "{}",
                json!({"kind": "skipped", "step": s.step + 1, "reason": msg})
            )?;
            s.step += 1;
            s.opt.count += 1;
            pb.set_position(s.step);
            continue;
        }
        let (net, info) = s.opt.step(s.net, &acc, HEAD_PATH)?;
        s.net = net;
        if s.step == first_step {
            mem.push(("optimizer", Rss::now()));
            let shown: Vec<String> = mem
                .iter()
                .filter_map(|(k, r)| r.map(|r| format!("{k}: {r}")))
                .collect();
            if !shown.is_empty() && !opts.quiet {
                pb.suspend(|| eprintln!("memory at step {}: {}", s.step + 1, shown.join("; ")));
            }
            for (k, r) in mem.iter().filter_map(|(k, r)| r.map(|r| (k, r))) {
                writeln!(
                    metrics,
                    "{}",
                    json!({"kind": "memory", "step": s.step + 1, "stage": k, "rss_bytes": r.total,
                           "file_bytes": r.file, "anon_bytes": r.anon, "peak_bytes": r.peak})
                )?;
            }
        }
        if let Some(b) = crate::model::device::reserved_bytes(&device) {
            peak = Some(peak.unwrap_or(0).max(b));
        }
        s.step += 1;
        let n = accum as f64;
        let (loss, flow, event) = (loss_sum / n, flow_sum / n, event_sum / n);
        let acc_e = correct as f64 / seen.max(1) as f64;
        let elapsed = t0.elapsed().as_secs_f64();
        let sps = samples as f64 / elapsed.max(1e-9);
        writeln!(
            metrics,
            "{}",
            json!({"kind": "train", "step": s.step, "lr": info.lr, "loss": loss, "flow": flow, "event": event, "event_acc": acc_e,
                   "grad_norm": info.grad_norm, "clipped": info.clipped, "truncated_prompts": truncated, "samples_per_s": sps, "elapsed_s": elapsed})
        )?;
        if first_losses.len() < 10 {
            first_losses.push(loss);
        }
        last_losses.push(loss);
        if last_losses.len() > 10 {
            last_losses.remove(0);
        }
        recent.push_back(loss);
        if recent.len() > 20 {
            recent.pop_front();
        }
        if recent.len() == 20 {
            let avg = recent.iter().sum::<f64>() / 20.0;
            best_avg = best_avg.min(avg);
            if avg > 4.0 * best_avg && s.step >= warned_divergence + 100 {
                warned_divergence = s.step;
                pb.suspend(|| eprintln!("warning: step {}: the loss is diverging (20-step mean {avg:.4} vs best {best_avg:.4}; batch {}); consider a lower peak_lr", s.step, s.step * accum - 1));
            }
        }
        pb.set_position(s.step);
        pb.set_message(format!("loss {loss:.4} (flow {flow:.4} event {event:.4}) acc {acc_e:.2} lr {:.2e} {sps:.1} smp/s", info.lr));
        if truncated > 0 && s.step == 1 {
            pb.suspend(|| eprintln!("warning: {truncated} prompt(s) in the first batch were cut at max_token_len {}; raise model.max_token_len", s.res.model.max_token_len));
        }
        let at_end = s.step == end;
        if (c.checkpoint.interval > 0 && s.step % c.checkpoint.interval == 0) || at_end {
            metrics.flush()?;
            last_ckpt = save_checkpoint(&mut s, &run_dir)?;
            checkpoint::prune(&run_dir, c.checkpoint.keep, c.checkpoint.keep_every)?;
        }
        if (c.eval.interval > 0 && s.step % c.eval.interval == 0) || s.step == total {
            let ev = pb.suspend(|| run_evals(&s))?;
            for e in &ev {
                writeln!(
                    metrics,
                    "{}",
                    json!({"kind": "eval", "step": s.step, "eval": e})
                )?;
            }
            let dir = run_dir.join("eval");
            std::fs::create_dir_all(&dir)?;
            crate::util::atomic::write_file(
                &dir.join(format!("step_{:08}.json", s.step)),
                serde_json::to_string_pretty(&ev)?.as_bytes(),
            )?;
            evals = ev;
        }
    }
    metrics.flush()?;
    drop(metrics);
    pb.finish_and_clear();
    let sps = samples as f64 / t0.elapsed().as_secs_f64().max(1e-9);
    if s.step == total {
        super::report::write_curves(&run_dir)?;
    }
    Ok(Summary {
        run_dir,
        step: s.step,
        first_losses,
        last_losses,
        evals,
        checkpoint: last_ckpt,
        samples_per_s: sps,
        peak_device_bytes: peak,
        workers: workers_n,
    })
}

fn save_checkpoint(s: &mut Setup, run_dir: &Path) -> Result<PathBuf> {
    let mut st = s.state.clone();
    st.step = s.step;
    st.next_batch = s.step * s.res.cfg.grad_accum as u64;
    let dir = checkpoint::save(run_dir, st, &trainable_values(&s.net)?, &s.opt.state_map()?)?;
    Ok(dir)
}
