//! Deep merge, canonical JSON and stage keys; the Wilson interval; the demos' env seeds; the
//! deploy report and the interval of a task's metric.

use std::collections::BTreeSet;
use std::fs;
use std::path::{Path, PathBuf};

use anyhow::{bail, ensure, Context, Result};
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

use crate::util::hash::sha256_hex;

/// z of the 95 % Wilson interval.
pub const WILSON_Z: f64 = 1.96;

// ------------------------------------------------------------------- merge, keys, statistics

/// Deep merge: mappings merge key by key (recursively); any other value in `over`, `null`
/// included, replaces the one in `base`.
pub fn deep_merge(base: &mut Value, over: &Value) {
    match (base, over) {
        (Value::Object(b), Value::Object(o)) => {
            for (k, v) in o {
                match b.get_mut(k) {
                    Some(slot) if slot.is_object() && v.is_object() => deep_merge(slot, v),
                    _ => {
                        b.insert(k.clone(), v.clone());
                    }
                }
            }
        }
        (b, o) => *b = o.clone(),
    }
}

/// JSON with every object's keys sorted and no spaces: the same value, the same bytes.
pub fn canonical_json(v: &Value) -> String {
    fn put(v: &Value, out: &mut String) {
        match v {
            Value::Object(m) => {
                let mut keys: Vec<&String> = m.keys().collect();
                keys.sort();
                out.push('{');
                for (i, k) in keys.into_iter().enumerate() {
                    if i > 0 {
                        out.push(',');
                    }
                    out.push_str(&Value::String(k.clone()).to_string());
                    out.push(':');
                    put(&m[k], out);
                }
                out.push('}');
            }
            Value::Array(a) => {
                out.push('[');
                for (i, x) in a.iter().enumerate() {
                    if i > 0 {
                        out.push(',');
                    }
                    put(x, out);
                }
                out.push(']');
            }
            other => out.push_str(&other.to_string()),
        }
    }
    let mut s = String::new();
    put(v, &mut s);
    s
}

/// A stage's cache key: SHA-256 (hex) over the stage name, its inputs and the upstream key.
pub fn stage_key(stage: &str, inputs: &Value, upstream: Option<&str>) -> String {
    let v = json!({"stage": stage, "inputs": inputs, "upstream": upstream});
    sha256_hex(canonical_json(&v).as_bytes())
}

/// The 95 % Wilson score interval (z = 1.96) of `successes` in `trials` Bernoulli trials;
/// `None` without trials.
pub fn wilson(successes: u64, trials: u64) -> Option<(f64, f64)> {
    if trials == 0 {
        return None;
    }
    let n = trials as f64;
    let p = successes.min(trials) as f64 / n;
    let z2 = WILSON_Z * WILSON_Z;
    let den = 1.0 + z2 / n;
    let centre = (p + z2 / (2.0 * n)) / den;
    let half = WILSON_Z / den * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
    Some(((centre - half).max(0.0), (centre + half).min(1.0)))
}

/// The env seeds of a demo dataset's episodes, from its `sim_episodes.jsonl`.
pub fn demo_seeds(sim_episodes: &Path) -> Result<BTreeSet<i64>> {
    let text = fs::read_to_string(sim_episodes).with_context(|| {
        format!(
            "{}: cannot read the demos' env seeds",
            sim_episodes.display()
        )
    })?;
    let mut out = BTreeSet::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let v: Value = serde_json::from_str(line)
            .with_context(|| format!("{}: line {}: not JSON", sim_episodes.display(), i + 1))?;
        let seed = v
            .get("seed")
            .and_then(|s| s.as_i64().or_else(|| s.as_u64().map(|u| u as i64)))
            .with_context(|| {
                format!(
                    "{}: line {}: no integer `seed`",
                    sim_episodes.display(),
                    i + 1
                )
            })?;
        out.insert(seed);
    }
    Ok(out)
}

/// Fails when an eval seed (`seed0 .. seed0 + n`) is the env seed of a demo the policy was
/// trained on: the table must score unseen layouts.
pub fn check_eval_seeds(demos: &BTreeSet<i64>, seed0: i64, n: usize, what: &str) -> Result<()> {
    let clash: Vec<i64> = (0..n as i64)
        .map(|i| seed0 + i)
        .filter(|s| demos.contains(s))
        .collect();
    if !clash.is_empty() {
        let shown: Vec<String> = clash.iter().take(10).map(i64::to_string).collect();
        bail!(
            "{what}: eval seeds {seed0}..{} include {} env seed(s) of the training demos ({}{}); choose another `eval.seed`",
            seed0 + n as i64,
            clash.len(),
            shown.join(", "),
            if clash.len() > 10 { ", ..." } else { "" }
        );
    }
    Ok(())
}

// ----------------------------------------------------------------------- the deploy report

/// The fields of `unimem deploy --robot robosuite --report` this table reads.
#[derive(Debug, Clone, Deserialize)]
pub struct DeployReport {
    pub task: String,
    pub seed: i64,
    pub episodes: usize,
    pub event_tolerance: u64,
    /// `[before, after]` of the window score (`deploy --event-window`), when one was asked for.
    #[serde(default)]
    pub event_window: Option<[u64; 2]>,
    pub summary: ReportSummary,
    pub rollouts: Vec<ReportRollout>,
}

#[derive(Debug, Clone, Deserialize)]
pub struct ReportSummary {
    pub successes: usize,
    #[serde(default)]
    pub mean_metric: Option<f64>,
    #[serde(default)]
    pub event_precision: Option<f64>,
    #[serde(default)]
    pub event_recall: Option<f64>,
    pub episodes_without_events: usize,
    /// The pooled score within the label window (`deploy --event-window`).
    #[serde(default)]
    pub window: Option<WindowScore>,
}

#[derive(Debug, Clone, Deserialize)]
pub struct WindowScore {
    #[serde(default)]
    pub precision: Option<f64>,
    #[serde(default)]
    pub recall: Option<f64>,
}

#[derive(Debug, Clone, Deserialize)]
pub struct ReportRollout {
    pub episode: usize,
    pub seed: i64,
    pub success: bool,
    pub metric: f64,
    /// The env's score details: a JSON string (as the env server sends it) or an object.
    #[serde(default)]
    pub details: Value,
    #[serde(default)]
    pub policy_events: Vec<Value>,
    #[serde(default)]
    pub rerun: Option<PathBuf>,
}

impl ReportRollout {
    fn details(&self) -> Result<Value> {
        match &self.details {
            Value::String(s) => serde_json::from_str(s)
                .with_context(|| format!("episode {}: `details` is not JSON", self.episode)),
            v => Ok(v.clone()),
        }
    }
}

pub fn parse_report(text: &str, path: &Path) -> Result<DeployReport> {
    let r: DeployReport = serde_json::from_str(text).with_context(|| {
        format!(
            "{}: not a `unimem deploy --robot robosuite --report` file",
            path.display()
        )
    })?;
    ensure!(
        r.rollouts.len() == r.episodes,
        "{}: {} episodes but {} rollouts",
        path.display(),
        r.episodes,
        r.rollouts.len()
    );
    Ok(r)
}

/// What the interval of a cell counts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Interval {
    /// `success`, `subtasks` (UpDown3Times: min(places, 3) of 3 per episode) or
    /// `success (score >= 0.8)` (UpDownSpatial, whose metric is the Gaussian score).
    pub basis: String,
    pub successes: u64,
    pub trials: u64,
    pub lo: f64,
    pub hi: f64,
    pub z: f64,
}

/// The Wilson interval of a task's metric from its rollouts (the env's scores, never
/// recomputed): successes/N; UpDown3Times' subtasks as 3N trials; UpDownSpatial's success.
pub fn metric_interval(task: &str, r: &DeployReport) -> Result<Interval> {
    let n = r.rollouts.len() as u64;
    let (basis, successes, trials) = match task {
        "UpDown3Times" => {
            let mut places = 0u64;
            for ro in &r.rollouts {
                let d = ro.details()?;
                let counts = d.get("counts").with_context(|| {
                    format!(
                        "episode {}: the env's details have no `counts` ({d})",
                        ro.episode
                    )
                })?;
                let placed = counts
                    .get("placed box")
                    .and_then(Value::as_u64)
                    .unwrap_or(0);
                places += placed.min(3);
            }
            ("subtasks", places, 3 * n)
        }
        "UpDownSpatial" => (
            "success (score >= 0.8)",
            r.rollouts.iter().filter(|ro| ro.success).count() as u64,
            n,
        ),
        _ => (
            "success",
            r.rollouts.iter().filter(|ro| ro.success).count() as u64,
            n,
        ),
    };
    let (lo, hi) = wilson(successes, trials).unwrap_or((0.0, 1.0));
    Ok(Interval {
        basis: basis.into(),
        successes,
        trials,
        lo,
        hi,
        z: WILSON_Z,
    })
}
#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-5
    }

    #[test]
    fn wilson_matches_known_values() {
        // the roots of (p̂ − p)² n = z² p (1 − p), solved independently; 0/10 → 0.2775 and
        // 18/25 → [0.5242, 0.8572] as published tables give them
        let cases = [
            (0, 10, 0.0, 0.277_540),
            (5, 10, 0.236_590, 0.763_410),
            (10, 10, 0.722_460, 1.0),
            (18, 25, 0.524_230, 0.857_163),
            (1, 3, 0.061_490, 0.792_345),
        ];
        for (k, n, lo, hi) in cases {
            let (a, b) = wilson(k, n).unwrap();
            assert!(
                close(a, lo) && close(b, hi),
                "{k}/{n}: [{a}, {b}] want [{lo}, {hi}]"
            );
        }
        assert_eq!(wilson(0, 0), None);
        // symmetric around 1/2
        let (a, b) = wilson(3, 10).unwrap();
        let (c, d) = wilson(7, 10).unwrap();
        assert!(close(a, 1.0 - d) && close(b, 1.0 - c));
    }

    #[test]
    fn deep_merge_replaces_leaves_and_merges_maps() {
        let mut base = json!({"samples": {"from": "a", "mode": "full", "k": [1, 2]}, "model": {"video": {"pe": "x"}, "preset": "tiny"}, "steps": 5});
        deep_merge(
            &mut base,
            &json!({"samples": {"mode": "no_memory", "k": [3]}, "model": {"video": null}, "new": {"a": 1}}),
        );
        assert_eq!(
            base,
            json!({"samples": {"from": "a", "mode": "no_memory", "k": [3]}, "model": {"video": null, "preset": "tiny"}, "steps": 5, "new": {"a": 1}})
        );
        // a map over a leaf replaces it; a leaf over a map too
        let mut b = json!({"a": 1, "b": {"c": 2}});
        deep_merge(&mut b, &json!({"a": {"x": 1}, "b": 7}));
        assert_eq!(b, json!({"a": {"x": 1}, "b": 7}));
        // merging an empty map changes nothing
        let before = b.clone();
        deep_merge(&mut b, &json!({}));
        assert_eq!(b, before);
    }

    #[test]
    fn eval_seeds_must_not_be_demo_seeds() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("sim_episodes.jsonl");
        fs::write(
            &p,
            "{\"episode_index\": 0, \"seed\": 3056913213}\n{\"episode_index\": 1, \"seed\": 500003}\n",
        )
        .unwrap();
        let seeds = demo_seeds(&p).unwrap();
        assert_eq!(seeds, BTreeSet::from([3_056_913_213, 500_003]));
        check_eval_seeds(&seeds, 500_004, 25, "t").unwrap();
        check_eval_seeds(&seeds, 499_990, 13, "t").unwrap();
        let e = check_eval_seeds(&seeds, 500_000, 25, "cfg: key `eval.seed`").unwrap_err();
        assert_eq!(
            e.to_string(),
            "cfg: key `eval.seed`: eval seeds 500000..500025 include 1 env seed(s) of the training demos (500003); choose another `eval.seed`"
        );
        fs::write(&p, "{\"episode_index\": 0}\n").unwrap();
        assert!(format!("{:#}", demo_seeds(&p).unwrap_err()).contains("line 1: no integer `seed`"));
    }

    fn report_json(task: &str, placed: &[u64], success: &[bool]) -> String {
        let rollouts: Vec<Value> = placed
            .iter()
            .zip(success)
            .enumerate()
            .map(|(i, (p, s))| {
                json!({
                    "episode": i, "seed": 500000 + i as i64, "steps": 300, "success": s,
                    "metric": (*p).min(3) as f64 / 3.0,
                    "details": serde_json::to_string(&json!({"counts": {"placed box": p, "grabbed box": p}, "expected": {}})).unwrap(),
                    "env_events": [{"event": "grabbed box", "frame": 40}],
                    "policy_events": (0..*p).map(|k| json!({"step": 10 * k, "id": 0, "name": "grab", "p": 0.9, "history": "History: grabbed box"})).collect::<Vec<_>>(),
                    "event_match": {"true_positives": 1, "false_positives": 0, "false_negatives": 0},
                    "history": "History: grabbed box", "calls": 60, "mean_call_ms": 11.5,
                    "rerun": if i == 0 { json!("/x/episode_000.rrd") } else { Value::Null },
                })
            })
            .collect();
        let succ = success.iter().filter(|s| **s).count();
        serde_json::to_string_pretty(&json!({
            "task": task, "bundle": "/b", "seed": 500000, "episodes": placed.len(), "event_tolerance": 2,
            "summary": {"successes": succ, "success_rate": succ as f64 / placed.len() as f64,
                        "mean_metric": 0.5, "true_positives": 3, "false_positives": 1, "false_negatives": 2,
                        "event_precision": 0.75, "event_recall": null, "episodes_without_events": 1, "mean_call_ms": 11.5},
            "rollouts": rollouts,
        }))
        .unwrap()
    }

    #[test]
    fn reports_parse_and_give_the_task_interval() {
        let p = Path::new("r.json");
        let r = parse_report(
            &report_json("UpDown3Times", &[0, 3, 5, 1], &[false, true, false, false]),
            p,
        )
        .unwrap();
        assert_eq!(r.summary.event_precision, Some(0.75));
        assert_eq!(r.summary.event_recall, None);
        assert_eq!(
            r.rollouts[0].rerun.as_deref(),
            Some(Path::new("/x/episode_000.rrd"))
        );
        let i = metric_interval("UpDown3Times", &r).unwrap();
        // min(places, 3) summed: 0 + 3 + 3 + 1 over 3 * 4 trials
        assert_eq!(
            (i.successes, i.trials, i.basis.as_str()),
            (7, 12, "subtasks")
        );
        let (lo, hi) = wilson(7, 12).unwrap();
        assert!(close(i.lo, lo) && close(i.hi, hi));
        let i = metric_interval("UpDown", &r).unwrap();
        assert_eq!((i.successes, i.trials, i.basis.as_str()), (1, 4, "success"));
        let i = metric_interval("UpDownSpatial", &r).unwrap();
        assert_eq!(i.basis, "success (score >= 0.8)");
        // details as an object work too
        let mut v: Value =
            serde_json::from_str(&report_json("UpDown3Times", &[2], &[false])).unwrap();
        v["rollouts"][0]["details"] = json!({"counts": {"placed box": 2}});
        let text = v.to_string();
        let r = parse_report(&text, p).unwrap();
        assert!(r.rollouts[0].details.is_object(), "{text}");
        assert_eq!(metric_interval("UpDown3Times", &r).unwrap().successes, 2);
        // the old list-of-episodes report is refused with the file named
        let e = parse_report("[{\"episode\": 0}]", p).unwrap_err();
        assert!(
            e.to_string().starts_with("r.json: not a `unimem deploy"),
            "{e}"
        );
    }
}
