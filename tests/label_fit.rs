//! `unimem label --fit`: deliberately mis-set rules on the bundled xArm dataset (real parquet,
//! the generator's true event frames as the person's marks) are fitted on 5 marked episodes and
//! checked on the 2 others, for three rule shapes: a threshold crossing, a gripper plateau and a
//! sliding-window test.

mod label_support;

use std::path::PathBuf;
use std::process::Command;

use label_support::*;
use unimem::dataset::Dataset;
use unimem::label::eval::{evaluate, Truth, TruthEpisode};
use unimem::label::fit::{fit, FitOptions, Marked};
use unimem::label::{label_signals, run, LabelOptions, Task};

fn dataset_dir() -> PathBuf {
    root().join("data-samples/xarm_tapscooppour_v21")
}

/// The generator's true frames, split into the marked episodes (0–4) and the others (5–6).
fn marks() -> (Truth, Truth) {
    let t = Truth::load(&dataset_dir().join("true_events.json"))
        .unwrap()
        .with_event_names(&task("TapScoopPour"))
        .unwrap();
    let (a, b): (Vec<TruthEpisode>, Vec<TruthEpisode>) =
        t.episodes.into_iter().partition(|e| e.episode_index < 5);
    assert_eq!((a.len(), b.len()), (5, 2));
    (
        Truth {
            task: t.task.clone(),
            episodes: a,
        },
        Truth {
            task: t.task,
            episodes: b,
        },
    )
}

fn signals(task: &Task, eps: &[i64]) -> Vec<unimem::label::Signals> {
    let ds = Dataset::open(&dataset_dir()).unwrap();
    run::episode_signals(&ds, task, &labeler("xarm_samples"), eps).unwrap()
}

/// (recall, false positives) per event of `task` on the held-out episodes.
fn held_out_scores(task: &Task, other: &Truth) -> Vec<(String, f64, usize)> {
    let eps: Vec<i64> = other.episodes.iter().map(|e| e.episode_index).collect();
    let res: Vec<_> = signals(task, &eps)
        .iter()
        .map(|s| label_signals(task, s, &LabelOptions::default()).unwrap())
        .collect();
    evaluate(&task.name, &res, other, 2)
        .events
        .into_iter()
        .map(|e| (e.event, e.recall, e.false_positives))
        .collect()
}

/// One coordinate search from the file's values on the marked episodes, without restarts or
/// leave-one-out refits (those are what the CLI test runs).
fn quick_fit(t: &Task, marked: &Truth) -> unimem::label::fit::FitReport {
    let eps: Vec<i64> = marked.episodes.iter().map(|e| e.episode_index).collect();
    let sig = signals(t, &eps);
    let opts = FitOptions {
        held_out: false,
        restarts: 0,
        ..Default::default()
    };
    fit(
        t,
        Marked {
            truth: marked,
            signals: &sig,
        },
        &opts,
    )
    .unwrap()
}

fn mis_set_and_fit(param: &str, value: &str, broken_event: &str) {
    let good = task("TapScoopPour");
    let bad = good
        .configure(None, &[(param.to_string(), value.to_string())])
        .unwrap();
    let (marked, other) = marks();
    let before = held_out_scores(&bad, &other);
    let broken = before.iter().find(|(e, _, _)| e == broken_event).unwrap();
    assert!(
        broken.1 < 0.95,
        "{param}={value} should break `{broken_event}` on the held-out episodes: {before:?}"
    );
    let report = quick_fit(&bad, &marked);
    assert!(
        report.changes.iter().any(|c| c.name == param),
        "{param} did not move: {}",
        report.text()
    );
    assert!(report.unfit.is_empty(), "{}", report.text());
    let fitted = report.apply(&bad);
    let correct_fp: Vec<(String, usize)> = held_out_scores(&good, &other)
        .into_iter()
        .map(|(e, _, fp)| (e, fp))
        .collect();
    for (event, recall, fp) in held_out_scores(&fitted, &other) {
        assert!(
            recall >= 0.95,
            "{param}: `{event}` recall {recall} on the held-out episodes\n{}",
            report.text()
        );
        let cfp = correct_fp.iter().find(|(e, _)| *e == event).unwrap().1;
        assert!(
            fp <= cfp,
            "{param}: `{event}` has {fp} false positives, the correct rules {cfp}"
        );
    }
}

#[test]
fn a_mis_set_close_threshold_is_fitted_back() {
    mis_set_and_fit("close_threshold", "0.7", "place");
}

#[test]
fn a_mis_set_plateau_tolerance_is_fitted_back() {
    mis_set_and_fit("plateau_tol", "0.1", "grab");
}

#[test]
fn a_mis_set_sliding_window_bound_is_fitted_back() {
    mis_set_and_fit("scoop_z_max", "225", "scoop");
}

#[test]
fn marks_no_setting_reaches_are_reported_per_event() {
    // every scoop marked 12 frames late: the anchor that places it is not tunable
    let (mut marked, _) = marks();
    for e in &mut marked.episodes {
        for ev in &mut e.events {
            if ev.event == "scoop" {
                ev.frame += 12;
            }
        }
    }
    let t = task("TapScoopPour");
    let r = quick_fit(&t, &marked);
    let unfit: Vec<&str> = r.unfit.iter().map(|u| u.event.as_str()).collect();
    assert!(unfit.contains(&"scoop"), "{}", r.text());
    assert!(!unfit.contains(&"tap"), "{}", r.text());
    let scoop = r.unfit.iter().find(|u| u.event == "scoop").unwrap();
    assert!(!scoop.misses.is_empty());
    assert!(r.text().contains("CANNOT FIT `scoop`"), "{}", r.text());
}

#[test]
fn no_tunables_and_unknown_episodes_are_clear_errors() {
    let (marked, _) = marks();
    let t = task("UpDown");
    let e = fit(
        &t,
        Marked {
            truth: &marked,
            signals: &[],
        },
        &FitOptions::default(),
    )
    .unwrap_err();
    assert!(
        e.to_string()
            .contains("task UpDown declares no tunable parameters"),
        "{e}"
    );
    let t = task("TapScoopPour");
    let sig = signals(&t, &[0, 1]);
    let e = fit(
        &t,
        Marked {
            truth: &marked,
            signals: &sig,
        },
        &FitOptions::default(),
    )
    .unwrap_err();
    assert!(
        e.to_string()
            .contains("marks name episode 2, which is not among the episodes given"),
        "{e}"
    );
}

fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_unimem")
}

/// The command end to end, as a person runs it: default search (restarts, leave one out), the
/// fitted file written with comments and loadable as a task.
#[test]
fn the_cli_writes_a_commented_fitted_file_deterministically() {
    let (marked, other) = marks();
    let dir = tempfile::tempdir().unwrap();
    let marks_path = dir.path().join("marks.json");
    std::fs::write(&marks_path, serde_json::to_string(&marked).unwrap()).unwrap();
    let run_fit = |out: &std::path::Path| {
        let o = Command::new(bin())
            .current_dir(root())
            .args(["label", "--task", "TapScoopPour", "--dataset"])
            .arg(dataset_dir())
            .args(["--set", "close_threshold=0.7", "--fit"])
            .arg(&marks_path)
            .arg("--out")
            .arg(out)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        String::from_utf8(o.stdout).unwrap()
    };
    let out1 = dir.path().join("TapScoopPour.fitted.yaml");
    let stdout = run_fit(&out1);
    assert!(stdout.contains("close_threshold      0.7 -> "), "{stdout}");
    assert!(stdout.contains("leave one episode out"), "{stdout}");
    let text = std::fs::read_to_string(&out1).unwrap();
    let shipped = task_text("TapScoopPour");
    // the fit took close_threshold back to the file's 0.25, so that line is the shipped one
    let line_of = |t: &str, key: &str| {
        t.lines()
            .find(|l| l.trim_start().starts_with(key))
            .unwrap()
            .to_string()
    };
    assert_eq!(
        line_of(&text, "close_threshold:"),
        line_of(&shipped, "close_threshold:")
    );
    // every other moved value is written and commented with what it was
    let orig = task("TapScoopPour");
    let mut moved = 0;
    for l in text.lines() {
        let Some(i) = l.find("# fitted from 5 marked episode(s): was ") else {
            continue;
        };
        moved += 1;
        let name = l.trim_start().split(':').next().unwrap();
        let was: f64 = l[i + "# fitted from 5 marked episode(s): was ".len()..]
            .split(';')
            .next()
            .unwrap()
            .trim()
            .parse()
            .unwrap();
        assert_eq!(orig.numbers[name], was, "{l}");
        assert!(stdout.contains(&format!("  {name:<20} ")), "{stdout}");
    }
    assert!(moved >= 1, "{stdout}\n{text}");
    let fitted = Task::load(&out1).unwrap();
    assert_eq!(fitted.name, "TapScoopPour");
    assert!(fitted.numbers["close_threshold"] < 0.7);
    for (event, recall, _) in held_out_scores(&fitted, &other) {
        assert!(recall >= 0.95, "{event}: {recall}");
    }
}

/// Same marks and seed, same result: the seeded restarts and the tie rules are deterministic.
#[test]
fn the_fit_is_deterministic_for_a_seed() {
    let (marked, _) = marks();
    let t = task("TapScoopPour")
        .configure(None, &[("scoop_z_max".into(), "225".into())])
        .unwrap();
    let eps: Vec<i64> = marked.episodes.iter().map(|e| e.episode_index).collect();
    let sig = signals(&t, &eps);
    let opts = FitOptions {
        held_out: false,
        seed: 7,
        ..Default::default()
    };
    let go = || {
        let mut r = fit(
            &t,
            Marked {
                truth: &marked,
                signals: &sig,
            },
            &opts,
        )
        .unwrap();
        r.seconds = 0.0;
        serde_json::to_string(&r).unwrap()
    };
    assert_eq!(go(), go());
}
