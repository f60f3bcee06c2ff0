use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};

use crate::model::checkpoint::{write_random_checkpoint, KeyLayout, StoreDtype};
use crate::model::infer::{run_infer_with, synthetic_input_map, Rss};
use crate::model::{LoadOptions, Pi05Config};

/// The flags that write files instead of running.
const WRITERS: [&str; 3] = [
    "write_random_checkpoint",
    "write_random_inputs",
    "write_random_bundle",
];

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum LayoutArg {
    /// lerobot's `model.`-prefixed keys (the hub's pi0.5 files).
    Lerobot,
    /// openpi's PyTorch keys.
    Openpi,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum DtypeArg {
    Bf16,
    F32,
}

impl DtypeArg {
    pub fn float(self) -> burn::tensor::FloatDType {
        match self {
            DtypeArg::Bf16 => burn::tensor::FloatDType::BF16,
            DtypeArg::F32 => burn::tensor::FloatDType::F32,
        }
    }
}

/// A bundle on `device` with its weights held as `--hold` asks (serve, deploy, bench).
pub fn load_policy(
    bundle: &std::path::Path,
    autodiff: bool,
    device: &str,
    hold: Option<DtypeArg>,
) -> Result<std::sync::Arc<crate::runtime::PolicyModel>> {
    crate::runtime::PolicyModel::load_held(bundle, autodiff, device, hold.map(DtypeArg::float))
}

#[derive(Args, Debug)]
#[command(
    after_help = "Runs pi0.5 once on inputs stored as named tensors in a safetensors file and writes the \
actions (and, with --trace, every intermediate) to --out. Tensor names and layouts: docs/model.md. \
The checkpoint is memory-mapped and bf16 weights stay bf16 in memory (computed in f32). The command \
prints the load and stage times and the resident memory after each stage.\n\n\
Example (the tiny parity fixture):\n  unimem infer --checkpoint tests/fixtures/pi05_tiny/ckpt_f32.safetensors --config tiny \\\n    \
--inputs tests/fixtures/pi05_tiny/inputs.safetensors --out out/infer.safetensors\n\n\
A full-size random pi0.5 in lerobot's layout and bf16 (6.7 GB, written tensor by tensor), inputs, and a run:\n  \
unimem infer --config pi05_base --write-random-checkpoint /tmp/pi05_base_bf16.safetensors \\\n    \
--write-random-inputs /tmp/pi05_base_inputs.safetensors\n  \
unimem infer --config pi05_base --checkpoint /tmp/pi05_base_bf16.safetensors \\\n    \
--inputs /tmp/pi05_base_inputs.safetensors --out /tmp/pi05_base_out.safetensors"
)]
pub struct InferArgs {
    /// pi0.5 weights (openpi or lerobot key layout; f32, bf16 or f16).
    #[arg(long, required_unless_present_any = WRITERS)]
    pub checkpoint: Option<PathBuf>,
    /// A preset (tiny, mid, pi05_base, pi05_libero) or a JSON config file.
    #[arg(long, default_value = "pi05_base")]
    pub config: String,
    /// Input tensors (safetensors).
    #[arg(long, required_unless_present_any = WRITERS)]
    pub inputs: Option<PathBuf>,
    /// Output tensors (safetensors).
    #[arg(long, required_unless_present_any = WRITERS)]
    pub out: Option<PathBuf>,
    /// Also write intermediate activations.
    #[arg(long)]
    pub trace: bool,
    /// Write a random-init checkpoint of --config here instead of running (the values of the
    /// model's seeded random init; written tensor by tensor, so a full-size file needs little
    /// memory). Never commit it: put it under /tmp or out/.
    #[arg(long, value_name = "PATH")]
    pub write_random_checkpoint: Option<PathBuf>,
    /// Write synthetic inputs for --config here instead of running (one sample, every camera,
    /// random image and tokens, noise).
    #[arg(long, value_name = "PATH")]
    pub write_random_inputs: Option<PathBuf>,
    /// Write a policy bundle shaped like --like (its task, events, norm stats, cameras, K,
    /// tokenizer, video and event-head settings) at the size of --config with random weights
    /// (openpi keys, --dtype), for `unimem serve`/`bench runtime` measurements at full size.
    #[arg(long, value_name = "DIR", requires = "like")]
    pub write_random_bundle: Option<PathBuf>,
    /// The bundle whose settings --write-random-bundle copies (e.g. out/bundles/tiny-cpu).
    #[arg(long, value_name = "BUNDLE")]
    pub like: Option<PathBuf>,
    /// Replace an existing --write-random-bundle folder.
    #[arg(long)]
    pub overwrite: bool,
    /// Keep linear weights and the token embedding in this dtype in memory: `bf16` rounds an
    /// f32 checkpoint once on load (about half the memory; computed in f32), `f32` widens a bf16
    /// one. Default: as stored.
    #[arg(long, value_enum, value_name = "DTYPE")]
    pub hold: Option<DtypeArg>,
    /// Seed of the random checkpoint and inputs.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Key layout of the random checkpoint.
    #[arg(long, value_enum, default_value = "lerobot")]
    pub layout: LayoutArg,
    /// Dtype of the random checkpoint.
    #[arg(long, value_enum, default_value = "bf16")]
    pub dtype: DtypeArg,
}

pub fn run(a: InferArgs) -> Result<()> {
    let mut o = super::stdout();
    if a.write_random_checkpoint.is_some()
        || a.write_random_inputs.is_some()
        || a.write_random_bundle.is_some()
    {
        let cfg = Pi05Config::load(&a.config)?;
        let (layout, dtype) = (
            match a.layout {
                LayoutArg::Lerobot => KeyLayout::Lerobot,
                LayoutArg::Openpi => KeyLayout::Openpi,
            },
            match a.dtype {
                DtypeArg::Bf16 => StoreDtype::BF16,
                DtypeArg::F32 => StoreDtype::F32,
            },
        );
        if let Some(p) = &a.write_random_checkpoint {
            let t0 = std::time::Instant::now();
            let n = write_random_checkpoint(p, &cfg.specs(), a.seed, layout, dtype)?;
            writeln!(
                o,
                "wrote {} ({:.2} GB, {} parameters, {layout:?} keys, {dtype:?}) in {:.1} s",
                p.display(),
                n as f64 / 1e9,
                cfg.num_params(),
                t0.elapsed().as_secs_f64()
            )?;
        }
        if let (Some(dir), Some(like)) = (&a.write_random_bundle, &a.like) {
            let t0 = std::time::Instant::now();
            let n = crate::policy::bundle::write_random_bundle(
                like,
                &cfg,
                a.seed,
                dtype,
                dir,
                a.overwrite,
            )?;
            writeln!(
                o,
                "wrote bundle {} (weights {:.2} GB, {dtype:?}, like {}) in {:.1} s",
                dir.display(),
                n as f64 / 1e9,
                like.display(),
                t0.elapsed().as_secs_f64()
            )?;
        }
        if let Some(p) = &a.write_random_inputs {
            let map = synthetic_input_map(&cfg, 1, a.seed)?;
            crate::util::tensor_io::write_tensors(p, &map)?;
            writeln!(o, "wrote {}", p.display())?;
        }
        return Ok(());
    }
    let (ck, inputs, out) = (
        a.checkpoint.context("--checkpoint is required")?,
        a.inputs.context("--inputs is required")?,
        a.out.context("--out is required")?,
    );
    let report = run_infer_with(
        &ck,
        &a.config,
        &inputs,
        &out,
        a.trace,
        &burn::tensor::Device::flex(),
        &LoadOptions {
            hold: a.hold.map(DtypeArg::float),
            ..LoadOptions::default()
        },
    )?;
    for (dtype, n, bytes, mapped) in &report.held {
        writeln!(
            o,
            "checkpoint {dtype}: {n} tensors, {:.2} GB ({:.2} GB views of the mapped file)",
            *bytes as f64 / 1e9,
            *mapped as f64 / 1e9
        )?;
    }
    for s in &report.stages {
        let rss = s.rss.map(|r| format!(", {r}")).unwrap_or_default();
        writeln!(o, "{}: {:.2} s{rss}", s.name, s.seconds)?;
    }
    if let Some(r) = Rss::now() {
        writeln!(o, "end: {r}")?;
    }
    writeln!(o, "wrote {}", out.display())?;
    Ok(())
}
