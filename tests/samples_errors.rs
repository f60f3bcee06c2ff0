//! Bad input for the samples stage: unlabeled data, unknown events in decisive ranges, corrupt video.

mod samples_support;

use samples_support::*;
use unimem::dataset::Dataset;
use unimem::samples::{plan_at, Loader, SampleIndex, SamplesConfig};

#[test]
fn unlabeled_dataset_names_unimem_label() {
    let cfg = config("TapScoopPour");
    let ds = Dataset::open(&root().join("data-samples/xarm_tapscooppour_v21")).unwrap();
    let e = format!("{:#}", SampleIndex::load(&ds, &cfg).unwrap_err());
    assert!(
        e.contains("not labeled") && e.contains("unimem label"),
        "{e}"
    );
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_unimem"))
        .args([
            "samples",
            "--task",
            "TapScoopPour",
            "--dataset",
            "data-samples/xarm_tapscooppour_v21",
        ])
        .current_dir(root())
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("unimem label"));
}

#[test]
fn decisive_range_with_unknown_event_fails_at_load_with_its_line() {
    let tmp = tempfile::tempdir().unwrap();
    let p = tmp.path().join("bad.yaml");
    std::fs::write(&p, "task: TapScoopPour\nnum_frames: 4\ndecisive:\n  - {after: scoop, frames: 10}\n  - {after: scooop, offset: 2, frames: 10}\n").unwrap();
    let e = unimem::cli::samples::resolve_config(None, Some(&p), Some(&root().join("tasks")))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("bad.yaml:5:") && e.contains("scooop") && e.contains("scoop"),
        "{e}"
    );
    // Unknown keys and bad values are load errors too.
    let e = SamplesConfig::parse("num_frame: 4\n", &p)
        .unwrap_err()
        .to_string();
    assert!(e.contains("num_frame"), "{e}");
    let e = SamplesConfig::parse("text_dropout: 1.5\n", &p)
        .unwrap_err()
        .to_string();
    assert!(e.contains(":1:") && e.contains("probability"), "{e}");
}

#[test]
fn every_shipped_config_loads_against_its_task() {
    // (config, K = num_frames, the events its decisive ranges follow): one per paper task
    let want: [(&str, usize, &[&str]); 9] = [
        ("BeanScoop", 4, &["pour"]),
        ("HammerMeasure", 4, &[]),
        ("OccludedTap", 3, &["retract"]),
        ("PlateRecall", 3, &[]),
        ("TableClean", 4, &[]),
        ("TapScoopPour", 4, &["scoop"]),
        ("UpDown", 3, &[]),
        ("UpDown3Times", 3, &["place"]),
        ("UpDownSpatial", 3, &[]),
    ];
    let stems = |dir: &str| {
        let mut v: Vec<String> = std::fs::read_dir(root().join(dir))
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.extension().is_some_and(|x| x == "yaml"))
            .map(|p| p.file_stem().unwrap().to_str().unwrap().to_string())
            .collect();
        v.sort();
        v
    };
    let names: Vec<String> = want.iter().map(|w| w.0.to_string()).collect();
    assert_eq!(stems("configs/samples"), names);
    assert_eq!(stems("tasks"), names, "one sample config per task");
    for (name, k, after) in want {
        let p = root().join("configs/samples").join(format!("{name}.yaml"));
        let c = unimem::cli::samples::resolve_config(None, Some(&p), Some(&root().join("tasks")))
            .unwrap_or_else(|e| panic!("{name}: {e:#}"));
        assert_eq!(c.task.as_deref(), Some(name));
        assert_eq!(c.num_frames, k, "{name}");
        let got: Vec<&str> = c.decisive.iter().map(|d| d.after.as_str()).collect();
        assert_eq!(got, after, "{name}");
    }
}

fn corrupt_copy() -> (tempfile::TempDir, std::path::PathBuf) {
    let tmp = tempfile::tempdir().unwrap();
    let dst = tmp.path().join("ds");
    copy(xarm(), &dst);
    let ds = Dataset::open(&dst).unwrap();
    let seg = &ds.meta.episodes[0].videos["observation.images.exterior"];
    let p = dst.join(&seg.path);
    let mut bytes = std::fs::read(&p).unwrap();
    // Garble the middle of the sample data (mdat), leaving the container index intact.
    let mdat = bytes.windows(4).position(|w| w == b"mdat").unwrap();
    let (a, b) = (mdat + 8, bytes.len());
    let from = a + (b - a) / 3;
    for (i, x) in bytes[from..from + (b - a) / 3].iter_mut().enumerate() {
        *x = (i as u8).wrapping_mul(151) ^ 0x5a;
    }
    std::fs::write(&p, bytes).unwrap();
    (tmp, dst)
}

fn copy(src: &std::path::Path, dst: &std::path::Path) {
    std::fs::create_dir_all(dst).unwrap();
    for e in std::fs::read_dir(src).unwrap() {
        let e = e.unwrap();
        let to = dst.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy(&e.path(), &to);
        } else {
            std::fs::copy(e.path(), &to).unwrap();
        }
    }
}

#[test]
fn corrupt_frames_fail_with_episode_and_timestamp_or_are_counted() {
    let (_tmp, dst) = corrupt_copy();
    let mut cfg = config("TapScoopPour");
    cfg.mode = unimem::samples::Mode::NoMemory;
    let idx = index(&dst, &cfg);
    let n = idx.episodes[0].len;
    let plans: Vec<_> = (0..n)
        .step_by(3)
        .map(|t| plan_at(&idx, &cfg, 0, t, 0))
        .collect();
    let strict = Loader::new(idx.clone(), cfg.clone(), 1, false).unwrap();
    let e = format!("{:#}", strict.load(plans.clone()).unwrap_err());
    assert!(
        e.contains("episode 0") && e.contains("timestamp") && e.contains("--skip-bad-frames"),
        "{e}"
    );
    let lenient = Loader::new(idx, cfg, 1, true).unwrap();
    let b = lenient.load(plans).unwrap();
    assert!(b.skipped_frames > 0, "bad frames are counted");
    assert!(
        b.skipped_frames < b.plans.len() * 2,
        "good frames still decode"
    );
}
