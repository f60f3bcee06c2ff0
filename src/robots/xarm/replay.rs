//! Replays a recorded episode's actions on the arm in servo mode, at the recording's rate.
//! The caller turns its dataset into [`ReplayAction`]s; this module knows nothing of datasets.

use std::thread;
use std::time::{Duration, Instant};

use super::arm::SafeArm;
use super::client::{XArmError, XResult};
use super::gripper;
use super::protocol::Mode;

/// One recorded action: absolute TCP pose (mm, rad) and an optional gripper value in [0, 1]
/// (0 open, 1 closed, UniMem's convention).
#[derive(Debug, Clone, PartialEq)]
pub struct ReplayAction {
    pub pose: [f64; 6],
    pub gripper: Option<f64>,
}

#[derive(Debug, Clone)]
pub struct ReplayOptions {
    /// Recording rate (frames per second).
    pub fps: f64,
    /// Servo command rate; each frame is split into `servo_hz / fps` interpolated set points.
    pub servo_hz: f64,
    /// Speed of the planned approach to the first pose, mm/s.
    pub approach_speed: f64,
    pub max_steps: Option<usize>,
}

impl Default for ReplayOptions {
    fn default() -> Self {
        ReplayOptions {
            fps: 20.0,
            servo_hz: 40.0,
            approach_speed: 50.0,
            max_steps: None,
        }
    }
}

#[derive(Debug, Clone, Default)]
pub struct ReplayStats {
    pub frames: usize,
    pub servo_commands: usize,
    pub clamped_commands: usize,
    /// Deviation of servo send times from the schedule, microseconds.
    pub jitter_p50_us: f64,
    pub jitter_p99_us: f64,
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

/// Moves to the first pose (mode 0), then streams every frame in servo mode (mode 1).
pub fn replay(
    arm: &SafeArm,
    actions: &[ReplayAction],
    opts: &ReplayOptions,
) -> XResult<ReplayStats> {
    if actions.is_empty() {
        return Err(XArmError::Protocol(
            "replay: the episode has no actions".into(),
        ));
    }
    if !(opts.fps > 0.0 && opts.servo_hz >= opts.fps) {
        return Err(XArmError::Protocol(format!(
            "replay: need fps > 0 and servo_hz >= fps (fps {}, servo_hz {})",
            opts.fps, opts.servo_hz
        )));
    }
    let n = opts
        .max_steps
        .map_or(actions.len(), |m| m.min(actions.len()));
    arm.reset(Mode::Position)?;
    arm.move_line(
        actions[0].pose,
        opts.approach_speed,
        Some(Duration::from_secs(60)),
    )?;
    if let Some(g) = actions[0].gripper {
        arm.gripper_setup(3000)?;
        arm.gripper_position(gripper::pulses_from_unit(g as f32))?;
    }
    arm.reset(Mode::Servo)?;
    let sub = (opts.servo_hz / opts.fps).round().max(1.0) as usize;
    let period = Duration::from_secs_f64(1.0 / (opts.fps * sub as f64));
    let mut stats = ReplayStats::default();
    let mut jitter = Vec::with_capacity(n * sub);
    let mut prev = actions[0].pose;
    let mut last_grip = actions[0]
        .gripper
        .map(|g| gripper::pulses_from_unit(g as f32));
    let t0 = Instant::now();
    let mut k = 0u32;
    for a in &actions[..n] {
        for s in 1..=sub {
            let f = s as f64 / sub as f64;
            let target: [f64; 6] = std::array::from_fn(|i| {
                if i < 3 {
                    prev[i] + f * (a.pose[i] - prev[i])
                } else {
                    // Interpolate angles the short way round.
                    prev[i] + f * super::kinematics::wrap_angle(a.pose[i] - prev[i])
                }
            });
            let due = t0 + period * k;
            let now = Instant::now();
            if due > now {
                thread::sleep(due - now);
            }
            let sent = Instant::now();
            jitter.push(sent.saturating_duration_since(due).as_secs_f64() * 1e6);
            let (_, clamps) = arm.servo_cartesian(target)?;
            stats.servo_commands += 1;
            if !clamps.is_empty() {
                stats.clamped_commands += 1;
            }
            k += 1;
        }
        if let Some(g) = a.gripper {
            let p = gripper::pulses_from_unit(g as f32);
            if last_grip.is_none_or(|l| (l - p).abs() > 5) {
                arm.gripper_position(p)?;
                last_grip = Some(p);
            }
        }
        prev = a.pose;
        stats.frames += 1;
    }
    arm.end_stream();
    jitter.sort_by(f64::total_cmp);
    stats.jitter_p50_us = percentile(&jitter, 0.5);
    stats.jitter_p99_us = percentile(&jitter, 0.99);
    Ok(stats)
}
