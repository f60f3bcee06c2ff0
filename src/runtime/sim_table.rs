//! `unimem sim table`: the closed-loop ablation table (robosuite tasks × memory modes) from one
//! config, by running the pipeline's own subcommands as subprocesses of this binary, so the table
//! is exactly what a user gets from `unimem sim demos`, `label`, `train`, `export` and `deploy`.
//!
//! Every stage gets a folder `OUT/<stage>/<task>[-<mode>]-<key12>`, where the key is a SHA-256
//! over the stage name, its inputs (canonical JSON) and the upstream stage's key. A stage writes
//! `DONE.json` last (atomically); a folder with it is skipped on the next run, one without it is
//! redone (training resumes from its newest checkpoint). Each finished eval gives a cell file
//! `OUT/cells/<task>-<mode>.json`; the results (markdown + PNG) are drawn from the cell files
//! alone. See docs/sim.md, "The ablation table".

use std::collections::{BTreeMap, BTreeSet};
use std::ffi::OsString;
use std::fs;
use std::io::{Read as _, Write as _};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::{anyhow, bail, ensure, Context, Result};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use serde::{Deserialize, Serialize};
use serde_json::{json, Map, Value};

use crate::util::atomic::write_file;
use crate::util::hash::sha256_hex;

/// The robosuite tasks of `sim/` (docs/sim.md).
pub const SIM_TASKS: [&str; 5] = [
    "UpDown",
    "UpDown3Times",
    "OccludedTap",
    "UpDownSpatial",
    "PlateRecall",
];

/// z of the 95 % Wilson interval.
pub const WILSON_Z: f64 = 1.96;

/// How long `serve-env` may take to accept connections (robosuite's import on a loaded machine).
const ENV_START_TIMEOUT: Duration = Duration::from_secs(180);

/// Lines of a failed stage's log shown in the error.
const LOG_TAIL_LINES: usize = 40;

// ------------------------------------------------------------------------------------ config

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawConfig {
    out_dir: PathBuf,
    results: PathBuf,
    tasks: Vec<String>,
    modes: Map<String, Value>,
    demos: DemosConfig,
    train: PathBuf,
    #[serde(default)]
    task_overrides: Map<String, Value>,
    eval: EvalConfig,
    #[serde(default)]
    quick: Option<QuickConfig>,
}

/// `demos:` — the scripted demonstrations per task.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DemosConfig {
    pub episodes: usize,
    pub seed: i64,
    pub camera_size: u32,
}

/// `eval:` — the closed-loop rollouts per cell.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalConfig {
    pub episodes: usize,
    pub seed: i64,
    pub camera_size: u32,
    pub execution_horizon: usize,
    /// Episodes (the first ones) recorded to Rerun files; 0 for none.
    #[serde(default)]
    pub rerun_episodes: usize,
    /// Env steps per episode (default: the task's own).
    #[serde(default)]
    pub max_steps: Option<u64>,
    /// Steps an accepted event may lie from the env's event of its name and still match.
    #[serde(default = "default_tolerance")]
    pub event_tolerance: u64,
}

fn default_tolerance() -> u64 {
    2
}

/// `quick:` — the small table of `--quick`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct QuickConfig {
    pub tasks: Vec<String>,
    pub modes: Vec<String>,
    pub episodes: usize,
}

/// A validated table config (`configs/sim-table-cpu.yaml`).
#[derive(Debug, Clone)]
pub struct TableConfig {
    pub path: PathBuf,
    pub out_dir: PathBuf,
    /// Path stem of the results: `<results>.md` and `<results>.png`.
    pub results: PathBuf,
    pub tasks: Vec<String>,
    /// Mode name → overrides deep-merged into the train template (config order).
    pub modes: Vec<(String, Value)>,
    pub demos: DemosConfig,
    /// The train template (a `unimem train` config).
    pub train: PathBuf,
    pub task_overrides: BTreeMap<String, Value>,
    pub eval: EvalConfig,
    pub quick: Option<QuickConfig>,
}

fn is_name(s: &str) -> bool {
    !s.is_empty()
        && s.chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '.')
}

impl TableConfig {
    pub fn load(path: &Path) -> Result<TableConfig> {
        let text = fs::read_to_string(path)
            .with_context(|| format!("{}: cannot read the table config", path.display()))?;
        TableConfig::parse(&text, path)
    }

    /// Parses and validates; every error names the file and the key.
    pub fn parse(text: &str, path: &Path) -> Result<TableConfig> {
        let file = path.display();
        let raw: RawConfig = serde_norway::from_str(text).map_err(|e| anyhow!("{file}: {e}"))?;
        let bad = |key: &str, why: String| anyhow!("{file}: key `{key}`: {why}");
        if raw.tasks.is_empty() {
            return Err(bad("tasks", "names no task".into()));
        }
        let mut seen = BTreeSet::new();
        for t in &raw.tasks {
            if !SIM_TASKS.contains(&t.as_str()) {
                return Err(bad(
                    "tasks",
                    format!("unknown task {t:?} (the sim has {})", SIM_TASKS.join(", ")),
                ));
            }
            if !seen.insert(t) {
                return Err(bad("tasks", format!("{t:?} is listed twice")));
            }
        }
        if raw.modes.is_empty() {
            return Err(bad("modes", "names no mode".into()));
        }
        let mut modes = Vec::new();
        for (m, v) in &raw.modes {
            if !is_name(m) {
                return Err(bad(
                    &format!("modes.{m}"),
                    "a mode name may hold only letters, digits, `_` and `.` (it names folders)"
                        .into(),
                ));
            }
            let v = match v {
                Value::Null => Value::Object(Map::new()),
                Value::Object(_) => v.clone(),
                other => {
                    return Err(bad(
                        &format!("modes.{m}"),
                        format!("must be a mapping of train-config overrides (like `{{samples: {{mode: {m}}}}}`), not {other}"),
                    ))
                }
            };
            modes.push((m.clone(), v));
        }
        let mut task_overrides = BTreeMap::new();
        for (t, v) in &raw.task_overrides {
            if !raw.tasks.contains(t) {
                return Err(bad(
                    &format!("task_overrides.{t}"),
                    format!("{t:?} is not in `tasks` ({})", raw.tasks.join(", ")),
                ));
            }
            match v {
                Value::Object(_) => {
                    task_overrides.insert(t.clone(), v.clone());
                }
                Value::Null => {}
                other => {
                    return Err(bad(
                        &format!("task_overrides.{t}"),
                        format!("must be a mapping of train-config overrides, not {other}"),
                    ))
                }
            }
        }
        if raw.demos.episodes == 0 {
            return Err(bad("demos.episodes", "must be at least 1".into()));
        }
        if raw.demos.camera_size < 64 {
            return Err(bad(
                "demos.camera_size",
                format!(
                    "{} is too small: the recorder's AV1 videos need at least 64 pixels",
                    raw.demos.camera_size
                ),
            ));
        }
        let e = &raw.eval;
        if e.episodes == 0 {
            return Err(bad("eval.episodes", "must be at least 1".into()));
        }
        if e.camera_size < 8 {
            return Err(bad("eval.camera_size", "must be at least 8 pixels".into()));
        }
        if e.execution_horizon == 0 {
            return Err(bad("eval.execution_horizon", "must be at least 1".into()));
        }
        if e.max_steps == Some(0) {
            return Err(bad("eval.max_steps", "must be at least 1".into()));
        }
        if e.seed < 0 {
            return Err(bad("eval.seed", "must not be negative".into()));
        }
        if raw.train.as_os_str().is_empty() {
            return Err(bad("train", "names no train template".into()));
        }
        if let Some(q) = &raw.quick {
            if q.tasks.is_empty() {
                return Err(bad("quick.tasks", "names no task".into()));
            }
            if q.modes.is_empty() {
                return Err(bad("quick.modes", "names no mode".into()));
            }
            for t in &q.tasks {
                if !raw.tasks.contains(t) {
                    return Err(bad(
                        "quick.tasks",
                        format!("{t:?} is not in `tasks` ({})", raw.tasks.join(", ")),
                    ));
                }
            }
            for m in &q.modes {
                if !raw.modes.contains_key(m) {
                    return Err(bad(
                        "quick.modes",
                        format!(
                            "unknown mode {m:?} (modes: {})",
                            raw.modes.keys().cloned().collect::<Vec<_>>().join(", ")
                        ),
                    ));
                }
            }
            if q.episodes == 0 {
                return Err(bad("quick.episodes", "must be at least 1".into()));
            }
        }
        Ok(TableConfig {
            path: path.to_path_buf(),
            out_dir: raw.out_dir,
            results: raw.results,
            tasks: raw.tasks,
            modes,
            demos: raw.demos,
            train: raw.train,
            task_overrides,
            eval: raw.eval,
            quick: raw.quick,
        })
    }

    /// The train template: as written (relative to the working directory), else beside the
    /// table config.
    pub fn train_template(&self) -> PathBuf {
        resolve_beside(&self.train, &self.path)
    }

    fn mode_overrides(&self, mode: &str) -> &Value {
        &self
            .modes
            .iter()
            .find(|(m, _)| m == mode)
            .expect("modes are validated")
            .1
    }
}

/// `p` as given when it exists (or is absolute), else relative to `config`'s folder.
fn resolve_beside(p: &Path, config: &Path) -> PathBuf {
    if p.is_absolute() || p.exists() {
        return p.to_path_buf();
    }
    match config.parent() {
        Some(d) if d.join(p).exists() => d.join(p),
        _ => p.to_path_buf(),
    }
}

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

// ----------------------------------------------------------------------------------- cells

/// One finished cell: `OUT/cells/<task>-<mode>.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Cell {
    pub task: String,
    pub mode: String,
    /// Eval episodes.
    pub n: usize,
    pub successes: usize,
    /// Mean of the env's per-episode metric.
    pub metric_mean: f64,
    pub interval: Interval,
    pub event_tolerance: u64,
    pub event_precision: Option<f64>,
    pub event_recall: Option<f64>,
    /// Rollouts in which the memory never accepted an event.
    pub episodes_without_events: usize,
    pub mean_events_per_rollout: f64,
    pub train_steps: u64,
    /// Training time summed over the run's invocations (metrics.jsonl `elapsed_s`).
    pub train_wall_s: f64,
    /// Parameters of the exported model (every tensor of model.safetensors).
    pub params: u64,
    pub demo_episodes: usize,
    pub demo_seed: i64,
    /// Eval seeds are `eval_seed .. eval_seed + n`.
    pub eval_seed: i64,
    pub bundle: PathBuf,
    pub report: PathBuf,
    pub rerun: Vec<PathBuf>,
    pub git_commit: String,
    /// Seconds each stage took (demos and label are shared by a task's cells).
    pub stage_seconds: BTreeMap<String, f64>,
    /// Stage → its folder.
    pub stages: BTreeMap<String, PathBuf>,
}

fn fmt_pct(v: f64) -> String {
    format!("{:.1}", 100.0 * v)
}

fn fmt_rate(v: Option<f64>) -> String {
    v.map_or_else(|| "n/a".into(), |v| format!("{v:.2}"))
}

fn fmt_secs(s: f64) -> String {
    if !s.is_finite() || s < 0.0 {
        return "?".into();
    }
    let s = s.round() as u64;
    if s >= 3600 {
        format!("{}h{:02}m", s / 3600, (s % 3600) / 60)
    } else if s >= 60 {
        format!("{}m{:02}s", s / 60, s % 60)
    } else {
        format!("{s}s")
    }
}

fn fmt_count(n: u64) -> String {
    if n >= 1_000_000 {
        format!("{:.2} M", n as f64 / 1e6)
    } else if n >= 1_000 {
        format!("{:.1} k", n as f64 / 1e3)
    } else {
        n.to_string()
    }
}

/// What the results say besides the cells.
#[derive(Debug, Clone, Default)]
pub struct ResultsNotes {
    pub title: String,
    pub command: String,
    pub commit: String,
    pub config: PathBuf,
}

/// The results markdown: metric table (rows tasks, columns modes), event table, per-cell
/// details, notes. Missing cells show "—".
pub fn results_markdown(
    tasks: &[String],
    modes: &[String],
    cells: &BTreeMap<(String, String), Cell>,
    notes: &ResultsNotes,
) -> String {
    let mut s = String::new();
    let get = |t: &String, m: &String| cells.get(&(t.clone(), m.clone()));
    let header = |s: &mut String, first: &str| {
        s.push_str(&format!("| {first} |"));
        for m in modes {
            s.push_str(&format!(" {m} |"));
        }
        s.push_str("\n|---|");
        for _ in modes {
            s.push_str("---|");
        }
        s.push('\n');
    };
    s.push_str(&format!("# {}\n\n", notes.title));
    s.push_str("Closed-loop metric, % [95 % Wilson interval]:\n\n");
    header(&mut s, "task");
    for t in tasks {
        s.push_str(&format!("| {t} |"));
        for m in modes {
            match get(t, m) {
                Some(c) => s.push_str(&format!(
                    " {} % [{}, {}] |",
                    fmt_pct(c.metric_mean),
                    fmt_pct(c.interval.lo),
                    fmt_pct(c.interval.hi)
                )),
                None => s.push_str(" — |"),
            }
        }
        s.push('\n');
    }
    let tol: BTreeSet<u64> = cells.values().map(|c| c.event_tolerance).collect();
    let tol = tol
        .iter()
        .map(|t| format!("±{t}"))
        .collect::<Vec<_>>()
        .join(", ");
    s.push_str(&format!(
        "\nEvents: precision / recall of the accepted events against the env's (within {} steps); \"never\": rollouts in which the memory never filled (no accepted event):\n\n",
        if tol.is_empty() { "±2".into() } else { tol }
    ));
    header(&mut s, "task");
    for t in tasks {
        s.push_str(&format!("| {t} |"));
        for m in modes {
            match get(t, m) {
                Some(c) => s.push_str(&format!(
                    " {} / {}, never {}/{} |",
                    fmt_rate(c.event_precision),
                    fmt_rate(c.event_recall),
                    c.episodes_without_events,
                    c.n
                )),
                None => s.push_str(" — |"),
            }
        }
        s.push('\n');
    }
    s.push_str("\nPer cell:\n\n| task | mode | N | successes | interval counts | events / rollout | params | train steps | train time | commit |\n|---|---|---|---|---|---|---|---|---|---|\n");
    for t in tasks {
        for m in modes {
            if let Some(c) = get(t, m) {
                s.push_str(&format!(
                    "| {t} | {m} | {} | {} | {}/{} ({}) | {:.2} | {} | {} | {} | {} |\n",
                    c.n,
                    c.successes,
                    c.interval.successes,
                    c.interval.trials,
                    c.interval.basis,
                    c.mean_events_per_rollout,
                    fmt_count(c.params),
                    c.train_steps,
                    fmt_secs(c.train_wall_s),
                    c.git_commit
                ));
            }
        }
    }
    let all: Vec<&Cell> = cells.values().collect();
    let set = |f: &dyn Fn(&Cell) -> String| -> String {
        let v: BTreeSet<String> = all.iter().map(|c| f(c)).collect();
        if v.is_empty() {
            "—".into()
        } else {
            v.into_iter().collect::<Vec<_>>().join(", ")
        }
    };
    // stage time: demos and labels once per task, the rest per cell
    let mut total = 0.0;
    let mut shared = BTreeSet::new();
    for c in &all {
        for (stage, secs) in &c.stage_seconds {
            let once = stage == "demos" || stage == "label";
            if !once || shared.insert((c.task.clone(), stage.clone())) {
                total += secs;
            }
        }
    }
    s.push_str("\nNotes:\n\n");
    s.push_str(&format!(
        "- {} of {} cells. Missing cells show \"—\".\n",
        all.len(),
        tasks.len() * modes.len()
    ));
    s.push_str("- Metric: success rate, scored by the env's own rules (`unimem_sim.scoring`, through `serve-env`), with the 95 % Wilson interval (z = 1.96) of the successes over N episodes.\n");
    if tasks.iter().any(|t| t == "UpDown3Times") {
        s.push_str("- UpDown3Times: the metric is the mean subtask success min(places, 3)/3; its interval treats the N rollouts as 3N Bernoulli trials (Σ min(places, 3) successes, from the env's place counts).\n");
    }
    if tasks.iter().any(|t| t == "UpDownSpatial") {
        s.push_str("- UpDownSpatial: the metric is the mean Gaussian placement score (σ = 5 cm); its interval is the Wilson interval of its success (score ≥ 0.8), not of the score.\n");
    }
    s.push_str(&format!(
        "- Model size: {} parameters (exported model). Demos per task: {}. Eval episodes N: {}.\n",
        set(&|c| fmt_count(c.params)),
        set(&|c| c.demo_episodes.to_string()),
        set(&|c| c.n.to_string())
    ));
    s.push_str(&format!(
        "- Seeds: demos from seed {} (env seeds in each dataset's sim_episodes.jsonl, checked disjoint from the eval seeds); eval seeds {}.\n",
        set(&|c| c.demo_seed.to_string()),
        set(&|c| format!("{}..{}", c.eval_seed, c.eval_seed + c.n as i64))
    ));
    s.push_str(&format!(
        "- Total stage time: {} (demos and labels counted once per task).\n",
        fmt_secs(total)
    ));
    s.push_str(&format!(
        "- Commit: {} (cells: {}). Config: `{}`.\n",
        notes.commit,
        set(&|c| c.git_commit.clone()),
        notes.config.display()
    ));
    s.push_str(&format!("- Command: `{}`\n", notes.command));
    s
}

// ------------------------------------------------------------------------------------ chart

const PALETTE: [[u8; 3]; 10] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [127, 127, 127],
    [188, 189, 34],
    [23, 190, 207],
];

/// A grouped bar chart (groups = tasks, bars = modes) of the metric in % with Wilson error bars,
/// as PNG bytes. Missing cells get "—" at the baseline. Deterministic.
pub fn results_png(
    title: &str,
    tasks: &[String],
    modes: &[String],
    cells: &BTreeMap<(String, String), Cell>,
) -> Result<Vec<u8>> {
    use crate::util::font;
    use plotters::prelude::*;

    const TITLE_PX: f64 = 16.0;
    const LABEL_PX: f64 = 12.0;
    let bar = 20i32;
    let gap = 26i32;
    let group = modes.len() as i32 * bar + gap;
    let left = 56i32;
    let legend_w = modes
        .iter()
        .map(|m| font::text_size(m, LABEL_PX).map(|s| s.0 as i32))
        .collect::<Result<Vec<_>>>()?
        .into_iter()
        .max()
        .unwrap_or(0)
        + 40;
    let top = 40i32;
    let plot_h = 300i32;
    let bottom = 44i32;
    let plot_w = (tasks.len() as i32 * group).max(120);
    let w = (left + plot_w + 16 + legend_w).max(360) as u32;
    let h = (top + plot_h + bottom) as u32;
    let (x0, y0, y1) = (left, top, top + plot_h);
    let y_of = |v: f64| y1 - (v.clamp(0.0, 1.0) * plot_h as f64).round() as i32;
    let mut px = vec![255u8; w as usize * h as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut px, (w, h)).into_drawing_area();
        let draw = |e: anyhow::Error| e.context("drawing the table chart");
        let grey = RGBColor(222, 222, 222);
        for k in 0..=5 {
            let y = y_of(k as f64 / 5.0);
            root.draw(&PathElement::new(
                vec![(x0, y), (x0 + plot_w, y)],
                grey.stroke_width(1),
            ))
            .map_err(|e| draw(anyhow!("{e}")))?;
        }
        for (ti, t) in tasks.iter().enumerate() {
            for (mi, m) in modes.iter().enumerate() {
                let Some(c) = cells.get(&(t.clone(), m.clone())) else {
                    continue;
                };
                let bx = x0 + ti as i32 * group + gap / 2 + mi as i32 * bar;
                let c3 = PALETTE[mi % PALETTE.len()];
                let col = RGBColor(c3[0], c3[1], c3[2]);
                let top_y = y_of(c.metric_mean).min(y1 - 1);
                root.draw(&Rectangle::new(
                    [(bx + 1, top_y), (bx + bar - 2, y1)],
                    col.filled(),
                ))
                .map_err(|e| draw(anyhow!("{e}")))?;
                let cx = bx + bar / 2 - 1;
                let (lo, hi) = (y_of(c.interval.lo), y_of(c.interval.hi));
                let black = RGBColor(30, 30, 30);
                for seg in [
                    vec![(cx, lo), (cx, hi)],
                    vec![(cx - 4, lo), (cx + 4, lo)],
                    vec![(cx - 4, hi), (cx + 4, hi)],
                ] {
                    root.draw(&PathElement::new(seg, black.stroke_width(1)))
                        .map_err(|e| draw(anyhow!("{e}")))?;
                }
            }
        }
        let frame = RGBColor(40, 40, 40);
        root.draw(&PathElement::new(
            vec![(x0, y0), (x0, y1), (x0 + plot_w, y1)],
            frame.stroke_width(1),
        ))
        .map_err(|e| draw(anyhow!("{e}")))?;
        let lx = x0 + plot_w + 16;
        for (mi, _) in modes.iter().enumerate() {
            let c3 = PALETTE[mi % PALETTE.len()];
            let y = top + 4 + mi as i32 * 20;
            root.draw(&Rectangle::new(
                [(lx, y + 2), (lx + 14, y + 14)],
                RGBColor(c3[0], c3[1], c3[2]).filled(),
            ))
            .map_err(|e| draw(anyhow!("{e}")))?;
        }
        root.present().map_err(|e| draw(anyhow!("{e}")))?;
    }
    let text = [20u8, 20, 20];
    let wu = w as usize;
    let (tw, _) = font::text_size(title, TITLE_PX)?;
    font::draw_rgb(
        &mut px,
        wu,
        ((w as i32 - tw as i32) / 2, 10),
        title,
        TITLE_PX,
        text,
    )?;
    for k in 0..=5 {
        let label = format!("{}%", k * 20);
        let (lw, lh) = font::text_size(&label, LABEL_PX)?;
        let y = y_of(k as f64 / 5.0) - lh as i32 / 2;
        font::draw_rgb(&mut px, wu, (x0 - 6 - lw as i32, y), &label, LABEL_PX, text)?;
    }
    for (ti, t) in tasks.iter().enumerate() {
        let gx = x0 + ti as i32 * group + group / 2;
        let (lw, _) = font::text_size(t, LABEL_PX)?;
        font::draw_rgb(&mut px, wu, (gx - lw as i32 / 2, y1 + 8), t, LABEL_PX, text)?;
        for (mi, m) in modes.iter().enumerate() {
            if !cells.contains_key(&(t.clone(), m.clone())) {
                let bx = x0 + ti as i32 * group + gap / 2 + mi as i32 * bar;
                let (dw, dh) = font::text_size("—", LABEL_PX)?;
                font::draw_rgb(
                    &mut px,
                    wu,
                    (bx + bar / 2 - dw as i32 / 2, y1 - dh as i32 - 2),
                    "—",
                    LABEL_PX,
                    [120, 120, 120],
                )?;
            }
        }
    }
    let lx = x0 + plot_w + 16;
    for (mi, m) in modes.iter().enumerate() {
        let y = top + 4 + mi as i32 * 20;
        font::draw_rgb(&mut px, wu, (lx + 20, y + 1), m, LABEL_PX, text)?;
    }
    let note = "bars: metric; whiskers: 95 % Wilson interval";
    font::draw_rgb(&mut px, wu, (x0, y1 + 26), note, 11.0, [90, 90, 90])?;
    crate::util::png::encode_png_rgb(&px, w, h)
}

// ---------------------------------------------------------------------------- the orchestrator

/// `unimem sim table`'s flags.
#[derive(Debug, Clone, Default)]
pub struct TableOptions {
    pub config: PathBuf,
    /// Only these tasks (default: the config's, or quick's).
    pub tasks: Vec<String>,
    pub modes: Vec<String>,
    pub quick: bool,
    /// Eval episodes per cell (overrides eval.episodes and quick.episodes).
    pub episodes: Option<usize>,
    pub dry_run: bool,
    pub report_only: bool,
    /// `unimem sim --python`, passed on to `sim demos` and `sim serve-env`.
    pub python: Option<PathBuf>,
    /// The command line, for the results.
    pub command_line: String,
}

/// What a run did.
#[derive(Debug, Clone, Default)]
pub struct TableOutcome {
    /// `--dry-run`: one line per stage (status, folder, command).
    pub plan: Vec<String>,
    pub markdown: Option<PathBuf>,
    pub png: Option<PathBuf>,
    pub cells: usize,
    pub stages_run: usize,
    pub stages_cached: usize,
}

/// The cells a run works on, after `--quick`, `--task`, `--mode` and `--episodes`.
#[derive(Debug, Clone, PartialEq)]
pub struct Selection {
    pub tasks: Vec<String>,
    pub modes: Vec<String>,
    pub eval_episodes: usize,
    /// Rows and columns of the results (all of the config's, or quick's).
    pub table_tasks: Vec<String>,
    pub table_modes: Vec<String>,
}

pub fn select(cfg: &TableConfig, o: &TableOptions) -> Result<Selection> {
    let all_modes: Vec<String> = cfg.modes.iter().map(|(m, _)| m.clone()).collect();
    let (mut tasks, mut modes, mut episodes) =
        (cfg.tasks.clone(), all_modes.clone(), cfg.eval.episodes);
    if o.quick {
        let q = cfg.quick.as_ref().with_context(|| {
            format!(
                "{}: --quick needs a `quick: {{tasks, modes, episodes}}` section",
                cfg.path.display()
            )
        })?;
        tasks = q.tasks.clone();
        modes = q.modes.clone();
        episodes = q.episodes;
    }
    let (table_tasks, table_modes) = (tasks.clone(), modes.clone());
    if !o.tasks.is_empty() {
        for t in &o.tasks {
            ensure!(
                tasks.contains(t),
                "--task {t}: not a task of {}{} ({})",
                cfg.path.display(),
                if o.quick { " --quick" } else { "" },
                tasks.join(", ")
            );
        }
        tasks.retain(|t| o.tasks.contains(t));
    }
    if !o.modes.is_empty() {
        for m in &o.modes {
            ensure!(
                modes.contains(m),
                "--mode {m}: not a mode of {}{} ({})",
                cfg.path.display(),
                if o.quick { " --quick" } else { "" },
                modes.join(", ")
            );
        }
        modes.retain(|m| o.modes.contains(m));
    }
    if let Some(n) = o.episodes {
        ensure!(n > 0, "--episodes must be at least 1");
        episodes = n;
    }
    Ok(Selection {
        tasks,
        modes,
        eval_episodes: episodes,
        table_tasks,
        table_modes,
    })
}

/// `DONE.json`: written last, atomically, when a stage finished.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Done {
    pub stage: String,
    pub folder: String,
    pub key: String,
    pub inputs: Value,
    pub upstream: Option<String>,
    pub started_unix_s: f64,
    pub duration_s: f64,
    pub outputs: BTreeMap<String, Value>,
}

/// One stage of one task or cell.
#[derive(Debug, Clone)]
struct Stage {
    kind: &'static str,
    folder: String,
    dir: PathBuf,
    key: String,
    inputs: Value,
    upstream: Option<String>,
}

impl Stage {
    fn new(
        out: &Path,
        kind: &'static str,
        who: &str,
        inputs: Value,
        upstream: Option<&str>,
    ) -> Stage {
        let key = stage_key(kind, &inputs, upstream);
        let folder = format!("{who}-{}", &key[..12]);
        Stage {
            kind,
            dir: out.join(stage_root(kind)).join(&folder),
            folder,
            key,
            inputs,
            upstream: upstream.map(String::from),
        }
    }

    fn done_path(&self) -> PathBuf {
        self.dir.join("DONE.json")
    }

    /// The stage's DONE.json, when it is there and belongs to this key.
    fn done(&self) -> Result<Option<Done>> {
        let p = self.done_path();
        if !p.exists() {
            return Ok(None);
        }
        let text = fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?;
        let d: Done = serde_json::from_str(&text).with_context(|| {
            format!(
                "{}: not a DONE.json (remove it to redo the stage)",
                p.display()
            )
        })?;
        ensure!(
            d.key == self.key,
            "{}: key {} does not match the folder's {} (remove the folder to redo the stage)",
            p.display(),
            d.key,
            self.key
        );
        Ok(Some(d))
    }

    fn finish(&self, started: (f64, Instant), outputs: BTreeMap<String, Value>) -> Result<Done> {
        let d = Done {
            stage: self.kind.into(),
            folder: self.folder.clone(),
            key: self.key.clone(),
            inputs: self.inputs.clone(),
            upstream: self.upstream.clone(),
            started_unix_s: started.0,
            duration_s: started.1.elapsed().as_secs_f64(),
            outputs,
        };
        write_file(
            &self.done_path(),
            serde_json::to_string_pretty(&d)?.as_bytes(),
        )?;
        Ok(d)
    }

    /// Empties the folder for a fresh attempt.
    fn reset_dir(&self) -> Result<()> {
        if self.dir.exists() {
            fs::remove_dir_all(&self.dir).with_context(|| {
                format!(
                    "{}: cannot remove the unfinished stage folder",
                    self.dir.display()
                )
            })?;
        }
        fs::create_dir_all(&self.dir)
            .with_context(|| format!("{}: cannot create the stage folder", self.dir.display()))
    }
}

fn stage_root(kind: &str) -> &'static str {
    match kind {
        "demos" => "demos",
        "label" => "labeled",
        "train" => "train",
        "export" => "bundles",
        _ => "eval",
    }
}

fn now_unix() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

fn text_of(p: &Path, what: &str) -> Result<String> {
    fs::read_to_string(p).with_context(|| format!("{}: cannot read {what}", p.display()))
}

fn abs(p: &Path) -> PathBuf {
    std::path::absolute(p).unwrap_or_else(|_| p.to_path_buf())
}

fn out_str(v: &BTreeMap<String, Value>, k: &str, d: &Done) -> Result<PathBuf> {
    v.get(k)
        .and_then(Value::as_str)
        .map(PathBuf::from)
        .with_context(|| format!("{}/DONE.json: no output `{k}`", d.folder))
}

/// The last `n` lines of a log file.
pub fn log_tail(p: &Path, n: usize) -> String {
    let Ok(b) = fs::read(p) else {
        return String::from("(no log)");
    };
    let t = String::from_utf8_lossy(&b);
    // progress bars redraw with \r: keep the last state of each line
    let lines: Vec<&str> = t
        .lines()
        .map(|l| l.rsplit('\r').next().unwrap_or(l))
        .collect();
    lines[lines.len().saturating_sub(n)..].join("\n")
}

/// The current commit (`git rev-parse --short HEAD`), or "unknown".
pub fn git_commit() -> String {
    Command::new("git")
        .args(["rev-parse", "--short", "HEAD"])
        .stderr(Stdio::null())
        .output()
        .ok()
        .filter(|o| o.status.success())
        .and_then(|o| String::from_utf8(o.stdout).ok())
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty())
        .unwrap_or_else(|| "unknown".into())
}

/// The number of parameters in a safetensors file (the product of every tensor's shape), read
/// from its header alone.
pub fn safetensors_params(p: &Path) -> Result<u64> {
    let mut f = fs::File::open(p).with_context(|| format!("opening {}", p.display()))?;
    let mut len = [0u8; 8];
    f.read_exact(&mut len)
        .with_context(|| format!("{}: no safetensors header", p.display()))?;
    let n = u64::from_le_bytes(len);
    ensure!(
        n < 256 << 20,
        "{}: safetensors header of {n} bytes",
        p.display()
    );
    let mut head = vec![0u8; n as usize];
    f.read_exact(&mut head)
        .with_context(|| format!("{}: truncated safetensors header", p.display()))?;
    let v: Map<String, Value> = serde_json::from_slice(&head)
        .with_context(|| format!("{}: the safetensors header is not JSON", p.display()))?;
    let mut total = 0u64;
    for (k, t) in &v {
        if k == "__metadata__" {
            continue;
        }
        let shape = t
            .get("shape")
            .and_then(Value::as_array)
            .with_context(|| format!("{}: tensor {k} has no shape", p.display()))?;
        total += shape
            .iter()
            .map(|d| d.as_u64().unwrap_or(0))
            .product::<u64>();
    }
    Ok(total)
}

/// (optimizer steps, wall seconds) of a training run from its metrics.jsonl: the last step, and
/// `elapsed_s` summed over the run's invocations (it restarts at each resume).
pub fn train_metrics(metrics: &Path) -> Result<(u64, f64)> {
    let text = text_of(metrics, "the training metrics")?;
    let (mut step, mut total, mut prev) = (0u64, 0.0f64, 0.0f64);
    for line in text.lines() {
        let Ok(v) = serde_json::from_str::<Value>(line) else {
            continue;
        };
        if v.get("kind").and_then(Value::as_str) != Some("train") {
            continue;
        }
        let e = v.get("elapsed_s").and_then(Value::as_f64).unwrap_or(0.0);
        if e < prev {
            total += prev;
        }
        prev = e;
        step = v.get("step").and_then(Value::as_u64).unwrap_or(step);
    }
    Ok((step, total + prev))
}

/// The newest checkpoint step of a run folder, from `checkpoints/step_NNNNNNNN` names.
fn newest_checkpoint(run: &Path) -> Option<u64> {
    fs::read_dir(run.join("checkpoints"))
        .ok()?
        .filter_map(|e| e.ok())
        .filter(|e| e.path().is_dir())
        .filter_map(|e| {
            e.file_name()
                .to_str()?
                .strip_prefix("step_")?
                .parse::<u64>()
                .ok()
        })
        .max()
}

/// Kills a spawned `unimem sim serve-env` and everything it started (its process group) when
/// dropped: on success, on error and on unwinding.
struct EnvServer {
    child: Child,
    addr: SocketAddr,
}

impl EnvServer {
    fn pgid(&self) -> libc::pid_t {
        self.child.id() as libc::pid_t
    }
}

impl Drop for EnvServer {
    fn drop(&mut self) {
        let pgid = self.pgid();
        let signal = |sig| {
            // SAFETY: kill(2) on the process group this struct created (process_group(0) made
            // the child its leader); it touches no memory.
            unsafe {
                libc::kill(-pgid, sig);
            }
        };
        signal(libc::SIGTERM);
        let deadline = Instant::now() + Duration::from_secs(5);
        while Instant::now() < deadline {
            if let Ok(Some(_)) = self.child.try_wait() {
                break;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        // the group may hold the Python server even after the wrapper exited
        signal(libc::SIGKILL);
        let _ = self.child.wait();
    }
}

fn free_port() -> Result<u16> {
    let l = TcpListener::bind("127.0.0.1:0").context("finding a free port for serve-env")?;
    Ok(l.local_addr()?.port())
}

struct Runner {
    exe: PathBuf,
    python: Option<PathBuf>,
    logs: PathBuf,
    pb: ProgressBar,
    stages_run: usize,
    stages_cached: usize,
    dry_run: bool,
    plan: Vec<String>,
}

impl Runner {
    fn say(&self, msg: &str) {
        self.pb.suspend(|| eprintln!("{msg}"));
    }

    fn log_path(&self, st: &Stage) -> PathBuf {
        self.logs.join(format!("{}-{}.log", st.kind, st.folder))
    }

    fn log_file(&self, st: &Stage, args: &[OsString]) -> Result<(PathBuf, fs::File)> {
        fs::create_dir_all(&self.logs)
            .with_context(|| format!("creating {}", self.logs.display()))?;
        let p = self.log_path(st);
        let mut f = fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&p)
            .with_context(|| format!("opening the log {}", p.display()))?;
        writeln!(
            f,
            "== {} {} (unix time {:.0})",
            self.exe.display(),
            shell_words(args),
            now_unix()
        )?;
        Ok((p, f))
    }

    fn sim_prefix(&self) -> Vec<OsString> {
        let mut v: Vec<OsString> = vec!["sim".into()];
        if let Some(p) = &self.python {
            v.push("--python".into());
            v.push(p.into());
        }
        v
    }

    /// Runs `unimem ARGS` with its output in the stage's log; a failure is an error with the
    /// log's tail.
    fn run(&self, st: &Stage, args: Vec<OsString>) -> Result<()> {
        if crate::util::interrupt_flag().load(std::sync::atomic::Ordering::SeqCst) {
            bail!("interrupted before stage {} {}", st.kind, st.folder);
        }
        let (log, f) = self.log_file(st, &args)?;
        let status = Command::new(&self.exe)
            .args(&args)
            .stdin(Stdio::null())
            .stdout(f.try_clone()?)
            .stderr(f)
            .status()
            .with_context(|| format!("starting {} {}", self.exe.display(), shell_words(&args)))?;
        if crate::util::interrupt_flag().load(std::sync::atomic::Ordering::SeqCst) {
            bail!(
                "interrupted during stage {} {}; log {}",
                st.kind,
                st.folder,
                log.display()
            );
        }
        if !status.success() {
            bail!(
                "stage {} {} failed ({status}): `unimem {}`\nlast lines of {}:\n{}",
                st.kind,
                st.folder,
                shell_words(&args),
                log.display(),
                log_tail(&log, LOG_TAIL_LINES)
            );
        }
        Ok(())
    }

    /// Starts `unimem sim serve-env` on a free port and waits until it accepts connections.
    fn start_env(&self, st: &Stage) -> Result<EnvServer> {
        use std::os::unix::process::CommandExt as _;
        let port = free_port()?;
        let mut args = self.sim_prefix();
        args.extend(
            [
                "serve-env",
                "--host",
                "127.0.0.1",
                "--port",
                &port.to_string(),
            ]
            .map(OsString::from),
        );
        let (log, f) = self.log_file(st, &args)?;
        let child = Command::new(&self.exe)
            .args(&args)
            .stdin(Stdio::null())
            .stdout(f.try_clone()?)
            .stderr(f)
            // its own process group, so the guard can stop the Python server with it
            .process_group(0)
            .spawn()
            .with_context(|| format!("starting {} {}", self.exe.display(), shell_words(&args)))?;
        let mut env = EnvServer {
            child,
            addr: SocketAddr::from(([127, 0, 0, 1], port)),
        };
        let t0 = Instant::now();
        loop {
            if TcpStream::connect_timeout(&env.addr, Duration::from_millis(500)).is_ok() {
                return Ok(env);
            }
            if let Ok(Some(s)) = env.child.try_wait() {
                bail!(
                    "stage {} {}: `unimem {}` exited ({s}) before accepting connections\nlast lines of {}:\n{}",
                    st.kind,
                    st.folder,
                    shell_words(&args),
                    log.display(),
                    log_tail(&log, LOG_TAIL_LINES)
                );
            }
            if t0.elapsed() > ENV_START_TIMEOUT {
                bail!(
                    "stage {} {}: `unimem {}` did not accept connections on {} within {} s\nlast lines of {}:\n{}",
                    st.kind,
                    st.folder,
                    shell_words(&args),
                    env.addr,
                    ENV_START_TIMEOUT.as_secs(),
                    log.display(),
                    log_tail(&log, LOG_TAIL_LINES)
                );
            }
            if crate::util::interrupt_flag().load(std::sync::atomic::Ordering::SeqCst) {
                bail!("interrupted while starting serve-env");
            }
            std::thread::sleep(Duration::from_millis(200));
        }
    }

    /// Runs a stage unless its DONE.json is there: `work` does it and returns its outputs.
    fn stage(
        &mut self,
        st: &Stage,
        label: &str,
        status_if_todo: &str,
        commands: &[String],
        work: impl FnOnce(&mut Runner) -> Result<BTreeMap<String, Value>>,
    ) -> Result<Option<Done>> {
        if let Some(d) = st.done()? {
            self.stages_cached += 1;
            if self.dry_run {
                self.plan.push(format!(
                    "{label} {:<6} done    {}",
                    st.kind,
                    st.dir.display()
                ));
            } else {
                self.say(&format!(
                    "{label} {} {}: cached ({})",
                    st.kind,
                    st.folder,
                    st.done_path().display()
                ));
            }
            return Ok(Some(d));
        }
        if self.dry_run {
            self.plan.push(format!(
                "{label} {:<6} {status_if_todo:<7} {}",
                st.kind,
                st.dir.display()
            ));
            for c in commands {
                self.plan.push(format!("        $ unimem {c}"));
            }
            return Ok(None);
        }
        let started = (now_unix(), Instant::now());
        let word = match status_if_todo {
            "todo" => "start",
            w => w,
        };
        self.say(&format!(
            "{label} {} {}: {word} (log {})",
            st.kind,
            st.folder,
            self.log_path(st).display()
        ));
        let outputs = work(self)?;
        let d = st.finish(started, outputs)?;
        self.stages_run += 1;
        self.say(&format!(
            "{label} {} {}: done in {}",
            st.kind,
            st.folder,
            fmt_secs(d.duration_s)
        ));
        Ok(Some(d))
    }
}

fn shell_words(args: &[OsString]) -> String {
    args.iter()
        .map(|a| {
            let s = a.to_string_lossy();
            if s.is_empty()
                || s.chars()
                    .any(|c| c.is_whitespace() || "'\"$`\\".contains(c))
            {
                format!("'{}'", s.replace('\'', r"'\''"))
            } else {
                s.into_owned()
            }
        })
        .collect::<Vec<_>>()
        .join(" ")
}

fn os(v: &[&str]) -> Vec<OsString> {
    v.iter().map(OsString::from).collect()
}

/// The path values of a train config that must survive the move into the stage folder:
/// relative ones that exist from the working directory or beside the template become absolute.
fn anchor_paths(cfg: &mut Value, template: &Path) {
    let dir = template.parent().unwrap_or(Path::new(""));
    let fix = |v: &mut Value| {
        if let Some(s) = v.as_str() {
            let p = Path::new(s);
            if p.is_relative() {
                if p.exists() {
                    *v = Value::String(abs(p).display().to_string());
                } else if dir.join(p).exists() {
                    *v = Value::String(abs(&dir.join(p)).display().to_string());
                }
            }
        }
    };
    if let Some(m) = cfg.get_mut("model").and_then(Value::as_object_mut) {
        for k in ["tokenizer", "preset", "base_checkpoint"] {
            if let Some(v) = m.get_mut(k) {
                fix(v);
            }
        }
    }
}

/// What identifies the files the model section names, so that editing one retrains: the
/// SHA-256 of a preset JSON and of the tokenizer; the size of a base checkpoint (gigabytes:
/// hashing it per cell would cost more than it saves).
fn model_file_hashes(cfg: &Value) -> Result<Value> {
    let mut out = Map::new();
    if let Some(m) = cfg.get("model").and_then(Value::as_object) {
        for k in ["preset", "tokenizer", "base_checkpoint"] {
            let Some(p) = m.get(k).and_then(Value::as_str).map(Path::new) else {
                continue;
            };
            if !p.is_file() {
                continue;
            }
            let v = if k == "base_checkpoint" {
                let bytes = fs::metadata(p)
                    .with_context(|| format!("reading {}", p.display()))?
                    .len();
                format!("bytes:{bytes}")
            } else {
                crate::util::hash::hash_file(p)?.sha256
            };
            out.insert(k.into(), Value::String(v));
        }
    }
    Ok(Value::Object(out))
}

/// A sample-settings file per task: `configs/samples/<task>.yaml`.
fn samples_file(task: &str) -> PathBuf {
    crate::util::repo_dir("configs")
        .join("samples")
        .join(format!("{task}.yaml"))
}

/// Runs the table; see the module docs.
pub fn run_table(o: &TableOptions) -> Result<TableOutcome> {
    let cfg = TableConfig::load(&o.config)?;
    let sel = select(&cfg, o)?;
    let out = cfg.out_dir.clone();
    let cells_dir = out.join(if o.quick { "cells-quick" } else { "cells" });
    let stem = if o.quick {
        let mut s = cfg.results.clone().into_os_string();
        s.push("-quick");
        PathBuf::from(s)
    } else {
        cfg.results.clone()
    };
    let mut outcome = TableOutcome::default();
    if o.report_only {
        let (md, png, n) = write_results(&cfg, &sel, &cells_dir, &stem, o)?;
        outcome.markdown = Some(md);
        outcome.png = Some(png);
        outcome.cells = n;
        return Ok(outcome);
    }
    let template_path = cfg.train_template();
    let template_text = fs::read_to_string(&template_path).with_context(|| {
        format!(
            "{}: key `train`: cannot read the train template {}",
            cfg.path.display(),
            template_path.display()
        )
    })?;
    let template: Value = serde_norway::from_str(&template_text)
        .map_err(|e| anyhow!("{}: {e}", template_path.display()))?;
    ensure!(
        template.is_object(),
        "{}: the train template is not a mapping",
        template_path.display()
    );
    if !o.dry_run {
        let py = o
            .python
            .clone()
            .unwrap_or_else(|| crate::util::repo_dir("sim").join(".venv/bin/python"));
        ensure!(
            py.exists(),
            "{} missing: the table runs the robosuite tasks of sim/ (run ./setup.sh, which creates sim/.venv, or pass `unimem sim --python PY table ...`)",
            py.display()
        );
        // Ctrl-C reaches the stage subprocesses (same process group) and ends them; this
        // process then stops on their failure and the env server guard still runs.
        crate::util::interrupt_flag();
    }
    let exe = std::env::current_exe().context("locating the unimem binary")?;
    let n_cells = (sel.tasks.len() * sel.modes.len()) as u64;
    let pb = ProgressBar::new(n_cells);
    if o.dry_run {
        pb.set_draw_target(ProgressDrawTarget::hidden());
    }
    pb.set_style(
        ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} cells, {elapsed}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    pb.set_message("table");
    let mut r = Runner {
        exe,
        python: o.python.clone(),
        logs: out.join("logs"),
        pb,
        stages_run: 0,
        stages_cached: 0,
        dry_run: o.dry_run,
        plan: Vec::new(),
    };
    let commit = git_commit();
    let t_run = Instant::now();
    // finished-cell and per-task (demos + label) durations of the stages that ran, for the ETA
    let mut cell_secs: Vec<f64> = Vec::new();
    let mut task_secs_done: Vec<f64> = Vec::new();
    let mut cell_no = 0usize;
    for (task_no, task) in sel.tasks.iter().enumerate() {
        let t_task = Instant::now();
        let mut task_stage_work = false;
        // ---- demos
        let demos_in = json!({"task": task, "episodes": cfg.demos.episodes, "seed": cfg.demos.seed, "camera_size": cfg.demos.camera_size});
        let demos = Stage::new(&out, "demos", task, demos_in, None);
        let demos_ds = demos.dir.join("dataset");
        let mut demos_args = r.sim_prefix();
        demos_args.extend(os(&[
            "demos",
            "--task",
            task,
            "--episodes",
            &cfg.demos.episodes.to_string(),
            "--seed",
            &cfg.demos.seed.to_string(),
            "--camera-size",
            &cfg.demos.camera_size.to_string(),
            "--out",
        ]));
        demos_args.push(demos_ds.clone().into());
        let tag = format!("[{task}]");
        let before = r.stages_run;
        let d_demos = r.stage(&demos, &tag, "todo", &[shell_words(&demos_args)], |r| {
            demos.reset_dir()?;
            r.run(&demos, demos_args.clone())?;
            ensure!(
                demos_ds.join("sim_episodes.jsonl").exists(),
                "stage demos {}: {} has no sim_episodes.jsonl",
                demos.folder,
                demos_ds.display()
            );
            Ok(BTreeMap::from([(
                "dataset".to_string(),
                Value::String(demos_ds.display().to_string()),
            )]))
        })?;
        // ---- the eval seeds must not be demo seeds
        if let Some(d) = &d_demos {
            let ds = out_str(&d.outputs, "dataset", d)?;
            let seeds = demo_seeds(&ds.join("sim_episodes.jsonl"))?;
            check_eval_seeds(
                &seeds,
                cfg.eval.seed,
                sel.eval_episodes,
                &format!("{}: key `eval.seed`, task {task}", cfg.path.display()),
            )?;
        }
        // ---- label
        let task_rules = crate::util::repo_dir("tasks").join(format!("{task}.yaml"));
        let rules_text = fs::read_to_string(&task_rules).unwrap_or_default();
        let label_in = json!({"task": task, "rules": rules_text});
        let label = Stage::new(&out, "label", task, label_in, Some(&demos.key));
        let labeled_ds = label.dir.join("dataset");
        let mut label_args = os(&["label", "--task", task, "--dataset"]);
        label_args.push(demos_ds.clone().into());
        label_args.push("--out".into());
        label_args.push(labeled_ds.clone().into());
        label_args.extend(os(&["--overwrite", "-q"]));
        let d_label = r.stage(&label, &tag, "todo", &[shell_words(&label_args)], |r| {
            label.reset_dir()?;
            r.run(&label, label_args.clone())?;
            Ok(BTreeMap::from([(
                "dataset".to_string(),
                Value::String(labeled_ds.display().to_string()),
            )]))
        })?;
        task_stage_work |= r.stages_run > before;
        let task_secs = t_task.elapsed().as_secs_f64();
        if task_stage_work {
            task_secs_done.push(task_secs);
        }
        let samples_path = samples_file(task);
        let samples_text = fs::read_to_string(&samples_path).with_context(|| {
            format!(
                "task {task}: cannot read its sample settings {}",
                samples_path.display()
            )
        })?;
        for mode in &sel.modes {
            cell_no += 1;
            let t_cell = Instant::now();
            let before = r.stages_run;
            let tag = format!("[{cell_no}/{n_cells} {task}-{mode}]");
            let who = format!("{task}-{mode}");
            // ---- train
            let task_over = cfg.task_overrides.get(task).cloned().unwrap_or(Value::Null);
            let mode_over = cfg.mode_overrides(mode).clone();
            let mut merged = template.clone();
            merged["task"] = Value::String(task.clone());
            merged["datasets"] =
                json!([{"path": abs(&labeled_ds).display().to_string(), "weight": 1.0}]);
            if !merged.get("samples").is_some_and(Value::is_object) {
                merged["samples"] = json!({});
            }
            merged["samples"]["from"] = Value::String(abs(&samples_path).display().to_string());
            if task_over.is_object() {
                deep_merge(&mut merged, &task_over);
            }
            deep_merge(&mut merged, &mode_over);
            anchor_paths(&mut merged, &template_path);
            let train_in = json!({
                "task": task, "mode": mode, "template": template_text,
                "task_overrides": task_over, "mode_overrides": mode_over,
                "samples_from": samples_text,
                "model_files": model_file_hashes(&merged)?,
            });
            let train = Stage::new(&out, "train", &who, train_in, Some(&label.key));
            let run_dir = train.dir.join("run");
            let train_cfg_path = train.dir.join("config.yaml");
            merged["run_dir"] = Value::String(abs(&run_dir).display().to_string());
            let steps = merged
                .get("steps")
                .and_then(Value::as_u64)
                .with_context(|| {
                    format!(
                        "{}: the train template has no integer `steps`",
                        template_path.display()
                    )
                })?;
            let resume_at = newest_checkpoint(&run_dir).filter(|_| train.dir.exists());
            let train_status = match resume_at {
                Some(s) if s >= steps => "finish",
                Some(_) => "resume",
                None => "todo",
            };
            let mut train_args = os(&["train", "--config"]);
            train_args.push(train_cfg_path.clone().into());
            train_args.push("-q".into());
            let mut resume_args = os(&["train", "--resume"]);
            resume_args.push(run_dir.clone().into());
            resume_args.push("-q".into());
            let shown = if train_status == "resume" {
                &resume_args
            } else {
                &train_args
            };
            let d_train = r.stage(
                &train,
                &tag,
                train_status,
                &[shell_words(shown)],
                |r| {
                    match newest_checkpoint(&run_dir) {
                        Some(s) if s >= steps => {}
                        Some(_) => r.run(&train, resume_args.clone())?,
                        None => {
                            train.reset_dir()?;
                            let yaml = serde_norway::to_string(&merged)
                                .context("writing the generated train config")?;
                            let head = format!(
                                "# Generated by `unimem sim table` from {} (task {task}, mode {mode}); do not edit.\n",
                                template_path.display()
                            );
                            write_file(&train_cfg_path, format!("{head}{yaml}").as_bytes())?;
                            r.run(&train, train_args.clone())?;
                        }
                    }
                    let at = newest_checkpoint(&run_dir).unwrap_or(0);
                    ensure!(
                        at >= steps,
                        "stage train {}: the run stopped at step {at} of {steps}; log {}",
                        train.folder,
                        r.log_path(&train).display()
                    );
                    let (done_steps, wall) = train_metrics(&run_dir.join("metrics.jsonl"))?;
                    Ok(BTreeMap::from([
                        ("run".into(), Value::String(run_dir.display().to_string())),
                        ("config".into(), Value::String(train_cfg_path.display().to_string())),
                        ("train_steps".into(), json!(done_steps)),
                        ("train_wall_s".into(), json!(wall)),
                    ]))
                },
            )?;
            // ---- export
            let export = Stage::new(&out, "export", &who, json!({}), Some(&train.key));
            let bundle = export.dir.join("bundle");
            let mut export_args = os(&["export", "--checkpoint"]);
            export_args.push(run_dir.clone().into());
            export_args.push("--out".into());
            export_args.push(bundle.clone().into());
            let d_export = r.stage(&export, &tag, "todo", &[shell_words(&export_args)], |r| {
                export.reset_dir()?;
                r.run(&export, export_args.clone())?;
                let params = safetensors_params(&bundle.join("model.safetensors"))?;
                Ok(BTreeMap::from([
                    ("bundle".into(), Value::String(bundle.display().to_string())),
                    ("params".into(), json!(params)),
                ]))
            })?;
            // ---- eval
            let e = &cfg.eval;
            let eval_in = json!({
                "task": task, "episodes": sel.eval_episodes, "seed": e.seed,
                "camera_size": e.camera_size, "execution_horizon": e.execution_horizon,
                "rerun_episodes": e.rerun_episodes, "max_steps": e.max_steps,
                "event_tolerance": e.event_tolerance,
            });
            let eval = Stage::new(&out, "eval", &who, eval_in, Some(&export.key));
            let report = eval.dir.join("report.json");
            let rerun = eval.dir.join("rerun");
            let mut deploy_args = os(&["deploy", "--robot", "robosuite", "--bundle"]);
            deploy_args.push(bundle.clone().into());
            deploy_args.extend(os(&[
                "--task",
                task,
                "--episodes",
                &sel.eval_episodes.to_string(),
                "--seed",
                &e.seed.to_string(),
                "--camera-size",
                &e.camera_size.to_string(),
                "--execution-horizon",
                &e.execution_horizon.to_string(),
                "--report",
            ]));
            deploy_args.push(report.clone().into());
            deploy_args.extend(os(&["--event-tolerance", &e.event_tolerance.to_string()]));
            if e.rerun_episodes > 0 {
                deploy_args.push("--rerun".into());
                deploy_args.push(rerun.clone().into());
                deploy_args.extend(os(&["--rerun-episodes", &e.rerun_episodes.to_string()]));
            }
            if let Some(m) = e.max_steps {
                deploy_args.extend(os(&["--max-steps", &m.to_string()]));
            }
            deploy_args.push("-q".into());
            let mut shown = r.sim_prefix();
            shown.extend(os(&["serve-env", "--port", "P", "&"]));
            let d_eval = r.stage(
                &eval,
                &tag,
                "todo",
                &[
                    shell_words(&shown),
                    format!("{} --sim 127.0.0.1:P", shell_words(&deploy_args)),
                ],
                |r| {
                    eval.reset_dir()?;
                    let env = r.start_env(&eval)?;
                    let mut args = deploy_args.clone();
                    args.push("--sim".into());
                    args.push(env.addr.to_string().into());
                    let res = r.run(&eval, args);
                    drop(env);
                    res?;
                    let text = text_of(&report, "the deploy report")?;
                    let rep = parse_report(&text, &report)?;
                    ensure!(
                        rep.task == *task
                            && rep.seed == e.seed
                            && rep
                                .rollouts
                                .iter()
                                .enumerate()
                                .all(|(i, ro)| ro.seed == e.seed + i as i64),
                        "{}: the rollouts are not task {task} with seeds {}..{}",
                        report.display(),
                        e.seed,
                        e.seed + sel.eval_episodes as i64
                    );
                    let mut reruns: Vec<PathBuf> = rep
                        .rollouts
                        .iter()
                        .filter_map(|ro| ro.rerun.clone())
                        .collect();
                    if reruns.is_empty() {
                        if let Ok(rd) = fs::read_dir(&rerun) {
                            reruns = rd
                                .filter_map(|x| x.ok().map(|x| x.path()))
                                .filter(|p| p.extension().is_some_and(|x| x == "rrd"))
                                .collect();
                            reruns.sort();
                        }
                    }
                    Ok(BTreeMap::from([
                        ("report".into(), Value::String(report.display().to_string())),
                        ("rerun".into(), json!(reruns)),
                        ("git_commit".into(), Value::String(commit.clone())),
                    ]))
                },
            )?;
            // ---- the cell
            if let (Some(dd), Some(dl), Some(dt), Some(dx), Some(dv)) =
                (&d_demos, &d_label, &d_train, &d_export, &d_eval)
            {
                let cell = build_cell(task, mode, &cfg, [dd, dl, dt, dx, dv])?;
                write_file(
                    &cells_dir.join(format!("{task}-{mode}.json")),
                    serde_json::to_string_pretty(&cell)?.as_bytes(),
                )?;
                outcome.cells += 1;
            }
            let first_of_task = sel.modes.first() == Some(mode);
            let worked = r.stages_run > before || (task_stage_work && first_of_task);
            let own = t_cell.elapsed().as_secs_f64();
            let secs = own + if first_of_task { task_secs } else { 0.0 };
            if r.stages_run > before {
                cell_secs.push(own);
            }
            r.pb.inc(1);
            let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
            let cells_left = n_cells - r.pb.position();
            let tasks_left = sel.tasks.len() - task_no - 1;
            let eta = if cell_secs.is_empty() || cells_left == 0 {
                String::new()
            } else {
                let t = mean(&cell_secs) * cells_left as f64
                    + mean(&task_secs_done) * tasks_left as f64;
                format!(", ETA {}", fmt_secs(t))
            };
            if !o.dry_run {
                r.say(&format!(
                    "{tag} cell {}: {} in {}{eta}",
                    who,
                    if worked { "finished" } else { "cached" },
                    fmt_secs(secs)
                ));
                r.pb.set_message(format!("table{eta}"));
            }
        }
    }
    r.pb.finish_and_clear();
    outcome.stages_run = r.stages_run;
    outcome.stages_cached = r.stages_cached;
    if o.dry_run {
        outcome.plan = std::mem::take(&mut r.plan);
        return Ok(outcome);
    }
    let (md, png, _) = write_results(&cfg, &sel, &cells_dir, &stem, o)?;
    eprintln!(
        "table: {} stage(s) run, {} cached, in {}; {} cell(s) in {}",
        outcome.stages_run,
        outcome.stages_cached,
        fmt_secs(t_run.elapsed().as_secs_f64()),
        outcome.cells,
        cells_dir.display()
    );
    outcome.markdown = Some(md);
    outcome.png = Some(png);
    Ok(outcome)
}

fn build_cell(task: &str, mode: &str, cfg: &TableConfig, d: [&Done; 5]) -> Result<Cell> {
    let [dd, _label, dt, dx, dv] = d;
    let report = out_str(&dv.outputs, "report", dv)?;
    let rep = parse_report(&text_of(&report, "the deploy report")?, &report)?;
    let interval = metric_interval(task, &rep)?;
    let n = rep.rollouts.len();
    let metric_mean = rep
        .summary
        .mean_metric
        .unwrap_or_else(|| rep.rollouts.iter().map(|r| r.metric).sum::<f64>() / n.max(1) as f64);
    let events: usize = rep.rollouts.iter().map(|r| r.policy_events.len()).sum();
    let u = |v: &Done, k: &str| v.outputs.get(k).and_then(Value::as_u64).unwrap_or(0);
    let f = |v: &Done, k: &str| v.outputs.get(k).and_then(Value::as_f64).unwrap_or(0.0);
    let rerun: Vec<PathBuf> = dv
        .outputs
        .get("rerun")
        .and_then(Value::as_array)
        .map(|a| {
            a.iter()
                .filter_map(|p| p.as_str().map(PathBuf::from))
                .collect()
        })
        .unwrap_or_default();
    let mut stage_seconds = BTreeMap::new();
    let mut stages = BTreeMap::new();
    for x in d {
        stage_seconds.insert(x.stage.clone(), x.duration_s);
        stages.insert(
            x.stage.clone(),
            cfg.out_dir.join(stage_root(&x.stage)).join(&x.folder),
        );
    }
    Ok(Cell {
        task: task.into(),
        mode: mode.into(),
        n,
        successes: rep.summary.successes,
        metric_mean,
        interval,
        event_tolerance: rep.event_tolerance,
        event_precision: rep.summary.event_precision,
        event_recall: rep.summary.event_recall,
        episodes_without_events: rep.summary.episodes_without_events,
        mean_events_per_rollout: events as f64 / n.max(1) as f64,
        train_steps: u(dt, "train_steps"),
        train_wall_s: f(dt, "train_wall_s"),
        params: u(dx, "params"),
        demo_episodes: dd
            .inputs
            .get("episodes")
            .and_then(Value::as_u64)
            .unwrap_or(0) as usize,
        demo_seed: dd.inputs.get("seed").and_then(Value::as_i64).unwrap_or(0),
        eval_seed: rep.seed,
        bundle: out_str(&dx.outputs, "bundle", dx)?,
        report,
        rerun,
        git_commit: dv
            .outputs
            .get("git_commit")
            .and_then(Value::as_str)
            .unwrap_or("unknown")
            .into(),
        stage_seconds,
        stages,
    })
}

/// Reads the cell files of the table's rows and columns and writes `<stem>.md` and
/// `<stem>.png` atomically. Returns the paths and the number of cells found.
fn write_results(
    cfg: &TableConfig,
    sel: &Selection,
    cells_dir: &Path,
    stem: &Path,
    o: &TableOptions,
) -> Result<(PathBuf, PathBuf, usize)> {
    let mut cells = BTreeMap::new();
    for t in &sel.table_tasks {
        for m in &sel.table_modes {
            let p = cells_dir.join(format!("{t}-{m}.json"));
            if !p.exists() {
                continue;
            }
            let c: Cell =
                serde_json::from_str(&text_of(&p, "a cell file")?).with_context(|| {
                    format!("{}: not a cell file of `unimem sim table`", p.display())
                })?;
            ensure!(
                c.task == *t && c.mode == *m,
                "{}: holds cell {}-{}",
                p.display(),
                c.task,
                c.mode
            );
            cells.insert((t.clone(), m.clone()), c);
        }
    }
    let title = format!(
        "Closed-loop ablation{}: memory modes on the robosuite tasks",
        if o.quick { " (quick)" } else { "" }
    );
    let notes = ResultsNotes {
        title: title.clone(),
        command: o.command_line.clone(),
        commit: git_commit(),
        config: cfg.path.clone(),
    };
    let mut md_text = results_markdown(&sel.table_tasks, &sel.table_modes, &cells, &notes);
    let png_path = stem.with_file_name(format!(
        "{}.png",
        stem.file_name()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default()
    ));
    let md_path = stem.with_file_name(format!(
        "{}.md",
        stem.file_name()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default()
    ));
    md_text.push_str(&format!(
        "\n![the table as a chart]({})\n",
        png_path
            .file_name()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default()
    ));
    let png = results_png(&title, &sel.table_tasks, &sel.table_modes, &cells)?;
    write_file(&md_path, md_text.as_bytes())?;
    write_file(&png_path, &png)?;
    Ok((md_path, png_path, cells.len()))
}

#[cfg(test)]
mod tests {
    use super::*;

    const CONFIG: &str = r#"
out_dir: out/sim-table
results: docs/results/sim-table
tasks: [UpDown, UpDown3Times, OccludedTap, UpDownSpatial, PlateRecall]
modes:
  full: {}
  no_memory: {samples: {mode: no_memory}, model: {video: null}}
  text_only: {samples: {mode: text_only}, model: {video: null}}
  keyframe_only: {samples: {mode: keyframe_only}}
  video: {samples: {mode: video}}
demos: {episodes: 100, seed: 1000, camera_size: 64}
train: configs/sim-small.yaml
eval: {episodes: 25, seed: 500000, camera_size: 64, execution_horizon: 5, rerun_episodes: 2}
quick: {tasks: [UpDown, UpDown3Times], modes: [full, no_memory], episodes: 10}
"#;

    fn parse(text: &str) -> Result<TableConfig> {
        TableConfig::parse(text, Path::new("configs/t.yaml"))
    }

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
    fn the_shipped_config_is_valid() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/sim-table-cpu.yaml");
        let c = TableConfig::load(&path).unwrap();
        assert_eq!(c.tasks.len(), 5);
        let modes: Vec<&str> = c.modes.iter().map(|(m, _)| m.as_str()).collect();
        assert_eq!(
            modes,
            ["full", "no_memory", "text_only", "keyframe_only", "video"]
        );
        assert_eq!(c.eval.event_tolerance, 2);
        let c2 = parse(CONFIG).unwrap();
        assert_eq!(c2.modes, c.modes);
        assert_eq!(
            c2.mode_overrides("no_memory")["model"]["video"],
            Value::Null
        );
    }

    #[test]
    fn config_errors_name_the_file_and_key() {
        let err = |text: &str| format!("{:#}", parse(text).unwrap_err());
        let e = err(&CONFIG.replace("tasks: [UpDown,", "tasks: [Nope,"));
        assert!(
            e.starts_with("configs/t.yaml: key `tasks`: unknown task \"Nope\""),
            "{e}"
        );
        let e = err(&CONFIG.replace("episodes: 25", "episodes: 0"));
        assert!(
            e.starts_with("configs/t.yaml: key `eval.episodes`: must be at least 1"),
            "{e}"
        );
        let e = err(&CONFIG.replace("modes: [full, no_memory]", "modes: [full, nope]"));
        assert!(
            e.contains("configs/t.yaml: key `quick.modes`: unknown mode \"nope\""),
            "{e}"
        );
        let e = err(&CONFIG.replace("  video: {samples: {mode: video}}", "  video: 3"));
        assert!(e.contains("key `modes.video`: must be a mapping"), "{e}");
        let e = err(&CONFIG.replace("rerun_episodes: 2", "rerun_episodes: 2, colour: red"));
        assert!(
            e.starts_with("configs/t.yaml: eval: unknown field `colour`"),
            "{e}"
        );
        let e = err(&CONFIG.replace("demos:", "dmos:"));
        assert!(e.starts_with("configs/t.yaml: unknown field `dmos`"), "{e}");
        let e = err(&CONFIG.replace("train: configs/sim-small.yaml\n", ""));
        assert!(
            e.starts_with("configs/t.yaml: missing field `train`"),
            "{e}"
        );
        let e = err(&format!(
            "{CONFIG}task_overrides: {{PlateRecal: {{steps: 3}}}}\n"
        ));
        assert!(
            e.contains("key `task_overrides.PlateRecal`: \"PlateRecal\" is not in `tasks`"),
            "{e}"
        );
        let e = err(&CONFIG.replace("  full: {}", "  full/x: {}"));
        assert!(e.contains("key `modes.full/x`"), "{e}");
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
    fn keys_change_with_their_inputs_only() {
        let a = json!({"task": "UpDown", "episodes": 3, "nested": {"x": 1, "y": [1, 2]}});
        let reordered = json!({"nested": {"y": [1, 2], "x": 1}, "episodes": 3, "task": "UpDown"});
        let k = stage_key("demos", &a, None);
        assert_eq!(k.len(), 64);
        assert_eq!(
            k,
            stage_key("demos", &reordered, None),
            "key order must not matter"
        );
        assert_eq!(k, stage_key("demos", &a.clone(), None));
        assert_ne!(k, stage_key("label", &a, None), "the stage name is hashed");
        assert_ne!(
            k,
            stage_key("demos", &a, Some("abc")),
            "the upstream key is hashed"
        );
        assert_ne!(
            stage_key("demos", &a, Some("abc")),
            stage_key("demos", &a, Some("abd"))
        );
        let mut b = a.clone();
        b["nested"]["y"] = json!([2, 1]);
        assert_ne!(k, stage_key("demos", &b, None), "array order matters");
        let mut c = a.clone();
        c["episodes"] = json!(4);
        assert_ne!(k, stage_key("demos", &c, None));
        assert_eq!(
            canonical_json(&reordered),
            r#"{"episodes":3,"nested":{"x":1,"y":[1,2]},"task":"UpDown"}"#
        );
        // stage folders carry the first 12 hex digits
        let st = Stage::new(
            Path::new("/o"),
            "train",
            "UpDown-full",
            a.clone(),
            Some("u"),
        );
        assert_eq!(st.folder, format!("UpDown-full-{}", &st.key[..12]));
        assert_eq!(st.dir, Path::new("/o/train").join(&st.folder));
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

    fn cell(task: &str, mode: &str, metric: f64, k: u64, n: u64) -> Cell {
        let (lo, hi) = wilson(k, n).unwrap();
        Cell {
            task: task.into(),
            mode: mode.into(),
            n: n as usize,
            successes: k as usize,
            metric_mean: metric,
            interval: Interval {
                basis: "success".into(),
                successes: k,
                trials: n,
                lo,
                hi,
                z: WILSON_Z,
            },
            event_tolerance: 2,
            event_precision: Some(0.5),
            event_recall: None,
            episodes_without_events: 2,
            mean_events_per_rollout: 1.5,
            train_steps: 3000,
            train_wall_s: 3725.0,
            params: 12_345_678,
            demo_episodes: 100,
            demo_seed: 1000,
            eval_seed: 500000,
            bundle: "/b".into(),
            report: "/r".into(),
            rerun: vec![],
            git_commit: "abc1234".into(),
            stage_seconds: BTreeMap::from([("demos".into(), 10.0), ("train".into(), 100.0)]),
            stages: BTreeMap::new(),
        }
    }

    #[test]
    fn results_show_cells_and_dashes() {
        let tasks = vec!["UpDown".to_string(), "UpDown3Times".to_string()];
        let modes = vec!["full".to_string(), "no_memory".to_string()];
        let mut cells = BTreeMap::new();
        cells.insert(
            ("UpDown".into(), "full".into()),
            cell("UpDown", "full", 0.72, 18, 25),
        );
        cells.insert(
            ("UpDown".into(), "no_memory".into()),
            cell("UpDown", "no_memory", 0.0, 0, 25),
        );
        let md = results_markdown(
            &tasks,
            &modes,
            &cells,
            &ResultsNotes {
                title: "T".into(),
                command: "unimem sim table --config c.yaml".into(),
                commit: "abc1234".into(),
                config: "c.yaml".into(),
            },
        );
        assert!(
            md.contains("| UpDown | 72.0 % [52.4, 85.7] | 0.0 % [0.0, 13.3] |"),
            "{md}"
        );
        assert!(md.contains("| UpDown3Times | — | — |"), "{md}");
        assert!(md.contains("| UpDown | 0.50 / n/a, never 2/25 |"), "{md}");
        assert!(md.contains("3N Bernoulli trials"), "{md}");
        assert!(md.contains("12.35 M parameters"), "{md}");
        assert!(md.contains("| 3000 | 1h02m |"), "{md}");
        // demos counted once per task: 10 + 100 + 100
        assert!(md.contains("Total stage time: 3m30s"), "{md}");
        assert!(md.contains("`unimem sim table --config c.yaml`"), "{md}");
        let png = results_png("T", &tasks, &modes, &cells).unwrap();
        let (w, h, _) = crate::util::png::decode_png_rgb(&png).unwrap();
        assert!(w >= 360 && h > 300, "{w}x{h}");
        assert_eq!(
            png,
            results_png("T", &tasks, &modes, &cells).unwrap(),
            "deterministic"
        );
        // an empty table still draws
        results_png("T", &tasks, &modes, &BTreeMap::new()).unwrap();
    }

    #[test]
    fn selection_follows_quick_task_mode_and_episodes() {
        let c = parse(CONFIG).unwrap();
        let o = TableOptions {
            quick: true,
            ..Default::default()
        };
        let s = select(&c, &o).unwrap();
        assert_eq!(s.tasks, ["UpDown", "UpDown3Times"]);
        assert_eq!(s.modes, ["full", "no_memory"]);
        assert_eq!(s.eval_episodes, 10);
        let o = TableOptions {
            tasks: vec!["PlateRecall".into()],
            modes: vec!["video".into()],
            episodes: Some(3),
            ..Default::default()
        };
        let s = select(&c, &o).unwrap();
        assert_eq!(
            (s.tasks.as_slice(), s.modes.as_slice(), s.eval_episodes),
            (
                &["PlateRecall".to_string()][..],
                &["video".to_string()][..],
                3
            )
        );
        assert_eq!(s.table_tasks.len(), 5);
        let o = TableOptions {
            quick: true,
            tasks: vec!["PlateRecall".into()],
            ..Default::default()
        };
        assert!(select(&c, &o)
            .unwrap_err()
            .to_string()
            .contains("--task PlateRecall: not a task of configs/t.yaml --quick"));
    }

    #[test]
    fn train_metrics_sum_resumed_segments() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("metrics.jsonl");
        fs::write(
            &p,
            "{\"kind\":\"train\",\"step\":1,\"elapsed_s\":1.0}\n{\"kind\":\"train\",\"step\":2,\"elapsed_s\":2.5}\n{\"kind\":\"eval\",\"step\":2}\n{\"kind\":\"train\",\"step\":3,\"elapsed_s\":0.5}\n{\"kind\":\"train\",\"step\":4,\"elapsed_s\":1.5}\n{\"kind\":\"tr",
        )
        .unwrap();
        assert_eq!(train_metrics(&p).unwrap(), (4, 4.0));
    }

    #[test]
    fn params_come_from_the_safetensors_header() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m.safetensors");
        let head = br#"{"a":{"dtype":"F32","shape":[2,3],"data_offsets":[0,24]},"b":{"dtype":"F32","shape":[4],"data_offsets":[24,40]},"__metadata__":{"x":"y"}}"#;
        let mut bytes = (head.len() as u64).to_le_bytes().to_vec();
        bytes.extend_from_slice(head);
        bytes.extend(vec![0u8; 40]);
        fs::write(&p, bytes).unwrap();
        assert_eq!(safetensors_params(&p).unwrap(), 10);
    }
}
