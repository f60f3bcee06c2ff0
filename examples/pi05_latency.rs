//! CPU latency of pi0.5 inference (prefix into the KV cache + N Euler steps) on the flex
//! backend, random weights. `cargo run --example pi05_latency -- [preset ...] [--iters N]`.
// A measuring program: its report is its stdout (the lint guards the commands' closed-pipe handling).
#![allow(clippy::print_stdout)]

use std::time::Instant;

use burn::tensor::Device;
use rand::SeedableRng;
use unimem::model::flow::{sample_actions, sample_noise};
use unimem::model::pi05::{synthetic_inputs, Pi05, Pi05Config};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let mut iters = 5usize;
    let mut presets = Vec::new();
    let mut i = 0;
    while i < args.len() {
        if args[i] == "--iters" {
            iters = args.get(i + 1).and_then(|s| s.parse().ok()).unwrap_or(5);
            i += 2;
        } else {
            presets.push(args[i].clone());
            i += 1;
        }
    }
    if presets.is_empty() {
        presets = vec!["tiny".into(), "mid".into()];
    }
    let d = Device::flex();
    for p in presets {
        let cfg = Pi05Config::preset(&p)?;
        let m = Pi05::random(&cfg, 1, &d)?;
        let inp = synthetic_inputs(&cfg, 1, 2, &d)?;
        let noise = sample_noise(
            &mut rand_chacha::ChaCha8Rng::seed_from_u64(3),
            [1, cfg.action_horizon, cfg.expert.action_dim],
            &d,
        );
        let steps = cfg.flow.num_steps;
        let _ = sample_actions(&m, &inp, noise.clone(), steps)?.into_data(); // warm-up
        let mut ms = Vec::new();
        for _ in 0..iters {
            let t0 = Instant::now();
            let a = sample_actions(&m, &inp, noise.clone(), steps)?;
            let _ = a.into_data(); // force the computation
            ms.push(t0.elapsed().as_secs_f64() * 1e3);
        }
        ms.sort_by(|a, b| a.total_cmp(b));
        // the same call split into its phases, timed over as many runs (medians):
        // vision + embedding, prefix into the cache, the Euler steps
        let (mut emb, mut fill, mut den) = (Vec::new(), Vec::new(), Vec::new());
        for _ in 0..iters {
            let t0 = Instant::now();
            let prefix = m.embed_prefix(&inp)?;
            let _ = prefix.emb.to_data();
            let t1 = Instant::now();
            let cache = m.fill_cache(&prefix);
            let _ = cache.kv[cache.kv.len() - 1].1.to_data();
            let t2 = Instant::now();
            let mut x = noise.clone();
            for t in unimem::model::flow::euler_times(steps) {
                x = x.clone()
                    + m.denoise_step(&cache, x, &[t])?
                        .mul_scalar(-1.0 / steps as f64);
            }
            let _ = x.into_data();
            let t3 = Instant::now();
            emb.push((t1 - t0).as_secs_f64() * 1e3);
            fill.push((t2 - t1).as_secs_f64() * 1e3);
            den.push((t3 - t2).as_secs_f64() * 1e3);
        }
        let med = |v: &mut Vec<f64>| {
            v.sort_by(|a, b| a.total_cmp(b));
            v[v.len() / 2]
        };
        println!(
            "{p}: split: embed_prefix median {:.1} ms, fill_cache median {:.1} ms, {steps} steps median {:.1} ms",
            med(&mut emb),
            med(&mut fill),
            med(&mut den)
        );
        println!(
            "{p}: params {:.2} M, prefix {} tokens, H {}, {steps} steps: median {:.1} ms (min {:.1}, max {:.1}, {iters} runs)",
            cfg.num_params() as f64 / 1e6,
            cfg.prefix_len(),
            cfg.action_horizon,
            ms[ms.len() / 2],
            ms[0],
            ms[ms.len() - 1]
        );
    }
    Ok(())
}
