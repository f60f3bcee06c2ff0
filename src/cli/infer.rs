use std::path::PathBuf;

use anyhow::Result;
use clap::Args;

#[derive(Args, Debug)]
#[command(
    after_help = "Runs pi0.5 once on inputs stored as named tensors in a safetensors file and writes the \
actions (and, with --trace, every intermediate) to --out. Tensor names and layouts: docs/model.md.\n\n\
Example (the tiny parity fixture):\n  unimem infer --checkpoint tests/fixtures/pi05_tiny/ckpt_f32.safetensors --config tiny \\\n    \
--inputs tests/fixtures/pi05_tiny/inputs.safetensors --out out/infer.safetensors"
)]
pub struct InferArgs {
    /// pi0.5 weights (openpi or lerobot key layout; f32, bf16 or f16).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// A preset (tiny, mid, pi05_base, pi05_libero) or a JSON config file.
    #[arg(long, default_value = "pi05_base")]
    pub config: String,
    /// Input tensors (safetensors).
    #[arg(long)]
    pub inputs: PathBuf,
    /// Output tensors (safetensors).
    #[arg(long)]
    pub out: PathBuf,
    /// Also write intermediate activations.
    #[arg(long)]
    pub trace: bool,
}

pub fn run(a: InferArgs) -> Result<()> {
    let mut o = super::stdout();
    crate::model::infer::run_infer(
        &a.checkpoint,
        &a.config,
        &a.inputs,
        &a.out,
        a.trace,
        &burn::tensor::Device::flex(),
    )?;
    writeln!(o, "wrote {}", a.out.display())?;
    Ok(())
}
