//! Fitting a task's tunable parameters to a few human-marked event frames
//! (`unimem label --task T --fit MARKS --out tasks/T.fitted.yaml`).
//!
//! A parameter is tunable when the task file writes it `{value: 255, tunable: {min, max, step}}`.
//! The search maximises agreement with the marks: the mean over events of F1 at ±k frames
//! (recall and precision together), then the mean frame error. It is exhaustive when the grid
//! is small, else a coordinate search from the file's values plus seeded restarts. Among
//! settings that score the same, the file's own value is kept, else the middle of the tied
//! values, so a threshold lands inside the range that works rather than on its edge.

use std::collections::BTreeMap;
use std::path::Path;

use rand::{Rng, SeedableRng};
use rayon::prelude::*;
use serde::Serialize;

use super::engine::{label_signals, EpisodeLabels, LabelOptions};
use super::eval::{evaluate, Miss, Truth, TruthEpisode};
use super::rules::{Param, Task};
use super::signals::Signals;

#[derive(Debug, Clone)]
pub struct FitOptions {
    /// match window in frames
    pub tolerance: usize,
    pub seed: u64,
    /// grids up to this many settings are searched exhaustively
    pub max_exhaustive: usize,
    /// random restarts of the coordinate search (beyond the one from the file's values)
    pub restarts: usize,
    /// leave-one-episode-out refits, one per marked episode
    pub held_out: bool,
}

impl Default for FitOptions {
    fn default() -> Self {
        FitOptions {
            tolerance: 2,
            seed: 0,
            max_exhaustive: 4096,
            restarts: 2,
            held_out: true,
        }
    }
}

/// One tunable parameter and the values the search tries.
#[derive(Debug, Clone, Serialize)]
pub struct Tunable {
    pub name: String,
    pub value: f64,
    pub grid: Vec<f64>,
}

/// The tunable parameters of a task, in file order, with their grids.
pub fn tunables(task: &Task) -> Vec<Tunable> {
    let mut out = Vec::new();
    for (name, p) in &task.file.params {
        let Param::Tunable(t) = p else { continue };
        let value = task.numbers.get(name).copied().unwrap_or(t.value);
        let r = &t.tunable;
        let whole = [r.min, r.max, t.value].iter().all(|v| v.fract() == 0.0);
        let step = r.step.unwrap_or(if whole {
            1.0_f64.max(((r.max - r.min) / 40.0).ceil())
        } else {
            (r.max - r.min) / 20.0
        });
        let mut grid = Vec::new();
        if step > 0.0 && r.max > r.min {
            let n = ((r.max - r.min) / step + 1e-9).floor() as usize;
            for i in 0..=n {
                // rounded so printed values stay short (0.30000000000000004 → 0.3)
                grid.push(round_sig(r.min + i as f64 * step));
            }
        } else {
            grid.push(r.min);
        }
        if !grid.iter().any(|g| (g - value).abs() < 1e-12) {
            grid.push(value);
            grid.sort_by(|a, b| a.total_cmp(b));
        }
        out.push(Tunable {
            name: name.clone(),
            value,
            grid,
        });
    }
    out
}

fn round_sig(v: f64) -> f64 {
    (v * 1e9).round() / 1e9
}

/// Agreement of one event with the marks.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Agreement {
    pub event: String,
    pub marks: usize,
    pub detections: usize,
    pub recall: f64,
    pub precision: f64,
    pub mean_abs_error: Option<f64>,
}

/// What the search maximises: F1 averaged over events, then the mean frame error (lower wins).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Score {
    pub f1: f64,
    pub mean_abs_error: f64,
}

impl Score {
    fn better_than(&self, o: &Score) -> bool {
        self.f1 > o.f1 + 1e-12
            || ((self.f1 - o.f1).abs() <= 1e-12 && self.mean_abs_error < o.mean_abs_error - 1e-9)
    }
    fn ties(&self, o: &Score) -> bool {
        !self.better_than(o) && !o.better_than(self)
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct Change {
    pub name: String,
    pub was: f64,
    pub now: f64,
}

/// A leave-one-episode-out check: fitted on the other marked episodes, scored on this one.
#[derive(Debug, Clone, Serialize)]
pub struct HeldOut {
    pub episode_index: i64,
    /// the file's values on this episode
    pub before: Vec<Agreement>,
    /// the values fitted without this episode, on this episode
    pub after: Vec<Agreement>,
    pub changes: Vec<Change>,
}

/// An event no setting of the tunable parameters brings to the marks.
#[derive(Debug, Clone, Serialize)]
pub struct Unfit {
    pub event: String,
    pub recall: f64,
    pub precision: f64,
    /// the closest setting's misses: marks not found and detections not marked
    pub misses: Vec<Miss>,
}

#[derive(Debug, Clone, Serialize)]
pub struct FitReport {
    pub task: String,
    pub tolerance: usize,
    pub episodes: Vec<i64>,
    pub tunables: Vec<Tunable>,
    /// `exhaustive` or `coordinate`
    pub search: String,
    pub evaluations: usize,
    pub seconds: f64,
    pub changes: Vec<Change>,
    pub before: Vec<Agreement>,
    pub after: Vec<Agreement>,
    pub score_before: Score,
    pub score_after: Score,
    pub held_out: Vec<HeldOut>,
    pub unfit: Vec<Unfit>,
}

/// The marked episodes' signals, in the marks' episode order.
pub struct Marked<'a> {
    pub truth: &'a Truth,
    pub signals: &'a [Signals],
}

struct Problem<'a> {
    task: &'a Task,
    tunables: &'a [Tunable],
    signals: Vec<&'a Signals>,
    truth: Truth,
    k: usize,
}

impl Problem<'_> {
    /// Label every episode with `values` for the tunables; an episode the rules reject under
    /// this setting (out of order, too short) counts as detecting nothing.
    fn label(&self, values: &[f64]) -> Vec<EpisodeLabels> {
        let mut t = self.task.clone();
        for (tu, v) in self.tunables.iter().zip(values) {
            t.numbers.insert(tu.name.clone(), *v);
        }
        self.signals
            .par_iter()
            .filter_map(|s| label_signals(&t, s, &LabelOptions::default()).ok())
            .collect()
    }

    fn agreement(&self, results: &[EpisodeLabels]) -> Vec<Agreement> {
        let rep = evaluate(&self.task.name, results, &self.truth, self.k);
        let unlabeled: Vec<&TruthEpisode> = self
            .truth
            .episodes
            .iter()
            .filter(|e| rep.unlabeled_episodes.contains(&e.episode_index))
            .collect();
        rep.events
            .iter()
            .map(|e| {
                let extra = unlabeled
                    .iter()
                    .flat_map(|u| &u.events)
                    .filter(|x| x.event == e.event)
                    .count();
                let marks = e.truths + extra;
                Agreement {
                    event: e.event.clone(),
                    marks,
                    detections: e.detections,
                    recall: if marks == 0 {
                        0.0
                    } else {
                        e.true_positives as f64 / marks as f64
                    },
                    precision: e.precision,
                    mean_abs_error: e.mean_abs_error,
                }
            })
            .collect()
    }

    fn score(&self, values: &[f64]) -> Score {
        let res = self.label(values);
        score_of(&self.agreement(&res))
    }
}

fn score_of(a: &[Agreement]) -> Score {
    if a.is_empty() {
        return Score {
            f1: 0.0,
            mean_abs_error: f64::INFINITY,
        };
    }
    let f1: f64 = a
        .iter()
        .map(|e| {
            if e.recall + e.precision == 0.0 {
                0.0
            } else {
                2.0 * e.recall * e.precision / (e.recall + e.precision)
            }
        })
        .sum::<f64>()
        / a.len() as f64;
    let errs: Vec<f64> = a.iter().filter_map(|e| e.mean_abs_error).collect();
    let mean_abs_error = if errs.is_empty() {
        f64::INFINITY
    } else {
        errs.iter().sum::<f64>() / errs.len() as f64
    };
    Score { f1, mean_abs_error }
}

/// The search over the grids: (best values, best score, settings evaluated, kind).
fn search(p: &Problem<'_>, opts: &FitOptions) -> (Vec<f64>, Score, usize, &'static str) {
    let start: Vec<f64> = p.tunables.iter().map(|t| t.value).collect();
    let sizes: Vec<usize> = p.tunables.iter().map(|t| t.grid.len()).collect();
    let total = sizes.iter().try_fold(1usize, |a, &s| a.checked_mul(s));
    let mut evals = 0;
    let mut eval = |v: &[f64]| {
        evals += 1;
        p.score(v)
    };
    if total.is_some_and(|t| t <= opts.max_exhaustive) {
        let start_score = eval(&start);
        let mut best = start_score;
        let mut tied: Vec<Vec<usize>> = Vec::new();
        let mut idx = vec![0usize; sizes.len()];
        loop {
            let v: Vec<f64> = idx
                .iter()
                .zip(p.tunables)
                .map(|(&i, t)| t.grid[i])
                .collect();
            let s = eval(&v);
            if s.better_than(&best) {
                best = s;
                tied.clear();
            }
            if s.ties(&best) {
                tied.push(idx.clone());
            }
            // odometer
            let mut d = 0;
            while d < idx.len() {
                idx[d] += 1;
                if idx[d] < sizes[d] {
                    break;
                }
                idx[d] = 0;
                d += 1;
            }
            if d == idx.len() {
                break;
            }
        }
        if start_score.ties(&best) || tied.is_empty() {
            return (start, start_score, evals, "exhaustive");
        }
        // the tied setting nearest the coordinate-wise median of all tied settings
        let med: Vec<f64> = (0..sizes.len())
            .map(|d| {
                let mut c: Vec<usize> = tied.iter().map(|t| t[d]).collect();
                c.sort();
                c[c.len() / 2] as f64
            })
            .collect();
        let pick = tied
            .iter()
            .min_by(|a, b| {
                let da: f64 = a.iter().zip(&med).map(|(&x, m)| (x as f64 - m).abs()).sum();
                let db: f64 = b.iter().zip(&med).map(|(&x, m)| (x as f64 - m).abs()).sum();
                da.total_cmp(&db)
            })
            .expect("tied is not empty");
        let v = pick
            .iter()
            .zip(p.tunables)
            .map(|(&i, t)| t.grid[i])
            .collect();
        return (v, best, evals, "exhaustive");
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(opts.seed);
    let mut starts = vec![start.clone()];
    for _ in 0..opts.restarts {
        starts.push(
            p.tunables
                .iter()
                .map(|t| t.grid[rng.random_range(0..t.grid.len())])
                .collect(),
        );
    }
    let mut best: Option<(Vec<f64>, Score)> = None;
    for s0 in starts {
        let mut cur = s0;
        let mut cur_s = eval(&cur);
        for _sweep in 0..8 {
            let mut moved = false;
            for d in 0..cur.len() {
                let scores: Vec<Score> = p.tunables[d]
                    .grid
                    .iter()
                    .map(|&g| {
                        let mut v = cur.clone();
                        v[d] = g;
                        eval(&v)
                    })
                    .collect();
                let top = scores
                    .iter()
                    .copied()
                    .fold(cur_s, |a, s| if s.better_than(&a) { s } else { a });
                let tied: Vec<usize> = (0..scores.len())
                    .filter(|&i| scores[i].ties(&top))
                    .collect();
                let keep = top.ties(&cur_s)
                    && p.tunables[d]
                        .grid
                        .iter()
                        .any(|g| (g - cur[d]).abs() < 1e-12);
                if !keep && !tied.is_empty() {
                    let g = p.tunables[d].grid[tied[tied.len() / 2]];
                    if (g - cur[d]).abs() > 1e-12 {
                        cur[d] = g;
                        moved = true;
                    }
                    cur_s = top;
                }
            }
            if !moved {
                break;
            }
        }
        if best.as_ref().is_none_or(|(_, b)| cur_s.better_than(b)) {
            best = Some((cur, cur_s));
        }
    }
    let (v, s) = best.expect("at least one start");
    (v, s, evals, "coordinate")
}

fn changes(t: &[Tunable], values: &[f64]) -> Vec<Change> {
    t.iter()
        .zip(values)
        .filter(|(t, v)| (t.value - **v).abs() > 1e-12)
        .map(|(t, v)| Change {
            name: t.name.clone(),
            was: t.value,
            now: *v,
        })
        .collect()
}

/// Fit the task's tunable parameters to the marks. `signals` holds each marked episode.
pub fn fit(task: &Task, marked: Marked<'_>, opts: &FitOptions) -> anyhow::Result<FitReport> {
    let t0 = std::time::Instant::now();
    let tunables = tunables(task);
    if tunables.is_empty() {
        anyhow::bail!(
            "{}: task {} declares no tunable parameters; write one as `name: {{value: 255, tunable: {{min: 240, max: 280}}}}` under `params:`",
            task.path.display(),
            task.name
        );
    }
    let by_ep: BTreeMap<i64, &Signals> = marked
        .signals
        .iter()
        .map(|s| (s.episode_index, s))
        .collect();
    let mut signals = Vec::new();
    for e in &marked.truth.episodes {
        match by_ep.get(&e.episode_index) {
            Some(s) => signals.push(*s),
            None => anyhow::bail!(
                "marks name episode {}, which is not among the episodes given",
                e.episode_index
            ),
        }
    }
    if signals.is_empty() {
        anyhow::bail!("the marks file marks no episodes");
    }
    let p = Problem {
        task,
        tunables: &tunables,
        signals,
        truth: marked.truth.clone(),
        k: opts.tolerance,
    };
    let start: Vec<f64> = tunables.iter().map(|t| t.value).collect();
    let before = p.agreement(&p.label(&start));
    let (best, score_after, mut evaluations, kind) = search(&p, opts);
    let after_res = p.label(&best);
    let after = p.agreement(&after_res);
    let rep = evaluate(&task.name, &after_res, &p.truth, opts.tolerance);
    let unfit = after
        .iter()
        .filter(|a| a.recall < 1.0 || a.precision < 1.0)
        .map(|a| Unfit {
            event: a.event.clone(),
            recall: a.recall,
            precision: a.precision,
            misses: rep
                .false_negatives
                .iter()
                .chain(&rep.false_positives)
                .filter(|m| m.event == a.event)
                .cloned()
                .collect(),
        })
        .collect();
    let mut held_out = Vec::new();
    if opts.held_out && p.truth.episodes.len() > 1 {
        for (i, e) in p.truth.episodes.iter().enumerate() {
            let rest = Truth {
                task: p.truth.task.clone(),
                episodes: p
                    .truth
                    .episodes
                    .iter()
                    .enumerate()
                    .filter(|(j, _)| *j != i)
                    .map(|(_, e)| e.clone())
                    .collect(),
            };
            let one = Truth {
                task: p.truth.task.clone(),
                episodes: vec![e.clone()],
            };
            let sub = Problem {
                task,
                tunables: &tunables,
                signals: p
                    .signals
                    .iter()
                    .enumerate()
                    .filter(|(j, _)| *j != i)
                    .map(|(_, s)| *s)
                    .collect(),
                truth: rest,
                k: opts.tolerance,
            };
            let (v, _, n, _) = search(&sub, opts);
            evaluations += n;
            let only = Problem {
                task,
                tunables: &tunables,
                signals: vec![p.signals[i]],
                truth: one,
                k: opts.tolerance,
            };
            held_out.push(HeldOut {
                episode_index: e.episode_index,
                before: only.agreement(&only.label(&start)),
                after: only.agreement(&only.label(&v)),
                changes: changes(&tunables, &v),
            });
        }
    }
    Ok(FitReport {
        task: task.name.clone(),
        tolerance: opts.tolerance,
        episodes: p.truth.episodes.iter().map(|e| e.episode_index).collect(),
        changes: changes(&tunables, &best),
        tunables,
        search: kind.to_string(),
        evaluations,
        seconds: t0.elapsed().as_secs_f64(),
        score_before: score_of(&before),
        before,
        after,
        score_after,
        held_out,
        unfit,
    })
}

impl FitReport {
    /// The task with the fitted values, for labeling right away.
    pub fn apply(&self, task: &Task) -> Task {
        let mut t = task.clone();
        for c in &self.changes {
            t.numbers.insert(c.name.clone(), c.now);
        }
        t
    }

    /// A plain-text report: what moved, per-event before/after, held-out episodes, unfit events.
    pub fn text(&self) -> String {
        let mut s = format!(
            "fit of task {} on {} marked episode(s) ({}), ±{} frames: {} search, {} settings in {:.2} s\n",
            self.task,
            self.episodes.len(),
            self.episodes
                .iter()
                .map(|e| e.to_string())
                .collect::<Vec<_>>()
                .join(", "),
            self.tolerance,
            self.search,
            self.evaluations,
            self.seconds
        );
        if self.changes.is_empty() {
            s.push_str("parameters: none moved (the file's values agree best)\n");
        } else {
            s.push_str("parameters:\n");
            for c in &self.changes {
                s.push_str(&format!(
                    "  {:<20} {} -> {} ({:+})\n",
                    c.name,
                    fmt_num(c.was),
                    fmt_num(c.now),
                    round_sig(c.now - c.was)
                ));
            }
        }
        s.push_str(&format!(
            "{:<16} {:>6} {:>16} {:>16} {:>14}\n",
            "event", "marks", "recall", "precision", "mean |err|"
        ));
        for (b, a) in self.before.iter().zip(&self.after) {
            s.push_str(&format!(
                "{:<16} {:>6} {:>7.2} -> {:<6.2} {:>7.2} -> {:<6.2} {:>6} -> {:<6}\n",
                b.event,
                b.marks,
                b.recall,
                a.recall,
                b.precision,
                a.precision,
                b.mean_abs_error.map_or("-".into(), |e| format!("{e:.1}")),
                a.mean_abs_error.map_or("-".into(), |e| format!("{e:.1}")),
            ));
        }
        if !self.held_out.is_empty() {
            s.push_str("leave one episode out (fitted on the others, scored on it):\n");
            for h in &self.held_out {
                let r = |a: &[Agreement]| {
                    let (tp, m): (f64, usize) = a.iter().fold((0.0, 0), |(x, y), e| {
                        (x + e.recall * e.marks as f64, y + e.marks)
                    });
                    if m == 0 {
                        0.0
                    } else {
                        tp / m as f64
                    }
                };
                s.push_str(&format!(
                    "  episode {:>4}: recall {:.2} -> {:.2}{}\n",
                    h.episode_index,
                    r(&h.before),
                    r(&h.after),
                    if h.changes.is_empty() {
                        String::new()
                    } else {
                        format!(
                            " ({})",
                            h.changes
                                .iter()
                                .map(|c| format!("{}={}", c.name, fmt_num(c.now)))
                                .collect::<Vec<_>>()
                                .join(", ")
                        )
                    }
                ));
            }
        }
        for u in &self.unfit {
            s.push_str(&format!(
                "CANNOT FIT `{}`: no setting of the tunable parameters reaches the marks (closest: recall {:.2}, precision {:.2}); the rule's shape may be wrong, not its numbers\n",
                u.event, u.recall, u.precision
            ));
            for m in u.misses.iter().take(8) {
                s.push_str(&format!(
                    "    episode {} frame {}{}\n",
                    m.episode_index,
                    m.frame,
                    m.paired_with
                        .map_or(" (unpaired)".into(), |p| format!(" (paired with {p})"))
                ));
            }
        }
        s
    }

    /// The task file's text with `task`'s values written in (the fitted ones, and any `--set`
    /// the fit started from), each changed line commented.
    pub fn fitted_text(&self, task: &Task, text: &str) -> anyhow::Result<String> {
        let file = Task::parse(text, &task.path)?;
        let mut edits = Vec::new();
        for (name, v) in &task.numbers {
            let Some(old) = file.numbers.get(name) else {
                continue;
            };
            if (old - v).abs() <= 1e-12 {
                continue;
            }
            let note = match self.changes.iter().find(|c| &c.name == name) {
                Some(c) => format!(
                    "fitted from {} marked episode(s): was {}",
                    self.episodes.len(),
                    fmt_num(c.was)
                ),
                None => format!("set with --set: was {}", fmt_num(*old)),
            };
            edits.push((name.clone(), *v, note));
        }
        let mut lines: Vec<String> = text.lines().map(String::from).collect();
        for (name, now, note) in &edits {
            let (line, _) = super::locate::locate(text, &["params", name]).ok_or_else(|| {
                anyhow::anyhow!(
                    "{}: cannot find parameter `{}` to write its fitted value",
                    task.path.display(),
                    name
                )
            })?;
            let l = &mut lines[line - 1];
            let key = format!("{}:", name);
            let Some(at) = l.find(&key) else {
                anyhow::bail!(
                    "{}:{line}: parameter `{}` is not on one line; cannot write its fitted value",
                    task.path.display(),
                    name
                );
            };
            let (head, rest) = l.split_at(at + key.len());
            let (body, comment) = match rest.find(" #") {
                Some(i) => (&rest[..i], rest[i + 2..].trim()),
                None => (rest, ""),
            };
            let new_body = if body.contains("value:") {
                replace_value(body.trim_end(), *now)
            } else {
                format!(" {}", fmt_num(*now))
            };
            *l = if comment.is_empty() {
                format!("{head}{new_body}  # {note}")
            } else {
                format!("{head}{new_body}  # {note}; {comment}")
            };
        }
        let mut out = lines.join("\n");
        if text.ends_with('\n') {
            out.push('\n');
        }
        Ok(out)
    }
}

/// `{value: 255, tunable: ...}` with the value replaced.
fn replace_value(body: &str, v: f64) -> String {
    let i = body.find("value:").expect("checked by the caller") + "value:".len();
    let rest = &body[i..];
    let end = rest.find([',', '}']).unwrap_or(rest.len());
    format!("{} {}{}", &body[..i], fmt_num(v), &rest[end..])
}

fn fmt_num(v: f64) -> String {
    let r = round_sig(v);
    if r.fract() == 0.0 && r.abs() < 1e15 {
        format!("{}", r as i64)
    } else {
        format!("{r}")
    }
}

/// Read a marks file (the `--truth` layout), with event phrases mapped to names.
pub fn load_marks(path: &Path, task: &Task) -> anyhow::Result<Truth> {
    let t = Truth::load(path)?.with_event_names(task)?;
    if let Some(n) = &t.task {
        if n != &task.name {
            anyhow::bail!(
                "{}: the marks are for task {n}, not {}",
                path.display(),
                task.name
            );
        }
    }
    Ok(t)
}
