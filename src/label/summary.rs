//! End-of-run summary and the per-episode event table rows (meta/events.jsonl).

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use super::engine::{EpisodeLabels, Outcome};
use super::LabelError;

/// One row of the event table (`meta/events.jsonl`), written by `unimem label` and read by
/// verify and samples.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EventRow {
    pub episode_index: i64,
    pub event: String,
    #[serde(default)]
    pub id: i64,
    #[serde(default)]
    pub phrase: String,
    #[serde(default)]
    pub occurrence: usize,
    pub trigger: usize,
    pub window_start: Option<usize>,
    pub window_end: Option<usize>,
    #[serde(default)]
    pub history_from: i64,
}

/// Where a labeled dataset keeps its event table ([`EventRow`] lines).
pub const EVENTS_FILE: &str = "meta/events.jsonl";

/// Where a labeled dataset keeps [`LabelsMeta`], beside `meta/events.jsonl`.
pub const LABELS_META_FILE: &str = "meta/unimem_labels.json";

/// What `unimem label` wrote and how (`meta/unimem_labels.json`): the task, the two columns and
/// the History format their strings follow, which training carries into the bundle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LabelsMeta {
    pub task: String,
    pub label_column: String,
    pub history_column: String,
    pub history: super::history::HistoryFormat,
}

impl LabelsMeta {
    /// Reads `root/meta/unimem_labels.json`; `None` for datasets labeled before the file existed
    /// (they used the default format, the only one the labeler wrote then).
    pub fn load(root: &std::path::Path) -> anyhow::Result<Option<LabelsMeta>> {
        use anyhow::Context;
        let p = root.join(LABELS_META_FILE);
        if !p.is_file() {
            return Ok(None);
        }
        let text =
            std::fs::read_to_string(&p).with_context(|| format!("{}: cannot read", p.display()))?;
        let m = serde_json::from_str(&text)
            .with_context(|| format!("{}: not a unimem labels file", p.display()))?;
        Ok(Some(m))
    }
}

/// Reads an event table; each bad line is an error naming the file and line.
pub fn read_event_rows(path: &std::path::Path) -> anyhow::Result<Vec<EventRow>> {
    use anyhow::Context;
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("{}: cannot read", path.display()))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            serde_json::from_str(l)
                .with_context(|| format!("{}:{}: not an event row", path.display(), i + 1))
        })
        .collect()
}

/// Rows for one episode, in window-write order.
pub fn event_rows(r: &EpisodeLabels) -> Vec<EventRow> {
    r.events
        .iter()
        .map(|e| EventRow {
            episode_index: r.episode_index,
            event: e.event.clone(),
            id: e.id,
            phrase: e.phrase.clone(),
            occurrence: e.occurrence,
            trigger: e.trigger,
            window_start: e.window.map(|w| w[0]),
            window_end: e.window.map(|w| w[1]),
            history_from: e.history_from,
        })
        .collect()
}

/// Counts over a run. Add episodes in episode order for a deterministic report.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct RunSummary {
    pub episodes: usize,
    pub frames: usize,
    /// event name → occurrences found
    pub found: BTreeMap<String, usize>,
    /// episode → missing occurrences
    pub missing: BTreeMap<i64, Vec<String>>,
    pub skipped: Vec<i64>,
    pub warnings: Vec<String>,
    pub errors: Vec<String>,
}

impl RunSummary {
    pub fn add(&mut self, r: &EpisodeLabels) {
        self.episodes += 1;
        self.frames += r.len;
        for e in &r.events {
            *self.found.entry(e.event.clone()).or_insert(0) += 1;
        }
        if !r.missing.is_empty() {
            self.missing.insert(r.episode_index, r.missing.clone());
        }
        if r.outcome == Outcome::Skipped {
            self.skipped.push(r.episode_index);
        }
        self.warnings.extend(r.warnings.iter().cloned());
    }

    pub fn add_error(&mut self, e: &LabelError) {
        self.episodes += 1;
        self.errors.push(e.to_string());
    }

    pub fn render(&self) -> String {
        let mut s = format!("{} episode(s), {} frames\n", self.episodes, self.frames);
        s.push_str("events found:\n");
        for (k, v) in &self.found {
            s.push_str(&format!("  {k:<16} {v}\n"));
        }
        s.push_str(&format!(
            "episodes with missing events: {}\n",
            self.missing.len()
        ));
        for (ep, m) in self.missing.iter().take(20) {
            s.push_str(&format!("  episode {ep}: {}\n", m.join(", ")));
        }
        if !self.skipped.is_empty() {
            s.push_str(&format!("skipped episodes: {:?}\n", self.skipped));
        }
        s.push_str(&format!("warnings: {}\n", self.warnings.len()));
        for w in self.warnings.iter().take(20) {
            s.push_str(&format!("  {w}\n"));
        }
        if !self.errors.is_empty() {
            s.push_str(&format!("errors: {}\n", self.errors.len()));
            for e in self.errors.iter().take(20) {
                s.push_str(&format!("  {e}\n"));
            }
        }
        s
    }
}
