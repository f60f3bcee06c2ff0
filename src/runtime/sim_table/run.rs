//! The orchestrator: every task's chain of stages and every cell's, up to `jobs` at once.

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::time::Instant;

use anyhow::{anyhow, bail, ensure, Context, Result};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use serde_json::{json, Map, Value};

use super::config::{select, Selection, TableConfig, TableOptions};
use super::jobs::{is_stopped, run_queue};
use super::results::{build_cell, fmt_secs, read_cell, write_results};
use super::stage::{
    abs, git_commit, os, out_str, shell_words, text_of, Chain, Done, Runner, Stage,
};
use super::stats::{check_eval_seeds, deep_merge, demo_seeds, parse_report};
use crate::util::atomic::write_file;

/// What a run did.
#[derive(Debug, Clone, Default)]
pub struct TableOutcome {
    /// `--dry-run`: one line per stage (status, folder, command).
    pub plan: Vec<String>,
    pub markdown: Option<PathBuf>,
    pub png: Option<PathBuf>,
    pub cells: usize,
    /// Cells skipped because their file already carried their key.
    pub cells_committed: usize,
    pub stages_run: usize,
    pub stages_cached: usize,
}

/// The number of parameters in a safetensors file (the product of every tensor's shape), read
/// from its header alone.
pub fn safetensors_params(p: &Path) -> Result<u64> {
    // the map is lazy: only the header's pages are read
    let map = crate::model::checkpoint::map_file(p)?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(&map)
        .map_err(|e| anyhow!("{}: bad safetensors header: {e}", p.display()))?;
    Ok(meta
        .tensors()
        .values()
        .map(|t| t.shape.iter().product::<usize>() as u64)
        .sum())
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

/// What every chain of a run reads.
struct Plan<'a> {
    cfg: &'a TableConfig,
    sel: &'a Selection,
    out: &'a Path,
    cells_dir: &'a Path,
    template_path: &'a Path,
    template_text: &'a str,
    template: &'a Value,
    commit: &'a str,
}

/// What a task's chain (demos, the eval seed check, label) hands its cells.
struct TaskDone {
    demos: Option<Done>,
    label: Option<Done>,
    label_key: String,
    labeled_ds: PathBuf,
    samples_path: PathBuf,
    samples_text: String,
    /// Wall time of the demos and label stages, and whether one of them ran.
    secs: f64,
    worked: bool,
}

/// What a cell's chain (train, export, eval, the cell file) did.
struct CellDone {
    written: bool,
    secs: f64,
}

/// A job of the work queue: a task's chain, or a cell's (after its task's).
enum Job {
    Task {
        task: usize,
    },
    /// `first`: the first of its task's cells that runs, which counts the task's time.
    Cell {
        task: usize,
        mode: usize,
        no: usize,
        first: bool,
    },
}

/// A finished job.
enum JobDone {
    Task(Box<TaskDone>, Chain),
    Cell(CellDone, Chain),
}

impl JobDone {
    fn chain(&self) -> Chain {
        match self {
            JobDone::Task(_, c) | JobDone::Cell(_, c) => *c,
        }
    }
}

/// Runs the table; see the module docs.
pub fn run_table(o: &TableOptions) -> Result<TableOutcome> {
    let cfg = TableConfig::load(&o.config)?;
    let sel = select(&cfg, o)?;
    let out = cfg.out_dir.clone();
    let (cells_dir, stem) = cfg.outputs(o.quick, &sel);
    let mut outcome = TableOutcome::default();
    if let Some(j) = o.jobs {
        ensure!(j > 0, "--jobs must be at least 1");
    }
    // the plan lists the stages in the order one job runs them
    let jobs = if o.dry_run {
        1
    } else {
        o.jobs.unwrap_or(cfg.jobs)
    };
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
    let commit = git_commit();
    let plan = Plan {
        cfg: &cfg,
        sel: &sel,
        out: &out,
        cells_dir: &cells_dir,
        template_path: &template_path,
        template_text: &template_text,
        template: &template,
        commit: &commit,
    };
    // every cell of the results' eval stage, whose key a cell file must carry to count
    let evals = eval_stages(&plan, &sel.table_tasks, &sel.table_modes)?;
    let keys: BTreeMap<(String, String), String> = evals
        .iter()
        .map(|(id, st)| (id.clone(), st.key.clone()))
        .collect();
    if o.report_only {
        let (md, png, n) = write_results(&cfg, &sel, &cells_dir, &keys, &stem, o)?;
        outcome.markdown = Some(md);
        outcome.png = Some(png);
        outcome.cells = n;
        return Ok(outcome);
    }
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
    let r = Runner::new(exe, o.python.clone(), out.join("logs"), pb, o.dry_run);
    let t_run = Instant::now();
    // the jobs in the order one job slot runs them: each task's chain, then its cells'
    // A cell whose file carries its key but whose stages are not on this machine was finished
    // elsewhere (cell files are committed): neither it nor its task's demos run again. Where
    // the stages are here, they are checked as usual (and the cell file rewritten from them).
    let mut queue: Vec<Job> = Vec::new();
    let mut after: Vec<Option<usize>> = Vec::new();
    for task in 0..sel.tasks.len() {
        let mut todo = Vec::new();
        for mode in 0..sel.modes.len() {
            let no = task * sel.modes.len() + mode + 1;
            let (t, m) = (&sel.tasks[task], &sel.modes[mode]);
            let path = cells_dir.join(format!("{t}-{m}.json"));
            let eval = &evals[&(t.clone(), m.clone())];
            let here = eval.done_path().exists();
            if !here && read_cell(&path)?.is_some_and(|c| c.eval_key.as_ref() == Some(&eval.key)) {
                outcome.cells_committed += 1;
                r.pb.inc(1);
                if o.dry_run {
                    r.plan_line(format!(
                        "[{t}-{m}] cell   done    {} (finished elsewhere)",
                        path.display()
                    ));
                } else {
                    r.say(&format!(
                        "[{no}/{n_cells} {t}-{m}] cell {t}-{m}: finished elsewhere, its file carries this config's key ({})",
                        path.display()
                    ));
                }
            } else {
                todo.push((mode, no));
            }
        }
        if todo.is_empty() {
            continue;
        }
        let at = queue.len();
        queue.push(Job::Task { task });
        after.push(None);
        for (i, (mode, no)) in todo.into_iter().enumerate() {
            queue.push(Job::Cell {
                task,
                mode,
                no,
                first: i == 0,
            });
            after.push(Some(at));
        }
    }
    let task_jobs = queue
        .iter()
        .filter(|j| matches!(j, Job::Task { .. }))
        .count();
    let tag = |j: &Job| match *j {
        Job::Task { task } => format!("[{}]", sel.tasks[task]),
        Job::Cell { task, mode, no, .. } => {
            format!("[{no}/{n_cells} {}-{}]", sel.tasks[task], sel.modes[mode])
        }
    };
    if jobs > 1 && !o.dry_run {
        r.say(&format!(
            "table: {n_cells} cell(s) of {} task(s), up to {jobs} stage chains at once",
            sel.tasks.len()
        ));
    }
    // finished-cell and per-task (demos + label) durations of the stages that ran, for the ETA
    let mut cell_secs: Vec<f64> = Vec::new();
    let mut task_secs_done: Vec<f64> = Vec::new();
    let mut task_info: Vec<Option<(f64, bool)>> = vec![None; sel.tasks.len()];
    let mut tasks_finished = 0usize;
    let work = |j: usize, dep: Option<&JobDone>| -> Result<JobDone> {
        let mut chain = Chain::default();
        match queue[j] {
            Job::Task { task } => {
                let t = task_chain(&r, &plan, &mut chain, &sel.tasks[task])?;
                Ok(JobDone::Task(Box::new(t), chain))
            }
            Job::Cell { task, mode, .. } => {
                let Some(JobDone::Task(t, _)) = dep else {
                    unreachable!("a cell runs after its task")
                };
                let c = cell_chain(
                    &r,
                    &plan,
                    &mut chain,
                    t,
                    &sel.tasks[task],
                    &sel.modes[mode],
                    &tag(&queue[j]),
                )?;
                Ok(JobDone::Cell(c, chain))
            }
        }
    };
    let report = |j: usize, res: Result<&JobDone, &anyhow::Error>, running: usize| {
        let done = match res {
            Ok(d) => d,
            Err(e) => {
                let interrupted = crate::util::interrupt_flag().load(Ordering::SeqCst);
                if running > 0 && !is_stopped(e) && !interrupted {
                    let first = format!("{e:#}");
                    let first = first.lines().next().unwrap_or("");
                    r.say(&format!(
                        "{} failed: {first}\n  waiting for {running} running stage chain(s) to finish their current stage; no new ones start (every error follows at the end)",
                        tag(&queue[j])
                    ));
                }
                return;
            }
        };
        let chain = done.chain();
        outcome.stages_run += chain.ran;
        outcome.stages_cached += chain.cached;
        let (cell, task, mode, first_of_task) = match (done, &queue[j]) {
            (JobDone::Task(t, _), Job::Task { task }) => {
                if t.worked {
                    task_secs_done.push(t.secs);
                }
                task_info[*task] = Some((t.secs, t.worked));
                tasks_finished += 1;
                return;
            }
            (
                JobDone::Cell(c, _),
                Job::Cell {
                    task, mode, first, ..
                },
            ) => (c, *task, *mode, *first),
            _ => unreachable!("a job's result is of its kind"),
        };
        if cell.written {
            outcome.cells += 1;
        }
        let (task_secs, task_stage_work) = task_info[task].expect("a cell runs after its task");
        let worked = chain.ran > 0 || (task_stage_work && first_of_task);
        let own = cell.secs;
        let secs = own + if first_of_task { task_secs } else { 0.0 };
        if chain.ran > 0 {
            cell_secs.push(own);
        }
        r.pb.inc(1);
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
        let cells_left = n_cells - r.pb.position();
        let tasks_left = task_jobs - tasks_finished;
        let eta = if cell_secs.is_empty() || cells_left == 0 {
            String::new()
        } else {
            // the remaining work shared by the job slots it can keep busy
            let parallel = (jobs as u64).min(cells_left).max(1) as f64;
            let t = (mean(&cell_secs) * cells_left as f64
                + mean(&task_secs_done) * tasks_left as f64)
                / parallel;
            format!(", ETA {}", fmt_secs(t))
        };
        if !o.dry_run {
            r.say(&format!(
                "{} cell {}-{}: {} in {}{eta}",
                tag(&queue[j]),
                sel.tasks[task],
                sel.modes[mode],
                if worked { "finished" } else { "cached" },
                fmt_secs(secs)
            ));
            r.pb.set_message(format!("table{eta}"));
        }
    };
    let mut failures = run_queue(jobs, &after, &r.stop, work, report);
    r.pb.finish_and_clear();
    if failures.len() == 1 {
        return Err(failures.remove(0).1);
    }
    if !failures.is_empty() {
        let all: Vec<String> = failures
            .iter()
            .map(|(j, e)| format!("{}: {e:#}", tag(&queue[*j])))
            .collect();
        bail!(
            "{} stage chains failed (the others ended after their current stage):\n\n{}",
            failures.len(),
            all.join("\n\n")
        );
    }
    if o.dry_run {
        outcome.plan = std::mem::take(&mut *r.plan.lock().unwrap_or_else(|e| e.into_inner()));
        return Ok(outcome);
    }
    let (md, png, _) = write_results(&cfg, &sel, &cells_dir, &keys, &stem, o)?;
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

/// A task's demos and label stages; their keys come from the config and the rule file alone.
fn task_stages(p: &Plan, task: &str) -> (Stage, Stage) {
    let d = &p.sel.demos;
    let demos_in =
        json!({"task": task, "episodes": d.episodes, "seed": d.seed, "camera_size": d.camera_size});
    let demos = Stage::new(p.out, "demos", task, demos_in, None);
    let task_rules = crate::util::repo_dir("tasks").join(format!("{task}.yaml"));
    let rules_text = fs::read_to_string(&task_rules).unwrap_or_default();
    let label_in = json!({"task": task, "rules": rules_text});
    let label = Stage::new(p.out, "label", task, label_in, Some(&demos.key));
    (demos, label)
}

/// A task's sample settings file and its text.
fn samples_of(task: &str) -> Result<(PathBuf, String)> {
    let path = samples_file(task);
    let text = fs::read_to_string(&path).with_context(|| {
        format!(
            "task {task}: cannot read its sample settings {}",
            path.display()
        )
    })?;
    Ok((path, text))
}

/// A cell's train stage and its train config: the template with the task's labeled demos and
/// sample settings, then the task's and the mode's overrides (`run_dir` is the caller's to set).
/// The folders it names are this machine's, so they are no part of the key.
fn train_stage(p: &Plan, task: &str, mode: &str, t: &TaskDone) -> Result<(Stage, Value)> {
    let cfg = p.cfg;
    let task_over = cfg.task_overrides.get(task).cloned().unwrap_or(Value::Null);
    let mode_over = cfg.mode_overrides(mode).clone();
    let mut merged = p.template.clone();
    merged["task"] = Value::String(task.to_string());
    merged["datasets"] = json!([{"path": abs(&t.labeled_ds).display().to_string(), "weight": 1.0}]);
    if !merged.get("samples").is_some_and(Value::is_object) {
        merged["samples"] = json!({});
    }
    merged["samples"]["from"] = Value::String(abs(&t.samples_path).display().to_string());
    if task_over.is_object() {
        deep_merge(&mut merged, &task_over);
    }
    let quick_over = &p.sel.train_overrides;
    if quick_over.is_object() {
        deep_merge(&mut merged, quick_over);
    }
    deep_merge(&mut merged, &mode_over);
    anchor_paths(&mut merged, p.template_path);
    let mut train_in = json!({
        "task": task, "mode": mode, "template": p.template_text,
        "task_overrides": task_over, "mode_overrides": mode_over,
        "samples_from": t.samples_text,
        "model_files": model_file_hashes(&merged)?,
    });
    // only where there are any, so that the full table's keys stay what they were
    if quick_over.is_object() {
        train_in["quick_overrides"] = quick_over.clone();
    }
    let train = Stage::new(
        p.out,
        "train",
        &format!("{task}-{mode}"),
        train_in,
        Some(&t.label_key),
    );
    Ok((train, merged))
}

fn export_stage(out: &Path, who: &str, train_key: &str) -> Stage {
    Stage::new(out, "export", who, json!({}), Some(train_key))
}

fn eval_stage(p: &Plan, task: &str, who: &str, export_key: &str) -> Stage {
    let e = &p.cfg.eval;
    let eval_in = json!({
        "task": task, "episodes": p.sel.eval_episodes, "seed": e.seed,
        "camera_size": e.camera_size, "execution_horizon": e.execution_horizon,
        "rerun_episodes": e.rerun_episodes, "max_steps": e.max_steps,
        "event_tolerance": e.event_tolerance,
    });
    Stage::new(p.out, "eval", who, eval_in, Some(export_key))
}

/// The eval stage of each task × mode, from the config and the files it names alone (no stage
/// runs). Its key hashes every input of the cell's stages from the demos on, so a cell file that
/// carries it was made with exactly this config, template and rule files.
fn eval_stages(
    p: &Plan,
    tasks: &[String],
    modes: &[String],
) -> Result<BTreeMap<(String, String), Stage>> {
    let mut out = BTreeMap::new();
    for task in tasks {
        let (_, label) = task_stages(p, task);
        let (samples_path, samples_text) = samples_of(task)?;
        let t = TaskDone {
            demos: None,
            label: None,
            labeled_ds: label.dir.join("dataset"),
            label_key: label.key,
            samples_path,
            samples_text,
            secs: 0.0,
            worked: false,
        };
        for mode in modes {
            let (train, _) = train_stage(p, task, mode, &t)?;
            let who = format!("{task}-{mode}");
            let export = export_stage(p.out, &who, &train.key);
            out.insert(
                (task.clone(), mode.clone()),
                eval_stage(p, task, &who, &export.key),
            );
        }
    }
    Ok(out)
}

/// A task's chain: its demos, the check that no eval seed is a demo's, its labels.
fn task_chain(r: &Runner, p: &Plan, chain: &mut Chain, task: &str) -> Result<TaskDone> {
    let cfg = p.cfg;
    let t_task = Instant::now();
    // ---- demos
    let (demos, label) = task_stages(p, task);
    let demos_ds = demos.dir.join("dataset");
    let mut demos_args = r.sim_prefix();
    demos_args.extend(os(&[
        "demos",
        "--task",
        task,
        "--episodes",
        &p.sel.demos.episodes.to_string(),
        "--seed",
        &p.sel.demos.seed.to_string(),
        "--camera-size",
        &p.sel.demos.camera_size.to_string(),
        "--out",
    ]));
    demos_args.push(demos_ds.clone().into());
    let tag = format!("[{task}]");
    let d_demos = r.stage(
        chain,
        &demos,
        &tag,
        "todo",
        &[shell_words(&demos_args)],
        |r| {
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
        },
    )?;
    // ---- the eval seeds must not be demo seeds
    if let Some(d) = &d_demos {
        let ds = out_str(&d.outputs, "dataset", d)?;
        let seeds = demo_seeds(&ds.join("sim_episodes.jsonl"))?;
        check_eval_seeds(
            &seeds,
            cfg.eval.seed,
            p.sel.eval_episodes,
            &format!("{}: key `eval.seed`, task {task}", cfg.path.display()),
        )?;
    }
    // ---- label
    let labeled_ds = label.dir.join("dataset");
    let mut label_args = os(&["label", "--task", task, "--dataset"]);
    label_args.push(demos_ds.clone().into());
    label_args.push("--out".into());
    label_args.push(labeled_ds.clone().into());
    label_args.extend(os(&["--overwrite", "-q"]));
    let d_label = r.stage(
        chain,
        &label,
        &tag,
        "todo",
        &[shell_words(&label_args)],
        |r| {
            label.reset_dir()?;
            r.run(&label, label_args.clone())?;
            Ok(BTreeMap::from([(
                "dataset".to_string(),
                Value::String(labeled_ds.display().to_string()),
            )]))
        },
    )?;
    let worked = chain.ran > 0;
    let secs = t_task.elapsed().as_secs_f64();
    let (samples_path, samples_text) = samples_of(task)?;
    Ok(TaskDone {
        demos: d_demos,
        label: d_label,
        label_key: label.key,
        labeled_ds,
        samples_path,
        samples_text,
        secs,
        worked,
    })
}

/// The widest `[before, after]` window (frames around the trigger) among the events of a labeled
/// dataset's `meta/events.jsonl`; `None` when it has no windowed event.
fn label_window(labeled: &Path) -> Result<Option<[u64; 2]>> {
    let rows =
        crate::label::summary::read_event_rows(&labeled.join(crate::label::summary::EVENTS_FILE))?;
    let mut w: Option<[u64; 2]> = None;
    for r in &rows {
        if let (Some(s), Some(e)) = (r.window_start, r.window_end) {
            let (b, f) = (
                r.trigger.saturating_sub(s) as u64,
                e.saturating_sub(r.trigger) as u64,
            );
            let [wb, wf] = w.get_or_insert([0, 0]);
            *wb = (*wb).max(b);
            *wf = (*wf).max(f);
        }
    }
    Ok(w)
}

/// A cell's chain: train (the template with the task's and the mode's overrides), export,
/// eval against its own `serve-env`, then the cell file.
fn cell_chain(
    r: &Runner,
    p: &Plan,
    chain: &mut Chain,
    t: &TaskDone,
    task: &str,
    mode: &str,
    tag: &str,
) -> Result<CellDone> {
    let (cfg, out, template_path) = (p.cfg, p.out, p.template_path);
    let labeled_ds = &t.labeled_ds;
    let t_cell = Instant::now();
    let who = format!("{task}-{mode}");
    // ---- train
    let (train, mut merged) = train_stage(p, task, mode, t)?;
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
        chain,
        &train,
        tag,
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
                (
                    "config".into(),
                    Value::String(train_cfg_path.display().to_string()),
                ),
                ("train_steps".into(), json!(done_steps)),
                ("train_wall_s".into(), json!(wall)),
            ]))
        },
    )?;
    // ---- export
    let export = export_stage(out, &who, &train.key);
    let bundle = export.dir.join("bundle");
    let mut export_args = os(&["export", "--checkpoint"]);
    export_args.push(run_dir.clone().into());
    export_args.push("--out".into());
    export_args.push(bundle.clone().into());
    let d_export = r.stage(
        chain,
        &export,
        tag,
        "todo",
        &[shell_words(&export_args)],
        |r| {
            export.reset_dir()?;
            r.run(&export, export_args.clone())?;
            let params = safetensors_params(&bundle.join("model.safetensors"))?;
            Ok(BTreeMap::from([
                ("bundle".into(), Value::String(bundle.display().to_string())),
                ("params".into(), json!(params)),
            ]))
        },
    )?;
    // ---- eval
    let e = &cfg.eval;
    let episodes = p.sel.eval_episodes;
    let eval = eval_stage(p, task, &who, &export.key);
    let report = eval.dir.join("report.json");
    let rerun = eval.dir.join("rerun");
    let mut deploy_args = os(&["deploy", "--robot", "robosuite", "--bundle"]);
    deploy_args.push(bundle.clone().into());
    deploy_args.extend(os(&[
        "--task",
        task,
        "--episodes",
        &episodes.to_string(),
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
    // Also score the events within the label windows of this task's demos (a dry run before
    // the labels exist shows where the window goes).
    let events = labeled_ds.join(crate::label::summary::EVENTS_FILE);
    if r.dry_run && !events.exists() {
        deploy_args.extend(os(&["--event-window", "B:F"]));
    } else if let Some([b, f]) = label_window(labeled_ds)? {
        deploy_args.extend(os(&["--event-window", &format!("{b}:{f}")]));
    }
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
        chain,
        &eval,
        tag,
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
                e.seed + episodes as i64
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
                ("git_commit".into(), Value::String(p.commit.to_string())),
            ]))
        },
    )?;
    // ---- the cell
    let mut written = false;
    if let (Some(dd), Some(dl), Some(dt), Some(dx), Some(dv)) =
        (&t.demos, &t.label, &d_train, &d_export, &d_eval)
    {
        let mut cell = build_cell(task, mode, cfg, [dd, dl, dt, dx, dv])?;
        // the report goes beside the cell file, so a committed cell keeps its rollouts
        let kept = p.cells_dir.join(format!("{task}-{mode}.report.json"));
        write_file(
            &kept,
            text_of(&cell.report, "the deploy report")?.as_bytes(),
        )?;
        cell.report = kept;
        write_file(
            &p.cells_dir.join(format!("{task}-{mode}.json")),
            serde_json::to_string_pretty(&cell)?.as_bytes(),
        )?;
        written = true;
    }
    Ok(CellDone {
        written,
        secs: t_cell.elapsed().as_secs_f64(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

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
