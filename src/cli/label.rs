use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;

use super::DatasetArg;
use crate::dataset::Dataset;
use crate::label::{self, eval, run};

#[derive(Args, Debug)]
#[command(after_help = "Examples:\n  \
unimem label --task TapScoopPour                       # bundled xArm sample -> out/labeled/xarm_tapscooppour_v21\n  \
unimem label --task UpDown --dataset data-samples/panda_sim_v30 --truth data-samples/panda_sim_v30/true_events.json\n  \
unimem label --task TapScoopPour --profile paper       # the paper's -5/+20 windows\n  \
unimem label --task TapScoopPour --check               # validate the rule file (and labeler) only\n  \
unimem label --list                                    # tasks and labelers available\n  \
unimem label --task TapScoopPour --fit marks.json --out tasks/TapScoopPour.fitted.yaml   # fit tunable params to marks\n\n\
The output is a LeRobot dataset of the input's version with two new per-frame columns (event id, -1 = null, \
and the History string) plus meta/events.jsonl (event, phrase, trigger frame, window per episode). \
Rules live in tasks/<Task>.yaml and robot signal maps in labelers/<robot>.yaml: see docs/labeling.md.")]
pub struct LabelArgs {
    #[command(flatten)]
    pub dataset: DatasetArg,
    /// Task rule file name (tasks/<TASK>.yaml).
    #[arg(long, required_unless_present = "list")]
    pub task: Option<String>,
    /// Robot signal map (labelers/<NAME>.yaml). Default: the one whose columns match the dataset.
    #[arg(long)]
    pub labeler: Option<String>,
    /// A named profile of the task file, e.g. `paper`.
    #[arg(long)]
    pub profile: Option<String>,
    /// Override a task parameter, e.g. --set tb=5 (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// Output folder. Default: out/labeled/<dataset folder name>. With --fit: the fitted task
    /// file (default tasks/<TASK>.fitted.yaml).
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Fit the task's tunable parameters (`name: {value: X, tunable: {min, max, step}}`) to the
    /// event frames in this marks file (the --truth layout, e.g. made with `unimem mark`):
    /// prints per-event agreement before and after, leave-one-episode-out checks and events no
    /// setting can reach, and writes the fitted task file with each changed value commented.
    #[arg(long, value_name = "MARKS", conflicts_with_all = ["truth", "check"])]
    pub fit: Option<PathBuf>,
    /// Seed of --fit's random restarts (the search is deterministic for a seed).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Replace an existing output folder.
    #[arg(long)]
    pub overwrite: bool,
    /// Label and report without writing a dataset.
    #[arg(long)]
    pub no_write: bool,
    /// Only these episodes, e.g. 0,3..7 (needs --no-write or --truth).
    #[arg(long)]
    pub episodes: Option<String>,
    /// Only shard i of n, e.g. 1/4 (needs --no-write or --truth).
    #[arg(long)]
    pub shard: Option<String>,
    /// Validate the task file (and its fit with the labeler) without labeling.
    #[arg(long)]
    pub check: bool,
    /// Score detections against true event frames in this JSON file (implies --no-write).
    #[arg(long, value_name = "FILE")]
    pub truth: Option<PathBuf>,
    /// Match window in frames for --truth.
    #[arg(long, default_value_t = 2)]
    pub tolerance: usize,
    /// Print the summary (or the --truth report) as JSON.
    #[arg(long)]
    pub json: bool,
    /// Name of the event-id column.
    #[arg(long, default_value = "labels")]
    pub label_column: String,
    /// Name of the History column.
    #[arg(long, default_value = "phase_history")]
    pub history_column: String,
    /// List the available tasks and labelers.
    #[arg(long)]
    pub list: bool,
    /// Folder of task files.
    #[arg(long, value_name = "DIR")]
    pub tasks_dir: Option<PathBuf>,
    /// Folder of labeler files.
    #[arg(long, value_name = "DIR")]
    pub labelers_dir: Option<PathBuf>,
    /// No progress bar.
    #[arg(long, short)]
    pub quiet: bool,
}

pub fn run(a: LabelArgs) -> Result<()> {
    let mut o = super::stdout();
    let tasks_dir = a
        .tasks_dir
        .clone()
        .unwrap_or_else(|| crate::util::repo_dir("tasks"));
    let labelers_dir = a
        .labelers_dir
        .clone()
        .unwrap_or_else(|| crate::util::repo_dir("labelers"));
    if a.list {
        writeln!(o, "tasks ({}):", tasks_dir.display())?;
        for (n, _) in label::list_tasks(&tasks_dir)? {
            writeln!(o, "  {n}")?;
        }
        writeln!(o, "labelers ({}):", labelers_dir.display())?;
        for (n, _) in label::list_labelers(&labelers_dir)? {
            writeln!(o, "  {n}")?;
        }
        return Ok(());
    }
    let name = a.task.as_deref().expect("clap requires --task");
    let sets = super::parse_sets(&a.sets)?;
    let task = label::load_task_with(&tasks_dir, name, a.profile.as_deref(), &sets)?;

    crate::util::keep_freed_memory();
    let ds = Dataset::open(&a.dataset.path())?;
    let labeler = label::pick_labeler(
        &labelers_dir,
        a.labeler.as_deref(),
        &run::feature_names(&ds),
        &task,
    )?;
    if a.check {
        task.check_labeler(&labeler)?;
        writeln!(o, "{}", task.describe())?;
        writeln!(
            o,
            "ok: task {} fits labeler {} on {}",
            task.name,
            labeler.name,
            ds.root().display()
        )?;
        return Ok(());
    }

    if let Some(marks) = &a.fit {
        return fit(&a, &task, &ds, &labeler, marks, &tasks_dir);
    }

    let n = ds.num_episodes();
    let episodes = match (&a.episodes, &a.shard) {
        (Some(_), Some(_)) => anyhow::bail!("give --episodes or --shard, not both"),
        (Some(e), None) => Some(run::parse_episode_list(e, n)?),
        (None, Some(s)) => Some(run::parse_shard(s, n)?),
        (None, None) => None,
    };
    let write = !(a.no_write || a.truth.is_some());
    let out = a.out.clone().unwrap_or_else(|| {
        PathBuf::from("out/labeled").join(
            ds.root()
                .file_name()
                .map(|n| n.to_os_string())
                .unwrap_or_else(|| "dataset".into()),
        )
    });
    let opts = run::LabelRunOptions {
        out: write.then(|| out.clone()),
        overwrite: a.overwrite,
        label_column: a.label_column.clone(),
        history_column: a.history_column.clone(),
        episodes: episodes.clone(),
        diagnostics: false,
    };
    let total = episodes.as_ref().map_or(n, Vec::len) as u64 * if write { 2 } else { 1 };
    let pb = crate::util::progress(total, "label", a.quiet);
    let res = run::label_dataset(&ds, &task, &labeler, &opts, &|| pb.inc(1));
    pb.finish_and_clear();
    let res = res?;

    if let Some(truth) = &a.truth {
        let t = eval::Truth::load(truth)?.with_event_names(&task)?;
        let report = eval::evaluate(&task.name, &res.results, &t, a.tolerance);
        if a.json {
            writeln!(o, "{}", serde_json::to_string_pretty(&report)?)?;
        } else {
            write!(o, "{}", report.table())?;
        }
        return Ok(());
    }
    if a.json {
        writeln!(o, "{}", serde_json::to_string_pretty(&res.summary)?)?;
    } else {
        eprint!("{}", res.summary.render());
        writeln!(
            o,
            "task {} with labeler {}: {} episodes labeled",
            task.name,
            labeler.name,
            res.results.len()
        )?;
    }
    if let Some(w) = &res.written {
        writeln!(
            o,
            "wrote {} ({} episodes, {} frames, new columns {})",
            out.display(),
            w.episodes,
            w.frames,
            w.new_features.join(", ")
        )?;
    }
    Ok(())
}

fn fit(
    a: &LabelArgs,
    task: &label::Task,
    ds: &Dataset,
    labeler: &label::Labeler,
    marks: &std::path::Path,
    tasks_dir: &std::path::Path,
) -> Result<()> {
    let mut o = super::stdout();
    let truth = label::fit::load_marks(marks, task)?;
    let eps: Vec<i64> = truth.episodes.iter().map(|e| e.episode_index).collect();
    let signals = run::episode_signals(ds, task, labeler, &eps)?;
    let opts = label::fit::FitOptions {
        tolerance: a.tolerance,
        seed: a.seed,
        ..Default::default()
    };
    let report = label::fit::fit(
        task,
        label::fit::Marked {
            truth: &truth,
            signals: &signals,
        },
        &opts,
    )?;
    let out = a
        .out
        .clone()
        .unwrap_or_else(|| tasks_dir.join(format!("{}.fitted.yaml", task.name)));
    let text = std::fs::read_to_string(&task.path)
        .with_context(|| format!("reading {}", task.path.display()))?;
    let result = report.apply(task);
    let fitted = report.fitted_text(&result, &text)?;
    // the written file must load and give the fitted values back
    let check = label::Task::parse(&fitted, &out)?;
    for (k, v) in &result.numbers {
        anyhow::ensure!(
            check.numbers.get(k) == Some(v),
            "internal: the fitted file does not hold {k} = {v}"
        );
    }
    crate::util::atomic::write_file(&out, fitted.as_bytes())?;
    if a.json {
        writeln!(o, "{}", serde_json::to_string_pretty(&report)?)?;
    } else {
        write!(o, "{}", report.text())?;
        writeln!(o, "wrote {}", out.display())?;
    }
    Ok(())
}
