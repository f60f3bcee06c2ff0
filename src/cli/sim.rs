use std::path::PathBuf;
use std::process::Command;

use anyhow::{bail, Context, Result};
use clap::Args;

#[derive(Args, Debug)]
#[command(
    trailing_var_arg = true,
    after_help = "Runs the robosuite package in sim/ (its own venv, sim/.venv) with the arguments given:\n  \
unimem sim demos --task UpDown3Times --episodes 50 --out DIR     # scripted demos -> LeRobot v3.0 + true_events.json\n  \
unimem sim check --task PlateRecall --episodes 20                 # demo success rate\n  \
unimem sim eval --task PlateRecall --server ws://127.0.0.1:8000 --episodes 25 --out runs/\n  \
unimem sim score runs/                                            # the paper-style table\n  \
unimem sim serve-env --port 8100                                  # the sim as a robot for `unimem deploy --robot robosuite`\n\n\
`demos` is `record`; every subcommand's own --help: `unimem sim record --help`. MUJOCO_GL defaults to egl. See docs/sim.md."
)]
pub struct SimArgs {
    /// The sim venv's Python (default: sim/.venv/bin/python beside the repository).
    #[arg(long, value_name = "PYTHON")]
    pub python: Option<PathBuf>,
    /// Subcommand and its arguments: demos | record | check | eval | score | serve-oracle | serve-env | bench.
    #[arg(required = true, allow_hyphen_values = true)]
    pub args: Vec<String>,
}

pub fn run(a: SimArgs) -> Result<()> {
    let root = crate::util::repo_dir("sim");
    let py = a
        .python
        .clone()
        .unwrap_or_else(|| root.join(".venv/bin/python"));
    if !py.exists() {
        bail!("{} missing: run ./setup.sh (it creates sim/.venv with robosuite 1.5.2 and mujoco 3.3.7), or pass --python", py.display());
    }
    let mut args = a.args.clone();
    if args.first().map(String::as_str) == Some("demos") {
        args[0] = "record".into();
    }
    let gl = std::env::var("MUJOCO_GL").unwrap_or_else(|_| "egl".into());
    // the package is installed (editable) in its venv, so relative paths stay the caller's
    let mut cmd = Command::new(&py);
    cmd.arg("-m")
        .arg("unimem_sim")
        .args(&args)
        .env("MUJOCO_GL", &gl)
        .env("PYOPENGL_PLATFORM", &gl);
    // the recorder writes datasets through this binary's `unimem import`
    if std::env::var_os("UNIMEM_BIN").is_none() {
        if let Ok(exe) = std::env::current_exe() {
            cmd.env("UNIMEM_BIN", exe);
        }
    }
    let status = cmd
        .status()
        .with_context(|| format!("running {} -m unimem_sim", py.display()))?;
    if !status.success() {
        bail!(
            "unimem_sim {} exited with {status}",
            args.first().map(String::as_str).unwrap_or("")
        );
    }
    Ok(())
}
