use std::path::PathBuf;

use anyhow::{bail, Result};
use clap::Args;

use crate::verify::{self, Sink, VerifyOptions, RERUN_VERSION};

#[derive(Args, Debug)]
#[command(after_help = "Examples:\n  \
unimem label --task TapScoopPour && unimem verify      # labeled xArm sample -> out/verify/xarm_tapscooppour_v21.rrd\n  \
unimem verify --dataset out/labeled/panda_sim_v30 --episodes 0,2..4\n  \
unimem verify --dataset data-samples/panda_sim_v30 --unlabeled --task UpDown   # live labels, nothing stored\n  \
unimem verify --spawn                                  # open the viewer directly\n\n\
Open a file with the viewer of the same version as the crate: pip install rerun-sdk==0.36.3, then rerun FILE.rrd \
(or rerun --web-viewer FILE.rrd for a browser). See docs/verify.md.")]
pub struct VerifyArgs {
    /// Labeled LeRobot dataset. Default: out/labeled/xarm_tapscooppour_v21 (from `unimem label --task TapScoopPour`).
    #[arg(long, value_name = "DIR")]
    pub dataset: Option<PathBuf>,
    /// Task whose rules are re-run for diagnostics and missing events. Default: inferred from meta/events.jsonl.
    #[arg(long)]
    pub task: Option<String>,
    /// Robot signal map (labelers/<NAME>.yaml). Default: the one whose columns match the dataset.
    #[arg(long)]
    pub labeler: Option<String>,
    /// Only these episodes, e.g. 0,3..7 (half-open ranges; 3..=7 includes 7).
    #[arg(long)]
    pub episodes: Option<String>,
    /// Output .rrd file. Default: out/verify/<dataset folder name>.rrd.
    #[arg(long, value_name = "FILE.rrd", conflicts_with_all = ["spawn", "connect"])]
    pub out: Option<PathBuf>,
    /// Start the Rerun viewer (needs `rerun` on PATH) and stream to it instead of writing a file.
    #[arg(long, conflicts_with = "connect")]
    pub spawn: bool,
    /// Stream to a running viewer: HOST:PORT or rerun+http://HOST:PORT/proxy.
    #[arg(long, value_name = "ADDR")]
    pub connect: Option<String>,
    /// Accept a dataset without label columns: signals only, plus live labels when --task is given.
    #[arg(long)]
    pub unlabeled: bool,
    /// Leave out the rules' intermediate quantities.
    #[arg(long)]
    pub no_diagnostics: bool,
    /// Log decoded frames instead of mp4 assets (for viewers without the codec).
    #[arg(long)]
    pub decode_frames: bool,
    /// Name of the event-id column.
    #[arg(long, default_value = "labels")]
    pub label_column: String,
    /// Name of the History column.
    #[arg(long, default_value = "phase_history")]
    pub history_column: String,
    /// Folder of task files.
    #[arg(long, value_name = "DIR")]
    pub tasks_dir: Option<PathBuf>,
    /// Folder of labeler files.
    #[arg(long, value_name = "DIR")]
    pub labelers_dir: Option<PathBuf>,
    /// No progress bar.
    /// Also mark the keyframes the sample builder takes for this frame of each episode (settings
    /// from configs/samples/<TASK>.yaml, or --samples-config; dropout off).
    #[arg(long, value_name = "FRAME")]
    pub keyframes_at: Option<usize>,
    /// Sample settings for --keyframes-at (default configs/samples/<TASK>.yaml).
    #[arg(long, value_name = "FILE", requires = "keyframes_at")]
    pub samples_config: Option<PathBuf>,
    #[arg(long, short)]
    pub quiet: bool,
}

pub fn run(a: VerifyArgs) -> Result<()> {
    let mut o = super::stdout();
    let root = match &a.dataset {
        Some(d) => d.clone(),
        None => {
            let d = PathBuf::from("out/labeled/xarm_tapscooppour_v21");
            if !d.is_dir() {
                bail!(
                    "no labeled dataset at {}: run `unimem label --task TapScoopPour` first, or pass --dataset DIR",
                    d.display()
                );
            }
            d
        }
    };
    let ds_name = root
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_else(|| "dataset".into());
    let sink = if a.spawn {
        Sink::Spawn
    } else if let Some(c) = &a.connect {
        Sink::Connect(c.clone())
    } else {
        Sink::File(
            a.out
                .clone()
                .unwrap_or_else(|| PathBuf::from("out/verify").join(format!("{ds_name}.rrd"))),
        )
    };
    let meta = crate::dataset::meta::Meta::load(&root)?;
    let episodes = a
        .episodes
        .as_deref()
        .map(|e| crate::label::run::parse_episode_list(e, meta.episodes.len()))
        .transpose()?;
    let n = episodes.as_ref().map_or(meta.episodes.len(), Vec::len);
    let mut opts = VerifyOptions {
        task: a.task.clone(),
        labeler: a.labeler.clone(),
        episodes,
        unlabeled: a.unlabeled,
        diagnostics: !a.no_diagnostics,
        decode_frames: a.decode_frames,
        label_column: a.label_column.clone(),
        history_column: a.history_column.clone(),
        ..VerifyOptions::default()
    };
    if let Some(t) = a.keyframes_at {
        if a.task.is_none() && a.samples_config.is_none() {
            bail!("--keyframes-at needs the sample settings: --task NAME (configs/samples/NAME.yaml) or --samples-config FILE");
        }
        let cfg = super::samples::resolve_config(
            a.task.as_deref(),
            a.samples_config.as_deref(),
            a.tasks_dir.as_deref(),
        )?;
        opts.sample_keyframes = Some((cfg, t));
    }
    if let Some(d) = &a.tasks_dir {
        opts.tasks_dir = d.clone();
    }
    if let Some(d) = &a.labelers_dir {
        opts.labelers_dir = d.clone();
    }
    let pb = crate::util::progress(n as u64, "verify", a.quiet);
    let t0 = std::time::Instant::now();
    let res = verify::record(&root, &sink, &opts, &|| pb.inc(1));
    pb.finish_and_clear();
    let r = res?;
    for note in &r.notes {
        eprintln!("note: {note}");
    }
    for w in &r.warnings {
        eprintln!("warning: {w}");
    }
    writeln!(
        o,
        "recorded {} episode(s), {} frames, {} detections, {} video + {} image camera stream(s){}{} in {:.2} s",
        r.episodes,
        r.frames,
        r.events,
        r.video_streams,
        r.image_streams,
        r.task.as_deref().map(|t| format!(", task {t}")).unwrap_or_default(),
        r.labeler.as_deref().map(|l| format!(", labeler {l}")).unwrap_or_default(),
        t0.elapsed().as_secs_f64()
    )?;
    match sink {
        Sink::File(p) => {
            let size = std::fs::metadata(&p).map(|m| m.len()).unwrap_or(0);
            writeln!(
                o,
                "wrote {} ({:.1} KiB, of which mp4 {:.1} KiB)",
                p.display(),
                size as f64 / 1024.0,
                r.video_bytes as f64 / 1024.0
            )?;
            writeln!(o, "open it with:  rerun {}    (viewer {RERUN_VERSION}: pip install rerun-sdk=={RERUN_VERSION})", p.display())?;
        }
        Sink::Spawn => writeln!(o, "streamed to the spawned viewer")?,
        Sink::Connect(c) => writeln!(o, "streamed to {}", verify::connect_url(&c))?,
    }
    Ok(())
}
