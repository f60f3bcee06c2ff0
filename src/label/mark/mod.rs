//! `unimem mark`: a local web page where a person marks the frames where a task's events really
//! happen, so the rules can later be fitted to the marks (`unimem label --task T --fit MARKS`).
//!
//! A [`Session`] holds the dataset, the task, the labeler and the marks; [`server::MarkServer`]
//! serves the page (`page.html`, embedded) and its JSON API on 127.0.0.1. The marks file has the
//! layout `unimem label --truth` reads ([`Truth`]), and every change is written atomically.

pub mod server;

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use anyhow::{bail, Context, Result};
use serde::Serialize;

use super::eval::{Truth, TruthEpisode, TruthEvent};
use super::rules::EventDef;
use super::{run, LabelOptions, Labeler, Signals, Task};
use crate::dataset::meta::Meta;
use crate::dataset::Dataset;

pub use server::MarkServer;

/// Where the marks go unless `--marks` names a file: relative to the dataset folder.
pub const DEFAULT_MARKS_FILE: &str = "meta/unimem_marks.json";

/// The page's port unless `--port` names one.
pub const DEFAULT_PORT: u16 = 8765;

/// The task's signals of one episode, read and built as `unimem label` does.
fn task_signals(ds: &Dataset, task: &Task, labeler: &Labeler, index: usize) -> Result<Signals> {
    run::episode_signals(ds, task, labeler, &[index as i64])?
        .pop()
        .context("no signals came back")
}

/// What `unimem mark` was asked to open.
#[derive(Clone, Debug)]
pub struct MarkOptions {
    pub dataset: PathBuf,
    /// Task name (`tasks_dir/<task>.yaml`).
    pub task: String,
    /// Labeler name; `None`: the one whose columns match the dataset.
    pub labeler: Option<String>,
    /// A named profile of the task file, for the detections shown.
    pub profile: Option<String>,
    /// Task parameter overrides (`--set k=v`), for the detections shown.
    pub sets: Vec<(String, String)>,
    /// The marks file; `None`: `<dataset>/meta/unimem_marks.json`.
    pub marks: Option<PathBuf>,
    pub tasks_dir: PathBuf,
    pub labelers_dir: PathBuf,
}

impl MarkOptions {
    pub fn new(dataset: &Path, task: &str) -> MarkOptions {
        MarkOptions {
            dataset: dataset.to_path_buf(),
            task: task.to_string(),
            labeler: None,
            profile: None,
            sets: Vec::new(),
            marks: None,
            tasks_dir: crate::util::repo_dir("tasks"),
            labelers_dir: crate::util::repo_dir("labelers"),
        }
    }

    pub fn marks_path(&self) -> PathBuf {
        self.marks
            .clone()
            .unwrap_or_else(|| self.dataset.join(DEFAULT_MARKS_FILE))
    }
}

/// A request the page got wrong (a 400, not a 500): an unknown event, a frame past the end, …
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct Invalid(pub String);

/// One event type of the task, as the page lists it (by id).
#[derive(Clone, Debug, Serialize)]
pub struct EventType {
    pub id: i64,
    pub name: String,
    pub phrase: String,
}

/// One camera of an episode: where the page fetches it and where the episode lies in the file.
#[derive(Clone, Debug, Serialize)]
pub struct VideoRef {
    pub camera: String,
    pub url: String,
    /// seconds into the mp4 where the episode's frame 0 is (v3.0 packs episodes; 0 for v2.1)
    pub start: f64,
    pub end: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct SignalSeries {
    pub name: String,
    pub unit: String,
    pub values: Vec<f64>,
}

/// One detection of the current rules.
#[derive(Clone, Debug, Serialize)]
pub struct Detection {
    pub event: String,
    pub id: i64,
    pub occurrence: usize,
    pub frame: usize,
    /// the label window, inclusive
    pub window: Option<[usize; 2]>,
}

/// Everything the page shows for one episode.
#[derive(Clone, Debug, Serialize)]
pub struct EpisodeData {
    pub episode_index: i64,
    pub fps: f64,
    pub length: usize,
    pub videos: Vec<VideoRef>,
    pub signals: Vec<SignalSeries>,
    pub detections: Vec<Detection>,
    /// required occurrences the rules did not find, e.g. `scoop#2`
    pub missing: Vec<String>,
    /// the rules' warnings, missing cameras, absent optional signals
    pub warnings: Vec<String>,
    /// the rules failed on this episode (fail policies, evaluation errors): no detections
    pub rules_error: Option<String>,
    /// the rules' named frame steps (diagnostics), for jumping to them
    pub steps: Vec<(String, usize)>,
    pub marks: Vec<TruthEvent>,
}

/// One row of the episode list.
#[derive(Clone, Debug, Serialize)]
pub struct EpisodeRow {
    pub episode_index: i64,
    pub length: usize,
    pub marks: usize,
}

/// What the page needs first: the task's event types and the episodes.
#[derive(Clone, Debug, Serialize)]
pub struct Overview {
    pub dataset: String,
    pub task: String,
    pub labeler: String,
    pub marks_file: String,
    pub fps: f64,
    pub events: Vec<EventType>,
    pub episodes: Vec<EpisodeRow>,
}

/// A dataset, a task, its labeler and the marks, shared by the server's threads.
pub struct Session {
    pub ds: Dataset,
    pub task: Task,
    pub labeler: Labeler,
    pub marks_path: PathBuf,
    events: Vec<EventType>,
    marks: Mutex<Truth>,
}

impl Session {
    /// Loads the task (with its profile and overrides), the dataset's metadata, the labeler and
    /// the existing marks. Checks that the first episode yields the task's signals and that the
    /// marks file can be written, so those problems show before the page does.
    pub fn open(opts: &MarkOptions) -> Result<Session> {
        let task = super::load_task_with(
            &opts.tasks_dir,
            &opts.task,
            opts.profile.as_deref(),
            &opts.sets,
        )?;
        // Metadata only: a missing or broken video becomes a warning on the page, not an error.
        let ds = Dataset {
            meta: Meta::load(&opts.dataset)?,
        };
        let root = opts.dataset.display().to_string();
        let picked = super::pick_labeler(
            &opts.labelers_dir,
            opts.labeler.as_deref(),
            &run::feature_names(&ds),
            &task,
        );
        let labeler = match &opts.labeler {
            Some(_) => picked?,
            None => picked.with_context(|| {
                format!(
                    "{root}: no robot signal map (labelers/*.yaml) provides task {}'s signals {:?}",
                    task.name,
                    task.signal_names()
                )
            })?,
        };
        task.check_labeler(&labeler)?;
        if ds.num_episodes() == 0 {
            bail!("{root}: the dataset has no episodes to mark");
        }
        task_signals(&ds, &task, &labeler, 0).with_context(|| {
            format!(
                "{root}: labeler {} cannot build task {}'s signals",
                labeler.name, task.name
            )
        })?;
        let mut events: Vec<EventType> = task
            .events
            .values()
            .map(|d: &EventDef| EventType {
                id: d.id,
                name: d.name.clone(),
                phrase: d.phrase.clone(),
            })
            .collect();
        events.sort_by_key(|e| e.id);
        let marks_path = opts.marks_path();
        let mut s = Session {
            ds,
            task,
            labeler,
            marks_path,
            events,
            marks: Mutex::new(Truth {
                task: None,
                episodes: Vec::new(),
            }),
        };
        let loaded = s.load_marks()?;
        *s.marks.get_mut().expect("not shared yet") = loaded;
        // Fail now, not at the first mark, when the folder cannot take the file.
        crate::util::atomic::AtomicFile::create(&s.marks_path)
            .with_context(|| format!("marks file {}: cannot be written", s.marks_path.display()))?;
        Ok(s)
    }

    fn load_marks(&self) -> Result<Truth> {
        let p = &self.marks_path;
        let mut out = Truth {
            task: Some(self.task.name.clone()),
            episodes: Vec::new(),
        };
        if !p.exists() {
            return Ok(out);
        }
        let t = Truth::load(p)?;
        if let Some(name) = &t.task {
            if !name.eq_ignore_ascii_case(&self.task.name) {
                bail!(
                    "marks file {} is for task {name}, not {}: pass --task {name}, or another file with --marks",
                    p.display(),
                    self.task.name
                );
            }
        }
        let mut seen = BTreeSet::new();
        for ep in t.episodes {
            if !seen.insert(ep.episode_index) {
                bail!(
                    "marks file {}: episode {} is listed twice",
                    p.display(),
                    ep.episode_index
                );
            }
            let events = self
                .check_episode(ep.episode_index, ep.events)
                .with_context(|| format!("marks file {}", p.display()))?;
            if !events.is_empty() {
                out.episodes.push(TruthEpisode {
                    episode_index: ep.episode_index,
                    events,
                });
            }
        }
        out.episodes.sort_by_key(|e| e.episode_index);
        Ok(out)
    }

    /// The task's event types, by id.
    pub fn event_types(&self) -> &[EventType] {
        &self.events
    }

    /// A copy of the marks as they are in the file.
    pub fn marks(&self) -> Truth {
        self.marks.lock().expect("marks lock").clone()
    }

    fn episode_len(&self, episode: i64) -> Result<usize> {
        usize::try_from(episode)
            .ok()
            .and_then(|i| self.ds.meta.episodes.get(i))
            .map(|e| e.length)
            .ok_or_else(|| {
                Invalid(format!(
                    "{}: no episode {episode} (the dataset has {})",
                    self.ds.root().display(),
                    self.ds.num_episodes()
                ))
                .into()
            })
    }

    /// Checks one episode's marks (event names, phrases accepted and turned into names; frames
    /// inside the episode) and sorts them by frame; exact duplicates go.
    pub fn check_episode(&self, episode: i64, events: Vec<TruthEvent>) -> Result<Vec<TruthEvent>> {
        let len = self.episode_len(episode)?;
        let mut out = Vec::with_capacity(events.len());
        for e in events {
            let name = if self.task.events.contains_key(&e.event) {
                e.event
            } else if let Some((n, _)) = self.task.events.iter().find(|(_, d)| d.phrase == e.event)
            {
                n.clone()
            } else {
                return Err(Invalid(format!(
                    "episode {episode}: event {:?} is not an event of task {} (events: {})",
                    e.event,
                    self.task.name,
                    self.events
                        .iter()
                        .map(|e| e.name.as_str())
                        .collect::<Vec<_>>()
                        .join(", ")
                ))
                .into());
            };
            if e.frame >= len {
                return Err(Invalid(format!(
                    "episode {episode}: mark {name} at frame {} is past the episode's end ({len} frames)",
                    e.frame
                ))
                .into());
            }
            out.push(TruthEvent {
                event: name,
                frame: e.frame,
            });
        }
        out.sort_by(|a, b| (a.frame, &a.event).cmp(&(b.frame, &b.event)));
        out.dedup();
        Ok(out)
    }

    fn save(&self, t: &Truth) -> Result<()> {
        let text = serde_json::to_string_pretty(t)? + "\n";
        crate::util::atomic::write_file(&self.marks_path, text.as_bytes())
            .with_context(|| format!("saving marks to {}", self.marks_path.display()))
    }

    /// Replaces one episode's marks and writes the file; returns them as stored. An episode
    /// without marks is left out of the file (not marked, so it counts in no fit or score).
    pub fn set_episode_marks(
        &self,
        episode: i64,
        events: Vec<TruthEvent>,
    ) -> Result<Vec<TruthEvent>> {
        let events = self.check_episode(episode, events)?;
        let mut m = self.marks.lock().expect("marks lock");
        let mut next = m.clone();
        next.task = Some(self.task.name.clone());
        next.episodes.retain(|e| e.episode_index != episode);
        if !events.is_empty() {
            next.episodes.push(TruthEpisode {
                episode_index: episode,
                events: events.clone(),
            });
            next.episodes.sort_by_key(|e| e.episode_index);
        }
        self.save(&next)?;
        *m = next;
        Ok(events)
    }

    /// Replaces every mark (the whole file) after checking each episode.
    pub fn set_marks(&self, t: Truth) -> Result<Truth> {
        if let Some(name) = &t.task {
            if !name.eq_ignore_ascii_case(&self.task.name) {
                return Err(
                    Invalid(format!("marks for task {name}, not {}", self.task.name)).into(),
                );
            }
        }
        let mut next = Truth {
            task: Some(self.task.name.clone()),
            episodes: Vec::new(),
        };
        let mut seen = BTreeSet::new();
        for ep in t.episodes {
            if !seen.insert(ep.episode_index) {
                return Err(
                    Invalid(format!("episode {} is listed twice", ep.episode_index)).into(),
                );
            }
            let events = self.check_episode(ep.episode_index, ep.events)?;
            if !events.is_empty() {
                next.episodes.push(TruthEpisode {
                    episode_index: ep.episode_index,
                    events,
                });
            }
        }
        next.episodes.sort_by_key(|e| e.episode_index);
        let mut m = self.marks.lock().expect("marks lock");
        self.save(&next)?;
        *m = next.clone();
        Ok(next)
    }

    fn episode_marks(&self, episode: i64) -> Vec<TruthEvent> {
        self.marks
            .lock()
            .expect("marks lock")
            .episodes
            .iter()
            .find(|e| e.episode_index == episode)
            .map(|e| e.events.clone())
            .unwrap_or_default()
    }

    pub fn overview(&self) -> Overview {
        let marks = self.marks();
        Overview {
            dataset: self.ds.root().display().to_string(),
            task: self.task.name.clone(),
            labeler: self.labeler.name.clone(),
            marks_file: self.marks_path.display().to_string(),
            fps: self.ds.meta.info.fps,
            events: self.events.clone(),
            episodes: self
                .ds
                .meta
                .episodes
                .iter()
                .map(|e| EpisodeRow {
                    episode_index: e.index,
                    length: e.length,
                    marks: marks
                        .episodes
                        .iter()
                        .find(|m| m.episode_index == e.index)
                        .map_or(0, |m| m.events.len()),
                })
                .collect(),
        }
    }

    /// The mp4 holding `camera` of `episode`, when the metadata names one.
    pub fn video_file(&self, episode: i64, camera: &str) -> Option<PathBuf> {
        let i = usize::try_from(episode).ok()?;
        let seg = self.ds.meta.episodes.get(i)?.videos.get(camera)?;
        Some(self.ds.path(&seg.path))
    }

    /// Signals, the current rules' detections (a live run with diagnostics, as `unimem verify`
    /// does), the cameras and the marks of one episode.
    pub fn episode(&self, episode: i64) -> Result<EpisodeData> {
        let length = self.episode_len(episode)?;
        let i = episode as usize;
        let meta = &self.ds.meta.episodes[i];
        let mut warnings = Vec::new();
        let mut videos = Vec::new();
        for (camera, seg) in &meta.videos {
            let p = self.ds.path(&seg.path);
            if !p.is_file() {
                warnings.push(format!("camera {camera}: {} is missing", p.display()));
                continue;
            }
            videos.push(VideoRef {
                camera: camera.clone(),
                url: format!("/video/{episode}/{camera}"),
                start: seg.from_timestamp,
                end: seg.to_timestamp,
            });
        }
        let sig = task_signals(&self.ds, &self.task, &self.labeler, i)
            .with_context(|| format!("{}", self.ds.root().display()))?;
        let mut signals = Vec::new();
        for name in self.task.file.signals.keys() {
            match sig.map.get(name) {
                Some(v) => signals.push(SignalSeries {
                    name: name.clone(),
                    unit: sig.units.get(name).cloned().unwrap_or_default(),
                    values: v.clone(),
                }),
                None => warnings.push(format!(
                    "signal {name}: absent in this episode (optional in labeler {})",
                    self.labeler.name
                )),
            }
        }
        let (mut detections, mut missing, mut steps, mut rules_error) =
            (Vec::new(), Vec::new(), Vec::new(), None);
        match super::label_signals(&self.task, &sig, &LabelOptions { diagnostics: true }) {
            Ok(l) => {
                detections = l
                    .events
                    .iter()
                    .map(|e| Detection {
                        event: e.event.clone(),
                        id: e.id,
                        occurrence: e.occurrence,
                        frame: e.trigger,
                        window: e.window,
                    })
                    .collect();
                detections.sort_by_key(|d| (d.frame, d.id));
                missing = l.missing;
                warnings.extend(l.warnings);
                if let Some(d) = &l.diagnostics {
                    steps = d
                        .frames
                        .iter()
                        .filter_map(|(k, f)| f.map(|f| (k.clone(), f)))
                        .collect();
                    steps.sort_by_key(|(k, f)| (*f, k.clone()));
                }
            }
            Err(e) => rules_error = Some(e.to_string()),
        }
        Ok(EpisodeData {
            episode_index: episode,
            fps: self.ds.meta.info.fps,
            length,
            videos,
            signals,
            detections,
            missing,
            warnings,
            rules_error,
            steps,
            marks: self.episode_marks(episode),
        })
    }
}
