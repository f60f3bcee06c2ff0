//! Helpers for the verify tests: labeled copies of the data-samples, the rerun CLI of the
//! crate's version, and a JSON dump of an .rrd through the rerun-sdk Python reader.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::Value;
use unimem::dataset::Dataset;
use unimem::label::{self, run};

pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Labels `data-samples/<sample>` with `task` into `dir/<sample>` (what `unimem label` writes).
pub fn labeled(dir: &Path, sample: &str, task: &str) -> PathBuf {
    let ds = Dataset::open(&repo().join("data-samples").join(sample)).unwrap();
    let t = label::load_task(&repo().join("tasks"), task).unwrap();
    let labelers = label::load_labelers(&repo().join("labelers")).unwrap();
    let l = label::detect_labeler(&labelers, &run::feature_names(&ds), Some(&t))
        .unwrap()
        .clone();
    let out = dir.join(sample);
    let opts = run::LabelRunOptions {
        out: Some(out.clone()),
        ..Default::default()
    };
    run::label_dataset(&ds, &t, &l, &opts, &|| {}).unwrap();
    out
}

const INSTALL: &str = "python3 -m venv .venv && .venv/bin/pip install rerun-sdk==0.36.3 && .venv/bin/rerun analytics disable";

/// `$UNIMEM_RERUN`, else `<crate>/.venv/bin/rerun`. Fails loudly when absent.
pub fn rerun_cli() -> PathBuf {
    let p = std::env::var_os("UNIMEM_RERUN")
        .map(PathBuf::from)
        .unwrap_or_else(|| repo().join(".venv/bin/rerun"));
    assert!(
        p.is_file(),
        "the rerun CLI 0.36.3 is needed at {} (or set UNIMEM_RERUN): run in the crate root:\n  {INSTALL}",
        p.display()
    );
    p
}

/// The Python beside the rerun CLI (same venv).
pub fn python() -> PathBuf {
    let p = rerun_cli().with_file_name("python");
    assert!(
        p.is_file(),
        "no python beside {} (the rerun-sdk venv): {INSTALL}",
        rerun_cli().display()
    );
    p
}

/// `rerun rrd verify FILE` must accept the file.
pub fn rrd_verify(file: &Path) {
    let out = Command::new(rerun_cli())
        .args(["rrd", "verify"])
        .arg(file)
        .output()
        .unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        out.status.success() && text.contains("verified without error"),
        "rerun rrd verify {} failed:\n{text}",
        file.display()
    );
}

/// `rerun rrd print -vvv FILE`: every chunk with its ids and values, as text.
pub fn rrd_print(file: &Path) -> String {
    let out = Command::new(rerun_cli())
        .args(["rrd", "print", "-vvv"])
        .arg(file)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "rerun rrd print {} failed: {}",
        file.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

/// The .rrd as `{"entities": {path: {components, rows, static, texts, frames}}, "blueprints": n}`.
pub fn dump(file: &Path) -> Value {
    let out = Command::new(python())
        .arg(repo().join("tests/verify_support/dump_rrd.py"))
        .arg(file)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "dump_rrd.py failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

pub fn entity<'a>(d: &'a Value, path: &str) -> Option<&'a Value> {
    d["entities"].get(path)
}

pub fn has_component(d: &Value, path: &str, comp: &str) -> bool {
    entity(d, path)
        .and_then(|e| e["components"].as_array())
        .is_some_and(|c| c.iter().any(|x| x == comp))
}

pub fn texts(d: &Value, path: &str) -> Vec<(Option<i64>, String)> {
    entity(d, path)
        .and_then(|e| e["texts"].as_array())
        .map(|t| {
            t.iter()
                .map(|x| (x[0].as_i64(), x[1].as_str().unwrap_or("").to_string()))
                .collect()
        })
        .unwrap_or_default()
}
