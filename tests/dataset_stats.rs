//! Stats equal numpy's (1e-6 relative) and lerobot's own per-episode stats.

mod common;

use std::process::Command;

use common::{json, lerobot_fixture, python};
use unimem::dataset::{stats, Dataset};

#[test]
fn episode_stats_match_lerobots_episodes_stats_jsonl() {
    let root = lerobot_fixture("v21_xarm");
    let ds = Dataset::open(&root).unwrap();
    let text = std::fs::read_to_string(root.join("meta/episodes_stats.jsonl")).unwrap();
    for line in text.lines() {
        let want: serde_json::Value = serde_json::from_str(line).unwrap();
        let e = want["episode_index"].as_u64().unwrap() as usize;
        let ep = ds.read_episode(e).unwrap();
        let feats = ds.numeric_features();
        let got = stats::episode_stats(&ep, &feats).unwrap();
        for f in &feats {
            let w = &want["stats"][f];
            let g = &got[f];
            assert_eq!(w["count"], serde_json::json!([g.count]), "{f}");
            for (k, gv) in [
                ("min", &g.min),
                ("max", &g.max),
                ("mean", &g.mean),
                ("std", &g.std),
            ] {
                let wv: Vec<f64> = w[k]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|x| x.as_f64().unwrap())
                    .collect();
                for (d, (a, b)) in gv.iter().zip(&wv).enumerate() {
                    // lerobot reduces float32 arrays in float32: allow float32 rounding.
                    assert!(
                        (a - b).abs() <= 2e-6 * b.abs().max(1.0),
                        "episode {e} {f}.{k}[{d}]: {a} vs lerobot {b}"
                    );
                }
            }
        }
    }
}

#[test]
fn quantiles_follow_numpy_linear_interpolation() {
    let s = [1.0, 2.0, 3.0, 4.0, 10.0];
    assert_eq!(stats::quantile_sorted(&s, 0.5), 3.0);
    assert!((stats::quantile_sorted(&s, 0.9) - 7.6).abs() < 1e-12);
    assert_eq!(stats::quantile_sorted(&s, 0.0), 1.0);
    assert_eq!(stats::quantile_sorted(&[5.0], 0.99), 5.0);
    assert!(stats::quantile_sorted(&[], 0.5).is_nan());
}

fn cli_stats_match_numpy(name: &str) {
    let tmp = tempfile::tempdir().unwrap();
    let root = lerobot_fixture(name);
    let o = Command::new(env!("CARGO_BIN_EXE_unimem"))
        .args(["stats", "--quiet", "--dataset"])
        .arg(&root)
        .arg("--out")
        .arg(tmp.path())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let norm = json(&tmp.path().join("norm_stats.json"));
    assert_eq!(
        norm["norm_stats"]["state"]["q01"].as_array().unwrap().len(),
        json(&tmp.path().join("stats.json"))["observation.state"]["min"]
            .as_array()
            .unwrap()
            .len()
    );
    let chk = Command::new(python())
        .arg(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/py/stats_numpy.py"
        ))
        .arg(&root)
        .arg(tmp.path().join("stats.json"))
        .output()
        .unwrap();
    assert!(
        chk.status.success(),
        "{}{}",
        String::from_utf8_lossy(&chk.stdout),
        String::from_utf8_lossy(&chk.stderr)
    );
}

#[test]
fn stats_match_numpy_v21() {
    cli_stats_match_numpy("v21_xarm");
}

#[test]
fn stats_match_numpy_v30() {
    cli_stats_match_numpy("v30_panda");
}
