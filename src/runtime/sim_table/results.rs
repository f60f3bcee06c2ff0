//! Cell files, the results markdown and the PNG chart.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use anyhow::{anyhow, ensure, Context, Result};
use serde::{Deserialize, Serialize};
use serde_json::Value;

use super::config::{Selection, TableConfig, TableOptions};
use super::stage::{git_commit, out_str, stage_root, text_of, Done};
use super::stats::{metric_interval, parse_report, Interval};
use crate::util::atomic::write_file;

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
    /// `[before, after]` steps: the label windows of the task's demos. The event head learns to
    /// fire anywhere in an event's window (at its start, in practice), so this score says whether
    /// it fired for the right event at all; the ±tolerance one, whether it fired on the frame.
    #[serde(default)]
    pub event_window: Option<[u64; 2]>,
    #[serde(default)]
    pub window_precision: Option<f64>,
    #[serde(default)]
    pub window_recall: Option<f64>,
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
    /// The eval stage's key, which hashes every input of the cell's stages from the demos on; a
    /// run skips a cell whose file carries the key it computes (`None`: an older cell file).
    #[serde(default)]
    pub eval_key: Option<String>,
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

pub(super) fn fmt_secs(s: f64) -> String {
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
    // a task × mode table, one formatted value per cell, "—" where a cell is missing
    let grid = |s: &mut String, value: &dyn Fn(&Cell) -> String| {
        header(s, "task");
        for t in tasks {
            s.push_str(&format!("| {t} |"));
            for m in modes {
                match get(t, m) {
                    Some(c) => s.push_str(&format!(" {} |", value(c))),
                    None => s.push_str(" — |"),
                }
            }
            s.push('\n');
        }
    };
    grid(&mut s, &|c| {
        format!(
            "{} % [{}, {}]",
            fmt_pct(c.metric_mean),
            fmt_pct(c.interval.lo),
            fmt_pct(c.interval.hi)
        )
    });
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
    grid(&mut s, &|c| {
        format!(
            "{} / {}, never {}/{}",
            fmt_rate(c.event_precision),
            fmt_rate(c.event_recall),
            c.episodes_without_events,
            c.n
        )
    });
    let windows: BTreeSet<[u64; 2]> = cells.values().filter_map(|c| c.event_window).collect();
    if !windows.is_empty() {
        let w = windows
            .iter()
            .map(|[b, f]| format!("{b} before to {f} after"))
            .collect::<Vec<_>>()
            .join("; ");
        s.push_str(&format!(
            "\nEvents within the label window ({w} the env's event, as the demos' labels were made; the event head is trained on the whole window, so it may fire anywhere in it):\n\n"
        ));
        grid(&mut s, &|c| {
            format!(
                "{} / {}",
                fmt_rate(c.window_precision),
                fmt_rate(c.window_recall)
            )
        });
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

// the training curves' colours, so the two kinds of plot read alike
use crate::util::png::PALETTE;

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

pub(super) fn build_cell(task: &str, mode: &str, cfg: &TableConfig, d: [&Done; 5]) -> Result<Cell> {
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
        event_window: rep.event_window,
        window_precision: rep.summary.window.as_ref().and_then(|w| w.precision),
        window_recall: rep.summary.window.as_ref().and_then(|w| w.recall),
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
        eval_key: Some(dv.key.clone()),
        stage_seconds,
        stages,
    })
}

/// A cell file, if there is one.
pub(super) fn read_cell(p: &Path) -> Result<Option<Cell>> {
    if !p.exists() {
        return Ok(None);
    }
    let c: Cell = serde_json::from_str(&text_of(p, "a cell file")?)
        .with_context(|| format!("{}: not a cell file of `unimem sim table`", p.display()))?;
    let name = format!("{}-{}.json", c.task, c.mode);
    ensure!(
        p.file_name().is_some_and(|f| f == name.as_str()),
        "{}: holds cell {}-{}",
        p.display(),
        c.task,
        c.mode
    );
    Ok(Some(c))
}

/// Reads the cell files of the table's rows and columns and writes `<stem>.md` and
/// `<stem>.png` atomically. Returns the paths and the number of cells shown: those whose key is
/// the one the current config gives (`keys`); a cell made with other settings is listed under
/// the table, not shown in it.
pub(super) fn write_results(
    cfg: &TableConfig,
    sel: &Selection,
    cells_dir: &Path,
    keys: &BTreeMap<(String, String), String>,
    stem: &Path,
    o: &TableOptions,
) -> Result<(PathBuf, PathBuf, usize)> {
    let mut cells = BTreeMap::new();
    let mut stale = Vec::new();
    for t in &sel.table_tasks {
        for m in &sel.table_modes {
            let p = cells_dir.join(format!("{t}-{m}.json"));
            let Some(c) = read_cell(&p)? else {
                continue;
            };
            let id = (t.clone(), m.clone());
            if c.eval_key.is_some() && c.eval_key.as_ref() == keys.get(&id) {
                cells.insert(id, c);
            } else {
                stale.push(format!("`{}`", p.display()));
            }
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
    if !stale.is_empty() {
        md_text.push_str(&format!(
            "\nNot shown, made with other settings than this config's (their stages run again on the next run): {}.\n",
            stale.join(", ")
        ));
    }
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
    use crate::runtime::sim_table::stats::{wilson, WILSON_Z};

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
            event_window: None,
            window_precision: None,
            window_recall: None,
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
            eval_key: Some("k".into()),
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
        assert!(
            !md.contains("within the label window"),
            "no window asked: no grid\n{md}"
        );
        let mut w = cells.clone();
        for c in w.values_mut() {
            c.event_window = Some([25, 15]);
            c.window_precision = Some(0.36);
            c.window_recall = Some(0.83);
        }
        let mdw = results_markdown(
            &tasks,
            &modes,
            &w,
            &ResultsNotes {
                title: "T".into(),
                command: "c".into(),
                commit: "abc1234".into(),
                config: "c.yaml".into(),
            },
        );
        assert!(mdw.contains("label window (25 before to 15 after"), "{mdw}");
        assert!(
            mdw.contains("| UpDown | 0.36 / 0.83 | 0.36 / 0.83 |"),
            "{mdw}"
        );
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
}
