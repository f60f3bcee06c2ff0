//! The `unimem` command line: each subcommand turns flags into one library call.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Args, Parser, Subcommand};

mod bench;
mod info;
mod stats;

#[derive(Parser, Debug)]
#[command(
    name = "unimem",
    version,
    about = "Memory for vision-language-action policies: label LeRobot data, check it, train, deploy",
    long_about = "unimem runs the UniMem pipeline on LeRobot datasets (v2.1 and v3.0).\n\n\
Every command takes the dataset as --dataset DIR and defaults to the bundled data-samples.\n\n\
Start with:\n  unimem info             what is in a dataset\n  unimem stats            normalization stats from parquet, no video decoding"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Print a dataset's version, fps, episodes, frames, features, cameras and tasks.
    Info(info::InfoArgs),
    /// Compute min/max/mean/std/count and q01..q99 for every numeric feature (parquet only).
    Stats(stats::StatsArgs),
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
        self.dataset.clone().unwrap_or_else(crate::util::default_dataset)
    }
}

pub fn main() -> ExitCode {
    let cli = Cli::parse();
    let res = match cli.command {
        Command::Info(a) => info::run(a),
        Command::Stats(a) => stats::run(a),
        Command::Bench(a) => bench::run(a),
    };
    match res {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
