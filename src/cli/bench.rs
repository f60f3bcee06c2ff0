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
    /// Policy-call latency (single frame, cached K, uncached K) and control-loop jitter on a bundle.
    Runtime,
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
    /// Bundle for `bench runtime`.
    #[arg(long, default_value = "out/bundles/tiny-cpu")]
    pub bundle: std::path::PathBuf,
    /// Policy calls per variant for `bench runtime`.
    #[arg(long, default_value_t = 50)]
    pub calls: usize,
    /// Device for `bench runtime`: `cpu`, or `cuda:N` in a build with `--features cuda`.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// `bench runtime`: keep linear weights and the token embedding in this dtype in memory
    /// (`bf16` halves an f32 bundle's resident weights). Default: as stored.
    #[arg(long, value_enum, value_name = "DTYPE")]
    pub hold: Option<super::infer::DtypeArg>,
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
        Which::Runtime => run_runtime(a),
    }
}

/// A robot that only records when set points arrive (the loop's own timing, no I/O).
struct NullRobot {
    state: Vec<f32>,
}

impl crate::runtime::deploy::Robot for NullRobot {
    fn state(&mut self) -> Result<Vec<f32>> {
        Ok(self.state.clone())
    }
    fn send(&mut self, _: &[f32]) -> Result<()> {
        Ok(())
    }
    fn fault(&self) -> Option<String> {
        None
    }
    fn stop(&mut self) -> Result<()> {
        Ok(())
    }
}

fn run_runtime(a: BenchArgs) -> Result<()> {
    use crate::runtime::deploy::{self, percentile, DeployOptions};
    use crate::runtime::source::ReplaySource;
    use crate::runtime::{EncoderPath, Observation, Session};
    let mut o = super::stdout();
    let model = super::infer::load_policy(&a.bundle, false, &a.device, a.hold)?;
    let p = model.bundle.policy.clone();
    let root = a.dataset.path();
    let labeled =
        std::path::PathBuf::from("out/labeled").join(root.file_name().unwrap_or_default());
    let src_root = if labeled.is_dir() { labeled } else { root };
    let src = ReplaySource::open(&src_root, 0, Some(&p.cameras))?;
    let mut rows = Vec::new();
    for (name, path) in [
        ("single-frame", EncoderPath::SingleFrame),
        ("cached", EncoderPath::Cached),
        ("uncached", EncoderPath::Uncached),
    ] {
        let mut s = Session::new(model.clone(), path, 0)?;
        // K-1 real keyframes, so cached and uncached both attend to a full window
        for t in 0..p.num_frames.saturating_sub(1) {
            if path != EncoderPath::SingleFrame {
                s.add_keyframe(&src.frames[t * 10 % src.len()])?;
            }
        }
        s.memory.threshold = 2.0; // no event changes the window during the measurement
        let mut ms = Vec::with_capacity(a.calls);
        for i in 0..a.calls + 3 {
            let t = i % src.len();
            let o = Observation {
                frames: src.frames[t].clone(),
                state: src.states[t].clone(),
                prompt: src.task.clone(),
            };
            let t0 = Instant::now();
            s.step(&o, None)?;
            if i >= 3 {
                ms.push(t0.elapsed().as_secs_f64() * 1e3);
            }
        }
        rows.push((
            name,
            percentile(&ms, 0.5),
            percentile(&ms, 0.9),
            percentile(&ms, 0.99),
        ));
    }
    // control loop: 20 Hz actions at 40 Hz set points, policy in the loop, no robot I/O
    let mut robot = NullRobot {
        state: src.states[0].clone(),
    };
    let mut cams = src;
    let task = cams.task.clone();
    let opts = DeployOptions {
        control_hz: p.fps,
        servo_hz: 2.0 * p.fps,
        execution_horizon: (p.action_horizon / 2).max(1),
        max_steps: 200,
        stall_after_calls: None,
        quiet: true,
        rerun: None,
    };
    let stop = std::sync::atomic::AtomicBool::new(false);
    let r = deploy::run(
        Session::new(model.clone(), EncoderPath::Cached, 0)?,
        &mut robot,
        &mut cams,
        &task,
        &opts,
        &stop,
    )?;
    let single = rows[0].1;
    if a.json {
        let v: Vec<serde_json::Value> = rows.iter().map(|(n, p50, p90, p99)| serde_json::json!({"variant": n, "p50_ms": p50, "p90_ms": p90, "p99_ms": p99, "vs_single_frame": p50 / single})).collect();
        writeln!(
            o,
            "{}",
            serde_json::to_string_pretty(
                &serde_json::json!({"bundle": a.bundle, "calls": a.calls, "threads": rayon::current_num_threads(), "latency": v,
            "jitter_p50_us": percentile(&r.jitter_us, 0.5), "jitter_p99_us": percentile(&r.jitter_us, 0.99), "jitter_max_us": percentile(&r.jitter_us, 1.0), "starved_steps": r.starved_steps})
            )?
        )?;
    } else {
        writeln!(
            o,
            "policy call latency, {} calls each, bundle {} (K = {}, image {}, H = {}):",
            a.calls,
            a.bundle.display(),
            p.num_frames,
            p.image_size,
            p.action_horizon
        )?;
        for (n, p50, p90, p99) in &rows {
            writeln!(o, "  {n:<13} p50 {p50:7.2} ms  p90 {p90:7.2} ms  p99 {p99:7.2} ms  ({:.2}x single-frame)", p50 / single)?;
        }
        writeln!(o, "  uncached / cached = {:.2}x", rows[2].1 / rows[1].1)?;
        writeln!(
            o,
            "control loop ({} Hz set points, {} steps, policy in the loop): jitter p50 {:.0} us, p99 {:.0} us, max {:.0} us; {} starved steps",
            opts.servo_hz, r.steps, percentile(&r.jitter_us, 0.5), percentile(&r.jitter_us, 0.99), percentile(&r.jitter_us, 1.0), r.starved_steps
        )?;
    }
    Ok(())
}

fn run_label(a: BenchArgs) -> Result<()> {
    use crate::label::{self, run as lrun};
    let mut o = super::stdout();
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
    let tmp =
        crate::util::atomic::staging_path(&std::env::temp_dir().join("unimem-bench-label"), "out");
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
        writeln!(o, "{}", serde_json::to_string_pretty(&r)?)?;
    } else {
        writeln!(
            o,
            "{} episodes, {rows} rows, task {}, {threads} threads, best of {}",
            ds.num_episodes(),
            task.name,
            a.repeat
        )?;
        writeln!(o, "bare scan of {:?}   {t_scan:8.3} s", signal_cols)?;
        writeln!(
            o,
            "unimem label (no write)   {t_label:8.3} s  {:.2}x scan  ({events} events)",
            t_label / t_scan
        )?;
        writeln!(
            o,
            "unimem label + write      {t_write:8.3} s  {:.2}x scan",
            t_write / t_scan
        )?;
    }
    Ok(())
}

fn run_dataset(a: BenchArgs) -> Result<()> {
    let mut o = super::stdout();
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
        writeln!(o, "{}", serde_json::to_string_pretty(&r)?)?;
    } else {
        writeln!(
            o,
            "{} episodes, {rows} rows, {} numeric features, {threads} threads, best of {}",
            ds.num_episodes(),
            feats.len(),
            a.repeat
        )?;
        writeln!(
            o,
            "bare parquet scan   {t_scan:8.3} s  {:>12.0} rows/s",
            rows as f64 / t_scan
        )?;
        writeln!(
            o,
            "dataset read        {t_read:8.3} s  {:>12.0} rows/s  {:.2}x scan",
            rows as f64 / t_read,
            t_read / t_scan
        )?;
        writeln!(
            o,
            "unimem stats        {t_stats:8.3} s  {:>12.0} rows/s  {:.2}x scan",
            rows as f64 / t_stats,
            t_stats / t_scan
        )?;
    }
    Ok(())
}
