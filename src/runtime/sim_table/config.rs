//! The table config (`configs/sim-table-cpu.yaml`) and the cells a run works on.

use std::collections::{BTreeMap, BTreeSet};
use std::fs;
use std::path::{Path, PathBuf};

use anyhow::{anyhow, ensure, Context, Result};
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

/// The robosuite tasks of `sim/` (docs/sim.md).
pub const SIM_TASKS: [&str; 5] = [
    "UpDown",
    "UpDown3Times",
    "OccludedTap",
    "UpDownSpatial",
    "PlateRecall",
];

// ------------------------------------------------------------------------------------ config

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawConfig {
    out_dir: PathBuf,
    results: PathBuf,
    #[serde(default)]
    cells: Option<PathBuf>,
    tasks: Vec<String>,
    modes: Map<String, Value>,
    demos: DemosConfig,
    train: PathBuf,
    #[serde(default)]
    task_overrides: Map<String, Value>,
    eval: EvalConfig,
    #[serde(default)]
    quick: Option<QuickConfig>,
    #[serde(default)]
    jobs: Option<usize>,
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
    /// Demos of the quick table, in place of `demos:` (fewer episodes, so that it is quick).
    #[serde(default)]
    pub demos: Option<DemosConfig>,
    /// Train-config overrides of the quick table (e.g. fewer steps), deep-merged after the
    /// task's overrides and before the mode's.
    #[serde(default)]
    pub train: Option<Value>,
}

/// A validated table config (`configs/sim-table-cpu.yaml`).
#[derive(Debug, Clone)]
pub struct TableConfig {
    pub path: PathBuf,
    pub out_dir: PathBuf,
    /// Path stem of the results: `<results>.md` and `<results>.png`.
    pub results: PathBuf,
    /// Where the cell files go (`cells:`, default `<out_dir>/cells`); a folder in the repository
    /// makes finished cells outlive the machine that ran them.
    pub cells: PathBuf,
    pub tasks: Vec<String>,
    /// Mode name → overrides deep-merged into the train template (config order).
    pub modes: Vec<(String, Value)>,
    pub demos: DemosConfig,
    /// The train template (a `unimem train` config).
    pub train: PathBuf,
    pub task_overrides: BTreeMap<String, Value>,
    pub eval: EvalConfig,
    pub quick: Option<QuickConfig>,
    /// Stage chains run at once (`jobs:`, default 1; `--jobs` wins).
    pub jobs: usize,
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
            if let Some(d) = &q.demos {
                if d.episodes == 0 {
                    return Err(bad("quick.demos.episodes", "must be at least 1".into()));
                }
                if d.camera_size < 64 {
                    return Err(bad(
                        "quick.demos.camera_size",
                        format!(
                            "{} is too small: the recorder's AV1 videos need at least 64 pixels",
                            d.camera_size
                        ),
                    ));
                }
            }
            if let Some(t) = &q.train {
                if !t.is_object() && !t.is_null() {
                    return Err(bad(
                        "quick.train",
                        format!("must be a mapping of train-config overrides, not {t}"),
                    ));
                }
            }
        }
        if raw.cells.as_ref().is_some_and(|c| c.as_os_str().is_empty()) {
            return Err(bad("cells", "names no folder".into()));
        }
        if raw.jobs == Some(0) {
            return Err(bad("jobs", "must be at least 1".into()));
        }
        Ok(TableConfig {
            path: path.to_path_buf(),
            cells: raw.cells.unwrap_or_else(|| raw.out_dir.join("cells")),
            out_dir: raw.out_dir,
            results: raw.results,
            tasks: raw.tasks,
            modes,
            demos: raw.demos,
            train: raw.train,
            task_overrides,
            eval: raw.eval,
            quick: raw.quick,
            jobs: raw.jobs.unwrap_or(1),
        })
    }

    /// The train template: as written (relative to the working directory), else beside the
    /// table config.
    pub fn train_template(&self) -> PathBuf {
        resolve_beside(&self.train, &self.path)
    }

    /// The cell folder and the results stem of a run: the configured ones, with `-quick` for
    /// `--quick`, and `-n<N>` where `--episodes N` changes the eval count, so that a short
    /// iteration never overwrites the configured table's cells.
    pub fn outputs(&self, quick: bool, sel: &Selection) -> (PathBuf, PathBuf) {
        let configured = match (&self.quick, quick) {
            (Some(q), true) => q.episodes,
            _ => self.eval.episodes,
        };
        let mut suffix = String::new();
        if quick {
            suffix.push_str("-quick");
        }
        if sel.eval_episodes != configured {
            suffix.push_str(&format!("-n{}", sel.eval_episodes));
        }
        let with = |p: &Path| {
            let mut s = p.as_os_str().to_os_string();
            s.push(&suffix);
            PathBuf::from(s)
        };
        (with(&self.cells), with(&self.results))
    }

    pub(super) fn mode_overrides(&self, mode: &str) -> &Value {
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
    /// `--jobs N`: stage chains at once (default: the config's `jobs:`).
    pub jobs: Option<usize>,
    /// The command line, for the results.
    pub command_line: String,
}

/// The cells a run works on, after `--quick`, `--task`, `--mode` and `--episodes`.
#[derive(Debug, Clone, PartialEq)]
pub struct Selection {
    pub tasks: Vec<String>,
    pub modes: Vec<String>,
    pub eval_episodes: usize,
    /// The demos (`demos:`, or `quick.demos`).
    pub demos: DemosConfig,
    /// `quick.train` under `--quick` (`Null` otherwise).
    pub train_overrides: Value,
    /// Rows and columns of the results (all of the config's, or quick's).
    pub table_tasks: Vec<String>,
    pub table_modes: Vec<String>,
}

pub fn select(cfg: &TableConfig, o: &TableOptions) -> Result<Selection> {
    let all_modes: Vec<String> = cfg.modes.iter().map(|(m, _)| m.clone()).collect();
    let (mut tasks, mut modes, mut episodes) =
        (cfg.tasks.clone(), all_modes.clone(), cfg.eval.episodes);
    let (mut demos, mut train_overrides) = (cfg.demos.clone(), Value::Null);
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
        if let Some(d) = &q.demos {
            demos = d.clone();
        }
        if let Some(t) = q.train.as_ref().filter(|t| t.is_object()) {
            train_overrides = t.clone();
        }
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
        demos,
        train_overrides,
        table_tasks,
        table_modes,
    })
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

    #[test]
    fn cells_and_results_move_aside_for_quick_and_other_episode_counts() {
        let c = parse(CONFIG).unwrap();
        assert_eq!(c.cells, Path::new("out/sim-table/cells"));
        let opts = |quick: bool, episodes: Option<usize>| TableOptions {
            quick,
            episodes,
            ..TableOptions::default()
        };
        let at = |o: &TableOptions| {
            let (cells, results) = c.outputs(o.quick, &select(&c, o).unwrap());
            (cells.display().to_string(), results.display().to_string())
        };
        let want = |c: &str, r: &str| (c.to_string(), r.to_string());
        assert_eq!(
            at(&opts(false, None)),
            want("out/sim-table/cells", "docs/results/sim-table")
        );
        assert_eq!(
            at(&opts(false, Some(25))),
            want("out/sim-table/cells", "docs/results/sim-table")
        );
        assert_eq!(
            at(&opts(false, Some(5))),
            want("out/sim-table/cells-n5", "docs/results/sim-table-n5")
        );
        assert_eq!(
            at(&opts(true, None)),
            want("out/sim-table/cells-quick", "docs/results/sim-table-quick")
        );
        assert_eq!(
            at(&opts(true, Some(3))),
            want(
                "out/sim-table/cells-quick-n3",
                "docs/results/sim-table-quick-n3"
            )
        );
        let c = parse(&format!("cells: docs/results/cells\n{CONFIG}")).unwrap();
        assert_eq!(c.cells, Path::new("docs/results/cells"));
        let e = parse(&format!("cells: ''\n{CONFIG}")).unwrap_err();
        assert!(
            format!("{e}").contains("key `cells`: names no folder"),
            "{e}"
        );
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
        assert_eq!(c.jobs, 2, "the shipped config runs two chains at once");
        let c2 = parse(CONFIG).unwrap();
        assert_eq!(
            c2.jobs, 1,
            "one chain at a time unless `jobs:` says otherwise"
        );
        assert_eq!(parse(&format!("{CONFIG}jobs: 3\n")).unwrap().jobs, 3);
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
        let e = err(&format!("{CONFIG}jobs: 0\n"));
        assert!(
            e.starts_with("configs/t.yaml: key `jobs`: must be at least 1"),
            "{e}"
        );
        let e = err(&format!("{CONFIG}jobs: two\n"));
        assert!(e.starts_with("configs/t.yaml: jobs: invalid type"), "{e}");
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
        // without quick.demos / quick.train the quick table has the full table's demos and train
        let o = TableOptions {
            quick: true,
            ..Default::default()
        };
        let s = select(&c, &o).unwrap();
        assert_eq!((s.demos.episodes, &s.train_overrides), (100, &Value::Null));
        // with them, the quick table has its own
        let q = CONFIG.replace(
            "episodes: 10}",
            "episodes: 10, demos: {episodes: 6, seed: 9, camera_size: 64}, train: {steps: 40}}",
        );
        let c = parse(&q).unwrap();
        let s = select(&c, &o).unwrap();
        assert_eq!((s.demos.episodes, s.demos.seed), (6, 9));
        assert_eq!(s.train_overrides, serde_json::json!({"steps": 40}));
        let full = select(&c, &TableOptions::default()).unwrap();
        assert_eq!(
            (full.demos.episodes, &full.train_overrides),
            (100, &Value::Null)
        );
        let e = format!(
            "{:#}",
            parse(&q.replace("train: {steps: 40}", "train: 40")).unwrap_err()
        );
        assert!(e.contains("key `quick.train`: must be a mapping"), "{e}");
        let e = format!(
            "{:#}",
            parse(&q.replace("episodes: 6,", "episodes: 0,")).unwrap_err()
        );
        assert!(
            e.contains("key `quick.demos.episodes`: must be at least 1"),
            "{e}"
        );
    }
}
