//! What each frame of a labeled dataset offers a sample: event windows (keyframe candidates),
//! History strings, labels, state, actions, decisive ranges and the sampling weights.
//!
//! Built once from the parquet columns and `meta/events.jsonl`; no video is decoded here.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{anyhow, bail, Context, Result};
use arrow::array::{Array, AsArray};
use arrow::datatypes::DataType;
use rayon::prelude::*;

use super::config::SamplesConfig;
use super::rng::unit_f64;
use crate::dataset::{Dataset, VideoSegment};

/// One event window in the sense of the reference's `EventMemoryDataset`: it starts at the first
/// frame of a label run whose id differs from the previous non-null id, and holds the first
/// `keyframe_window` frames carrying that id (null frames in between do not end it).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Window {
    pub id: i64,
    /// Ascending; `frames[0]` is the window start.
    pub frames: Vec<usize>,
}

impl Window {
    pub fn start(&self) -> usize {
        self.frames[0]
    }
    /// Keyframe candidates for a sample at `t`: the window's frames before `t`.
    pub fn candidates(&self, t: usize) -> &[usize] {
        &self.frames[..self.frames.partition_point(|&f| f < t)]
    }
}

/// The reference's window scan over the `labels` column.
pub fn windows_from_labels(labels: &[i64], keyframe_window: usize) -> Vec<Window> {
    let mut out: Vec<Window> = Vec::new();
    let mut last = -1i64;
    for (f, &l) in labels.iter().enumerate() {
        if l < 0 {
            continue;
        }
        if l != last {
            out.push(Window {
                id: l,
                frames: vec![f],
            });
            last = l;
        } else if let Some(w) = out.last_mut() {
            if w.frames.len() < keyframe_window {
                w.frames.push(f);
            }
        }
    }
    out
}

/// The memory at `t`: windows that started before `t`, the newest `cap` of them, oldest first.
pub fn memory_at(windows: &[Window], t: usize, cap: usize) -> &[Window] {
    let started = windows.partition_point(|w| w.start() < t);
    &windows[started.saturating_sub(cap)..started]
}

/// Marks `[max(0, e+1+offset), +frames)` after the end `e` of every run of `id`, clamped.
pub fn decisive_mask(labels: &[i64], id: i64, offset: i64, frames: usize, mask: &mut [bool]) {
    let n = labels.len();
    for e in 0..n {
        let run_end = labels[e] == id && (e + 1 == n || labels[e + 1] != id);
        if !run_end {
            continue;
        }
        let from = (e as i64 + 1 + offset).max(0) as usize;
        for m in mask.iter_mut().take((from + frames).min(n)).skip(from) {
            *m = true;
        }
    }
}

pub use crate::label::summary::EventRow;

/// One episode, ready for sampling.
#[derive(Debug, Clone)]
pub struct EpisodeIndex {
    pub episode: usize,
    pub len: usize,
    pub task: String,
    pub labels: Vec<i64>,
    pub history: Vec<String>,
    /// Row timestamps in seconds (the `timestamp` column, else frame / fps).
    pub timestamps: Vec<f64>,
    /// Row-major, `state_dim` per frame.
    pub state: Vec<f32>,
    /// Row-major, `action_dim` per frame.
    pub actions: Vec<f32>,
    pub windows: Vec<Window>,
    pub events: Vec<EventRow>,
    pub decisive: Vec<bool>,
    /// Per camera (same order as `SampleIndex::cameras`); `None` for a camera stored as images
    /// (PNG in the episode's parquet, lerobot's `use_videos=False`).
    pub videos: Vec<Option<VideoSegment>>,
}

/// Every episode of a labeled dataset, plus the weighted sampler's table.
#[derive(Debug, Clone)]
pub struct SampleIndex {
    pub root: std::path::PathBuf,
    pub fps: f64,
    pub cameras: Vec<String>,
    /// Native (width, height) per camera from info.json.
    pub camera_sizes: Vec<(u32, u32)>,
    pub state_dim: usize,
    pub action_dim: usize,
    pub episodes: Vec<EpisodeIndex>,
    /// id → (name, phrase), from the event table.
    pub vocabulary: BTreeMap<i64, (String, String)>,
    /// The format of the dataset's History strings (`meta/unimem_labels.json`; the default for
    /// datasets labeled before that file existed). Dropped text becomes its `none`.
    pub history_format: crate::label::history::HistoryFormat,
    /// Global frame offset of each episode.
    pub offsets: Vec<usize>,
    /// Cumulative sampling weight per global frame.
    pub cumulative: Vec<f64>,
}

fn not_labeled(root: &Path, what: &str) -> anyhow::Error {
    anyhow!(
        "{}: {what}: this dataset is not labeled. Run `unimem label --task <TASK> --dataset {}` and point \
         `unimem samples --dataset` at its output (default out/labeled/<name>)",
        root.display(),
        root.display()
    )
}

/// Reads `meta/events.jsonl`; a missing file means the dataset was not labeled by `unimem label`.
pub fn read_events(root: &Path) -> Result<Vec<EventRow>> {
    let p = root.join(crate::label::summary::EVENTS_FILE);
    if !p.is_file() {
        return Err(not_labeled(root, "no meta/events.jsonl"));
    }
    crate::label::summary::read_event_rows(&p)
}

fn pick_column(
    ds: &Dataset,
    given: &Option<String>,
    defaults: &[&str],
    what: &str,
) -> Result<String> {
    if let Some(c) = given {
        if ds.meta.info.feature(c).is_none() {
            bail!(
                "{}: the {what} column {c:?} named in the config is not a feature of the dataset",
                ds.root().display()
            );
        }
        return Ok(c.clone());
    }
    defaults
        .iter()
        .find(|c| ds.meta.info.feature(c).is_some())
        .map(|c| c.to_string())
        .ok_or_else(|| {
            anyhow!(
                "{}: no {what} column (looked for {defaults:?}); name it in the samples config",
                ds.root().display()
            )
        })
}

fn string_column(ep: &crate::dataset::Episode, name: &str) -> Result<Vec<String>> {
    let col = ep.column(name)?;
    let c = arrow::compute::cast(col, &DataType::Utf8)
        .with_context(|| format!("episode {}, column {name:?}: not text", ep.meta.index))?;
    let s = c.as_string::<i32>();
    if s.null_count() > 0 {
        bail!("episode {}, column {name:?}: has null rows", ep.meta.index);
    }
    Ok((0..s.len()).map(|i| s.value(i).to_string()).collect())
}

impl SampleIndex {
    /// Reads labels, History, timestamps, state and actions of every episode (in parallel) and the
    /// event table; computes windows, decisive masks and weights.
    pub fn load(ds: &Dataset, cfg: &SamplesConfig) -> Result<SampleIndex> {
        let root = ds.root().to_path_buf();
        let info = &ds.meta.info;
        for c in [&cfg.label_column, &cfg.history_column] {
            if info.feature(c).is_none() {
                return Err(not_labeled(&root, &format!("no {c:?} column")));
            }
        }
        let events = read_events(&root)?;
        let history_format = crate::label::summary::LabelsMeta::load(&root)?
            .map(|m| m.history)
            .unwrap_or_default();
        let mut vocabulary = BTreeMap::new();
        for e in &events {
            vocabulary
                .entry(e.id)
                .or_insert_with(|| (e.event.clone(), e.phrase.clone()));
        }
        let cameras = match &cfg.cameras {
            Some(c) => c.clone(),
            None => info.camera_keys(),
        };
        let mut camera_sizes = Vec::new();
        let mut image_cameras = Vec::new();
        for c in &cameras {
            let f = info.feature(c).ok_or_else(|| {
                anyhow!(
                    "{}: camera {c:?} is not a feature (cameras: {:?})",
                    root.display(),
                    info.camera_keys()
                )
            })?;
            if !f.is_camera() {
                bail!(
                    "{}: camera {c:?} is stored as {:?}, not as video or image",
                    root.display(),
                    f.dtype
                );
            }
            image_cameras.push(f.is_image());
            let (h, w) = (
                f.shape.first().copied().unwrap_or(0),
                f.shape.get(1).copied().unwrap_or(0),
            );
            camera_sizes.push((w as u32, h as u32));
        }
        let state_cols = match &cfg.state {
            Some(s) => {
                for c in s {
                    if info.feature(c).is_none() {
                        bail!(
                            "{}: state column {c:?} named in the config is not a feature",
                            root.display()
                        );
                    }
                }
                s.clone()
            }
            None => vec![pick_column(
                ds,
                &None,
                &["observation.state", "state"],
                "state",
            )?],
        };
        let action_col = pick_column(ds, &cfg.action, &["action", "actions"], "action")?;
        let has_ts = info.feature("timestamp").is_some();
        let has_task_index = info.feature("task_index").is_some();
        let mut cols: Vec<&str> = vec![
            cfg.label_column.as_str(),
            cfg.history_column.as_str(),
            action_col.as_str(),
        ];
        cols.extend(state_cols.iter().map(String::as_str));
        if has_ts {
            cols.push("timestamp");
        }
        if has_task_index {
            cols.push("task_index");
        }
        let fps = info.fps;
        let mut by_ep: BTreeMap<i64, Vec<EventRow>> = BTreeMap::new();
        for e in events {
            by_ep.entry(e.episode_index).or_default().push(e);
        }
        // (episode, per-frame weights, state width, action width)
        type Loaded = (EpisodeIndex, Vec<f64>, usize, usize);
        let eps: Vec<Result<Loaded>> = (0..ds.num_episodes())
            .into_par_iter()
            .map(|i| {
                let ep = ds.read_episode_columns(i, Some(&cols))?;
                let n = ep.len();
                let labels = crate::dataset::meta::as_i64_vec(ep.column(&cfg.label_column)?)
                    .with_context(|| format!("episode {i}, column {:?}", cfg.label_column))?;
                let history = string_column(&ep, &cfg.history_column)?;
                let timestamps = if has_ts {
                    ep.numeric("timestamp")?.1
                } else {
                    (0..n).map(|f| f as f64 / fps).collect()
                };
                let mut state_dim = 0;
                let mut parts = Vec::new();
                for c in &state_cols {
                    let (d, v) = ep.numeric(c)?;
                    state_dim += d;
                    parts.push((d, v));
                }
                let mut state = Vec::with_capacity(n * state_dim);
                for f in 0..n {
                    for (d, v) in &parts {
                        state.extend(v[f * d..(f + 1) * d].iter().map(|&x| x as f32));
                    }
                }
                let (action_dim, a) = ep.numeric(&action_col)?;
                let actions = a.into_iter().map(|x| x as f32).collect();
                let task = match ep.meta.tasks.first() {
                    Some(t) => t.clone(),
                    None if has_task_index => {
                        let ti = crate::dataset::meta::as_i64_vec(ep.column("task_index")?)?;
                        ti.first()
                            .and_then(|&k| ds.meta.tasks.get(k as usize))
                            .cloned()
                            .unwrap_or_default()
                    }
                    None => String::new(),
                };
                let videos = cameras
                    .iter()
                    .zip(&image_cameras)
                    .map(|(c, &image)| match ep.meta.videos.get(c) {
                        _ if image => Ok(None),
                        Some(v) => Ok(Some(v.clone())),
                        None => Err(anyhow!("episode {i}: no video segment for camera {c:?}")),
                    })
                    .collect::<Result<Vec<_>>>()?;
                let mut decisive = vec![false; n];
                let mut weights = vec![1.0f64; n];
                for d in &cfg.decisive {
                    let id = vocabulary
                        .iter()
                        .find(|(_, (name, _))| *name == d.after)
                        .map(|(id, _)| *id);
                    // An event the table never saw marks nothing (the config was checked against the task).
                    if let Some(id) = id {
                        let mut m = vec![false; n];
                        decisive_mask(&labels, id, d.offset, d.frames, &mut m);
                        // Where ranges overlap, the later range's factor applies.
                        for f in 0..n {
                            if m[f] {
                                decisive[f] = true;
                                weights[f] = d.factor;
                            }
                        }
                    }
                }
                let windows = windows_from_labels(&labels, cfg.keyframe_window);
                let events = by_ep.get(&(i as i64)).cloned().unwrap_or_default();
                Ok((
                    EpisodeIndex {
                        episode: i,
                        len: n,
                        task,
                        labels,
                        history,
                        timestamps,
                        state,
                        actions,
                        windows,
                        events,
                        decisive,
                        videos,
                    },
                    weights,
                    state_dim,
                    action_dim,
                ))
            })
            .collect();
        let mut episodes = Vec::with_capacity(eps.len());
        let mut all_weights = Vec::with_capacity(eps.len());
        let (mut state_dim, mut action_dim) = (None, None);
        for r in eps {
            let (e, w, sd, ad) = r?;
            all_weights.push(w);
            if *state_dim.get_or_insert(sd) != sd || *action_dim.get_or_insert(ad) != ad {
                bail!(
                    "episode {}: state/action widths {sd}/{ad} differ from earlier episodes",
                    e.episode
                );
            }
            episodes.push(e);
        }
        if episodes.iter().all(|e| e.len == 0) {
            bail!("{}: the dataset has no frames", root.display());
        }
        let mut offsets = Vec::with_capacity(episodes.len());
        let mut cumulative = Vec::new();
        let mut acc = 0.0;
        for w in &all_weights {
            offsets.push(cumulative.len());
            for x in w {
                acc += x;
                cumulative.push(acc);
            }
        }
        Ok(SampleIndex {
            root,
            fps,
            cameras,
            camera_sizes,
            state_dim: state_dim.unwrap_or(0),
            action_dim: action_dim.unwrap_or(0),
            episodes,
            vocabulary,
            history_format,
            offsets,
            cumulative,
        })
    }

    pub fn total_frames(&self) -> usize {
        self.cumulative.len()
    }

    /// (episode, frame) of a global frame number.
    pub fn locate(&self, global: usize) -> (usize, usize) {
        let e = self.offsets.partition_point(|&o| o <= global) - 1;
        // Skip empty episodes that share the offset.
        let mut e = e;
        while self.episodes[e].len == 0 || global - self.offsets[e] >= self.episodes[e].len {
            e += 1;
        }
        (e, global - self.offsets[e])
    }

    /// The sampling weight of a global frame.
    pub fn weight(&self, global: usize) -> f64 {
        self.cumulative[global]
            - if global == 0 {
                0.0
            } else {
                self.cumulative[global - 1]
            }
    }

    /// Weighted draw with replacement: draw `i` of `seed` gives a global frame, the same on any thread.
    pub fn draw(&self, seed: u64, i: u64) -> usize {
        let total = *self.cumulative.last().expect("non-empty index");
        let u = unit_f64(seed, i, 0) * total;
        self.cumulative
            .partition_point(|&c| c <= u)
            .min(self.cumulative.len() - 1)
    }

    pub fn decisive_frames(&self) -> usize {
        self.episodes
            .iter()
            .map(|e| e.decisive.iter().filter(|&&d| d).count())
            .sum()
    }

    /// Expected share of draws that land on a decisive frame (their weight over the total).
    pub fn decisive_share(&self) -> f64 {
        let total = *self.cumulative.last().unwrap_or(&0.0);
        if total == 0.0 {
            return 0.0;
        }
        let mut w = 0.0;
        for (e, ep) in self.episodes.iter().enumerate() {
            for f in 0..ep.len {
                if ep.decisive[f] {
                    w += self.weight(self.offsets[e] + f);
                }
            }
        }
        w / total
    }

    pub fn event_name(&self, id: i64) -> String {
        if id < 0 {
            return "null".into();
        }
        self.vocabulary
            .get(&id)
            .map(|(n, _)| n.clone())
            .unwrap_or_else(|| format!("id{id}"))
    }
}
