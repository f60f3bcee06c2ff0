//! `unimem verify`: a Rerun recording of a labeled dataset, so a person can check every label.
//!
//! One recording holds the chosen episodes, each under its own entity prefix (`/episode_000003/…`)
//! on the shared timelines `frame_index` and `timestamp`. Per episode: cameras (mp4 segments as
//! video assets with frame references, no decoding), labeler signals and raw dims as scalar
//! series, the stored labels (event id, spans, detections, History), the rules' intermediate
//! quantities from a live re-run of the task, warnings, and keyframe marks. A blueprint lays it
//! out. See docs/verify.md.

pub mod blueprint;
pub mod rrd;
pub mod streams;

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};

use crate::dataset::meta::Meta;
use crate::dataset::Dataset;
use crate::label::{self, Diagnostics, LabelOptions, Labeler, Task};

/// The rerun-sdk version the recording format matches; the viewer must be the same version.
pub const RERUN_VERSION: &str = "0.36.3";

/// The recording's application id.
pub const APP_ID: &str = "unimem_verify";

/// Where the recording goes.
#[derive(Clone, Debug)]
pub enum Sink {
    /// An .rrd file.
    File(PathBuf),
    /// Start the `rerun` viewer (must be on PATH) and stream to it.
    Spawn,
    /// Stream to a running viewer, e.g. `rerun+http://127.0.0.1:9876/proxy`.
    Connect(String),
}

#[derive(Clone, Debug)]
pub struct VerifyOptions {
    /// Task whose rules are re-run for diagnostics, missing events and warnings. `None`: inferred
    /// from meta/events.jsonl when exactly one task in `tasks_dir` has all its event names.
    pub task: Option<String>,
    pub labeler: Option<String>,
    pub tasks_dir: PathBuf,
    pub labelers_dir: PathBuf,
    /// Episodes to record (all when `None`).
    pub episodes: Option<Vec<usize>>,
    /// Accept a dataset without label columns (signals, plus live labels when a task is given).
    pub unlabeled: bool,
    /// Log the rules' per-frame intermediate quantities.
    pub diagnostics: bool,
    /// Log decoded frames instead of video assets for every camera.
    pub decode_frames: bool,
    pub label_column: String,
    pub history_column: String,
    /// Mark the keyframes the sample builder takes for this frame of every episode (the sample
    /// settings, e.g. configs/samples/<task>.yaml, with dropout off).
    pub sample_keyframes: Option<(crate::samples::SamplesConfig, usize)>,
}

impl Default for VerifyOptions {
    fn default() -> Self {
        VerifyOptions {
            task: None,
            labeler: None,
            tasks_dir: crate::util::repo_dir("tasks"),
            labelers_dir: crate::util::repo_dir("labelers"),
            episodes: None,
            unlabeled: false,
            diagnostics: true,
            decode_frames: false,
            sample_keyframes: None,
            label_column: "labels".into(),
            history_column: "phase_history".into(),
        }
    }
}

/// What a recording contained.
#[derive(Clone, Debug, Default)]
pub struct VerifyReport {
    pub episodes: usize,
    pub frames: usize,
    /// detections shown (one text entry each)
    pub events: usize,
    pub task: Option<String>,
    pub labeler: Option<String>,
    /// camera streams logged as video assets / as decoded or stored images
    pub video_streams: usize,
    pub image_streams: usize,
    /// bytes of mp4 data put into the recording
    pub video_bytes: u64,
    /// size of the .rrd written (file sink only)
    pub file_bytes: Option<u64>,
    /// every warning, also logged into the recording
    pub warnings: Vec<String>,
    /// informational notes (task inferred, labels source, …)
    pub notes: Vec<String>,
}

/// One row of meta/events.jsonl, as `unimem label` writes it.
pub use crate::label::summary::EventRow as StoredEvent;

/// Reads meta/events.jsonl; each bad line is an error naming its line number.
pub fn read_events(path: &Path) -> Result<Vec<StoredEvent>> {
    crate::label::summary::read_event_rows(path)
}

/// The labels of one episode as the recording shows them.
#[derive(Clone, Debug, Default)]
pub struct EpisodeView {
    pub labels: Vec<i64>,
    pub history: Vec<String>,
    pub events: Vec<StoredEvent>,
    pub missing: Vec<String>,
    pub warnings: Vec<String>,
    pub diagnostics: Option<Diagnostics>,
}

/// The message for a dataset without label columns.
pub fn not_labeled_message(root: &Path, column: &str) -> String {
    let name = root
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_else(|| "dataset".into());
    format!(
        "{}: not labeled (no `{column}` column). Label it first:\n  unimem label --task <TASK> --dataset {}\n\
then verify the labeled copy:\n  unimem verify --dataset out/labeled/{name}\n\
or show its signals only (plus live labels with --task): unimem verify --dataset {} --unlabeled",
        root.display(),
        root.display(),
        root.display()
    )
}

fn infer_task(dir: &Path, events: &[StoredEvent]) -> Option<Task> {
    let names: BTreeSet<&str> = events.iter().map(|e| e.event.as_str()).collect();
    if names.is_empty() {
        return None;
    }
    let fits: Vec<Task> = label::list_tasks(dir)
        .ok()?
        .iter()
        .filter_map(|(_, p)| Task::load(p).ok())
        .filter(|t| names.iter().all(|n| t.events.contains_key(*n)))
        .collect();
    match fits.len() {
        1 => fits.into_iter().next(),
        _ => None,
    }
}

/// Opens the dataset without checking its video files: a missing mp4 becomes a warning later.
pub fn open_dataset(root: &Path) -> Result<Dataset> {
    Ok(Dataset {
        meta: Meta::load(root)?,
    })
}

/// Writes the recording of `root` to `sink`. `progress` is called once per episode.
pub fn record(
    root: &Path,
    sink: &Sink,
    opts: &VerifyOptions,
    progress: &dyn Fn(),
) -> Result<VerifyReport> {
    let ds = open_dataset(root)?;
    let mut report = VerifyReport::default();
    let labeled = ds.meta.info.feature(&opts.label_column).is_some();
    if !labeled && !opts.unlabeled {
        bail!("{}", not_labeled_message(root, &opts.label_column));
    }
    let stored_events = if labeled {
        let p = root.join(crate::label::summary::EVENTS_FILE);
        if p.is_file() {
            Some(read_events(&p)?)
        } else {
            report.warnings.push(format!(
                "{}: missing, so detections (trigger frames) are not shown; the label spans are",
                p.display()
            ));
            None
        }
    } else {
        None
    };

    let task = match &opts.task {
        Some(n) => Some(label::load_task(&opts.tasks_dir, n)?),
        None => {
            let t = stored_events
                .as_deref()
                .and_then(|ev| infer_task(&opts.tasks_dir, ev));
            match &t {
                Some(t) => report.notes.push(format!("task {} inferred from meta/events.jsonl (override with --task)", t.name)),
                None => report.notes.push("no task given or inferred: rule diagnostics and missing-event checks are off (pass --task)".into()),
            }
            t
        }
    };
    let labelers_all = label::load_labelers(&opts.labelers_dir).unwrap_or_default();
    let labeler: Option<Labeler> = match &opts.labeler {
        Some(n) => Some(label::load_labeler(&opts.labelers_dir, n)?),
        None => match label::detect_labeler(
            &labelers_all,
            &label::run::feature_names(&ds),
            task.as_ref(),
        ) {
            Ok(l) => Some(l.clone()),
            Err(e) if task.is_some() && opts.task.is_some() => return Err(e),
            Err(e) => {
                report.warnings.push(format!("no labeler signals: {e:#}"));
                None
            }
        },
    };
    if let (Some(t), Some(l)) = (&task, &labeler) {
        t.check_labeler(l)?;
    }
    report.task = task.as_ref().map(|t| t.name.clone());
    report.labeler = labeler.as_ref().map(|l| l.name.clone());

    let which: Vec<usize> = opts
        .episodes
        .clone()
        .unwrap_or_else(|| (0..ds.num_episodes()).collect());
    for &i in &which {
        ds.episode_meta(i)?;
    }

    let name = root
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_else(|| "dataset".into());
    let builder =
        rerun::RecordingStreamBuilder::new(APP_ID).recording_id(format!("unimem-verify-{name}"));
    let mut file = None;
    let rec = match sink {
        Sink::File(p) => {
            if let Some(dir) = p.parent().filter(|d| !d.as_os_str().is_empty()) {
                std::fs::create_dir_all(dir)
                    .with_context(|| format!("creating {}", dir.display()))?;
            }
            let (rec, f) =
                rrd::RrdFile::create(builder, APP_ID, &format!("unimem-verify-{name}"), p)?;
            file = Some(f);
            rec
        }
        Sink::Spawn => {
            if find_on_path("rerun").is_none() {
                bail!("--spawn needs the Rerun viewer {RERUN_VERSION} on PATH: pip install rerun-sdk=={RERUN_VERSION} (or write a file with --out and open it later)");
            }
            builder.spawn().context("starting the Rerun viewer")?
        }
        Sink::Connect(addr) => {
            let url = connect_url(addr);
            builder
                .connect_grpc_opts(url.clone())
                .with_context(|| format!("connecting to {url}"))?
        }
    };

    // Shown in the viewer's list of recordings (else "<unknown>").
    rec.send_recording_name(name.clone())
        .context("naming the recording")?;
    let sample_index = match &opts.sample_keyframes {
        Some((cfg, _)) => Some(
            crate::samples::SampleIndex::load(&ds, cfg).with_context(|| {
                format!(
                    "{}: the sample builder's view (--keyframes-at)",
                    root.display()
                )
            })?,
        ),
        None => None,
    };
    let mut ctx = streams::Context::new(&ds, &rec);
    let mut layouts = Vec::new();
    for &i in &which {
        let ep = ds.read_episode(i)?;
        let mut warnings = Vec::new();
        let prefix = streams::episode_prefix(ep.meta.index);
        let times = streams::Times::of(&ep, ds.meta.info.fps)?;

        streams::log_raw(
            &ctx,
            &prefix,
            &ep,
            &times,
            &[opts.label_column.as_str(), opts.history_column.as_str()],
        )?;
        let sig = match &labeler {
            Some(l) => {
                let present = label::run::feature_names(&ds);
                let cols: Vec<String> = l
                    .columns(None)
                    .into_iter()
                    .filter(|c| present.contains(c))
                    .collect();
                let raw = label::run::raw_episode(&ep, ds.meta.info.fps, &cols)?;
                match l.extract(&raw, None) {
                    Ok(s) => Some(s),
                    Err(e) => {
                        warnings.push(format!("labeler {}: {e}", l.name));
                        None
                    }
                }
            }
            None => None,
        };
        if let Some(s) = &sig {
            streams::log_signals(&ctx, &prefix, s, &times)?;
        }

        let live = match (&task, &sig) {
            (Some(t), Some(s)) => match label::label_signals(
                t,
                s,
                &LabelOptions {
                    diagnostics: opts.diagnostics,
                },
            ) {
                Ok(l) => Some(l),
                Err(e) => {
                    warnings.push(format!("re-running task {}: {e}", t.name));
                    None
                }
            },
            _ => None,
        };
        let mut view = EpisodeView::default();
        if labeled {
            view.labels = crate::dataset::meta::as_i64_vec(ep.column(&opts.label_column)?)
                .with_context(|| format!("episode {i}, column {:?}", opts.label_column))?;
            view.history = string_column(&ep, &opts.history_column).unwrap_or_else(|e| {
                warnings.push(format!("{e:#}"));
                Vec::new()
            });
            if let Some(all) = &stored_events {
                view.events = all
                    .iter()
                    .filter(|e| e.episode_index == ep.meta.index)
                    .cloned()
                    .collect();
            }
        } else if let Some(l) = &live {
            view.labels = l.labels.clone();
            view.history = l.history.to_strings();
            view.events = label::summary::event_rows(l)
                .into_iter()
                .map(|r| StoredEvent {
                    episode_index: r.episode_index,
                    event: r.event,
                    id: r.id,
                    phrase: r.phrase,
                    occurrence: r.occurrence,
                    trigger: r.trigger,
                    window_start: r.window_start,
                    window_end: r.window_end,
                    history_from: r.history_from,
                })
                .collect();
            warnings
                .push("labels shown are a live run of the rules (the dataset stores none)".into());
        }
        if let Some(l) = &live {
            view.missing = l.missing.clone();
            warnings.extend(l.warnings.iter().cloned());
            view.diagnostics = l.diagnostics.clone();
            if labeled && stored_events.is_some() {
                let a: Vec<(&str, usize)> = view
                    .events
                    .iter()
                    .map(|e| (e.event.as_str(), e.trigger))
                    .collect();
                let b: Vec<(&str, usize)> = l
                    .events
                    .iter()
                    .map(|e| (e.event.as_str(), e.trigger))
                    .collect();
                if a != b {
                    warnings.push(format!(
                        "stored detections {a:?} differ from a re-run of task {}: {b:?}",
                        task.as_ref().map_or("", |t| t.name.as_str())
                    ));
                }
            }
        }
        for m in &view.missing {
            warnings.push(format!("missing event {m}"));
        }

        let cams = streams::log_cameras(
            &mut ctx,
            &prefix,
            &ep,
            &times,
            opts.decode_frames,
            &mut warnings,
        )?;
        report.video_streams += cams
            .iter()
            .filter(|c| c.kind == streams::CameraKind::Video)
            .count();
        report.image_streams += cams
            .iter()
            .filter(|c| c.kind != streams::CameraKind::Video)
            .count();
        if labeled || live.is_some() {
            streams::log_labels(&ctx, &prefix, &view, &times)?;
            streams::log_events(&ctx, &prefix, &view, &times)?;
            streams::log_history(&ctx, &prefix, &view, &times)?;
            streams::log_keyframes(&ctx, &view, &cams, &times)?;
        }
        if let (Some(idx), Some((cfg, t))) = (&sample_index, &opts.sample_keyframes) {
            let mut cfg = cfg.clone();
            cfg.text_dropout = 0.0;
            cfg.keyframe_dropout = 0.0;
            let t = (*t).min(times.len().saturating_sub(1));
            let plan = crate::samples::plan_at(idx, &cfg, i, t, 0);
            streams::log_sample_keyframes(&ctx, &prefix, &cams, idx, &plan, &times)?;
        }
        if let Some(d) = &view.diagnostics {
            streams::log_diagnostics(&ctx, &prefix, d, &times)?;
        }
        streams::log_warnings(&ctx, &prefix, &warnings, &times)?;

        report.episodes += 1;
        report.frames += ep.len();
        report.events += view.events.len();
        report.warnings.extend(warnings.iter().map(|w| {
            if w.starts_with("episode ") {
                w.clone()
            } else {
                format!("episode {i}: {w}")
            }
        }));
        layouts.push(blueprint::EpisodeLayout {
            prefix,
            cameras: cams.iter().map(|c| c.entity.clone()).collect(),
            has_signals: sig.is_some(),
            has_labels: labeled || live.is_some(),
            has_rules: view.diagnostics.is_some(),
        });
        if let Some(f) = file.as_mut() {
            f.drain(&rec)?;
        }
        progress();
    }
    report.video_bytes = ctx.video_bytes;
    for w in &report.warnings {
        rerun_log_global_warning(&rec, w)?;
    }
    blueprint::send(&rec, &layouts)?;
    match file {
        Some(f) => report.file_bytes = Some(f.finish(&rec)?),
        None => rec
            .flush_blocking()
            .map_err(|e| anyhow!("flushing the recording: {e}"))?,
    }
    drop(ctx);
    drop(rec);
    Ok(report)
}

fn rerun_log_global_warning(rec: &rerun::RecordingStream, w: &str) -> Result<()> {
    rec.set_time_sequence("frame_index", 0);
    rec.log(
        "warnings",
        &rerun::TextLog::new(w.to_string()).with_level(rerun::TextLogLevel::WARN),
    )?;
    Ok(())
}

fn string_column(ep: &crate::dataset::Episode, name: &str) -> Result<Vec<String>> {
    use arrow::array::{Array, AsArray};
    let col = ep.column(name)?;
    let c = arrow::compute::cast(col, &arrow::datatypes::DataType::Utf8).map_err(|e| {
        anyhow!(
            "episode {}, column {name:?}: not a string column: {e}",
            ep.meta.index
        )
    })?;
    let s = c.as_string::<i32>();
    Ok((0..s.len())
        .map(|i| {
            if s.is_null(i) {
                String::new()
            } else {
                s.value(i).to_string()
            }
        })
        .collect())
}

/// `host:port` or a full `rerun+http://…/proxy` URL.
pub fn connect_url(addr: &str) -> String {
    if addr.contains("://") {
        addr.to_string()
    } else {
        format!("rerun+http://{addr}/proxy")
    }
}

/// First executable named `name` on PATH.
pub fn find_on_path(name: &str) -> Option<PathBuf> {
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path)
        .map(|d| d.join(name))
        .find(|p| p.is_file())
}

/// The rerun CLI: `$UNIMEM_RERUN`, else `./.venv/bin/rerun` (what `./setup.sh` installs), else
/// `rerun` on PATH.
pub fn rerun_cli() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("UNIMEM_RERUN") {
        return Some(PathBuf::from(p));
    }
    let venv = PathBuf::from(".venv/bin/rerun");
    if venv.is_file() {
        return Some(venv);
    }
    find_on_path("rerun")
}

/// Per-file reference counts, to tell a v3.0 shared mp4 from a per-episode one.
pub(crate) fn video_users(ds: &Dataset) -> HashMap<PathBuf, usize> {
    let mut m = HashMap::new();
    for ep in &ds.meta.episodes {
        for seg in ep.videos.values() {
            *m.entry(seg.path.clone()).or_insert(0) += 1;
        }
    }
    m
}

/// Event id → name, from the events shown.
pub(crate) fn id_names(view: &EpisodeView) -> BTreeMap<i64, String> {
    view.events
        .iter()
        .map(|e| (e.id, e.event.clone()))
        .collect()
}
