//! Engine-only throughput: TapScoopPour on 1000 synthetic 1200-frame episodes (20 fps), one
//! thread, no parquet. `cargo bench --bench label_engine`. Prints episodes/s and frames/s.
// A measuring program: its report is its stdout (the lint guards the commands' closed-pipe handling).
#![allow(clippy::print_stdout)]

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

use unimem::label::{label_episode, LabelOptions, RawColumn, RawEpisode};

fn ramp(n: usize, keys: &[(usize, f64)]) -> Vec<f64> {
    (0..n)
        .map(|t| {
            if t <= keys[0].0 {
                return keys[0].1;
            }
            for w in keys.windows(2) {
                if t <= w[1].0 {
                    return w[0].1
                        + (w[1].1 - w[0].1) * (t - w[0].0) as f64 / (w[1].0 - w[0].0) as f64;
                }
            }
            keys[keys.len() - 1].1
        })
        .collect()
}

fn episode(ep: usize, n: usize) -> RawEpisode {
    let s = ep % 50; // shift the timeline per episode
    let mut h = vec![0.0; n];
    h[100 + s] = 1.0;
    let grip = ramp(
        n,
        &[
            (0, 0.01),
            (200 + s, 0.01),
            (215 + s, 0.8),
            (900 + s, 0.8),
            (915 + s, 0.01),
        ],
    );
    let z = ramp(
        n,
        &[
            (290 + s, 300.0),
            (300 + s, 230.0),
            (420 + s, 230.0),
            (430 + s, 300.0),
        ],
    );
    let pitch = ramp(n, &[(320 + s, 0.0), (420 + s, 100.0)]);
    let roll = ramp(n, &[(600 + s, 180.0), (650 + s, 100.0), (700 + s, 180.0)]);
    let mut state = Vec::with_capacity(n * 6);
    for f in 0..n {
        state.extend([400.0, 0.0, z[f], roll[f], pitch[f], 0.0]);
    }
    let mut columns = BTreeMap::new();
    columns.insert(
        "observation.state".to_string(),
        RawColumn {
            dim: 6,
            values: state,
        },
    );
    columns.insert(
        "observation.gripper_position".to_string(),
        RawColumn {
            dim: 1,
            values: grip,
        },
    );
    columns.insert(
        "observation.human_event".to_string(),
        RawColumn { dim: 1, values: h },
    );
    RawEpisode {
        episode_index: ep as i64,
        fps: 20.0,
        len: n,
        columns,
    }
}

fn main() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let task = unimem::label::load_task(&root.join("tasks"), "TapScoopPour").unwrap();
    let lab = unimem::label::load_labeler(&root.join("labelers"), "xarm_samples").unwrap();
    let (eps, n) = (1000, 1200);
    let data: Vec<RawEpisode> = (0..eps).map(|e| episode(e, n)).collect();
    let need = task.signal_names();
    let t0 = Instant::now();
    let mut sigs = Vec::new();
    for ep in &data {
        sigs.push(lab.extract(ep, Some(&need)).unwrap());
    }
    println!(
        "signal extraction alone: {:.3} s",
        t0.elapsed().as_secs_f64()
    );
    let t0 = Instant::now();
    for s in &sigs {
        unimem::label::label_signals(&task, s, &LabelOptions::default()).unwrap();
    }
    println!("rules alone: {:.3} s", t0.elapsed().as_secs_f64());
    for diag in [false, true] {
        let opts = LabelOptions { diagnostics: diag };
        let t0 = Instant::now();
        let mut found = 0;
        let mut chars = 0usize;
        for ep in &data {
            let r = label_episode(&task, &lab, ep, &opts).unwrap();
            found += r.events.len();
            chars += r.history.values.iter().map(|s| s.len()).sum::<usize>();
        }
        let dt = t0.elapsed().as_secs_f64();
        assert_eq!(found, eps * 5);
        println!(
            "diagnostics={diag}: {eps} episodes x {n} frames in {dt:.3} s = {:.0} episodes/s, {:.1} M frames/s (1 thread; {chars} history chars)",
            eps as f64 / dt,
            (eps * n) as f64 / dt / 1e6
        );
    }
}
