//! Detections against true event frames: precision and recall at ±k frames, frame errors and
//! false positives.
//!
//! Truth format (JSON):
//! ```json
//! {"task": "TapScoopPour",
//!  "episodes": [{"episode_index": 0, "events": [{"event": "tap", "frame": 30}, …]}, …]}
//! ```
//! `event` is the task's event *name*; a repeated event is listed once per occurrence.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::Context;
use serde::{Deserialize, Serialize};

use super::engine::EpisodeLabels;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TruthEvent {
    pub event: String,
    pub frame: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TruthEpisode {
    pub episode_index: i64,
    pub events: Vec<TruthEvent>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Truth {
    #[serde(default)]
    pub task: Option<String>,
    pub episodes: Vec<TruthEpisode>,
}

/// The generator's form: episodes keyed by their index as a string.
#[derive(Deserialize)]
struct TruthByKey {
    #[serde(default)]
    task: Option<String>,
    episodes: BTreeMap<String, Vec<TruthEvent>>,
}

impl Truth {
    /// Reads either `{"episodes": [{"episode_index", "events"}]}` or the data generator's
    /// `{"episodes": {"0": [{"event", "frame"}]}}`.
    pub fn load(path: &Path) -> anyhow::Result<Truth> {
        let t = std::fs::read_to_string(path)
            .with_context(|| format!("reading truth file {}", path.display()))?;
        if let Ok(by_key) = serde_json::from_str::<TruthByKey>(&t) {
            let mut episodes = Vec::with_capacity(by_key.episodes.len());
            for (k, events) in by_key.episodes {
                let episode_index = k.parse().with_context(|| {
                    format!("{}: episode key {k:?} is not an integer", path.display())
                })?;
                episodes.push(TruthEpisode {
                    episode_index,
                    events,
                });
            }
            episodes.sort_by_key(|e| e.episode_index);
            return Ok(Truth {
                task: by_key.task,
                episodes,
            });
        }
        serde_json::from_str(&t).with_context(|| format!("parsing truth file {} (expected {{\"episodes\": [{{\"episode_index\", \"events\": [{{\"event\", \"frame\"}}]}}]}})", path.display()))
    }

    /// Maps event phrases (e.g. "grabbed spoon") to the task's event names, so truth written with
    /// either spelling scores the same. Unknown labels are an error that lists the task's events.
    pub fn with_event_names(mut self, task: &super::rules::Task) -> anyhow::Result<Truth> {
        for ep in &mut self.episodes {
            for ev in &mut ep.events {
                if task.events.contains_key(&ev.event) {
                    continue;
                }
                match task.events.iter().find(|(_, d)| d.phrase == ev.event) {
                    Some((name, _)) => ev.event = name.clone(),
                    None => anyhow::bail!(
                        "truth episode {}: event {:?} is neither an event name nor a phrase of task {} (events: {})",
                        ep.episode_index,
                        ev.event,
                        task.name,
                        task.events.keys().cloned().collect::<Vec<_>>().join(", ")
                    ),
                }
            }
        }
        Ok(self)
    }
}

/// Scores for one event name.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EventScore {
    pub event: String,
    pub truths: usize,
    pub detections: usize,
    /// pairs within ±k
    pub true_positives: usize,
    pub false_positives: usize,
    pub false_negatives: usize,
    pub precision: f64,
    pub recall: f64,
    /// over all paired occurrences (the i-th detection with the i-th truth), in frames
    pub mean_abs_error: Option<f64>,
    pub max_abs_error: Option<usize>,
}

/// A detection with no true event within ±k (or a truth never detected).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Miss {
    pub episode_index: i64,
    pub event: String,
    pub frame: usize,
    /// nearest paired frame of the other side, if any
    pub paired_with: Option<usize>,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EvalReport {
    pub task: String,
    pub k: usize,
    pub episodes: usize,
    /// episodes present in the truth but not among the results
    pub unlabeled_episodes: Vec<i64>,
    pub events: Vec<EventScore>,
    pub false_positives: Vec<Miss>,
    pub false_negatives: Vec<Miss>,
}

/// Compare results with truth at ±k. Occurrences of one event name are paired in order
/// (first detection with first truth, …); a pair counts as found when `|error| <= k`.
pub fn evaluate(task: &str, results: &[EpisodeLabels], truth: &Truth, k: usize) -> EvalReport {
    let by_ep: BTreeMap<i64, &EpisodeLabels> =
        results.iter().map(|r| (r.episode_index, r)).collect();
    let mut acc: BTreeMap<String, (usize, usize, usize, Vec<usize>)> = BTreeMap::new();
    let (mut fps, mut fns, mut unl) = (Vec::new(), Vec::new(), Vec::new());
    let mut episodes = 0;
    for te in &truth.episodes {
        let Some(r) = by_ep.get(&te.episode_index) else {
            unl.push(te.episode_index);
            continue;
        };
        episodes += 1;
        let mut names: Vec<String> = te.events.iter().map(|e| e.event.clone()).collect();
        names.extend(r.events.iter().map(|e| e.event.clone()));
        names.sort();
        names.dedup();
        for name in names {
            let mut tf: Vec<usize> = te
                .events
                .iter()
                .filter(|e| e.event == name)
                .map(|e| e.frame)
                .collect();
            let mut df: Vec<usize> = r
                .events
                .iter()
                .filter(|e| e.event == name)
                .map(|e| e.trigger)
                .collect();
            tf.sort();
            df.sort();
            let a = acc.entry(name.clone()).or_default();
            a.0 += tf.len();
            a.1 += df.len();
            for i in 0..tf.len().max(df.len()) {
                match (df.get(i), tf.get(i)) {
                    (Some(&d), Some(&t)) => {
                        let err = d.abs_diff(t);
                        a.3.push(err);
                        if err <= k {
                            a.2 += 1;
                        } else {
                            fps.push(Miss {
                                episode_index: te.episode_index,
                                event: name.clone(),
                                frame: d,
                                paired_with: Some(t),
                            });
                            fns.push(Miss {
                                episode_index: te.episode_index,
                                event: name.clone(),
                                frame: t,
                                paired_with: Some(d),
                            });
                        }
                    }
                    (Some(&d), None) => fps.push(Miss {
                        episode_index: te.episode_index,
                        event: name.clone(),
                        frame: d,
                        paired_with: None,
                    }),
                    (None, Some(&t)) => fns.push(Miss {
                        episode_index: te.episode_index,
                        event: name.clone(),
                        frame: t,
                        paired_with: None,
                    }),
                    (None, None) => {}
                }
            }
        }
    }
    let events = acc
        .into_iter()
        .map(|(event, (truths, detections, tp, errs))| EventScore {
            event,
            truths,
            detections,
            true_positives: tp,
            false_positives: detections - tp,
            false_negatives: truths - tp,
            precision: if detections == 0 {
                0.0
            } else {
                tp as f64 / detections as f64
            },
            recall: if truths == 0 {
                0.0
            } else {
                tp as f64 / truths as f64
            },
            mean_abs_error: (!errs.is_empty())
                .then(|| errs.iter().sum::<usize>() as f64 / errs.len() as f64),
            max_abs_error: errs.iter().copied().max(),
        })
        .collect();
    EvalReport {
        task: task.to_string(),
        k,
        episodes,
        unlabeled_episodes: unl,
        events,
        false_positives: fps,
        false_negatives: fns,
    }
}

impl EvalReport {
    /// A plain-text table, one row per event.
    pub fn table(&self) -> String {
        let mut s = format!(
            "task {} — {} episode(s), match window ±{} frames\n",
            self.task, self.episodes, self.k
        );
        s.push_str(&format!(
            "{:<16} {:>6} {:>6} {:>5} {:>5} {:>5} {:>9} {:>7} {:>8} {:>7}\n",
            "event",
            "truth",
            "found",
            "tp",
            "fp",
            "fn",
            "precision",
            "recall",
            "mean err",
            "max err"
        ));
        for e in &self.events {
            s.push_str(&format!(
                "{:<16} {:>6} {:>6} {:>5} {:>5} {:>5} {:>9.3} {:>7.3} {:>8} {:>7}\n",
                e.event,
                e.truths,
                e.detections,
                e.true_positives,
                e.false_positives,
                e.false_negatives,
                e.precision,
                e.recall,
                e.mean_abs_error.map_or("-".into(), |v| format!("{v:.2}")),
                e.max_abs_error.map_or("-".into(), |v| v.to_string())
            ));
        }
        for m in self.false_positives.iter().take(20) {
            s.push_str(&format!(
                "false positive: episode {} `{}` at frame {}{}\n",
                m.episode_index,
                m.event,
                m.frame,
                m.paired_with
                    .map_or(String::new(), |t| format!(" (true frame {t})"))
            ));
        }
        if self.false_positives.len() > 20 {
            s.push_str(&format!(
                "… {} more false positives (see --json)\n",
                self.false_positives.len() - 20
            ));
        }
        if !self.unlabeled_episodes.is_empty() {
            s.push_str(&format!(
                "episodes in the truth without results: {:?}\n",
                self.unlabeled_episodes
            ));
        }
        s
    }
}
