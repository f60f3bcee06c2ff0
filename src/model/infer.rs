//! `unimem infer`: run pi0.5 on fixed inputs from a safetensors file and write actions, the
//! velocity field, the flow loss and (with `trace`) intermediate tensors. Tensor names are in
//! docs/model.md.

use std::path::Path;

use anyhow::{ensure, Context, Result};
use burn::tensor::{Device, Tensor, TensorData};

use super::checkpoint::{load_pi05, LoadOptions};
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
    let cfg = &model.cfg;
    let inp = inputs_from_map(map, file, device)?;
    let noise = tensor3(get(map, "noise", file)?, "noise", device)?;
    let b = noise.dims()[0];
    let mut out = TensorMap::new();
    let actions = sample_actions(model, &inp, noise.clone(), cfg.flow.num_steps)
        .with_context(|| format!("sampling actions for {file}"))?;
    put(&mut out, "actions".into(), actions)?;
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
    }
    Ok(out)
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
    )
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
) -> Result<()> {
    let cfg = Pi05Config::load(config)?;
    let (model, _) = load_pi05(checkpoint, &cfg, device, opts)?;
    let map = read_tensors(inputs)?;
    let res = infer_map(&model, &map, &inputs.display().to_string(), trace, device)?;
    write_tensors(out, &res)
}
