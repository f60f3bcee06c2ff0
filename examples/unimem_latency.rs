//! UniMem inference latency sweep (the paper's latency figure, as ratios): single-frame pi0.5
//! vs the cached keyframe encoder vs the uncached re-encode of all K frames, each followed by the
//! same prefix pass and Euler steps. Random weights, batch 1, flex backend (CPU).
//!
//!   cargo run --example unimem_latency -- [--iters N] [--full] [--siglip-depth D] [--device cpu|cuda:N] [--cases 4x2,16x4]
//!
//! Default: the `mid` preset with an 8-layer SigLIP (temporal blocks at 3 and 7); `--full` uses
//! pi05_base sizes (27 SigLIP layers, blocks 3..23), meant for a GPU build.
// A measuring program: its report is its stdout (the lint guards the commands' closed-pipe handling).
#![allow(clippy::print_stdout)]

use std::time::Instant;

use anyhow::Result;
use burn::tensor::{Device, Tensor, TensorData};
use rand::{Rng, SeedableRng};
use unimem::model::cache::{KeyframeCache, SlideMode};
use unimem::model::flow::{euler_times, sample_noise};
use unimem::model::pi05::{synthetic_inputs, Pi05, Pi05Config, Prefix};
use unimem::model::video::{encode_video, prefix_from_tower, VideoConfig};

fn act(m: &Pi05, prefix: &Prefix, noise: Tensor<3>) -> Result<Tensor<3>> {
    let steps = m.cfg.flow.num_steps;
    let cache = m.fill_cache(prefix);
    let mut x = noise;
    for t in euler_times(steps) {
        x = x.clone()
            + m.denoise_step(&cache, x, &[t])?
                .mul_scalar(-1.0 / steps as f64);
    }
    Ok(x)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let get = |k: &str| {
        args.iter()
            .position(|a| a == k)
            .and_then(|i| args.get(i + 1))
            .and_then(|s| s.parse::<usize>().ok())
    };
    let iters = get("--iters").unwrap_or(5);
    let full = args.iter().any(|a| a == "--full");
    let dev = args
        .iter()
        .position(|a| a == "--device")
        .and_then(|i| args.get(i + 1))
        .cloned()
        .unwrap_or_else(|| "cpu".into());
    let d: Device = unimem::model::device::parse(&dev)?;
    let mut base = if full {
        Pi05Config::pi05_base()
    } else {
        Pi05Config::mid()
    };
    if let Some(depth) = get("--siglip-depth") {
        base.siglip.depth = depth;
    } else if !full {
        base.siglip.depth = 8;
    }
    let vcfg = VideoConfig::unimem(base.siglip.depth);
    println!(
        "config: {} (SigLIP {} layers x {} wide, {} tokens/frame; temporal blocks {:?}), {} Euler steps, {iters} runs, median ms",
        if full { "pi05_base" } else { "mid" },
        base.siglip.depth,
        base.siglip.width,
        base.siglip.tokens(),
        vcfg.temporal_layers,
        base.flow.num_steps
    );
    println!("| K | cams | single-frame | cached | uncached | cached/single | uncached/cached | enc single | enc cached | enc uncached |");
    println!("|---|---|---|---|---|---|---|---|---|---|");
    // `--cases 4x2,16x4` (K x cameras): the default sweep; one case keeps a CPU run short
    let cases: Vec<(usize, usize)> = match args.iter().position(|a| a == "--cases") {
        Some(i) => args
            .get(i + 1)
            .map(|v| {
                v.split(',')
                    .map(|c| {
                        let (k, n) = c.split_once('x').unwrap_or((c, "2"));
                        Ok((k.parse()?, n.parse()?))
                    })
                    .collect::<Result<Vec<_>>>()
            })
            .transpose()?
            .unwrap_or_default(),
        None => vec![(4, 2), (16, 4)],
    };
    for (k, cams) in cases {
        let cfg = Pi05Config {
            num_cameras: cams,
            ..base.clone()
        };
        let m = Pi05::random(&cfg, 1, &d)?;
        let mut inp = synthetic_inputs(&cfg, 1, 2, &d)?;
        inp.image_masks = vec![vec![true; cams]];
        let noise = sample_noise(
            &mut rand_chacha::ChaCha8Rng::seed_from_u64(3),
            [1, cfg.action_horizon, cfg.expert.action_dim],
            &d,
        );
        let s = cfg.siglip.image_size;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let frames: Vec<Tensor<4>> = (0..k)
            .map(|_| {
                let v: Vec<f32> = (0..cams * 3 * s * s)
                    .map(|_| rng.random_range(-1.0f32..1.0))
                    .collect();
                Tensor::from_data(TensorData::new(v, [cams, 3, s, s]), &d)
            })
            .collect();
        let mut cache =
            KeyframeCache::new(vcfg.clone(), k - 1, SlideMode::Recompute, cfg.siglip.depth)?;
        for f in &frames[..k - 1] {
            let e = cache.encode(&m.siglip, f.clone())?;
            cache.add_keyframe(&e)?;
        }
        let cur = frames[k - 1].clone();
        let clip = Tensor::cat(
            frames
                .iter()
                .map(|f| f.clone().unsqueeze_dim::<5>(1))
                .collect(),
            1,
        );
        // the six measurements run interleaved, so machine load hits them alike
        let mut ts: Vec<Vec<f64>> = vec![Vec::new(); 6];
        for it in 0..=iters {
            let mut rec = |i: usize, t0: Instant| {
                if it > 0 {
                    ts[i].push(t0.elapsed().as_secs_f64() * 1e3);
                }
            };
            let t0 = Instant::now();
            let p = m.embed_prefix(&inp)?;
            let _ = act(&m, &p, noise.clone())?.into_data();
            rec(0, t0);
            let t0 = Instant::now();
            let e = cache.encode(&m.siglip, cur.clone())?;
            let p = prefix_from_tower(&m, e.tower, &inp)?;
            let _ = act(&m, &p, noise.clone())?.into_data();
            rec(1, t0);
            let t0 = Instant::now();
            let t = encode_video(&m.siglip, &vcfg, clip.clone())?;
            let p = prefix_from_tower(&m, t, &inp)?;
            let _ = act(&m, &p, noise.clone())?.into_data();
            rec(2, t0);
            let t0 = Instant::now();
            let _ = m.siglip.encode(cur.clone()).into_data();
            rec(3, t0);
            let t0 = Instant::now();
            let _ = cache.encode(&m.siglip, cur.clone())?.tower.into_data();
            rec(4, t0);
            let t0 = Instant::now();
            let _ = encode_video(&m.siglip, &vcfg, clip.clone())?.into_data();
            rec(5, t0);
        }
        let [single, cached, uncached, enc_single, enc_cached, enc_uncached]: [f64; 6] =
            std::array::from_fn(|i| median(ts[i].clone()));
        println!(
            "| {k} | {cams} | {single:.1} | {cached:.1} | {uncached:.1} | {:.2}x | {:.2}x | {enc_single:.1} | {enc_cached:.1} | {enc_uncached:.1} |",
            cached / single,
            uncached / cached
        );
    }
    Ok(())
}
