use std::path::PathBuf;

use anyhow::Result;
use clap::Args;

use super::DatasetArg;
use crate::dataset::{stats, Dataset};

#[derive(Args, Debug)]
#[command(
    after_help = "Writes <out>/stats.json (lerobot's meta/stats.json format) and <out>/norm_stats.json \
(openpi's format, from --state-key and --action-key). Only parquet is read: no video is decoded.\n\n\
Example:\n  unimem stats --dataset data-samples/panda_sim_v30 --out out/stats/panda"
)]
pub struct StatsArgs {
    #[command(flatten)]
    pub dataset: DatasetArg,
    /// Output folder. Default: out/stats/<dataset folder name>.
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Feature used as openpi's "state".
    #[arg(long, default_value = "observation.state")]
    pub state_key: String,
    /// Feature used as openpi's "actions".
    #[arg(long, default_value = "action")]
    pub action_key: String,
    /// Also replace the dataset's own meta/stats.json (atomically).
    #[arg(long)]
    pub write_into_dataset: bool,
    /// No progress bar.
    #[arg(long, short)]
    pub quiet: bool,
}

pub fn run(a: StatsArgs) -> Result<()> {
    let mut o = super::stdout();
    let root = a.dataset.path();
    let ds = Dataset::open(&root)?;
    let features = ds.numeric_features();
    let pb = crate::util::progress(ds.num_episodes() as u64, "stats", a.quiet);
    let st = stats::dataset_stats(&ds, &features, &|| pb.inc(1))?;
    pb.finish_and_clear();
    let out = a.out.clone().unwrap_or_else(|| {
        PathBuf::from("out/stats").join(
            root.file_name()
                .map(|n| n.to_os_string())
                .unwrap_or_else(|| "dataset".into()),
        )
    });
    let lerobot = stats::lerobot_stats_json(&st);
    stats::write_json_pretty(&out.join("stats.json"), &lerobot)?;
    match stats::openpi_norm_stats_json(&st, &a.state_key, &a.action_key) {
        Ok(v) => stats::write_json_pretty(&out.join("norm_stats.json"), &v)?,
        Err(e) => eprintln!("warning: norm_stats.json not written: {e:#}"),
    }
    if a.write_into_dataset {
        stats::write_json_pretty(&ds.root().join("meta/stats.json"), &lerobot)?;
    }
    writeln!(
        o,
        "{} features over {} episodes, {} frames -> {}",
        st.len(),
        ds.num_episodes(),
        ds.meta.total_frames(),
        out.display()
    )?;
    Ok(())
}
