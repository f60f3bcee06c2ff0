//! A tiny-cpu bundle trained on the labeled xArm sample, shared by the runtime tests.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

#[path = "../common/mod.rs"]
mod common;
#[path = "../samples_support/mod.rs"]
mod samples_support;

pub use samples_support::xarm;

struct Trained {
    _dir: tempfile::TempDir,
    bundle: PathBuf,
}

/// Trains configs/tiny-cpu.yaml for 400 steps and exports it (once per test binary).
pub fn bundle() -> &'static Path {
    static B: OnceLock<Trained> = OnceLock::new();
    &B.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
        let text = std::fs::read_to_string(root.join("configs/tiny-cpu.yaml")).unwrap();
        let mut v: serde_yaml::Value = serde_yaml::from_str(&text).unwrap();
        let run = dir.path().join("run");
        v["run_dir"] = run.display().to_string().into();
        v["datasets"][0]["path"] = xarm().display().to_string().into();
        v["model"]["tokenizer"] = common::fixtures()
            .join("tokenizers/sentencepiece-bpe-32k.tokenizer.json")
            .display()
            .to_string()
            .into();
        v["steps"] = 400.into();
        v["optim"]["decay_steps"] = 400.into();
        v["eval"]["interval"] = 0.into();
        v["eval"]["train_episodes"] = 0.into();
        let text = serde_yaml::to_string(&v).unwrap();
        let p = dir.path().join("tiny.yaml");
        std::fs::write(&p, &text).unwrap();
        let res = unimem::train::TrainConfig::parse(&text, &p).unwrap();
        unimem::train::train(
            res,
            &unimem::train::TrainOptions {
                quiet: true,
                ..Default::default()
            },
        )
        .unwrap();
        let bundle = dir.path().join("bundle");
        unimem::train::export(&run, &bundle, false).unwrap();
        Trained { _dir: dir, bundle }
    })
    .bundle
}

/// Frames and states of episode `ep` of the labeled xArm sample, through the replay source.
pub fn replay(ep: usize) -> unimem::runtime::source::ReplaySource {
    unimem::runtime::source::ReplaySource::open(xarm(), ep, None).unwrap()
}
