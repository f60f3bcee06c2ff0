//! `unimem infer`: run pi0.5 on fixed inputs from a safetensors file and write actions, the
//! velocity field, the flow loss and (with `trace`) intermediate tensors. Tensor names are in
//! docs/model.md.

use std::path::Path;

use anyhow::{ensure, Context, Result};
use burn::tensor::{Device, Tensor, TensorData};

use super::checkpoint::{read_weights, LoadOptions};
use super::flow::{flow_loss, sample_actions};
use super::pi05::{inputs_from_host, Pi05, Pi05Config, Pi05Inputs};
use crate::util::tensor_io::{
    get, host_tensor, read_tensors, write_tensors, HostTensor, TensorMap,
};

/// Adds an output tensor; a failed read names the output instead of writing an empty tensor.
fn put<const D: usize>(out: &mut TensorMap, name: String, t: Tensor<D>) -> Result<()> {
    let h = host_tensor(t, &name)?;
    out.insert(name, h);
    Ok(())
}

fn tensor3(t: &HostTensor, name: &str, device: &Device) -> Result<Tensor<3>> {
    ensure!(
        t.shape.len() == 3,
        "`{name}` must be rank 3, got {:?}",
        t.shape
    );
    Ok(Tensor::from_data(
        TensorData::new(t.to_f32(), [t.shape[0], t.shape[1], t.shape[2]]),
        device,
    ))
}

/// Builds model inputs from the tensors `images`, `image_masks`, `tokens`, `token_masks`.
pub fn inputs_from_map(map: &TensorMap, file: &str, device: &Device) -> Result<Pi05Inputs> {
    let im = get(map, "images", file)?;
    ensure!(
        im.shape.len() == 5,
        "{file}: `images` must be [B, cams, 3, H, W], got {:?}",
        im.shape
    );
    let shape = [
        im.shape[0],
        im.shape[1],
        im.shape[2],
        im.shape[3],
        im.shape[4],
    ];
    let (b, nc) = (shape[0], shape[1]);
    let masks = get(map, "image_masks", file)?;
    ensure!(
        masks.shape == [b, nc],
        "{file}: `image_masks` must be [{b}, {nc}], got {:?}",
        masks.shape
    );
    let mv = masks.to_i64();
    let image_masks = (0..b)
        .map(|i| (0..nc).map(|c| mv[i * nc + c] != 0).collect())
        .collect();
    let tok = get(map, "tokens", file)?;
    ensure!(
        tok.shape.len() == 2 && tok.shape[0] == b,
        "{file}: `tokens` must be [{b}, L], got {:?}",
        tok.shape
    );
    let l = tok.shape[1];
    let tv = tok.to_i64();
    ensure!(
        tv.iter().all(|&x| x >= 0 && x <= u32::MAX as i64),
        "{file}: negative or huge token id"
    );
    let tokens: Vec<Vec<u32>> = (0..b)
        .map(|i| tv[i * l..(i + 1) * l].iter().map(|&x| x as u32).collect())
        .collect();
    let tm = get(map, "token_masks", file)?;
    ensure!(
        tm.shape == [b, l],
        "{file}: `token_masks` must be [{b}, {l}], got {:?}",
        tm.shape
    );
    let tmv = tm.to_i64();
    let token_masks = (0..b)
        .map(|i| (0..l).map(|j| tmv[i * l + j] != 0).collect())
        .collect();
    inputs_from_host(
        im.to_f32(),
        shape,
        image_masks,
        &tokens,
        token_masks,
        device,
    )
}

/// Runs the model on an input map; returns the output map.
pub fn infer_map(
    model: &Pi05,
    map: &TensorMap,
    file: &str,
    trace: bool,
    device: &Device,
) -> Result<TensorMap> {
    Ok(infer_map_timed(model, map, file, trace, device)?.0)
}

/// Wall time and resident memory after one stage of a run.
#[derive(Clone, Debug)]
pub struct Stage {
    pub name: &'static str,
    pub seconds: f64,
    pub rss: Option<Rss>,
}

/// The process's resident memory (`/proc/self/status`, Linux): `file` = mapped file pages
/// (the memory-mapped weights), `anon` = heap.
#[derive(Clone, Copy, Debug, Default)]
pub struct Rss {
    pub total: u64,
    pub peak: u64,
    pub file: u64,
    pub anon: u64,
}

impl Rss {
    pub fn now() -> Option<Rss> {
        let text = std::fs::read_to_string("/proc/self/status").ok()?;
        let kb = |key: &str| -> Option<u64> {
            let line = text.lines().find(|l| l.starts_with(key))?;
            let n: u64 = line[key.len()..]
                .trim()
                .trim_end_matches("kB")
                .trim()
                .parse()
                .ok()?;
            Some(n * 1024)
        };
        Some(Rss {
            total: kb("VmRSS:")?,
            peak: kb("VmHWM:")?,
            file: kb("RssFile:").unwrap_or(0),
            anon: kb("RssAnon:").unwrap_or(0),
        })
    }
}

impl std::fmt::Display for Rss {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let g = |b: u64| b as f64 / 1e9;
        write!(
            f,
            "rss {:.2} GB (file {:.2}, anon {:.2}), peak {:.2} GB",
            g(self.total),
            g(self.file),
            g(self.anon),
            g(self.peak)
        )
    }
}

fn stage(stages: &mut Vec<Stage>, name: &'static str, t0: std::time::Instant) {
    stages.push(Stage {
        name,
        seconds: t0.elapsed().as_secs_f64(),
        rss: Rss::now(),
    });
}

/// [`infer_map`] with the wall time and memory after each stage: `actions` (SigLIP, the
/// prefix into the KV cache and `flow.num_steps` denoise steps: one policy call on the
/// frame), `v_t` (the uncached full pass, or the flow loss), `trace`.
pub fn infer_map_timed(
    model: &Pi05,
    map: &TensorMap,
    file: &str,
    trace: bool,
    device: &Device,
) -> Result<(TensorMap, Vec<Stage>)> {
    let cfg = &model.cfg;
    let mut stages = Vec::new();
    let inp = inputs_from_map(map, file, device)?;
    let noise = tensor3(get(map, "noise", file)?, "noise", device)?;
    let b = noise.dims()[0];
    let mut out = TensorMap::new();
    let t0 = std::time::Instant::now();
    let actions = sample_actions(model, &inp, noise.clone(), cfg.flow.num_steps)
        .with_context(|| format!("sampling actions for {file}"))?;
    put(&mut out, "actions".into(), actions)?;
    stage(&mut stages, "actions", t0);
    let t0 = std::time::Instant::now();
    let t: Vec<f32> = match map.get("t") {
        Some(t) => t.to_f32(),
        None => vec![1.0; b],
    };
    ensure!(t.len() == b, "{file}: `t` must have {b} values");
    if let Some(a) = map.get("actions") {
        let a = tensor3(a, "actions", device)?;
        let fl = flow_loss(model, &inp, a, noise.clone(), &t)?;
        put(&mut out, "v_t".into(), fl.v_t)?;
        put(&mut out, "x_t".into(), fl.x_t)?;
        put(&mut out, "loss".into(), fl.loss)?;
    } else {
        let prefix = model.embed_prefix(&inp)?;
        let (v, _) = model.forward_full(&prefix, noise, &t, false)?;
        put(&mut out, "v_t".into(), v)?;
    }
    stage(&mut stages, "v_t", t0);
    let t0 = std::time::Instant::now();
    if trace {
        let prefix = model.embed_prefix(&inp)?;
        let po = model.prefix_pass(&prefix, true);
        // Padding rows attend to nothing valid and hold arbitrary values: zero them.
        let [b, p, _] = prefix.emb.dims();
        let keep: Vec<f32> = prefix
            .valid
            .iter()
            .flat_map(|r| r.iter().map(|&v| v as u8 as f32))
            .collect();
        let keep: Tensor<3> = Tensor::from_data(TensorData::new(keep, [b, p, 1]), device);
        put(&mut out, "vision".into(), prefix.vision)?;
        for (l, h) in po.prefix_hidden.into_iter().enumerate() {
            put(&mut out, format!("prefix_hidden_{l}"), h * keep.clone())?;
        }
        if let Some(x) = po.prefix {
            put(&mut out, "prefix_out".into(), x * keep)?;
        }
        stage(&mut stages, "trace", t0);
    }
    Ok((out, stages))
}

/// The whole command: load checkpoint + config, read inputs, write outputs.
pub fn run_infer(
    checkpoint: &Path,
    config: &str,
    inputs: &Path,
    out: &Path,
    trace: bool,
    device: &Device,
) -> Result<()> {
    run_infer_with(
        checkpoint,
        config,
        inputs,
        out,
        trace,
        device,
        &LoadOptions::default(),
    )?;
    Ok(())
}

/// What a run did: the checkpoint's tensors by held dtype, and each stage's time and memory.
#[derive(Clone, Debug)]
pub struct InferReport {
    /// `(dtype, tensors, bytes, bytes that are views of the mapped file)`.
    pub held: Vec<(String, usize, u64, u64)>,
    pub stages: Vec<Stage>,
}

/// [`run_infer`] with explicit load options (layout, allow-lists, compute dtype).
pub fn run_infer_with(
    checkpoint: &Path,
    config: &str,
    inputs: &Path,
    out: &Path,
    trace: bool,
    device: &Device,
    opts: &LoadOptions,
) -> Result<InferReport> {
    let cfg = Pi05Config::load(config)?;
    let t0 = std::time::Instant::now();
    let (mut w, _) = read_weights(checkpoint, &cfg.specs(), opts)?;
    let mut held: std::collections::BTreeMap<String, (usize, u64, u64)> = Default::default();
    for d in w.stored.values() {
        let e = held.entry(format!("{:?}", d.dtype())).or_default();
        let n = d.as_bytes().len() as u64;
        e.0 += 1;
        e.1 += n;
        if d.bytes().property() == burn::tensor::AllocationProperty::File {
            e.2 += n;
        }
    }
    w.compute = opts.compute;
    w.hold = opts.hold;
    let model = Pi05::from_weights(&cfg, &mut w, device)
        .with_context(|| format!("building pi0.5 from {}", checkpoint.display()))?;
    drop(w);
    let mut stages = Vec::new();
    stage(&mut stages, "load", t0);
    let map = read_tensors(inputs)?;
    let (res, more) = infer_map_timed(&model, &map, &inputs.display().to_string(), trace, device)?;
    stages.extend(more);
    write_tensors(out, &res)?;
    Ok(InferReport {
        held: held
            .into_iter()
            .map(|(k, (n, b, f))| (k, n, b, f))
            .collect(),
        stages,
    })
}

/// Synthetic inputs for `cfg` as an input map: `batch` samples, every camera present, random
/// images and tokens (`synthetic_inputs`, all prompt slots but the last two real) and noise.
pub fn synthetic_input_map(cfg: &Pi05Config, batch: usize, seed: u64) -> Result<TensorMap> {
    use rand::SeedableRng;
    let device = Device::flex();
    let inp = super::pi05::synthetic_inputs(cfg, batch, seed, &device)?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x006e_6f69_7365);
    let noise = super::flow::sample_noise(
        &mut rng,
        [batch, cfg.action_horizon, cfg.expert.action_dim],
        &device,
    );
    let mut map = TensorMap::new();
    map.insert("images".into(), host_tensor(inp.images, "images")?);
    map.insert(
        "image_masks".into(),
        HostTensor::u8(
            vec![batch, cfg.num_cameras],
            vec![1; batch * cfg.num_cameras],
        ),
    );
    let [_, l] = inp.tokens.dims();
    let ids = inp
        .tokens
        .into_data()
        .convert::<i64>()
        .try_into_vec::<i64>()
        .map_err(|e| anyhow::anyhow!("token ids: {e:?}"))?;
    map.insert("tokens".into(), HostTensor::i64(vec![batch, l], ids));
    let tm: Vec<u8> = inp
        .token_masks
        .iter()
        .flat_map(|r| r.iter().map(|&x| x as u8))
        .collect();
    map.insert("token_masks".into(), HostTensor::u8(vec![batch, l], tm));
    map.insert("noise".into(), host_tensor(noise, "noise")?);
    Ok(map)
}
