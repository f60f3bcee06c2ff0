//! Shared helpers for the samples tests: labeled copies of the bundled data-samples.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};

use unimem::dataset::Dataset;
use unimem::label::{self, run};
use unimem::samples::{SampleIndex, SamplesConfig};

pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Labels `data-samples/<src>` with `task` into `dst` (the library path of `unimem label`).
pub fn label_into(src: &str, task: &str, dst: &Path) {
    label_path(&root().join("data-samples").join(src), task, &[], dst)
}

/// Labels the dataset at `src` with `task`, its parameters overridden by `sets` (`--set`), into `dst`.
pub fn label_path(src: &Path, task: &str, sets: &[(&str, &str)], dst: &Path) {
    let ds = Dataset::open(src).unwrap();
    let mut t = label::load_task(&root().join("tasks"), task).unwrap();
    if !sets.is_empty() {
        let sets: Vec<(String, String)> = sets
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect();
        t = t.configure(None, &sets).unwrap();
    }
    let labs = label::load_labelers(&root().join("labelers")).unwrap();
    let l = label::detect_labeler(&labs, &run::feature_names(&ds), Some(&t))
        .unwrap()
        .clone();
    let opts = run::LabelRunOptions {
        out: Some(dst.to_path_buf()),
        overwrite: true,
        ..Default::default()
    };
    run::label_dataset(&ds, &t, &l, &opts, &|| {}).unwrap();
}

struct Labeled {
    _dir: tempfile::TempDir,
    xarm: PathBuf,
    panda: PathBuf,
}

fn labeled() -> &'static Labeled {
    static L: OnceLock<Labeled> = OnceLock::new();
    L.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let xarm = dir.path().join("xarm");
        let panda = dir.path().join("panda");
        label_into("xarm_tapscooppour_v21", "TapScoopPour", &xarm);
        label_into("panda_sim_v30", "UpDown", &panda);
        Labeled {
            _dir: dir,
            xarm,
            panda,
        }
    })
}

/// The TapScoopPour-labeled xArm sample (v2.1, 2 AV1 cameras 96×72, 20 fps).
pub fn xarm() -> &'static Path {
    &labeled().xarm
}

/// The UpDown-labeled robosuite Panda sample (v3.0, 10 fps).
pub fn panda() -> &'static Path {
    &labeled().panda
}

pub fn config(task: &str) -> SamplesConfig {
    SamplesConfig::load(&root().join("configs/samples").join(format!("{task}.yaml"))).unwrap()
}

pub fn index(path: &Path, cfg: &SamplesConfig) -> Arc<SampleIndex> {
    Arc::new(SampleIndex::load(&Dataset::open(path).unwrap(), cfg).unwrap())
}
