//! The `unimem` command line: each subcommand turns flags into one library call.

use std::fmt;
use std::io::{ErrorKind, Write as _};
use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Args, Parser, Subcommand};

mod bench;
mod deploy;
mod import;
mod infer;
mod info;
mod label;
mod mark;
pub mod samples;
mod sim;
mod stats;
mod tokenizer;
mod train;
mod verify;
pub mod xarm;

#[derive(Parser, Debug)]
#[command(
    name = "unimem",
    version,
    about = "Memory for vision-language-action policies: label LeRobot data, check it, train, deploy",
    long_about = "unimem runs the UniMem pipeline on LeRobot datasets (v2.1 and v3.0).\n\n\
Every command takes the dataset as --dataset DIR and defaults to the bundled data-samples.\n\n\
Start with:\n  unimem info             what is in a dataset\n  unimem import           a new dataset from raw episodes (what the sim recorder writes)\n  unimem stats            normalization stats from parquet, no video decoding\n  unimem label --task T   detect task events and write a labeled dataset\n  unimem mark --task T    mark true event frames in a local web page (to score and fit the rules)\n  unimem verify           a Rerun recording of the labels to check them\n  unimem train --config configs/tiny-cpu.yaml   fine-tune (LoRA) with the event head and keyframe memory\n  unimem export / serve / deploy                bundle the model, serve openpi clients, run a robot"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Write a new LeRobot dataset from a raw episode folder (manifest.json + safetensors per episode).
    Import(import::ImportArgs),
    /// Print a dataset's version, fps, episodes, frames, features, cameras and tasks.
    Info(info::InfoArgs),
    /// Compute min/max/mean/std/count and q01..q99 for every numeric feature (parquet only).
    Stats(stats::StatsArgs),
    /// Label task events with declarative rules and write a labeled LeRobot dataset.
    Label(label::LabelArgs),
    /// Serve a local page to mark where events really happen (video, signals, rule detections), for fitting the rules.
    Mark(mark::MarkArgs),
    /// Write a Rerun recording of a labeled dataset (cameras, signals, events, History) to check the labels.
    Verify(verify::VerifyArgs),
    /// Training samples of a labeled dataset: counts per event and mode, decisive share, History strings, contact sheet, loader benchmark.
    Samples(samples::SamplesArgs),
    /// Loopback xArm6 controller simulator (port 502 + report ports 30000-30003) that the official SDK accepts.
    XarmSim(xarm::XarmSimArgs),
    /// Talk to an xArm6 or the simulator: status | home | estop | replay | bench.
    Xarm(xarm::XarmArgs),
    /// LoRA fine-tune pi0.5 with the event head and keyframe encoder from one YAML config (resumable).
    Train(train::TrainArgs),
    /// Write the bundle the runtime loads (merged weights, configs, tokenizer, norm stats, manifest).
    Export(train::ExportArgs),
    /// Serve a bundle to openpi clients over WebSocket (memory kept per connection).
    Serve(deploy::ServeArgs),
    /// Run the memory loop on an xArm6 (real-time chunking, safety layer) or the robosuite tasks.
    Deploy(deploy::DeployArgs),
    /// The robosuite tasks (sim/): scripted demos, rollouts against a policy server, scoring, the env server.
    Sim(sim::SimArgs),
    /// Run pi0.5 once on stored input tensors (parity checks, latency).
    Infer(infer::InferArgs),
    /// Tokenizers for models trained from scratch: `unimem tokenizer train`.
    Tokenizer(tokenizer::TokenizerArgs),
    /// Measure throughput against baselines run in the same process.
    Bench(bench::BenchArgs),
}

/// The dataset argument every command shares.
#[derive(Args, Debug, Clone)]
pub struct DatasetArg {
    /// LeRobot dataset folder (v2.1 or v3.0). Default: the bundled data-samples/xarm_tapscooppour_v21.
    #[arg(long, value_name = "DIR")]
    pub dataset: Option<PathBuf>,
}

impl DatasetArg {
    pub fn path(&self) -> PathBuf {
        self.dataset
            .clone()
            .unwrap_or_else(crate::util::default_dataset)
    }
}

/// `--set KEY=VALUE` flags as (key, value) pairs.
pub fn parse_sets(sets: &[String]) -> anyhow::Result<Vec<(String, String)>> {
    sets.iter()
        .map(|s| {
            s.split_once('=')
                .map(|(k, v)| (k.to_string(), v.to_string()))
                .ok_or_else(|| anyhow::anyhow!("--set {s:?}: expected KEY=VALUE"))
        })
        .collect()
}

/// Command output: `writeln!(stdout(), ...)?` instead of `println!`, which panics when the reader
/// has gone away (`unimem samples | head`). The error ends the command and [`main`] exits 0
/// without a message.
pub fn stdout() -> Stdout {
    Stdout
}

/// See [`stdout`]; `write!`/`writeln!` call its `write_fmt`.
pub struct Stdout;

impl Stdout {
    pub fn write_fmt(&mut self, args: fmt::Arguments) -> Result<(), StdoutError> {
        std::io::stdout()
            .lock()
            .write_fmt(args)
            .map_err(StdoutError)
    }
}

/// A failed write of command output. Its own type, so that [`main`] tells a reader that went
/// away from a broken pipe elsewhere (a robot or client socket), which stays an error.
#[derive(Debug)]
pub struct StdoutError(pub std::io::Error);

impl fmt::Display for StdoutError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "writing to stdout: {}", self.0)
    }
}

impl std::error::Error for StdoutError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        Some(&self.0)
    }
}

fn stdout_closed(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        c.downcast_ref::<StdoutError>()
            .is_some_and(|s| s.0.kind() == ErrorKind::BrokenPipe)
    })
}

/// Exit status: 0 success (a closed stdout pipe included), 1 error, 2 usage (clap, in
/// `Cli::parse`). README.md "Exit codes" documents it.
pub fn main() -> ExitCode {
    let cli = Cli::parse();
    let res = match cli.command {
        Command::Info(a) => info::run(a),
        Command::Import(a) => import::run(a),
        Command::Stats(a) => stats::run(a),
        Command::Bench(a) => bench::run(a),
        Command::Label(a) => label::run(a),
        Command::Mark(a) => mark::run(a),
        Command::Infer(a) => infer::run(a),
        Command::Tokenizer(a) => tokenizer::run(a),
        Command::Train(a) => train::run(a),
        Command::Serve(a) => deploy::run_serve(a),
        Command::Sim(a) => sim::run(a),
        Command::Deploy(a) => deploy::run_deploy(a),
        Command::Export(a) => train::run_export(a),
        Command::Verify(a) => verify::run(a),
        Command::Samples(a) => samples::run(a),
        Command::XarmSim(a) => xarm::run_sim(&a),
        Command::Xarm(a) => xarm::run(&a, Some(&xarm::load_xarm_episode)),
    };
    // Output still buffered is written here, so its errors count like the others.
    let res = res.and_then(|()| std::io::stdout().flush().map_err(|e| StdoutError(e).into()));
    match res {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) if stdout_closed(&e) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

#[cfg(test)]
mod tests {
    use clap::CommandFactory;

    /// clap's own consistency checks (duplicate flags, bad defaults, conflicting ids) for every
    /// subcommand, which it otherwise runs only when that subcommand is parsed.
    #[test]
    fn command_line_is_consistent() {
        super::Cli::command().debug_assert();
    }

    #[test]
    fn deploy_and_xarm_share_the_connection_flags() {
        let cmd = super::Cli::command();
        let flags = |name: &str| -> Vec<String> {
            let sub = cmd.find_subcommand(name).unwrap();
            sub.get_arguments()
                .filter_map(|a| a.get_long().map(String::from))
                .collect()
        };
        for f in ["host", "port", "report-port", "safety"] {
            assert!(
                flags("deploy").contains(&f.to_string()),
                "deploy lacks --{f}"
            );
            assert!(flags("xarm").contains(&f.to_string()), "xarm lacks --{f}");
        }
        assert!(!flags("xarm").contains(&"config".to_string()));
    }
}

#[cfg(test)]
mod stdout_tests {
    use super::*;

    /// Only a closed stdout is a quiet success: a broken pipe to a robot or a client, or any
    /// other stdout error, is still an error.
    #[test]
    fn only_a_closed_stdout_counts_as_success() {
        let pipe = || std::io::Error::from(ErrorKind::BrokenPipe);
        let closed = anyhow::Error::from(StdoutError(pipe())).context("printing the report");
        assert!(stdout_closed(&closed));
        assert!(!stdout_closed(
            &anyhow::Error::from(pipe()).context("xArm socket")
        ));
        let denied = std::io::Error::from(ErrorKind::PermissionDenied);
        assert!(!stdout_closed(&anyhow::Error::from(StdoutError(denied))));
    }
}
