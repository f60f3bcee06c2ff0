//! Event labeling: robot signal maps (`labelers/*.yaml`) and declarative event rules
//! (`tasks/*.yaml`) evaluated per episode. See docs/labeling.md for the language.
//!
//! The engine reads no files beyond the YAML: the dataset layer hands it a [`RawEpisode`].
//! Every per-episode function is pure, so episodes can be labeled in parallel.

pub mod engine;
pub mod eval;
pub mod expr;
pub mod fit;
pub mod history;
pub mod locate;
pub mod mark;
pub mod primitives;
pub mod rules;
pub mod run;
pub mod signals;
pub mod summary;

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

pub use engine::{label_signals, Diagnostics, EpisodeLabels, Event, LabelOptions, Outcome};
pub use locate::RuleError;
pub use rules::{MissingPolicy, Task};
pub use signals::{Labeler, RawColumn, RawEpisode, Signals};

/// Per-episode failures. Each names the episode, and the frame, signal or step where it applies.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LabelError {
    #[error("episode {episode}: signal `{signal}` of labeler `{labeler}` needs column {tried:?}, which the dataset lacks (columns: {available:?})")]
    MissingSignal {
        episode: i64,
        signal: String,
        labeler: String,
        tried: Vec<String>,
        available: Vec<String>,
    },
    #[error("episode {episode}: column `{column}`: {detail}")]
    BadColumn {
        episode: i64,
        column: String,
        detail: String,
    },
    #[error("episode {episode}: NaN in signal `{signal}` (column `{column}`) at frame {frame}")]
    NanInSignal {
        episode: i64,
        signal: String,
        column: String,
        frame: usize,
    },
    #[error("episode {episode}: {len} frames is shorter than {what} ({needed} frames)")]
    TooShort {
        episode: i64,
        len: usize,
        needed: usize,
        what: String,
    },
    #[error("episode {episode}: events out of order: `{later}` at frame {later_frame} comes before `{earlier}` at frame {earlier_frame}")]
    OutOfOrder {
        episode: i64,
        earlier: String,
        earlier_frame: usize,
        later: String,
        later_frame: usize,
    },
    #[error("episode {episode}: task {task} found no {missing:?} (missing: fail)")]
    MissingEvents {
        episode: i64,
        task: String,
        missing: Vec<String>,
    },
    #[error("episode {episode}: task {task}, step `{step}`: {detail}")]
    Eval {
        episode: i64,
        task: String,
        step: String,
        detail: String,
    },
}

impl LabelError {
    pub fn episode(&self) -> i64 {
        match self {
            LabelError::MissingSignal { episode, .. }
            | LabelError::BadColumn { episode, .. }
            | LabelError::NanInSignal { episode, .. }
            | LabelError::TooShort { episode, .. }
            | LabelError::OutOfOrder { episode, .. }
            | LabelError::MissingEvents { episode, .. }
            | LabelError::Eval { episode, .. } => *episode,
        }
    }
}

/// Label one raw episode: extract the task's signals with the labeler, then run the rules.
pub fn label_episode(
    task: &Task,
    labeler: &Labeler,
    ep: &RawEpisode,
    opts: &LabelOptions,
) -> Result<EpisodeLabels, LabelError> {
    let need = task.signal_names();
    let sig = labeler.extract(ep, Some(&need))?;
    label_signals(task, &sig, opts)
}

fn yaml_stems(dir: &Path) -> anyhow::Result<Vec<(String, PathBuf)>> {
    use anyhow::Context;
    let mut out = Vec::new();
    let entries = std::fs::read_dir(dir).with_context(|| {
        format!(
            "reading {} (run unimem from the repository root, or name the folder with its flag \
             or $UNIMEM_TASKS / $UNIMEM_LABELERS)",
            dir.display()
        )
    })?;
    for e in entries {
        let p = e?.path();
        if p.extension().is_some_and(|x| x == "yaml" || x == "yml") {
            if let Some(s) = p.file_stem().and_then(|s| s.to_str()) {
                out.push((s.to_string(), p.clone()));
            }
        }
    }
    out.sort();
    Ok(out)
}

/// Task names (file stems) and paths in `dir`, sorted.
pub fn list_tasks(dir: &Path) -> anyhow::Result<Vec<(String, PathBuf)>> {
    yaml_stems(dir)
}

/// Labeler names (file stems) and paths in `dir`, sorted.
pub fn list_labelers(dir: &Path) -> anyhow::Result<Vec<(String, PathBuf)>> {
    yaml_stems(dir)
}

/// Load `dir/<name>.yaml`; an unknown name lists the available tasks.
pub fn load_task(dir: &Path, name: &str) -> anyhow::Result<Task> {
    let all = list_tasks(dir)?;
    let Some((_, p)) = all
        .iter()
        .find(|(n, _)| n == name || n.eq_ignore_ascii_case(name))
    else {
        let names: Vec<_> = all.iter().map(|(n, _)| n.as_str()).collect();
        anyhow::bail!(
            "no task `{name}` in {} (available: {})",
            dir.display(),
            if names.is_empty() {
                "none".into()
            } else {
                names.join(", ")
            }
        );
    };
    Ok(Task::load(p)?)
}

/// Load `dir/<name>.yaml`; an unknown name lists the available labelers.
pub fn load_labeler(dir: &Path, name: &str) -> anyhow::Result<Labeler> {
    let all = list_labelers(dir)?;
    let Some((_, p)) = all.iter().find(|(n, _)| n == name) else {
        let names: Vec<_> = all.iter().map(|(n, _)| n.as_str()).collect();
        anyhow::bail!(
            "no labeler `{name}` in {} (available: {})",
            dir.display(),
            if names.is_empty() {
                "none".into()
            } else {
                names.join(", ")
            }
        );
    };
    Ok(Labeler::load(p)?)
}

/// Every labeler in `dir`.
pub fn load_labelers(dir: &Path) -> anyhow::Result<Vec<Labeler>> {
    list_labelers(dir)?
        .iter()
        .map(|(_, p)| Ok(Labeler::load(p)?))
        .collect()
}

/// A task file with a profile and `name=value` overrides applied (`--profile`, `--set`).
pub fn load_task_with(
    dir: &Path,
    name: &str,
    profile: Option<&str>,
    sets: &[(String, String)],
) -> anyhow::Result<Task> {
    let task = load_task(dir, name)?;
    if profile.is_some() || !sets.is_empty() {
        Ok(task.configure(profile, sets)?)
    } else {
        Ok(task)
    }
}

/// The labeler named (`--labeler`), or the one the dataset's columns and the task select.
pub fn pick_labeler(
    dir: &Path,
    name: Option<&str>,
    columns: &BTreeSet<String>,
    task: &Task,
) -> anyhow::Result<Labeler> {
    match name {
        Some(n) => load_labeler(dir, n),
        None => Ok(detect_labeler(&load_labelers(dir)?, columns, Some(task))?.clone()),
    }
}

/// Pick the one labeler whose `match` rule fits the dataset's columns (and, if given, that
/// provides the task's signals). None or several is an error naming the candidates.
pub fn detect_labeler<'a>(
    labelers: &'a [Labeler],
    columns: &BTreeSet<String>,
    task: Option<&Task>,
) -> anyhow::Result<&'a Labeler> {
    let fits: Vec<&Labeler> = labelers
        .iter()
        .filter(|l| l.matches(columns) && task.is_none_or(|t| t.check_labeler(l).is_ok()))
        .collect();
    match fits.as_slice() {
        [one] => Ok(one),
        [] => {
            anyhow::bail!(
            "no labeler matches the dataset columns {:?} (labelers: {}); name one with --labeler",
            columns,
            labelers.iter().map(|l| l.name.as_str()).collect::<Vec<_>>().join(", ")
        )
        }
        many => anyhow::bail!(
            "several labelers match the dataset columns: {}; name one with --labeler",
            many.iter()
                .map(|l| l.name.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        ),
    }
}

/// Validate a task (and, if given, its fit with a labeler) without running it.
pub fn check(task_path: &Path, labeler: Option<&Labeler>) -> Result<Task, RuleError> {
    let t = Task::load(task_path)?;
    if let Some(l) = labeler {
        t.check_labeler(l)?;
    }
    Ok(t)
}
