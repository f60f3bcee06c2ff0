use std::path::PathBuf;
use std::process::Command;

use anyhow::{bail, Context, Result};
use clap::{Args, Parser};

use crate::runtime::sim_table::{self, TableOptions};

#[derive(Args, Debug)]
#[command(
    trailing_var_arg = true,
    after_help = "Runs the robosuite package in sim/ (its own venv, sim/.venv) with the arguments given:\n  \
unimem sim demos --task UpDown3Times --episodes 50 --out DIR     # scripted demos -> LeRobot v3.0 + true_events.json\n  \
unimem sim check --task PlateRecall --episodes 20                 # demo success rate\n  \
unimem sim eval --task PlateRecall --server ws://127.0.0.1:8000 --episodes 25 --out runs/\n  \
unimem sim score runs/                                            # the paper-style table\n  \
unimem sim serve-env --port 8100                                  # the sim as a robot for `unimem deploy --robot robosuite`\n  \
unimem sim table --config configs/sim-table-cpu.yaml --quick      # the closed-loop ablation table (`unimem sim table --help`)\n\n\
`demos` is `record`; every subcommand's own --help: `unimem sim record --help`. MUJOCO_GL defaults to egl. See docs/sim.md."
)]
pub struct SimArgs {
    /// The sim venv's Python (default: sim/.venv/bin/python beside the repository).
    #[arg(long, value_name = "PYTHON")]
    pub python: Option<PathBuf>,
    /// Subcommand and its arguments: demos | record | check | eval | score | serve-oracle | serve-env | bench | table.
    #[arg(required = true, allow_hyphen_values = true)]
    pub args: Vec<String>,
}

/// `unimem sim table`: parsed here (the other subcommands are the Python package's).
#[derive(Parser, Debug)]
#[command(
    name = "unimem sim table",
    about = "The closed-loop ablation table: robosuite tasks x memory modes, every stage a unimem subcommand",
    after_help = "Examples:\n  \
unimem sim table --config configs/sim-table-cpu.yaml --dry-run          # the plan: every stage, its folder, done or not, its command\n  \
unimem sim table --config configs/sim-table-cpu.yaml --quick            # quick: 2 tasks x 2 modes, 10 eval episodes\n  \
unimem sim table --config configs/sim-table-cpu.yaml                    # the whole table (run it again to resume)\n  \
unimem sim table --config configs/sim-table-cpu.yaml --task PlateRecall --mode full --mode no_memory\n  \
unimem sim table --config configs/sim-table-cpu.yaml --jobs 1           # one stage chain at a time (the config says 2)\n  \
unimem sim table --config configs/sim-table-cpu.yaml --report-only      # redraw the results from the cell files\n\n\
Per task: `unimem sim demos` (scripted demos) -> `unimem label`; per task x mode: `unimem train` (the \
config's train template with the mode's overrides) -> `unimem export` -> `unimem deploy --robot robosuite` \
against `unimem sim serve-env` on a free port. Each stage is a subprocess of this binary with its output in \
OUT/logs/, in a folder OUT/<stage>/<task>[-<mode>]-<key> keyed by the SHA-256 of its inputs and the \
upstream key; DONE.json marks it finished, so a re-run skips it (an unfinished training run resumes). \
With --jobs N (config `jobs:`) up to N chains run at once: a task's demos -> label, and, once its \
labels are there, each of its cells' train -> export -> eval; what is written does not depend on N. \
Each cell gets <cells>/<task>-<mode>.json (config `cells:`, default OUT/cells: N, successes, metric, \
95 % Wilson interval, event precision/recall, train steps and time, parameters, bundle, Rerun \
recordings, commit, the key of all its inputs) and its deploy report beside it; the results are \
<results>.md and <results>.png (with --quick: <results>-quick.*, cells in <cells>-quick/; with an \
--episodes that differs from the config's, -n<N> besides). A cell whose file carries the key this \
config gives and whose stages are not on this machine counts as done, so a table whose cell files \
are committed resumes on another machine. \
See docs/sim.md, \"The ablation table\"."
)]
pub struct TableArgs {
    /// Table config (configs/sim-table-cpu.yaml).
    #[arg(long, value_name = "FILE")]
    pub config: PathBuf,
    /// Only this task (repeatable; default: the config's tasks).
    #[arg(long = "task", value_name = "TASK")]
    pub tasks: Vec<String>,
    /// Only this mode (repeatable; default: the config's modes).
    #[arg(long = "mode", value_name = "MODE")]
    pub modes: Vec<String>,
    /// The config's `quick:` tasks, modes and eval episodes.
    #[arg(long)]
    pub quick: bool,
    /// Eval episodes per cell (overrides eval.episodes / quick.episodes).
    #[arg(long, value_name = "N")]
    pub episodes: Option<usize>,
    /// Print every stage with its folder, status and command; run nothing.
    #[arg(long, conflicts_with = "report_only")]
    pub dry_run: bool,
    /// Only rewrite the results (markdown + PNG) from the cell files.
    #[arg(long)]
    pub report_only: bool,
    /// Stage chains run at once: a task's demos -> label, a cell's train -> export -> eval
    /// (default: the config's `jobs:`, else 1; --dry-run lists them as one job runs them).
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u64).range(1..))]
    pub jobs: Option<u64>,
}

fn run_table(python: Option<PathBuf>, rest: &[String]) -> Result<()> {
    let t = TableArgs::try_parse_from(
        std::iter::once("unimem sim table".to_string()).chain(rest.iter().cloned()),
    )
    .unwrap_or_else(|e| e.exit());
    let words = results_command(std::env::args());
    let o = TableOptions {
        config: t.config,
        tasks: t.tasks,
        modes: t.modes,
        quick: t.quick,
        episodes: t.episodes,
        dry_run: t.dry_run,
        report_only: t.report_only,
        python,
        jobs: t.jobs.map(|j| j as usize),
        command_line: words.join(" "),
    };
    let r = sim_table::run_table(&o)?;
    let mut out = super::stdout();
    for l in &r.plan {
        writeln!(out, "{l}")?;
    }
    if o.dry_run {
        writeln!(
            out,
            "{} stage(s) done, the others would run; nothing was run (--dry-run)",
            r.stages_cached
        )?;
    }
    if let (Some(md), Some(png)) = (&r.markdown, &r.png) {
        writeln!(
            out,
            "{} cell(s){}; {} stage(s) run, {} cached; wrote {} and {}",
            r.cells,
            if r.cells_committed > 0 {
                format!(" and {} finished elsewhere", r.cells_committed)
            } else {
                String::new()
            },
            r.stages_run,
            r.stages_cached,
            md.display(),
            png.display()
        )?;
    }
    Ok(())
}

/// The command line the results name: without `--report-only`, `--dry-run` and `--jobs N`,
/// which change neither the cells nor the results.
fn results_command(args: impl Iterator<Item = String>) -> Vec<String> {
    let mut words = vec!["unimem".to_string()];
    let mut args = args.skip(1);
    while let Some(w) = args.next() {
        if w == "--jobs" {
            args.next();
        } else if !(w == "--report-only" || w == "--dry-run" || w.starts_with("--jobs=")) {
            words.push(w);
        }
    }
    words
}

pub fn run(a: SimArgs) -> Result<()> {
    if a.args.first().map(String::as_str) == Some("table") {
        return run_table(a.python.clone(), &a.args[1..]);
    }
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

#[cfg(test)]
mod tests {
    use clap::CommandFactory;

    #[test]
    fn table_command_line_is_consistent() {
        super::TableArgs::command().debug_assert();
    }

    #[test]
    fn sim_table_results_command_leaves_out_jobs_and_report_flags() {
        let args = "unimem sim table --config c.yaml --jobs 2 --quick --jobs=3 --dry-run --report-only --task UpDown";
        assert_eq!(
            super::results_command(args.split(' ').map(String::from)).join(" "),
            "unimem sim table --config c.yaml --quick --task UpDown"
        );
    }
}
