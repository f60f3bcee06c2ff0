//! Synthetic episodes with known event frames, built from piecewise-linear keyframes.
#![allow(dead_code)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use unimem::label::{RawColumn, RawEpisode};

pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

pub fn task_path(name: &str) -> PathBuf {
    root().join("tasks").join(format!("{name}.yaml"))
}

pub fn labeler(name: &str) -> unimem::label::Labeler {
    unimem::label::load_labeler(&root().join("labelers"), name).unwrap()
}

pub fn task(name: &str) -> unimem::label::Task {
    unimem::label::Task::load(&task_path(name)).unwrap()
}

pub fn task_text(name: &str) -> String {
    std::fs::read_to_string(task_path(name)).unwrap()
}

pub fn parse_task(text: &str, name: &str) -> Result<unimem::label::Task, unimem::label::RuleError> {
    unimem::label::Task::parse(text, Path::new(&format!("tasks/{name}.yaml")))
}

/// Linear interpolation through `(frame, value)` keys; constant before the first and after the last.
pub fn ramp(n: usize, keys: &[(usize, f64)]) -> Vec<f64> {
    (0..n)
        .map(|t| {
            if t <= keys[0].0 {
                return keys[0].1;
            }
            for w in keys.windows(2) {
                let ((a, va), (b, vb)) = (w[0], w[1]);
                if t <= b {
                    return va + (vb - va) * (t - a) as f64 / (b - a) as f64;
                }
            }
            keys[keys.len() - 1].1
        })
        .collect()
}

/// Piecewise-constant: `value` from each key frame on.
pub fn steps(n: usize, init: f64, keys: &[(usize, f64)]) -> Vec<f64> {
    let mut v = vec![init; n];
    for &(f, x) in keys {
        for s in v.iter_mut().skip(f) {
            *s = x;
        }
    }
    v
}

/// A gripper that closes over `[c, c+15]` (0.01 → 0.8) and opens over `[o, o+15]`.
/// The close crossing of 0.25 is at c+5, the plateau (≥ 0.79) at c+15, the open crossing at o+11.
pub fn gripper(n: usize, cycles: &[(usize, usize)]) -> Vec<f64> {
    let mut keys = vec![(0, 0.01)];
    for &(c, o) in cycles {
        keys.extend([(c, 0.01), (c + 15, 0.8), (o, 0.8), (o + 15, 0.01)]);
    }
    ramp(n, &keys)
}

pub fn col(dim: usize, rows: &[Vec<f64>]) -> RawColumn {
    let n = rows[0].len();
    let mut values = Vec::with_capacity(n * dim);
    for f in 0..n {
        for r in rows {
            values.push(r[f]);
        }
    }
    RawColumn { dim, values }
}

/// An episode in the data-samples xArm layout (v2.1): state [x y z mm, r p y deg], gripper, flag.
pub struct Xarm {
    pub n: usize,
    pub x: Vec<f64>,
    pub y: Vec<f64>,
    pub z: Vec<f64>,
    pub roll: Vec<f64>,
    pub pitch: Vec<f64>,
    pub yaw: Vec<f64>,
    pub grip: Vec<f64>,
    pub human_event: Option<Vec<f64>>,
}

impl Xarm {
    pub fn new(n: usize) -> Xarm {
        Xarm {
            n,
            x: vec![400.0; n],
            y: vec![0.0; n],
            z: vec![300.0; n],
            roll: vec![180.0; n],
            pitch: vec![0.0; n],
            yaw: vec![0.0; n],
            grip: vec![0.01; n],
            human_event: None,
        }
    }

    pub fn episode(&self, index: i64) -> RawEpisode {
        let mut columns = BTreeMap::new();
        columns.insert(
            "observation.state".into(),
            col(
                6,
                &[
                    self.x.clone(),
                    self.y.clone(),
                    self.z.clone(),
                    self.roll.clone(),
                    self.pitch.clone(),
                    self.yaw.clone(),
                ],
            ),
        );
        columns.insert(
            "observation.gripper_position".into(),
            col(1, std::slice::from_ref(&self.grip)),
        );
        let act: Vec<Vec<f64>> = vec![vec![0.0; self.n]; 7];
        columns.insert("action".into(), col(7, &act));
        if let Some(h) = &self.human_event {
            columns.insert(
                "observation.human_event".into(),
                col(1, std::slice::from_ref(h)),
            );
        }
        RawEpisode {
            episode_index: index,
            fps: 20.0,
            len: self.n,
            columns,
        }
    }
}

/// An episode in the data-samples Panda layout (v3.0): state [eef xyz m, axis-angle, qpos ×2], action [7].
pub struct Panda {
    pub n: usize,
    /// metres
    pub x: Vec<f64>,
    pub y: Vec<f64>,
    pub z: Vec<f64>,
    pub dz: Vec<f64>,
    pub grip_cmd: Vec<f64>,
}

impl Panda {
    pub fn new(n: usize) -> Panda {
        Panda {
            n,
            x: vec![0.5; n],
            y: vec![0.0; n],
            z: vec![1.0; n],
            dz: vec![0.0; n],
            grip_cmd: vec![-1.0; n],
        }
    }

    pub fn episode(&self, index: i64) -> RawEpisode {
        let n = self.n;
        let mut columns = BTreeMap::new();
        let zero = vec![0.0; n];
        columns.insert(
            "observation.state".into(),
            col(
                8,
                &[
                    self.x.clone(),
                    self.y.clone(),
                    self.z.clone(),
                    vec![3.0; n],
                    zero.clone(),
                    zero.clone(),
                    vec![0.03; n],
                    vec![-0.03; n],
                ],
            ),
        );
        columns.insert(
            "action".into(),
            col(
                7,
                &[
                    zero.clone(),
                    zero.clone(),
                    self.dz.clone(),
                    zero.clone(),
                    zero.clone(),
                    zero.clone(),
                    self.grip_cmd.clone(),
                ],
            ),
        );
        RawEpisode {
            episode_index: index,
            fps: 10.0,
            len: n,
            columns,
        }
    }
}

/// Found trigger frames of `event`, in order.
pub fn triggers(r: &unimem::label::EpisodeLabels, event: &str) -> Vec<usize> {
    r.events
        .iter()
        .filter(|e| e.event == event)
        .map(|e| e.trigger)
        .collect()
}

/// Assert each `(event, true frames)` is detected within ±2 frames, occurrence by occurrence.
pub fn assert_within(r: &unimem::label::EpisodeLabels, truth: &[(&str, &[usize])]) {
    for (ev, frames) in truth {
        let got = triggers(r, ev);
        assert_eq!(
            got.len(),
            frames.len(),
            "event `{ev}`: found {got:?}, true {frames:?}; all events {:?}",
            r.events
        );
        for (g, t) in got.iter().zip(frames.iter()) {
            assert!(
                g.abs_diff(*t) <= 2,
                "event `{ev}`: found frame {g}, true frame {t} (more than ±2 off)"
            );
        }
    }
}

/// TapScoopPour at 20 fps, 1200 frames.
/// - tap flag at 100;
/// - gripper closes over [200, 215] → plateau (grab) at 215; opens over [900, 915] → crossing 911;
/// - z drops to 230 mm over [290, 300] and stays low until 420; roll 180°, yaw 0 (steady);
/// - pitch rises 1°/frame from 320: smooth(5)+diff is positive from 319, so the first 40-frame
///   window with ≥ 24 rising frames starts at 303 → scoop = 303 + 30 = 333;
/// - roll dips to 100° at 650 (pour), inside [scoop+150, scoop+450).
pub fn tapscooppour_episode() -> Xarm {
    let n = 1200;
    let mut e = Xarm::new(n);
    let mut h = vec![0.0; n];
    h[100] = 1.0;
    e.human_event = Some(h);
    e.grip = gripper(n, &[(200, 900)]);
    e.z = ramp(n, &[(290, 300.0), (300, 230.0), (420, 230.0), (430, 300.0)]);
    e.pitch = ramp(n, &[(320, 0.0), (420, 100.0)]);
    e.roll = ramp(n, &[(600, 180.0), (650, 100.0), (700, 180.0)]);
    e
}
