//! `unimem label` end to end on the bundled data-samples: real parquet in, a labeled LeRobot
//! dataset out, read back the way lerobot reads it (pyarrow + PyAV), and scored against truth.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use arrow::array::AsArray;

fn unimem(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_unimem"))
        .args(args)
        .output()
        .unwrap()
}

fn sample(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("data-samples")
        .join(name)
}

fn ok(o: &Output) -> String {
    assert!(
        o.status.success(),
        "stdout:\n{}\nstderr:\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// The events in a labeled dataset's own columns, per episode: every change of the History
/// column appends one phrase (the phrases in order), and the labels column has one run of an
/// event id per event window (checked to agree in number).
fn events_in_columns(out: &Path) -> BTreeMap<i64, Vec<String>> {
    let ds = unimem::dataset::Dataset::open(out).unwrap();
    let mut per = BTreeMap::new();
    for i in 0..ds.num_episodes() {
        let e = ds
            .read_episode_columns(i, Some(&["labels", "phase_history"]))
            .unwrap();
        let col = e.column("phase_history").unwrap();
        let col = arrow::compute::cast(col, &arrow::datatypes::DataType::Utf8).unwrap();
        let hist = col.as_string::<i32>();
        let (_, labels) = e.numeric("labels").unwrap();
        let mut phrases = Vec::new();
        let mut prev = "History: none".to_string();
        for h in hist.iter().map(Option::unwrap) {
            if h != prev {
                let added = if prev == "History: none" {
                    h.strip_prefix("History: ")
                } else {
                    h.strip_prefix(prev.as_str())
                        .and_then(|r| r.strip_prefix(", "))
                };
                let added = added.unwrap_or_else(|| panic!("episode {i}: {prev:?} -> {h:?}"));
                phrases.push(added.to_string());
                prev = h.to_string();
            }
        }
        let mut runs = 0;
        for (k, &l) in labels.iter().enumerate() {
            if l >= 0.0 && (k == 0 || labels[k - 1] != l) {
                runs += 1;
            }
        }
        assert_eq!(
            runs,
            phrases.len(),
            "episode {i}: label runs vs History phrases"
        );
        per.insert(e.meta.index, phrases);
    }
    per
}

fn label_and_check(dataset: &str, task: &str) {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("labeled");
    let ds = sample(dataset);
    ok(&unimem(&[
        "label",
        "-q",
        "--task",
        task,
        "--dataset",
        ds.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]));
    let chk = Command::new(common::python())
        .arg(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/py/check_lerobot.py"
        ))
        .arg(&out)
        .args(["--expect-columns", "labels,phase_history"])
        .output()
        .unwrap();
    ok(&chk);
    // The event table has one row per detected event: per episode, the events the labeled
    // columns themselves hold (History changes and label runs), in History order.
    let events = std::fs::read_to_string(out.join("meta/events.jsonl")).unwrap();
    let rows: Vec<serde_json::Value> = events
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert!(rows
        .iter()
        .all(|r| r["trigger"].is_u64() && r["phrase"].is_string()));
    let detected = events_in_columns(&out);
    let total: usize = detected.values().map(Vec::len).sum();
    assert!(total > 0, "no event in the labeled columns");
    assert_eq!(rows.len(), total, "{task}: rows of meta/events.jsonl");
    for (ep, phrases) in &detected {
        let mut mine: Vec<&serde_json::Value> = rows
            .iter()
            .filter(|r| r["episode_index"].as_i64() == Some(*ep))
            .collect();
        mine.sort_by_key(|r| r["history_from"].as_u64());
        let got: Vec<&str> = mine.iter().map(|r| r["phrase"].as_str().unwrap()).collect();
        assert_eq!(&got, phrases, "{task}: episode {ep}");
    }
    // Same input, same bytes.
    let out2 = tmp.path().join("again");
    ok(&unimem(&[
        "label",
        "-q",
        "--task",
        task,
        "--dataset",
        ds.to_str().unwrap(),
        "--out",
        out2.to_str().unwrap(),
    ]));
    let back = unimem::dataset::Dataset::open(&out).unwrap();
    for ep in &back.meta.episodes {
        assert_eq!(
            std::fs::read(out.join(&ep.data_path)).unwrap(),
            std::fs::read(out2.join(&ep.data_path)).unwrap()
        );
    }
    assert_eq!(
        events,
        std::fs::read_to_string(out2.join("meta/events.jsonl")).unwrap()
    );
}

#[test]
fn labels_the_v21_xarm_sample_into_a_loadable_dataset() {
    label_and_check("xarm_tapscooppour_v21", "TapScoopPour");
}

#[test]
fn labels_the_v30_panda_sample_into_a_loadable_dataset() {
    label_and_check("panda_sim_v30", "UpDown");
}

#[test]
fn detections_match_the_generators_true_events_at_2_frames() {
    for (ds, task) in [
        ("xarm_tapscooppour_v21", "TapScoopPour"),
        ("panda_sim_v30", "UpDown"),
    ] {
        let d = sample(ds);
        let truth = d.join("true_events.json");
        let o = ok(&unimem(&[
            "label",
            "-q",
            "--json",
            "--task",
            task,
            "--dataset",
            d.to_str().unwrap(),
            "--truth",
            truth.to_str().unwrap(),
        ]));
        let r: serde_json::Value = serde_json::from_str(&o).unwrap();
        for e in r["events"].as_array().unwrap() {
            assert_eq!(e["recall"], 1.0, "{ds} {e}");
            assert_eq!(e["precision"], 1.0, "{ds} {e}");
        }
        assert!(r["episodes"].as_u64().unwrap() >= 7);
    }
}

#[test]
fn existing_output_is_refused_and_kept() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("labeled");
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("keep.txt"), "x").unwrap();
    let o = unimem(&[
        "label",
        "-q",
        "--task",
        "TapScoopPour",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--overwrite"));
    assert!(out.join("keep.txt").exists());
}

#[test]
fn unknown_task_lists_the_available_ones() {
    let o = unimem(&["label", "--task", "NoSuchTask"]);
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("NoSuchTask") && e.contains("TapScoopPour") && e.contains("PlateRecall"),
        "{e}"
    );
}

#[test]
fn a_labeler_without_the_tasks_signals_is_an_error_before_anything_runs() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("labeled");
    let o = unimem(&[
        "label",
        "-q",
        "--task",
        "TapScoopPour",
        "--labeler",
        "panda_samples",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(!out.exists());
}

#[test]
fn check_validates_without_writing() {
    let o = ok(&unimem(&["label", "--task", "TapScoopPour", "--check"]));
    assert!(
        o.contains("ok: task TapScoopPour fits labeler xarm_samples"),
        "{o}"
    );
}
