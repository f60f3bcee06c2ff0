//! Labeling a whole dataset: read the signal columns of every episode (in parallel), run the task,
//! then write the labeled copy and its event table. Nothing is written unless every episode labels.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use rayon::prelude::*;

use super::{
    label_episode, summary, EpisodeLabels, LabelError, LabelOptions, Labeler, Outcome, RawColumn,
    RawEpisode, Signals, Task,
};
use crate::dataset::{
    write_dataset, ColumnData, Dataset, Episode, NewColumn, WriteOptions, WriteSummary,
};

#[derive(Clone, Debug)]
pub struct LabelRunOptions {
    /// Labeled dataset to write; `None` labels without writing (summary, evaluation, benchmarks).
    pub out: Option<PathBuf>,
    pub overwrite: bool,
    /// Per-frame event id column (int64, -1 = null). The authors' training code reads `labels`.
    pub label_column: String,
    /// Per-frame memory string column. The authors' training code reads `phase_history`.
    pub history_column: String,
    /// Episodes to label (all when `None`); only allowed without `out`.
    pub episodes: Option<Vec<usize>>,
    pub diagnostics: bool,
}

impl Default for LabelRunOptions {
    fn default() -> Self {
        LabelRunOptions {
            out: None,
            overwrite: false,
            label_column: "labels".into(),
            history_column: "phase_history".into(),
            episodes: None,
            diagnostics: false,
        }
    }
}

pub struct LabelRun {
    pub results: Vec<EpisodeLabels>,
    pub summary: summary::RunSummary,
    pub written: Option<WriteSummary>,
}

/// The dataset's feature names, which labeler detection matches against.
pub fn feature_names(ds: &Dataset) -> BTreeSet<String> {
    ds.meta
        .info
        .features
        .iter()
        .map(|f| f.name.clone())
        .collect()
}

/// Builds the engine's input from the columns of an episode that the labeler needs.
pub fn raw_episode(ep: &Episode, fps: f64, columns: &[String]) -> Result<RawEpisode> {
    let mut out = std::collections::BTreeMap::new();
    for c in columns {
        if ep.batch.column_by_name(c).is_none() {
            continue; // the labeler reports the signals it cannot build
        }
        let (dim, values) = ep.numeric(c)?;
        out.insert(c.clone(), RawColumn { dim, values });
    }
    Ok(RawEpisode {
        episode_index: ep.meta.index,
        fps,
        len: ep.len(),
        columns: out,
    })
}

/// The task's signals for some episodes (by episode index), as the engine sees them.
pub fn episode_signals(
    ds: &Dataset,
    task: &Task,
    labeler: &Labeler,
    episodes: &[i64],
) -> Result<Vec<Signals>> {
    task.check_labeler(labeler)?;
    let present = feature_names(ds);
    let wanted: Vec<String> = labeler
        .columns(Some(&task.signal_names()))
        .into_iter()
        .filter(|c| present.contains(c))
        .collect();
    let cols: Vec<&str> = wanted.iter().map(String::as_str).collect();
    let fps = ds.meta.info.fps;
    let n = ds.num_episodes();
    let need = task.signal_names();
    episodes
        .par_iter()
        .map(|&e| {
            let i = usize::try_from(e)
                .ok()
                .filter(|&i| i < n)
                .with_context(|| {
                    format!(
                        "episode {e}: the dataset {} has episodes 0..{n}",
                        ds.root().display()
                    )
                })?;
            let ep = ds.read_episode_columns(i, Some(&cols))?;
            let raw = raw_episode(&ep, fps, &wanted)?;
            Ok(labeler.extract(&raw, Some(&need))?)
        })
        .collect()
}

/// Labels `ds` with `task` through `labeler`; writes the labeled copy when `opts.out` is set.
pub fn label_dataset(
    ds: &Dataset,
    task: &Task,
    labeler: &Labeler,
    opts: &LabelRunOptions,
    progress: &(dyn Fn() + Sync),
) -> Result<LabelRun> {
    task.check_labeler(labeler)?;
    if opts.out.is_some() && opts.episodes.is_some() {
        bail!("--episodes/--shard label a subset, which cannot be written as a LeRobot dataset yet: use them with --no-write or --truth");
    }
    if let Some(out) = &opts.out {
        crate::util::atomic::check_output(out, opts.overwrite)?;
    }
    let present = feature_names(ds);
    let wanted: Vec<String> = labeler
        .columns(Some(&task.signal_names()))
        .into_iter()
        .filter(|c| present.contains(c))
        .collect();
    let cols: Vec<&str> = wanted.iter().map(String::as_str).collect();
    let fps = ds.meta.info.fps;
    let which: Vec<usize> = opts
        .episodes
        .clone()
        .unwrap_or_else(|| (0..ds.num_episodes()).collect());
    let lopts = LabelOptions {
        diagnostics: opts.diagnostics,
    };
    let outcomes: Vec<Result<EpisodeLabels, anyhow::Error>> = which
        .par_iter()
        .map(|&i| {
            let r = (|| {
                let ep = ds.read_episode_columns(i, Some(&cols))?;
                let raw = raw_episode(&ep, fps, &wanted)?;
                Ok(label_episode(task, labeler, &raw, &lopts)?)
            })();
            progress();
            r
        })
        .collect();
    let mut summary = summary::RunSummary::default();
    let mut results = Vec::with_capacity(outcomes.len());
    let mut errors = Vec::new();
    for r in outcomes {
        match r {
            Ok(l) => {
                summary.add(&l);
                results.push(l);
            }
            Err(e) => {
                if let Some(le) = e.downcast_ref::<LabelError>() {
                    summary.add_error(le);
                }
                errors.push(format!("{e:#}"));
            }
        }
    }
    if !errors.is_empty() {
        let shown = errors
            .iter()
            .take(10)
            .cloned()
            .collect::<Vec<_>>()
            .join("\n  ");
        bail!(
            "{} of {} episode(s) failed to label; nothing was written:\n  {shown}{}",
            errors.len(),
            which.len(),
            if errors.len() > 10 { "\n  …" } else { "" }
        );
    }
    let written = match &opts.out {
        None => None,
        Some(out) => Some(write_labeled(ds, task, out, opts, &results, progress)?),
    };
    Ok(LabelRun {
        results,
        summary,
        written,
    })
}

fn write_labeled(
    ds: &Dataset,
    task: &Task,
    out: &Path,
    opts: &LabelRunOptions,
    results: &[EpisodeLabels],
    progress: &(dyn Fn() + Sync),
) -> Result<WriteSummary> {
    let mut events = String::new();
    for r in results {
        if r.outcome == Outcome::Skipped {
            continue;
        }
        for row in summary::event_rows(r) {
            events.push_str(&serde_json::to_string(&row)?);
            events.push('\n');
        }
    }
    let format = task.file.history.format();
    let meta = summary::LabelsMeta {
        task: task.name.clone(),
        label_column: opts.label_column.clone(),
        history_column: opts.history_column.clone(),
        history: format.clone(),
    };
    let wopts = WriteOptions {
        overwrite: opts.overwrite,
        // The labels are computed already: the writer only needs each episode's length.
        columns: Some(Vec::new()),
        extra_files: vec![
            (
                PathBuf::from(super::summary::EVENTS_FILE),
                events.into_bytes(),
            ),
            (
                PathBuf::from(summary::LABELS_META_FILE),
                format!("{}\n", serde_json::to_string_pretty(&meta)?).into_bytes(),
            ),
        ],
    };
    write_dataset(
        ds,
        out,
        &wopts,
        |ep| {
            let r = &results[ep.meta.index as usize];
            let (labels, history) = if r.outcome == Outcome::Skipped {
                (
                    vec![-1; ep.len()],
                    ColumnData::StrIndexed {
                        values: vec![format.none.clone()],
                        rows: vec![0; ep.len()],
                    },
                )
            } else {
                (
                    r.labels.clone(),
                    ColumnData::StrIndexed {
                        values: r.history.values.clone(),
                        rows: r.history.per_frame.clone(),
                    },
                )
            };
            Ok(vec![
                NewColumn::new(opts.label_column.clone(), ColumnData::I64(labels)),
                NewColumn::new(opts.history_column.clone(), history),
            ])
        },
        progress,
    )
}

/// Parses `0,3..7,9` (ranges are half-open like Rust's: `3..7` is 3,4,5,6; `3..=7` includes 7).
pub fn parse_episode_list(s: &str, n: usize) -> Result<Vec<usize>> {
    let mut out = BTreeSet::new();
    for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let (lo, hi) = if let Some((a, b)) = part.split_once("..=") {
            (a.parse::<usize>()?, b.parse::<usize>()? + 1)
        } else if let Some((a, b)) = part.split_once("..") {
            (a.parse::<usize>()?, b.parse::<usize>()?)
        } else {
            let v = part
                .parse::<usize>()
                .map_err(|_| anyhow::anyhow!("bad episode {part:?} in --episodes {s:?}"))?;
            (v, v + 1)
        };
        for e in lo..hi {
            if e >= n {
                bail!("--episodes {s:?}: episode {e} does not exist (the dataset has {n})");
            }
            out.insert(e);
        }
    }
    Ok(out.into_iter().collect())
}

/// Episodes of shard `i/n` (0-based i): every n-th episode starting at i.
pub fn parse_shard(s: &str, total: usize) -> Result<Vec<usize>> {
    let (i, n) = s
        .split_once('/')
        .ok_or_else(|| anyhow::anyhow!("--shard {s:?}: expected i/n, e.g. 0/4"))?;
    let (i, n): (usize, usize) = (i.parse()?, n.parse()?);
    if n == 0 || i >= n {
        bail!("--shard {s:?}: need 0 <= i < n");
    }
    Ok((i..total).step_by(n).collect())
}
