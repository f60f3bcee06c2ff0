use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{anyhow, bail, Context, Result};
use clap::Args;

use crate::dataset::Dataset;
use crate::samples::{self, Loader, Mode, SampleIndex, SamplesConfig};

#[derive(Args, Debug)]
#[command(after_help = "Examples:\n  \
unimem label --task TapScoopPour --overwrite && unimem samples --task TapScoopPour\n  \
unimem samples --task TapScoopPour --sheet sheet.png     # look at a few samples\n  \
unimem samples --task UpDown --dataset out/labeled/panda_sim_v30 --mode video\n  \
unimem samples --task TapScoopPour --bench 20            # samples/s through the loader\n\n\
Settings (K, keyframe window, mode, dropout, padding, decisive ranges, loader) come from \
configs/samples/<TASK>.yaml or --config FILE: see docs/samples.md.")]
pub struct SamplesArgs {
    /// A labeled dataset (written by `unimem label`). Default: out/labeled/xarm_tapscooppour_v21.
    #[arg(long, value_name = "DIR")]
    pub dataset: Option<PathBuf>,
    /// Sample config configs/samples/<TASK>.yaml.
    #[arg(long)]
    pub task: Option<String>,
    /// Sample config file (instead of --task).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Override the config's mode: full | text_only | keyframe_only | no_memory | video.
    #[arg(long)]
    pub mode: Option<String>,
    #[arg(long)]
    pub seed: Option<u64>,
    /// Draws to tally (default: as many as the dataset has frames).
    #[arg(long)]
    pub draws: Option<u64>,
    /// Write a contact sheet of the first few samples.
    #[arg(long, value_name = "OUT.png")]
    pub sheet: Option<PathBuf>,
    /// Samples on the sheet.
    #[arg(long, default_value_t = 4)]
    pub sheet_samples: usize,
    /// Replace frames that fail to decode with black and count them, instead of failing.
    #[arg(long)]
    pub skip_bad_frames: bool,
    /// Run this many batches through the loader and report samples/s and memory.
    #[arg(long, value_name = "BATCHES")]
    pub bench: Option<u64>,
    /// Decode threads (default: the config's, 0 = one per core).
    #[arg(long)]
    pub threads: Option<usize>,
    #[arg(long)]
    pub batch_size: Option<usize>,
    /// Write the plans of the benchmarked batches (JSON lines) for benchmarks/loader_vs_lerobot.py.
    #[arg(long, value_name = "FILE")]
    pub plans_out: Option<PathBuf>,
    /// Folder of task files (for the event vocabulary).
    #[arg(long, value_name = "DIR")]
    pub tasks_dir: Option<PathBuf>,
    #[arg(long)]
    pub json: bool,
}

fn config_dir() -> PathBuf {
    crate::util::repo_dir("configs").join("samples")
}

/// The config of `--config` or `--task`, checked against the task file's event vocabulary.
pub fn resolve_config(
    task: Option<&str>,
    config: Option<&Path>,
    tasks_dir: Option<&Path>,
) -> Result<SamplesConfig> {
    let path = match (config, task) {
        (Some(p), _) => p.to_path_buf(),
        (None, Some(t)) => {
            let p = config_dir().join(format!("{t}.yaml"));
            if !p.is_file() {
                bail!(
                    "no sample config {} (available: {})",
                    p.display(),
                    list_configs().join(", ")
                );
            }
            p
        }
        (None, None) => bail!(
            "name a sample config with --task NAME or --config FILE (available: {})",
            list_configs().join(", ")
        ),
    };
    let cfg = SamplesConfig::load(&path)?;
    if let Some(name) = cfg.task.clone().or_else(|| task.map(str::to_string)) {
        let dir = tasks_dir
            .map(Path::to_path_buf)
            .unwrap_or_else(|| crate::util::repo_dir("tasks"));
        let t = crate::label::load_task(&dir, &name)
            .with_context(|| format!("{}: task {name:?}", path.display()))?;
        let vocab: Vec<(String, i64)> = t.events.values().map(|e| (e.name.clone(), e.id)).collect();
        cfg.check_events(&vocab, &t.path.display().to_string())?;
    } else if !cfg.decisive.is_empty() {
        bail!("{}: decisive ranges name events, so the config needs `task:` (the task file with the vocabulary)", path.display());
    }
    Ok(cfg)
}

fn list_configs() -> Vec<String> {
    crate::label::list_tasks(&config_dir())
        .map(|v| v.into_iter().map(|(n, _)| n).collect())
        .unwrap_or_default()
}

fn peak_rss_mib() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let l = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    Some(l.split_whitespace().nth(1)?.parse::<f64>().ok()? / 1024.0)
}

pub fn run(a: SamplesArgs) -> Result<()> {
    let mut o = super::stdout();
    let mut cfg = resolve_config(
        a.task.as_deref(),
        a.config.as_deref(),
        a.tasks_dir.as_deref(),
    )?;
    if let Some(m) = &a.mode {
        cfg.mode = Mode::parse(m).ok_or_else(|| {
            anyhow!(
                "--mode {m:?}: expected one of full, text_only, keyframe_only, no_memory, video"
            )
        })?;
    }
    if let Some(s) = a.seed {
        cfg.seed = s;
    }
    if let Some(b) = a.batch_size {
        cfg.loader.batch_size = b.max(1);
    }
    let root = a.dataset.clone().unwrap_or_else(|| {
        let name = crate::util::default_dataset()
            .file_name()
            .map(|s| s.to_owned())
            .unwrap_or_default();
        PathBuf::from("out/labeled").join(name)
    });
    if !root.is_dir() {
        bail!("no labeled dataset at {}: run `unimem label --task <TASK>` first (it writes out/labeled/<name>), or pass --dataset", root.display());
    }
    let ds = Dataset::open(&root)?;
    let index = Arc::new(SampleIndex::load(&ds, &cfg)?);
    let draws = a.draws.unwrap_or(index.total_frames() as u64);
    let report = tally(&index, &cfg, draws);
    let loader = if a.sheet.is_some() || a.bench.is_some() {
        Some(Arc::new(Loader::new(
            index.clone(),
            cfg.clone(),
            a.threads.unwrap_or(0),
            a.skip_bad_frames,
        )?))
    } else {
        None
    };
    // The sheet is written before the report is printed: a reader that closes stdout early
    // (`| head`) ends the command, and must not cost the file that was asked for.
    if let (Some(p), Some(loader)) = (&a.sheet, &loader) {
        let plans = (0..a.sheet_samples.max(1) as u64)
            .map(|d| samples::plan_draw(&index, &cfg, d))
            .collect();
        let b = loader.load(plans)?;
        warn_skipped(b.skipped_frames);
        samples::sheet::write_sheet(p, &index, &b, a.sheet_samples)?;
        eprintln!("wrote {}", p.display());
    }
    if a.json {
        writeln!(o, "{}", serde_json::to_string_pretty(&report)?)?;
    } else {
        print_report(&report)?;
    }
    if let (Some(n), Some(loader)) = (a.bench, &loader) {
        bench(loader, &cfg, n, a.plans_out.as_deref())?;
    }
    Ok(())
}

fn warn_skipped(n: usize) {
    if n > 0 {
        eprintln!("warning: {n} frame(s) failed to decode and were replaced with black (--skip-bad-frames)");
    }
}

fn bench(
    loader: &Arc<Loader>,
    cfg: &SamplesConfig,
    batches: u64,
    plans_out: Option<&Path>,
) -> Result<()> {
    let mut o = super::stdout();
    let mut out = match plans_out {
        Some(p) => Some(std::io::BufWriter::new(
            std::fs::File::create(p).with_context(|| format!("{}: cannot create", p.display()))?,
        )),
        None => None,
    };
    let mut stream = loader.stream(0);
    let t0 = std::time::Instant::now();
    let mut first_s = 0.0;
    let mut n = 0usize;
    let mut skipped = 0;
    for b in 0..batches {
        let batch = stream
            .next()
            .ok_or_else(|| anyhow!("the loader stopped"))??;
        if b == 0 {
            first_s = t0.elapsed().as_secs_f64();
        }
        n += batch.plans.len();
        skipped += batch.skipped_frames;
        if let Some(w) = out.as_mut() {
            for p in &batch.plans {
                let frames: Vec<Vec<Option<usize>>> = p
                    .slots
                    .iter()
                    .map(|s| s.iter().map(|x| x.source()).collect())
                    .collect();
                writeln!(
                    w,
                    "{}",
                    serde_json::json!({"draw": p.draw, "episode": p.episode, "t": p.t, "frames": frames})
                )?;
            }
        }
    }
    let total = t0.elapsed().as_secs_f64();
    stream.shutdown();
    warn_skipped(skipped);
    let steady = if batches > 1 {
        (n - cfg.loader.batch_size) as f64 / (total - first_s)
    } else {
        n as f64 / total
    };
    writeln!(
        o,
        "bench: {n} samples in {total:.2}s = {:.1} samples/s overall, {steady:.1} samples/s after the first batch \
         ({} threads, batch {}, {}x{}, {} camera(s), {} frame(s) each, mode {})",
        n as f64 / total,
        loader.threads(),
        cfg.loader.batch_size,
        cfg.image_size[0],
        cfg.image_size[1],
        loader.index.cameras.len(),
        cfg.frames_per_camera(),
        cfg.mode
    )?;
    let st = &loader.stats;
    use std::sync::atomic::Ordering::Relaxed;
    writeln!(
        o,
        "bench: frames decoded {}, cache hits {}, caches {:.1} MiB of {} MiB (decoded) + {:.1} MiB of {} MiB (resized), peak RSS {}",
        st.decoded.load(Relaxed),
        st.cache_hits.load(Relaxed),
        loader.cache_bytes().0 as f64 / (1 << 20) as f64,
        cfg.loader.cache_mib,
        loader.cache_bytes().1 as f64 / (1 << 20) as f64,
        cfg.loader.resized_cache_mib,
        peak_rss_mib().map(|m| format!("{m:.0} MiB")).unwrap_or_else(|| "unknown".into())
    )?;
    Ok(())
}

#[derive(Debug, serde::Serialize)]
pub struct Report {
    pub dataset: String,
    pub mode: Mode,
    pub num_frames: usize,
    pub frames: usize,
    pub episodes: usize,
    pub draws: u64,
    /// event name → (frames in the dataset, draws)
    pub per_event: BTreeMap<String, (usize, u64)>,
    /// effective inputs after dropout → draws
    pub per_mode: BTreeMap<String, u64>,
    pub decisive_frames: usize,
    pub decisive_share_expected: f64,
    pub decisive_share_drawn: f64,
    /// memory entries (0..K-1) → draws
    pub memory_sizes: BTreeMap<usize, u64>,
    /// History string → draws
    pub histories: BTreeMap<String, u64>,
    /// Frames whose History lists an event whose label window has not ended yet.
    pub history_before_window_end: usize,
    /// Decisive ranges whose event never occurs in the dataset's event table (they mark nothing).
    pub decisive_events_absent: Vec<String>,
}

/// Counts over `draws` draws of the sampler (no decoding).
pub fn tally(index: &SampleIndex, cfg: &SamplesConfig, draws: u64) -> Report {
    let mut per_event: BTreeMap<String, (usize, u64)> = BTreeMap::new();
    for ep in &index.episodes {
        for &l in &ep.labels {
            per_event.entry(index.event_name(l)).or_default().0 += 1;
        }
    }
    let mut per_mode = BTreeMap::new();
    let mut memory_sizes = BTreeMap::new();
    let mut histories = BTreeMap::new();
    let mut decisive = 0u64;
    for d in 0..draws {
        let p = samples::plan_draw(index, cfg, d);
        per_event.entry(index.event_name(p.label)).or_default().1 += 1;
        *per_mode.entry(p.effective.to_string()).or_insert(0) += 1;
        *memory_sizes.entry(p.memory.len()).or_insert(0) += 1;
        if let Some(h) = &p.history {
            *histories.entry(h.clone()).or_insert(0) += 1;
        }
        decisive += p.decisive as u64;
    }
    let mut leaks = 0;
    for ep in &index.episodes {
        for t in 0..ep.len {
            if ep
                .events
                .iter()
                .any(|e| e.history_from <= t as i64 && e.window_end.is_some_and(|we| we >= t))
            {
                leaks += 1;
            }
        }
    }
    Report {
        dataset: index.root.display().to_string(),
        mode: cfg.mode,
        num_frames: cfg.num_frames,
        frames: index.total_frames(),
        episodes: index.episodes.len(),
        draws,
        per_event,
        per_mode,
        decisive_frames: index.decisive_frames(),
        decisive_share_expected: index.decisive_share(),
        decisive_share_drawn: if draws > 0 {
            decisive as f64 / draws as f64
        } else {
            0.0
        },
        memory_sizes,
        histories,
        history_before_window_end: leaks,
        decisive_events_absent: cfg
            .decisive
            .iter()
            .filter(|d| !index.vocabulary.values().any(|(n, _)| *n == d.after))
            .map(|d| d.after.clone())
            .collect(),
    }
}

fn print_report(r: &Report) -> Result<()> {
    let mut o = super::stdout();
    writeln!(
        o,
        "{}: {} episodes, {} frames = {} samples (one per frame); mode {}, K = {}",
        r.dataset, r.episodes, r.frames, r.frames, r.mode, r.num_frames
    )?;
    writeln!(o, "tallied {} weighted draws (with replacement)", r.draws)?;
    writeln!(
        o,
        "  {:<24} {:>8} {:>8} {:>8}",
        "event label", "frames", "draws", "share"
    )?;
    for (e, (f, d)) in &r.per_event {
        writeln!(
            o,
            "  {:<24} {:>8} {:>8} {:>7.1}%",
            e,
            f,
            d,
            100.0 * *d as f64 / r.draws.max(1) as f64
        )?;
    }
    writeln!(o, "  inputs after dropout:")?;
    for (m, d) in &r.per_mode {
        writeln!(
            o,
            "  {:<24} {:>8} draws {:>7.1}%",
            m,
            d,
            100.0 * *d as f64 / r.draws.max(1) as f64
        )?;
    }
    writeln!(
        o,
        "decisive frames: {} of {} ({:.1}% of frames); effective decisive share of draws: {:.1}% expected, {:.1}% drawn",
        r.decisive_frames,
        r.frames,
        100.0 * r.decisive_frames as f64 / r.frames.max(1) as f64,
        100.0 * r.decisive_share_expected,
        100.0 * r.decisive_share_drawn
    )?;
    writeln!(
        o,
        "memory entries per sample: {}",
        r.memory_sizes
            .iter()
            .map(|(k, v)| format!("{k}: {v}"))
            .collect::<Vec<_>>()
            .join(", ")
    )?;
    for e in &r.decisive_events_absent {
        writeln!(o, "warning: decisive event `{e}` never occurs in this dataset's meta/events.jsonl, so its range marks nothing")?;
    }
    if r.history_before_window_end > 0 {
        writeln!(
            o,
            "note: {} frame(s) show a History phrase before its label window ends (the task's history delay is shorter than its window)",
            r.history_before_window_end
        )?;
    }
    writeln!(o, "History strings seen ({}):", r.histories.len())?;
    let mut h: Vec<_> = r.histories.iter().collect();
    h.sort_by(|a, b| b.1.cmp(a.1).then(a.0.cmp(b.0)));
    for (s, n) in h {
        writeln!(o, "  {n:>7}  {s}")?;
    }
    Ok(())
}
