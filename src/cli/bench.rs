use std::time::Instant;

use anyhow::Result;
use clap::{Args, ValueEnum};

use super::DatasetArg;
use crate::dataset::{bench, stats, Dataset};

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum Which {
    /// Dataset read and `stats` against a bare parquet column scan.
    Dataset,
    /// `label` (without and with writing) against a bare scan of the signal columns it reads.
    Label,
}

#[derive(Args, Debug)]
#[command(
    after_help = "Runs each measurement --repeat times and reports the best, with ratios against the \
baseline measured in the same run.\n\nExample (the 1,000-episode dataset comes from tools/gen_samples.py):\n  \
unimem bench dataset --dataset out/bench/tapscooppour_1000 --repeat 3"
)]
pub struct BenchArgs {
    #[arg(value_enum, default_value = "dataset")]
    pub which: Which,
    #[command(flatten)]
    pub dataset: DatasetArg,
    #[arg(long, default_value_t = 3)]
    pub repeat: usize,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
    /// Task for `bench label`.
    #[arg(long, default_value = "TapScoopPour")]
    pub task: String,
}

fn best<T>(repeat: usize, mut f: impl FnMut() -> Result<T>) -> Result<(f64, T)> {
    let mut best = f64::INFINITY;
    let mut out = None;
    for _ in 0..repeat.max(1) {
        let t = Instant::now();
        let r = f()?;
        best = best.min(t.elapsed().as_secs_f64());
        out = Some(r);
    }
    Ok((best, out.unwrap()))
}

pub fn run(a: BenchArgs) -> Result<()> {
    match a.which {
        Which::Dataset => run_dataset(a),
        Which::Label => run_label(a),
    }
}

fn run_label(a: BenchArgs) -> Result<()> {
    use crate::label::{self, run as lrun};
    let root = a.dataset.path();
    let ds = Dataset::open(&root)?;
    let task = label::load_task(&crate::util::repo_dir("tasks"), &a.task)?;
    let labelers = label::load_labelers(&crate::util::repo_dir("labelers"))?;
    let labeler = label::detect_labeler(&labelers, &lrun::feature_names(&ds), Some(&task))?.clone();
    let present = lrun::feature_names(&ds);
    let signal_cols: Vec<String> = labeler
        .columns(Some(&task.signal_names()))
        .into_iter()
        .filter(|c| present.contains(c))
        .collect();
    let cols: Vec<&str> = signal_cols.iter().map(String::as_str).collect();
    let (t_scan, rows) = best(a.repeat, || bench::bare_scan(&root, Some(&cols)))?;
    let opts = lrun::LabelRunOptions::default();
    let (t_label, events) = best(a.repeat, || {
        let r = lrun::label_dataset(&ds, &task, &labeler, &opts, &|| {})?;
        Ok(r.summary.found.values().sum::<usize>())
    })?;
    let tmp = crate::dataset::atomic::staging_path(
        &std::env::temp_dir().join("unimem-bench-label"),
        "out",
    );
    let wopts = lrun::LabelRunOptions {
        out: Some(tmp.clone()),
        overwrite: true,
        ..Default::default()
    };
    let (t_write, _) = best(a.repeat, || {
        lrun::label_dataset(&ds, &task, &labeler, &wopts, &|| {}).map(|_| ())
    })?;
    let _ = std::fs::remove_dir_all(&tmp);
    let threads = rayon::current_num_threads();
    let r = serde_json::json!({
        "dataset": root.display().to_string(), "task": task.name, "episodes": ds.num_episodes(), "rows": rows,
        "signal_columns": signal_cols, "events_found": events, "threads": threads,
        "bare_scan_signal_columns_s": t_scan, "label_s": t_label, "label_vs_scan": t_label / t_scan,
        "label_and_write_s": t_write, "label_and_write_vs_scan": t_write / t_scan,
    });
    if a.json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        println!(
            "{} episodes, {rows} rows, task {}, {threads} threads, best of {}",
            ds.num_episodes(),
            task.name,
            a.repeat
        );
        println!("bare scan of {:?}   {t_scan:8.3} s", signal_cols);
        println!(
            "unimem label (no write)   {t_label:8.3} s  {:.2}x scan  ({events} events)",
            t_label / t_scan
        );
        println!(
            "unimem label + write      {t_write:8.3} s  {:.2}x scan",
            t_write / t_scan
        );
    }
    Ok(())
}

fn run_dataset(a: BenchArgs) -> Result<()> {
    let root = a.dataset.path();
    let ds = Dataset::open(&root)?;
    let feats = ds.numeric_features();
    let cols: Vec<&str> = feats.iter().map(String::as_str).collect();
    let (t_scan, rows) = best(a.repeat, || bench::bare_scan(&root, Some(&cols)))?;
    let (t_read, _) = best(a.repeat, || {
        let mut n = 0;
        for i in 0..ds.num_episodes() {
            n += ds.read_episode_columns(i, Some(&cols))?.len();
        }
        Ok(n)
    })?;
    let (t_stats, _) = best(a.repeat, || stats::dataset_stats(&ds, &feats, &|| {}))?;
    let threads = rayon::current_num_threads();
    let r = serde_json::json!({
        "dataset": root.display().to_string(), "episodes": ds.num_episodes(), "rows": rows, "numeric_features": feats.len(),
        "threads": threads,
        "bare_scan_s": t_scan, "bare_scan_rows_per_s": rows as f64 / t_scan,
        "dataset_read_s": t_read, "dataset_read_rows_per_s": rows as f64 / t_read, "read_vs_scan": t_read / t_scan,
        "stats_s": t_stats, "stats_rows_per_s": rows as f64 / t_stats, "stats_vs_scan": t_stats / t_scan,
    });
    if a.json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        println!(
            "{} episodes, {rows} rows, {} numeric features, {threads} threads, best of {}",
            ds.num_episodes(),
            feats.len(),
            a.repeat
        );
        println!(
            "bare parquet scan   {t_scan:8.3} s  {:>12.0} rows/s",
            rows as f64 / t_scan
        );
        println!(
            "dataset read        {t_read:8.3} s  {:>12.0} rows/s  {:.2}x scan",
            rows as f64 / t_read,
            t_read / t_scan
        );
        println!(
            "unimem stats        {t_stats:8.3} s  {:>12.0} rows/s  {:.2}x scan",
            rows as f64 / t_stats,
            t_stats / t_scan
        );
    }
    Ok(())
}
