use std::path::PathBuf;

use anyhow::{bail, Result};
use clap::Args;

use crate::train::{checkpoint, report, run, TrainConfig, TrainOptions};

#[derive(Args, Debug)]
#[command(after_help = "Examples:\n  \
unimem label --task TapScoopPour --overwrite            # the labeled data-samples it trains on\n  \
unimem train --config configs/tiny-cpu.yaml             # a few minutes on 2 CPU cores\n  \
unimem train --resume out/train/tiny-cpu                # continue from the newest checkpoint\n  \
unimem train --report out/train/tiny-cpu                # curves.png + event-head scores again\n  \
unimem export --checkpoint out/train/tiny-cpu --out out/bundles/tiny-cpu\n\n\
One YAML holds the datasets and their mixing weights, the task, the sample settings, the model, \
LoRA, the loss, AdamW and its schedule, batch size, accumulation, steps, seed, and the checkpoint \
and eval intervals: see docs/training.md. A run folder gets metrics.jsonl, eval/step_*.json, \
checkpoints/step_*/ and curves.png.")]
pub struct TrainArgs {
    /// Training config (configs/*.yaml).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Continue a run: a checkpoint folder, or a run folder (its newest checkpoint). The config
    /// stored in the checkpoint is used unless --config names the same one.
    #[arg(long, value_name = "DIR")]
    pub resume: Option<PathBuf>,
    /// Override the number of optimizer steps.
    #[arg(long)]
    pub steps: Option<u64>,
    /// Stop after this many steps (with a checkpoint), e.g. to split a run across jobs.
    #[arg(long, value_name = "N")]
    pub stop_after: Option<u64>,
    /// Start over in a run folder that already has checkpoints (they are deleted).
    #[arg(long)]
    pub overwrite: bool,
    /// Devices to train on: `cpu`, or `cuda:N` in a build with `--features cuda`. Several
    /// (`cuda:0,cuda:1`) train data-parallel: micro-batches of a step are spread over the devices
    /// and their gradients merged on the first in a fixed order.
    #[arg(long, value_delimiter = ',', default_value = "cpu")]
    pub devices: Vec<String>,
    /// Redraw RUN/curves.png and rescore the newest checkpoint of run folder RUN, then exit.
    #[arg(long, value_name = "RUN")]
    pub report: Option<PathBuf>,
    /// No progress bar.
    #[arg(long, short)]
    pub quiet: bool,
}

pub fn run(a: TrainArgs) -> Result<()> {
    for d in &a.devices {
        crate::model::device::parse(d)?;
    }
    // several devices: data-parallel (a replica per device, gradients merged on the first)
    let device = a.devices.join(",");
    if let Some(r) = &a.report {
        let png = report::write_curves(r)?;
        eprintln!("wrote {}", png.display());
        let ck = checkpoint::resolve(r)?;
        let s = run::from_checkpoint(&ck, &run::train_device(false))?;
        eprintln!("scoring {} (step {})", ck.display(), s.step);
        for e in run::run_evals(&s)? {
            run::print_eval(&e);
        }
        return Ok(());
    }
    let res = match (&a.config, &a.resume) {
        (Some(c), _) => TrainConfig::load(c)?,
        (None, Some(r)) => {
            let ck = checkpoint::resolve(r)?;
            let l = checkpoint::load(&ck)?;
            TrainConfig::parse(&l.state.config_text, std::path::Path::new(&l.state.config_path))?
        }
        (None, None) => bail!("name a training config with --config configs/<name>.yaml (e.g. configs/tiny-cpu.yaml), or --resume a run"),
    };
    let opts = TrainOptions {
        resume: a.resume.clone(),
        steps: a.steps,
        stop_after: a.stop_after,
        overwrite: a.overwrite,
        quiet: a.quiet,
        device: Some(device),
    };
    eprintln!(
        "training {} on {} dataset(s): model {} ({} frames/camera, mode {}), {} steps of batch {} x {}",
        res.path.display(),
        res.cfg.datasets.len(),
        res.cfg.model.preset,
        res.samples.frames_per_camera(),
        res.samples.mode,
        a.steps.unwrap_or(res.cfg.steps),
        res.cfg.batch_size,
        res.cfg.grad_accum
    );
    if !a.quiet {
        for (key, p) in &res.files {
            eprintln!("  {key}: {}", p.display());
        }
    }
    let s = run::train(res, &opts)?;
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    eprintln!(
        "step {}: loss {:.4} (first 10 steps {:.4}, ratio {:.2}x), {:.2} samples/s; checkpoint {}",
        s.step,
        mean(&s.last_losses),
        mean(&s.first_losses),
        mean(&s.first_losses) / mean(&s.last_losses).max(1e-12),
        s.samples_per_s,
        s.checkpoint.display()
    );
    if let Some(b) = s.peak_device_bytes {
        eprintln!(
            "peak device memory held by the allocator: {:.2} GiB",
            b as f64 / (1u64 << 30) as f64
        );
    }
    for e in &s.evals {
        run::print_eval(e);
    }
    Ok(())
}

#[derive(Args, Debug)]
#[command(
    after_help = "Example:\n  unimem export --checkpoint out/train/tiny-cpu --out out/bundles/tiny-cpu\n\n\
The bundle holds model.safetensors (LoRA merged, openpi keys + phase_head.*), config.json, \
tokenizer.json, policy.json (task vocabulary, History format, norm stats, cameras, image size, K, \
event threshold) and manifest.json (SHA-256 of each file). `unimem serve` and `unimem deploy` load it \
and refuse a bundle whose files do not match."
)]
pub struct ExportArgs {
    /// A checkpoint folder, or a run folder (its newest checkpoint).
    #[arg(long, value_name = "DIR")]
    pub checkpoint: PathBuf,
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    #[arg(long)]
    pub overwrite: bool,
}

pub fn run_export(a: ExportArgs) -> Result<()> {
    let out = crate::train::export(&a.checkpoint, &a.out, a.overwrite)?;
    let b = crate::policy::Bundle::load(&out, &burn::tensor::Device::flex())?;
    eprintln!(
        "wrote {} (step {}, {} events, K = {}, {} camera(s)); verified by loading it back",
        out.display(),
        b.manifest.step,
        b.policy.events.len(),
        b.policy.num_frames,
        b.policy.cameras.len()
    );
    Ok(())
}
