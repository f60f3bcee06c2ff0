//! `unimem deploy --robot robosuite --report FILE --rerun DIR` against the real sim env server:
//! the report's object layout (summary with event precision/recall, rollouts with true events
//! and their frames and each episode's event match) and one Rerun recording per recorded
//! episode, read back by the rerun 0.36.3 CLI and its Python SDK.
//!
//! Skipped (with a note on stderr) when the sim venv (`sim/.venv`, or `$UNIMEM_SIM_PYTHON`) or
//! the rerun-sdk venv (`.venv/bin/rerun`, or `$UNIMEM_RERUN`) is missing.

mod runtime_support;
#[path = "verify_support/mod.rs"]
mod verify_support;

use std::path::PathBuf;
use std::process::Command;

use serde_json::Value;
use verify_support::{dump, entity, has_component, rrd_verify, texts};

fn present(var: &str, default: &str) -> Option<PathBuf> {
    let p = std::env::var_os(var)
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(default));
    p.exists().then_some(p)
}

fn skip_without_venvs() -> bool {
    for (var, default, what) in [
        ("UNIMEM_SIM_PYTHON", "sim/.venv/bin/python", "the sim venv"),
        ("UNIMEM_RERUN", ".venv/bin/rerun", "the rerun CLI"),
    ] {
        if present(var, default).is_none() {
            eprintln!("skipped: {what} is missing ({default}, or set {var}); run ./setup.sh");
            return true;
        }
    }
    false
}

fn rows(d: &Value, path: &str) -> i64 {
    entity(d, path).map_or(0, |e| e["rows"].as_i64().unwrap_or(0))
}

#[test]
fn report_has_event_scores_and_episodes_are_recorded() {
    if skip_without_venvs() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let bundle = runtime_support::updown_bundle(dir.path(), 60);
    let env = runtime_support::SimEnvServer::start();
    let report = dir.path().join("out/report.json");
    let rrd_dir = dir.path().join("out/rrd");
    let max_steps = 15;
    let o = Command::new(env!("CARGO_BIN_EXE_unimem"))
        .args(["deploy", "--robot", "robosuite", "--bundle"])
        .arg(&bundle)
        .args(["--sim", &env.addr, "--task", "UpDown", "--episodes", "2"])
        .args([
            "--seed",
            "5",
            "--camera-size",
            "64",
            "--execution-horizon",
            "5",
        ])
        .args([
            "--max-steps",
            &max_steps.to_string(),
            "--event-tolerance",
            "3",
            "--event-window",
            "25:15",
        ])
        .arg("--report")
        .arg(&report)
        .arg("--rerun")
        .arg(&rrd_dir)
        .args(["--rerun-episodes", "1", "--quiet"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout).to_string();
    assert!(
        o.status.success(),
        "deploy failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(
        stdout.contains("precision") && stdout.contains("recall"),
        "{stdout}"
    );

    // the report: an object, the summary pooled over the rollouts
    let r: Value = serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    assert_eq!(r["task"], "UpDown");
    assert_eq!(r["bundle"], bundle.display().to_string());
    assert_eq!(
        (r["seed"].as_i64(), r["episodes"].as_i64()),
        (Some(5), Some(2))
    );
    assert_eq!(r["event_tolerance"], 3);
    assert_eq!(r["event_window"], serde_json::json!([25, 15]));
    let rollouts = r["rollouts"].as_array().unwrap();
    assert_eq!(rollouts.len(), 2);
    let s = &r["summary"];
    for k in [
        "successes",
        "success_rate",
        "mean_metric",
        "true_positives",
        "false_positives",
        "false_negatives",
        "event_precision",
        "event_recall",
        "episodes_without_events",
        "mean_call_ms",
    ] {
        assert!(s.get(k).is_some(), "summary.{k} missing: {s}");
    }
    let sum = |k: &str| -> i64 {
        rollouts
            .iter()
            .map(|e| e["event_match"][k].as_i64().unwrap())
            .sum()
    };
    for k in ["true_positives", "false_positives", "false_negatives"] {
        assert_eq!(s[k].as_i64(), Some(sum(k)), "summary.{k}");
        // the window score pools its own per-rollout matches, and a window that reaches
        // further than ±3 finds at least the hits ±3 found
        let w: i64 = rollouts
            .iter()
            .map(|e| e["window_match"][k].as_i64().unwrap())
            .sum();
        assert_eq!(s["window"][k].as_i64(), Some(w), "summary.window.{k}");
    }
    for e in rollouts {
        let (n, w) = (&e["event_match"], &e["window_match"]);
        assert!(
            w["true_positives"].as_i64() >= n["true_positives"].as_i64(),
            "{e}"
        );
        let pol = e["policy_events"].as_array().unwrap().len() as i64;
        assert_eq!(
            w["true_positives"].as_i64().unwrap() + w["false_positives"].as_i64().unwrap(),
            pol
        );
    }
    assert!(stdout.contains("25 steps before to 15 after"), "{stdout}");
    let empty = rollouts
        .iter()
        .filter(|e| e["policy_events"].as_array().unwrap().is_empty())
        .count() as i64;
    assert_eq!(s["episodes_without_events"].as_i64(), Some(empty));
    if empty > 0 {
        assert!(stdout.contains("memory never filled"), "{stdout}");
    }
    let vocab = ["grabbed box", "retracted", "placed box"];
    for (i, e) in rollouts.iter().enumerate() {
        assert_eq!(e["seed"].as_i64(), Some(5 + i as i64));
        assert_eq!(e["steps"].as_i64(), Some(max_steps));
        for t in e["env_events"].as_array().unwrap() {
            assert!(t["event"].is_string() && t["frame"].is_i64(), "{t}");
        }
        let m = &e["event_match"];
        let pol = e["policy_events"].as_array().unwrap();
        let tp = m["true_positives"].as_i64().unwrap();
        assert_eq!(
            tp + m["false_positives"].as_i64().unwrap(),
            pol.len() as i64
        );
        let truth = e["env_events"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|t| vocab.contains(&t["event"].as_str().unwrap()))
            .count() as i64;
        assert_eq!(tp + m["false_negatives"].as_i64().unwrap(), truth);
        if pol.is_empty() {
            assert!(m["precision"].is_null(), "no detections: no precision");
        }
        for p in pol {
            assert!(vocab.contains(&p["phrase"].as_str().unwrap()), "{p}");
            assert_eq!(p["step"].as_i64().unwrap() % 5, 0, "calls every 5 steps");
        }
    }

    // recordings: only the first episode's, complete, no temporary files left
    let ep0 = rrd_dir.join("episode_000.rrd");
    assert_eq!(rollouts[0]["rerun"], ep0.display().to_string());
    assert!(rollouts[1]["rerun"].is_null());
    let mut names: Vec<String> = std::fs::read_dir(&rrd_dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(names, ["episode_000.rrd"]);
    rrd_verify(&ep0);
    let d = dump(&ep0);
    let steps = max_steps + 1; // the observation before each action and the last one
    for cam in ["/camera/agentview", "/camera/wrist"] {
        assert!(has_component(&d, cam, "Image:buffer"), "{cam}: {d}");
        assert_eq!(rows(&d, cam), steps, "{cam}: one image per env step");
    }
    assert!(has_component(&d, "/action", "Scalars:scalars"));
    // + 1: the static row with the series names
    assert_eq!(rows(&d, "/action"), max_steps + 1);
    assert_eq!(
        entity(&d, "/action").unwrap()["names"]
            .as_array()
            .unwrap()
            .len(),
        7
    );
    let calls = rollouts[0]["calls"].as_i64().unwrap();
    assert_eq!(calls, 3);
    for ev in ["grab", "retract", "place", "null"] {
        let p = format!("/policy/p/{ev}");
        assert!(has_component(&d, &p, "Scalars:scalars"), "{p}");
        assert_eq!(rows(&d, &p), calls + 1, "{p}: one probability per call");
    }
    let accepted = rollouts[0]["policy_events"].as_array().unwrap().len();
    assert_eq!(texts(&d, "/policy/events").len(), accepted);
    assert!(has_component(&d, "/policy/history", "TextDocument:text"));
    assert_eq!(rows(&d, "/policy/history"), 1 + accepted as i64);
    assert!(has_component(&d, "/result/success", "Scalars:scalars"));
    assert!(has_component(&d, "/result/metric", "Scalars:scalars"));
    let summary = texts(&d, "/result/summary");
    assert_eq!(summary.len(), 1);
    assert!(summary[0].1.contains("precision"), "{summary:?}");
    assert_eq!(
        texts(&d, "/env/events").len(),
        rollouts[0]["env_events"].as_array().unwrap().len()
    );
}
