//! CPU time of one LoRA training step of pi0.5 (flow-matching loss forward, backward, global-norm
//! clipping and AdamW) on the flex backend, random weights, a synthetic batch. The peer is
//! tools/train_step_torch.py (lerobot's PI05Pytorch + peft LoRA); benchmarks/train_step_vs_torch.sh
//! runs both.
//!   cargo run --release --example train_step -- [preset ...] [--batch B] [--steps N] [--warmup W]
//! Threads: RAYON_NUM_THREADS. Prints one `median ... ms` line per preset, after a per-phase split.
// A measuring program: its report is its stdout (the lint guards the commands' closed-pipe handling).
#![allow(clippy::print_stdout)]

use std::time::Instant;

use anyhow::Result;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use unimem::model::flow::{flow_loss, sample_noise};
use unimem::model::lora::{apply_lora, count_adapters, LoraConfig};
use unimem::model::pi05::{synthetic_inputs, Pi05, Pi05Config};
use unimem::train::config::OptimConfig;
use unimem::train::optim::{trainable_values, AdamW, GradAccum};
use unimem::train::run::{scalar, train_device};

struct Args {
    presets: Vec<String>,
    batch: usize,
    steps: usize,
    warmup: usize,
}

fn parse_args() -> Result<Args> {
    let mut a = Args {
        presets: Vec::new(),
        batch: 4,
        steps: 5,
        warmup: 2,
    };
    let mut it = std::env::args().skip(1);
    while let Some(s) = it.next() {
        let mut num = |name: &str| -> Result<usize> {
            it.next()
                .and_then(|v| v.parse().ok())
                .ok_or_else(|| anyhow::anyhow!("{name} needs a number"))
        };
        match s.as_str() {
            "--batch" => a.batch = num("--batch")?,
            "--steps" => a.steps = num("--steps")?.max(1),
            "--warmup" => a.warmup = num("--warmup")?,
            _ => a.presets.push(s),
        }
    }
    if a.presets.is_empty() {
        a.presets = vec!["tiny".into(), "mid".into()];
    }
    Ok(a)
}

fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(|a, b| a.total_cmp(b));
    s[s.len() / 2]
}

fn main() -> Result<()> {
    let args = parse_args()?;
    let device = train_device(false);
    for p in &args.presets {
        let cfg = Pi05Config::preset(p)?;
        let b = args.batch;
        // The reference LoRA (configs/pi05-lora-*.yaml): Gemma r16/α16 and expert r32/α32 on
        // q, kv, o, gate, up, down; SigLIP, its projector and the action/time projections train
        // fully; embeddings and norms stay frozen.
        let lora = LoraConfig::default();
        let model = apply_lora(Pi05::random(&cfg, 1, &device)?, &lora)?;
        let trainable: usize = trainable_values(&model)?
            .values()
            .map(|t| t.shape.iter().product::<usize>())
            .sum();
        println!(
            "{p}: params {} total, trainable {trainable} ({} adapted matrices), batch {b}, prefix {} tokens, H {}, {} threads",
            cfg.num_params(),
            count_adapters(&model),
            cfg.prefix_len(),
            cfg.action_horizon,
            std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "all".into()),
        );
        let inp = synthetic_inputs(&cfg, b, 2, &device)?;
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let shape = [b, cfg.action_horizon, cfg.expert.action_dim];
        let actions = sample_noise(&mut rng, shape, &device);
        let noise = sample_noise(&mut rng, shape, &device);
        let t = cfg.flow.sample_time(&mut rng, b);
        // Warmup is off so every step runs at the same learning rate and does the same work.
        let mut opt = AdamW::new(OptimConfig {
            peak_lr: 2.5e-5,
            warmup_steps: 0,
            decay_steps: 1_000_000,
            end_lr: 2.5e-5,
            clip_norm: 1.0,
            ..OptimConfig::default()
        });
        let mut model = model;
        let mut phases: [Vec<f64>; 3] = Default::default();
        let mut total = Vec::new();
        let mut last_loss = f64::NAN;
        for step in 0..args.warmup + args.steps {
            let t0 = Instant::now();
            let out = flow_loss(&model, &inp, actions.clone(), noise.clone(), &t)?;
            // Reading the loss on the host is what a training loop does anyway (logging); it
            // also closes the forward phase on any backend that queues work.
            last_loss = scalar(out.loss.clone());
            let t1 = Instant::now();
            let grads = out.loss.backward();
            let mut acc = GradAccum::default();
            acc.add(&model, &grads);
            drop(grads);
            let t2 = Instant::now();
            let (m, info) = opt.step(model, &acc, "head.")?;
            model = m;
            let t3 = Instant::now();
            if step == 0 && info.updated == 0 {
                anyhow::bail!("{p}: the optimizer updated no parameter");
            }
            if step >= args.warmup {
                for (v, d) in phases.iter_mut().zip([t1 - t0, t2 - t1, t3 - t2]) {
                    v.push(d.as_secs_f64() * 1e3);
                }
                total.push((t3 - t0).as_secs_f64() * 1e3);
            }
        }
        println!(
            "{p}: split (medians): forward {:.1} ms, backward {:.1} ms, optimizer {:.1} ms; last loss {last_loss:.4}",
            median(&phases[0]),
            median(&phases[1]),
            median(&phases[2]),
        );
        let mut sorted = total.clone();
        sorted.sort_by(|a, b| a.total_cmp(b));
        println!(
            "{p}: train step median {:.2} ms (min {:.2}, max {:.2}, {} steps after {} warm-up)",
            median(&total),
            sorted[0],
            sorted[sorted.len() - 1],
            total.len(),
            args.warmup
        );
    }
    Ok(())
}
