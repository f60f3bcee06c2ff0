//! `unimem sim table` end to end on a tiny config: 1 task (UpDown) × 2 modes (full, no_memory),
//! 2 scripted demos at 64 px, 4 training steps of the tiny preset, 1 eval episode of 10 steps.
//! Every stage runs as a subprocess of the binary; the cells, results.md and the PNG appear;
//! a second run skips every stage; the same table with `--jobs 2` runs both cells at once and
//! writes the same cells and DONE.json files; an eval seed that is a demo seed and failing
//! stages (one, and two at once) are clear errors. Skipped (with a message) where sim/.venv is
//! missing.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Instant, SystemTime};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The sim venv's Python: `$UNIMEM_SIM_PYTHON`, else `sim/.venv/bin/python`.
fn sim_python() -> PathBuf {
    std::env::var_os("UNIMEM_SIM_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| root().join("sim/.venv/bin/python"))
}

/// `unimem sim --python PY table ARGS` (the table passes --python on to its sim stages).
fn table(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_unimem"))
        .arg("sim")
        .arg("--python")
        .arg(sim_python())
        .arg("table")
        .args(args)
        .current_dir(root())
        .output()
        .unwrap()
}

/// Runs the table, which must succeed and print `summary` (its "N cell(s); …" line).
fn table_ok(args: &[&str], summary: &str) -> Output {
    let o = table(args);
    assert!(o.status.success(), "{}", text(&o));
    assert!(
        String::from_utf8_lossy(&o.stdout).contains(summary),
        "{}",
        text(&o)
    );
    o
}

fn text(o: &Output) -> String {
    format!(
        "status {}\n--- stdout\n{}\n--- stderr\n{}",
        o.status,
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

fn config(out: &Path, results: &Path, eval_seed: i64, extra_mode: &str) -> String {
    format!(
        r#"out_dir: {out}
results: {results}
tasks: [UpDown]
modes:
  full: {{}}
  no_memory: {{samples: {{mode: no_memory}}, model: {{video: null}}}}
{extra_mode}demos: {{episodes: 2, seed: 7, camera_size: 64}}
train: tests/fixtures/sim-table/train-tiny.yaml
eval: {{episodes: 1, seed: {eval_seed}, camera_size: 64, execution_horizon: 5, rerun_episodes: 1, max_steps: 10}}
quick: {{tasks: [UpDown], modes: [full], episodes: 1}}
"#,
        out = out.display(),
        results = results.display()
    )
}

/// Every DONE.json under `out` with its modification time.
fn done_files(out: &Path) -> Vec<(PathBuf, SystemTime)> {
    let mut v = Vec::new();
    for stage in std::fs::read_dir(out).unwrap() {
        let stage = stage.unwrap().path();
        if !stage.is_dir() {
            continue;
        }
        for f in std::fs::read_dir(&stage).unwrap() {
            let d = f.unwrap().path().join("DONE.json");
            if d.exists() {
                let t = std::fs::metadata(&d).unwrap().modified().unwrap();
                v.push((d, t));
            }
        }
    }
    v.sort();
    v
}

/// A cell file or DONE.json without what differs between two runs of one table: durations,
/// start times and the out folder (written as `OUT/`).
fn normalized(p: &Path, out: &Path) -> serde_json::Value {
    fn strip(v: &mut serde_json::Value) {
        match v {
            serde_json::Value::Object(m) => {
                for k in [
                    "stage_seconds",
                    "train_wall_s",
                    "started_unix_s",
                    "duration_s",
                ] {
                    m.remove(k);
                }
                m.values_mut().for_each(strip);
            }
            serde_json::Value::Array(a) => a.iter_mut().for_each(strip),
            _ => {}
        }
    }
    let text = std::fs::read_to_string(p)
        .unwrap_or_else(|e| panic!("{}: {e}", p.display()))
        .replace(&format!("{}/", out.display()), "OUT/");
    let mut v = serde_json::from_str(&text).unwrap();
    strip(&mut v);
    v
}

fn json(p: &Path) -> serde_json::Value {
    serde_json::from_str(
        &std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display())),
    )
    .unwrap()
}

#[test]
fn the_table_runs_every_stage_then_skips_them_all() {
    let py = sim_python();
    if !py.exists() {
        eprintln!(
            "skipped: {} missing (run ./setup.sh, which creates sim/.venv)",
            py.display()
        );
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let results = dir.path().join("results/table");
    let cfg = dir.path().join("table.yaml");
    std::fs::write(&cfg, config(&out, &results, 500_000, "")).unwrap();
    let cfg_s = cfg.to_str().unwrap();

    // the first run does everything
    let t0 = Instant::now();
    let o = table_ok(&["--config", cfg_s], "2 cell(s); 8 stage(s) run, 0 cached");
    let first = t0.elapsed();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(stderr.contains("[UpDown] demos UpDown-"), "{stderr}");
    assert!(stderr.contains("cell UpDown-full: finished in"), "{stderr}");
    assert!(
        stderr.contains(", ETA "),
        "an ETA after the first cell: {stderr}"
    );

    for mode in ["full", "no_memory"] {
        let c = json(&out.join(format!("cells/UpDown-{mode}.json")));
        assert_eq!(c["task"], "UpDown");
        assert_eq!(c["mode"], mode);
        assert_eq!(c["n"], 1);
        assert_eq!(c["eval_seed"], 500_000);
        assert_eq!(c["demo_episodes"], 2);
        assert_eq!(c["train_steps"], 4);
        assert_eq!(c["event_tolerance"], 2);
        assert_eq!(c["interval"]["trials"], 1);
        assert_eq!(c["interval"]["basis"], "success");
        let lo = c["interval"]["lo"].as_f64().unwrap();
        let hi = c["interval"]["hi"].as_f64().unwrap();
        assert!((0.0..=hi).contains(&lo) && hi <= 1.0, "{c}");
        assert!(c["params"].as_u64().unwrap() > 10_000, "{c}");
        assert!(c["train_wall_s"].as_f64().unwrap() > 0.0, "{c}");
        assert_ne!(c["git_commit"], "");
        let bundle = PathBuf::from(c["bundle"].as_str().unwrap());
        assert!(bundle.join("manifest.json").exists(), "{c}");
        let report = json(Path::new(c["report"].as_str().unwrap()));
        assert_eq!(report["rollouts"][0]["seed"], 500_000);
        // events are also scored within the demos' label windows (UpDown: 25 back, 15 forward,
        // clipped at the episode ends)
        let w = c["event_window"].as_array().expect("a label window");
        let (b, f) = (w[0].as_u64().unwrap(), w[1].as_u64().unwrap());
        assert!((1..=25).contains(&b) && (1..=15).contains(&f), "{c}");
        assert_eq!(report["event_window"], c["event_window"]);
        assert_eq!(report["rollouts"][0]["steps"], 10);
        let rerun = c["rerun"].as_array().unwrap();
        assert_eq!(rerun.len(), 1, "{c}");
        assert!(Path::new(rerun[0].as_str().unwrap()).exists(), "{c}");
        // each stage folder is <task>-<mode>-<key12> and finished with a DONE.json
        for (stage, folder) in c["stages"].as_object().unwrap() {
            let f = PathBuf::from(folder.as_str().unwrap());
            assert!(f.join("DONE.json").exists(), "{stage}: {}", f.display());
            let name = f.file_name().unwrap().to_str().unwrap().to_string();
            let key = name.rsplit('-').next().unwrap();
            assert_eq!(key.len(), 12, "{name}");
            assert!(key.chars().all(|ch| ch.is_ascii_hexdigit()), "{name}");
        }
    }
    // the mode's overrides reached the generated train config
    let nm = json(&out.join("cells/UpDown-no_memory.json"));
    let train_dir = PathBuf::from(nm["stages"]["train"].as_str().unwrap());
    let gen: serde_json::Value =
        serde_norway::from_str(&std::fs::read_to_string(train_dir.join("config.yaml")).unwrap())
            .unwrap();
    assert_eq!(gen["samples"]["mode"], "no_memory");
    assert_eq!(gen["model"]["video"], serde_json::Value::Null);
    assert_eq!(gen["task"], "UpDown");
    assert!(gen["samples"]["from"]
        .as_str()
        .unwrap()
        .ends_with("configs/samples/UpDown.yaml"));
    // every stage logged into OUT/logs
    let logs: Vec<_> = std::fs::read_dir(out.join("logs")).unwrap().collect();
    assert_eq!(logs.len(), 8, "{logs:?}");

    let md_path = dir.path().join("results/table.md");
    let md = std::fs::read_to_string(&md_path).unwrap();
    assert!(md.contains("| task | full | no_memory |"), "{md}");
    assert!(md.contains("| UpDown | "), "{md}");
    assert!(md.contains(" % ["), "{md}");
    assert!(md.contains("Events within the label window ("), "{md}");
    assert!(
        md.contains("- Command: `unimem sim --python ")
            && md.contains(&format!(" table --config {cfg_s}`\n")),
        "{md}"
    );
    let png = std::fs::read(dir.path().join("results/table.png")).unwrap();
    assert!(png.starts_with(b"\x89PNG"));

    // the same table with two chains at once: both cells train at the same time, and the cells,
    // DONE.json files and the results' tables are those of the run with one
    let out2 = dir.path().join("out-jobs2");
    let results2 = dir.path().join("results/table-jobs2");
    let cfg2 = dir.path().join("table-jobs2.yaml");
    std::fs::write(&cfg2, config(&out2, &results2, 500_000, "")).unwrap();
    let t2 = Instant::now();
    let o = table_ok(
        &["--config", cfg2.to_str().unwrap(), "--jobs", "2"],
        "2 cell(s); 8 stage(s) run, 0 cached",
    );
    let parallel = t2.elapsed();
    let stderr2 = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(
        stderr2.contains("up to 2 stage chains at once"),
        "{stderr2}"
    );
    let line = |what: &str, f: &dyn Fn(&str) -> bool| {
        stderr2
            .lines()
            .position(f)
            .unwrap_or_else(|| panic!("no line {what}: {stderr2}"))
    };
    let label_done = line("label done", &|l| {
        l.starts_with("[UpDown] label ") && l.contains(": done in")
    });
    let first_cell_done = line("cell finished", &|l| {
        l.contains(" cell UpDown-") && l.contains(": finished in")
    });
    for cell in ["[1/2 UpDown-full] train ", "[2/2 UpDown-no_memory] train "] {
        let start = line(cell, &|l| {
            l.starts_with(cell) && l.contains(": start (log ")
        });
        assert!(
            label_done < start && start < first_cell_done,
            "the cells start training after the labels and both before either finishes: {stderr2}"
        );
    }
    for mode in ["full", "no_memory"] {
        let name = format!("cells/UpDown-{mode}.json");
        assert_eq!(
            normalized(&out2.join(&name), &out2),
            normalized(&out.join(&name), &out),
            "{name}"
        );
    }
    let dones = |o: &Path| -> Vec<PathBuf> {
        done_files(o)
            .into_iter()
            .map(|(p, _)| p.strip_prefix(o).unwrap().to_path_buf())
            .collect()
    };
    assert_eq!(dones(&out2), dones(&out));
    for d in dones(&out) {
        assert_eq!(
            normalized(&out2.join(&d), &out2),
            normalized(&out.join(&d), &out),
            "{}",
            d.display()
        );
    }
    let md2 = std::fs::read_to_string(dir.path().join("results/table-jobs2.md")).unwrap();
    let tables = |md: &str| md.split("\nPer cell:").next().unwrap().to_string();
    assert_eq!(tables(&md2), tables(&md));
    assert!(
        !md2.contains("--jobs"),
        "the results do not depend on --jobs: {md2}"
    );
    eprintln!("table with --jobs 1: {first:?}; with --jobs 2: {parallel:?}");

    // the second run skips every stage
    let before = done_files(&out);
    assert_eq!(before.len(), 8, "{before:?}");
    let t1 = Instant::now();
    table_ok(&["--config", cfg_s], "2 cell(s); 0 stage(s) run, 8 cached");
    let second = t1.elapsed();
    assert_eq!(done_files(&out), before, "a cached stage was rewritten");
    assert!(
        second.as_secs_f64() < 15.0 && second < first / 3,
        "re-run took {second:?} (first {first:?})"
    );

    // a training run without DONE.json resumes from its newest checkpoint (step 2 of 4); one
    // whose last checkpoint is the final step only gets its DONE.json; nothing else reruns
    let full = json(&out.join("cells/UpDown-full.json"));
    let train_full = PathBuf::from(full["stages"]["train"].as_str().unwrap());
    std::fs::remove_file(train_full.join("DONE.json")).unwrap();
    std::fs::remove_dir_all(train_full.join("run/checkpoints/step_00000004")).unwrap();
    assert!(train_full.join("run/checkpoints/step_00000002").is_dir());
    let o = table_ok(&["--config", cfg_s], "2 cell(s); 1 stage(s) run, 7 cached");
    assert!(
        String::from_utf8_lossy(&o.stderr).contains(": resume (log "),
        "{}",
        text(&o)
    );
    assert!(train_full.join("run/checkpoints/step_00000004").is_dir());
    let log = std::fs::read_to_string(out.join("logs").join(format!(
        "train-{}.log",
        train_full.file_name().unwrap().to_str().unwrap()
    )))
    .unwrap();
    assert!(log.contains("train --resume "), "{log}");
    assert_eq!(
        json(&train_full.join("DONE.json"))["outputs"]["train_steps"],
        4
    );
    std::fs::remove_file(train_full.join("DONE.json")).unwrap();
    let o = table(&["--config", cfg_s]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(
        String::from_utf8_lossy(&o.stderr).contains(": finish (log "),
        "{}",
        text(&o)
    );
    assert_eq!(
        log,
        {
            let name = train_full.file_name().unwrap().to_str().unwrap();
            std::fs::read_to_string(out.join("logs").join(format!("train-{name}.log"))).unwrap()
        },
        "a finished run is not trained again"
    );

    // --dry-run shows every stage done; --report-only redraws from the cells alone
    let o = table(&["--config", cfg_s, "--dry-run"]);
    assert!(o.status.success(), "{}", text(&o));
    let plan = String::from_utf8_lossy(&o.stdout);
    assert_eq!(plan.matches(" done    ").count(), 8, "{plan}");
    let md = std::fs::read_to_string(&md_path).unwrap();
    std::fs::remove_file(&md_path).unwrap();
    let o = table(&["--config", cfg_s, "--report-only"]);
    assert!(o.status.success(), "{}", text(&o));
    assert_eq!(std::fs::read_to_string(&md_path).unwrap(), md);

    // each cell keeps its deploy report beside it, and its key
    let full = json(&out.join("cells/UpDown-full.json"));
    assert_eq!(
        Path::new(full["report"].as_str().unwrap()),
        out.join("cells/UpDown-full.report.json")
    );
    assert_eq!(full["eval_key"].as_str().unwrap().len(), 64, "{full}");

    // another machine: the same config with the cell files (committed) but none of the stage
    // folders runs nothing, not even the demos, and draws the same table
    let out3 = dir.path().join("out-elsewhere");
    let cfg3 = dir.path().join("table-elsewhere.yaml");
    let results3 = dir.path().join("results/table-elsewhere");
    std::fs::write(
        &cfg3,
        format!(
            "cells: {}\n{}",
            out.join("cells").display(),
            config(&out3, &results3, 500_000, "")
        ),
    )
    .unwrap();
    let o = table_ok(
        &["--config", cfg3.to_str().unwrap()],
        "0 cell(s) and 2 finished elsewhere; 0 stage(s) run, 0 cached",
    );
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("cell UpDown-full: finished elsewhere"),
        "{}",
        text(&o)
    );
    assert!(!out3.join("demos").exists(), "{}", text(&o));
    let md3 = std::fs::read_to_string(dir.path().join("results/table-elsewhere.md")).unwrap();
    assert_eq!(tables(&md3), tables(&md));
    // a cell file made with other settings is not shown, and named under the table
    let nm_path = out.join("cells/UpDown-no_memory.json");
    let nm_text = std::fs::read_to_string(&nm_path).unwrap();
    let mut v: serde_json::Value = serde_json::from_str(&nm_text).unwrap();
    v["eval_key"] = "0".repeat(64).into();
    std::fs::write(&nm_path, v.to_string()).unwrap();
    let o = table(&["--config", cfg3.to_str().unwrap(), "--report-only"]);
    assert!(o.status.success(), "{}", text(&o));
    let md3 = std::fs::read_to_string(dir.path().join("results/table-elsewhere.md")).unwrap();
    assert!(
        md3.contains("| UpDown | ") && md3.contains(" | — |"),
        "{md3}"
    );
    assert!(
        md3.contains("Not shown, made with other settings")
            && md3.contains("UpDown-no_memory.json"),
        "{md3}"
    );
    std::fs::write(&nm_path, nm_text).unwrap();

    // an eval seed that is a demo's env seed is refused before anything runs
    let demos = json(&out.join("cells/UpDown-full.json"))["stages"]["demos"]
        .as_str()
        .unwrap()
        .to_string();
    let sims =
        std::fs::read_to_string(Path::new(&demos).join("dataset/sim_episodes.jsonl")).unwrap();
    let seed = json_line_seed(sims.lines().next().unwrap());
    let clash = dir.path().join("clash.yaml");
    std::fs::write(&clash, config(&out, &results, seed, "")).unwrap();
    let o = table(&["--config", clash.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("key `eval.seed`, task UpDown: eval seeds")
            && err.contains("include 1 env seed(s) of the training demos"),
        "{err}"
    );

    // a failing stage stops the run with its log's tail and path
    let broken = dir.path().join("broken.yaml");
    std::fs::write(
        &broken,
        config(
            &out,
            &results,
            500_000,
            "  broken: {samples: {mode: no_such_mode}}\n",
        ),
    )
    .unwrap();
    let o = table(&["--config", broken.to_str().unwrap(), "--mode", "broken"]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("error: stage train UpDown-broken-") && err.contains("last lines of "),
        "{err}"
    );
    assert!(
        err.contains("no_such_mode"),
        "the log tail names the cause: {err}"
    );

    // two chains failing at once: both errors, each with its log's tail; nothing after them
    std::fs::write(
        &broken,
        config(
            &out,
            &results,
            500_000,
            "  broken: {samples: {mode: no_such_mode}}\n  broken2: {samples: {mode: no_such_mode_2}}\n",
        ),
    )
    .unwrap();
    let o = table(&[
        "--config",
        broken.to_str().unwrap(),
        "--mode",
        "broken",
        "--mode",
        "broken2",
        "--jobs",
        "2",
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("error: 2 stage chains failed")
            && err.contains("[1/2 UpDown-broken]: stage train UpDown-broken-")
            && err.contains("[2/2 UpDown-broken2]: stage train UpDown-broken2-")
            && err.matches("last lines of ").count() == 2
            && err.contains("no_such_mode_2"),
        "{err}"
    );
    assert!(
        !err.contains(" export "),
        "no stage starts after a failure: {err}"
    );
}

fn json_line_seed(line: &str) -> i64 {
    let v: serde_json::Value = serde_json::from_str(line).unwrap();
    v["seed"].as_i64().unwrap()
}
