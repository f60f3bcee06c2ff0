//! Driver-side safety: every limit comes from `configs/robots/xarm6.yaml`.
//! Commands are clamped (never silently dropped) and each clamp is reported.

use std::path::Path;

use anyhow::{bail, Context, Result};
use serde::Deserialize;

use super::kinematics::wrap_angle;

#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Workspace {
    /// `[min, max]` in mm, base frame.
    pub x: [f64; 2],
    pub y: [f64; 2],
    pub z: [f64; 2],
}

#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct StepLimits {
    /// Largest TCP translation per command, mm.
    pub max_tcp_step_mm: f64,
    /// Largest change of roll/pitch/yaw per command, rad.
    pub max_tcp_step_rad: f64,
    /// Largest change of one joint per command, rad.
    pub max_joint_step_rad: f64,
}

#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct WatchdogConfig {
    /// No fresh command for this long: hold (zero velocity / no new set point).
    pub hold_after_ms: u64,
    /// No fresh command for this long: stop the arm (set_state 4).
    pub stop_after_ms: u64,
    /// How often the watchdog looks.
    pub poll_ms: u64,
}

#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct GripperLimits {
    pub min_pulses: i32,
    pub max_pulses: i32,
    pub max_speed_rpm: u16,
}

#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SafetyConfig {
    pub robot: String,
    pub workspace: Workspace,
    /// `[lo, hi]` rad per joint, 6 joints.
    pub joint_limits: Vec<[f64; 2]>,
    /// mm/s: caps move speeds and the servo step rate.
    pub max_tcp_speed: f64,
    /// rad/s for orientation changes.
    pub max_tcp_rot_speed: f64,
    /// rad/s per joint.
    pub max_joint_speed: f64,
    /// mm/s^2 and rad/s^2 sent with moves.
    pub max_tcp_acc: f64,
    pub max_joint_acc: f64,
    pub step: StepLimits,
    /// Nominal servo stream rate; the speed cap per command is `max_speed / servo_rate_hz`.
    pub servo_rate_hz: f64,
    pub watchdog: WatchdogConfig,
    pub gripper: GripperLimits,
    /// `unimem xarm home` target, `[x, y, z (mm), roll, pitch, yaw (rad)]`.
    pub home_pose: [f64; 6],
    /// Speed of the home move, mm/s.
    pub home_speed: f64,
}

impl SafetyConfig {
    pub fn from_yaml_str(s: &str) -> Result<SafetyConfig> {
        let cfg: SafetyConfig = serde_norway::from_str(s).context("parsing xArm safety YAML")?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn load(path: &Path) -> Result<SafetyConfig> {
        let s =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        Self::from_yaml_str(&s).with_context(|| format!("in {}", path.display()))
    }

    fn validate(&self) -> Result<()> {
        if self.joint_limits.len() != 6 {
            bail!(
                "joint_limits: need 6 entries for an xArm6, got {}",
                self.joint_limits.len()
            );
        }
        for (i, l) in self.joint_limits.iter().enumerate() {
            if l[0].partial_cmp(&l[1]) != Some(std::cmp::Ordering::Less) {
                bail!(
                    "joint_limits[{i}]: lower {} must be below upper {}",
                    l[0],
                    l[1]
                );
            }
        }
        for (name, r) in [
            ("x", self.workspace.x),
            ("y", self.workspace.y),
            ("z", self.workspace.z),
        ] {
            if r[0].partial_cmp(&r[1]) != Some(std::cmp::Ordering::Less) {
                bail!("workspace.{name}: min {} must be below max {}", r[0], r[1]);
            }
        }
        for (name, v) in [
            ("max_tcp_speed", self.max_tcp_speed),
            ("max_tcp_rot_speed", self.max_tcp_rot_speed),
            ("max_joint_speed", self.max_joint_speed),
            ("max_tcp_acc", self.max_tcp_acc),
            ("max_joint_acc", self.max_joint_acc),
            ("servo_rate_hz", self.servo_rate_hz),
            ("home_speed", self.home_speed),
            ("step.max_tcp_step_mm", self.step.max_tcp_step_mm),
            ("step.max_tcp_step_rad", self.step.max_tcp_step_rad),
            ("step.max_joint_step_rad", self.step.max_joint_step_rad),
        ] {
            if !(v.is_finite() && v > 0.0) {
                bail!("{name}: must be a positive number, got {v}");
            }
        }
        if self.watchdog.stop_after_ms < self.watchdog.hold_after_ms || self.watchdog.poll_ms == 0 {
            bail!("watchdog: need 0 < poll_ms and hold_after_ms <= stop_after_ms");
        }
        if self.gripper.min_pulses >= self.gripper.max_pulses {
            bail!("gripper: min_pulses must be below max_pulses");
        }
        Ok(())
    }
}

/// Which limit changed a command.
#[derive(Debug, Clone, PartialEq)]
pub enum Clamp {
    /// Axis 0/1/2 = x/y/z left the workspace box.
    Workspace {
        axis: usize,
        requested: f64,
        applied: f64,
    },
    JointLimit {
        joint: usize,
        requested: f64,
        applied: f64,
    },
    /// The per-command step (or the speed cap over one servo period) was exceeded.
    TcpStep {
        requested_mm: f64,
        applied_mm: f64,
    },
    RotStep {
        axis: usize,
        requested: f64,
        applied: f64,
    },
    JointStep {
        joint: usize,
        requested: f64,
        applied: f64,
    },
    Speed {
        requested: f64,
        applied: f64,
    },
    Gripper {
        requested: i32,
        applied: i32,
    },
    NonFinite,
}

/// Applies [`SafetyConfig`] to commands.
#[derive(Debug, Clone)]
pub struct Safety {
    pub cfg: SafetyConfig,
}

impl Safety {
    pub fn new(cfg: SafetyConfig) -> Self {
        Safety { cfg }
    }

    fn tcp_step_mm(&self) -> f64 {
        self.cfg
            .step
            .max_tcp_step_mm
            .min(self.cfg.max_tcp_speed / self.cfg.servo_rate_hz)
    }
    fn rot_step(&self) -> f64 {
        self.cfg
            .step
            .max_tcp_step_rad
            .min(self.cfg.max_tcp_rot_speed / self.cfg.servo_rate_hz)
    }
    fn joint_step(&self) -> f64 {
        self.cfg
            .step
            .max_joint_step_rad
            .min(self.cfg.max_joint_speed / self.cfg.servo_rate_hz)
    }

    /// Clamps a pose into the workspace box only (for planned moves).
    pub fn clamp_workspace(&self, pose: [f64; 6], clamps: &mut Vec<Clamp>) -> [f64; 6] {
        let mut p = pose;
        let ws = &self.cfg.workspace;
        for (axis, r) in [ws.x, ws.y, ws.z].iter().enumerate() {
            let c = p[axis].clamp(r[0], r[1]);
            if c != p[axis] {
                clamps.push(Clamp::Workspace {
                    axis,
                    requested: p[axis],
                    applied: c,
                });
                p[axis] = c;
            }
        }
        p
    }

    /// A streamed Cartesian set point: workspace box, then the per-command step from `reference`
    /// (the last commanded or measured pose).
    pub fn clamp_servo_pose(
        &self,
        target: [f64; 6],
        reference: [f64; 6],
    ) -> ([f64; 6], Vec<Clamp>) {
        let mut clamps = Vec::new();
        if target.iter().any(|v| !v.is_finite()) {
            clamps.push(Clamp::NonFinite);
            return (reference, clamps);
        }
        let mut p = self.clamp_workspace(target, &mut clamps);
        let d = [
            p[0] - reference[0],
            p[1] - reference[1],
            p[2] - reference[2],
        ];
        let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        let max = self.tcp_step_mm();
        if n > max {
            let k = max / n;
            for i in 0..3 {
                p[i] = reference[i] + d[i] * k;
            }
            clamps.push(Clamp::TcpStep {
                requested_mm: n,
                applied_mm: max,
            });
        }
        let rmax = self.rot_step();
        for i in 3..6 {
            let delta = wrap_angle(p[i] - reference[i]);
            if delta.abs() > rmax {
                let applied = reference[i] + rmax.copysign(delta);
                clamps.push(Clamp::RotStep {
                    axis: i - 3,
                    requested: p[i],
                    applied,
                });
                p[i] = wrap_angle(applied);
            }
        }
        (p, clamps)
    }

    /// Clamps joints into the configured limits.
    pub fn clamp_joint_limits(&self, q: [f64; 6], clamps: &mut Vec<Clamp>) -> [f64; 6] {
        let mut out = q;
        for j in 0..6 {
            let l = self.cfg.joint_limits[j];
            let c = q[j].clamp(l[0], l[1]);
            if c != q[j] {
                clamps.push(Clamp::JointLimit {
                    joint: j,
                    requested: q[j],
                    applied: c,
                });
                out[j] = c;
            }
        }
        out
    }

    /// A streamed joint set point: joint limits, then the per-command step from `reference`.
    pub fn clamp_servo_joints(
        &self,
        target: [f64; 6],
        reference: [f64; 6],
    ) -> ([f64; 6], Vec<Clamp>) {
        let mut clamps = Vec::new();
        if target.iter().any(|v| !v.is_finite()) {
            clamps.push(Clamp::NonFinite);
            return (reference, clamps);
        }
        let mut q = self.clamp_joint_limits(target, &mut clamps);
        let max = self.joint_step();
        for j in 0..6 {
            let d = q[j] - reference[j];
            if d.abs() > max {
                let applied = reference[j] + max.copysign(d);
                clamps.push(Clamp::JointStep {
                    joint: j,
                    requested: q[j],
                    applied,
                });
                q[j] = applied;
            }
        }
        (q, clamps)
    }

    pub fn cap_tcp_speed(&self, v: f64, clamps: &mut Vec<Clamp>) -> f64 {
        cap(v, self.cfg.max_tcp_speed, clamps)
    }

    pub fn cap_joint_speed(&self, v: f64, clamps: &mut Vec<Clamp>) -> f64 {
        cap(v, self.cfg.max_joint_speed, clamps)
    }

    /// Caps a Cartesian velocity `[vx, vy, vz (mm/s), wx, wy, wz (rad/s)]` and zeroes the
    /// components that would push `pose` out of the workspace box.
    pub fn clamp_cartesian_velocity(&self, v: [f64; 6], pose: [f64; 6]) -> ([f64; 6], Vec<Clamp>) {
        let mut clamps = Vec::new();
        if v.iter().any(|x| !x.is_finite()) {
            clamps.push(Clamp::NonFinite);
            return ([0.0; 6], clamps);
        }
        let mut out = v;
        let lin = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        if lin > self.cfg.max_tcp_speed {
            let k = self.cfg.max_tcp_speed / lin;
            for x in out.iter_mut().take(3) {
                *x *= k;
            }
            clamps.push(Clamp::Speed {
                requested: lin,
                applied: self.cfg.max_tcp_speed,
            });
        }
        let ang = (v[3] * v[3] + v[4] * v[4] + v[5] * v[5]).sqrt();
        if ang > self.cfg.max_tcp_rot_speed {
            let k = self.cfg.max_tcp_rot_speed / ang;
            for x in out.iter_mut().skip(3) {
                *x *= k;
            }
            clamps.push(Clamp::Speed {
                requested: ang,
                applied: self.cfg.max_tcp_rot_speed,
            });
        }
        let ws = &self.cfg.workspace;
        for (axis, r) in [ws.x, ws.y, ws.z].iter().enumerate() {
            if (pose[axis] >= r[1] && out[axis] > 0.0) || (pose[axis] <= r[0] && out[axis] < 0.0) {
                clamps.push(Clamp::Workspace {
                    axis,
                    requested: out[axis],
                    applied: 0.0,
                });
                out[axis] = 0.0;
            }
        }
        (out, clamps)
    }

    /// Caps joint velocities (rad/s) and zeroes those pushing past a joint limit.
    pub fn clamp_joint_velocity(&self, v: [f64; 6], q: [f64; 6]) -> ([f64; 6], Vec<Clamp>) {
        let mut clamps = Vec::new();
        if v.iter().any(|x| !x.is_finite()) {
            clamps.push(Clamp::NonFinite);
            return ([0.0; 6], clamps);
        }
        let mut out = v;
        for j in 0..6 {
            let c = v[j].clamp(-self.cfg.max_joint_speed, self.cfg.max_joint_speed);
            if c != v[j] {
                clamps.push(Clamp::Speed {
                    requested: v[j],
                    applied: c,
                });
                out[j] = c;
            }
            let l = self.cfg.joint_limits[j];
            if (q[j] >= l[1] && out[j] > 0.0) || (q[j] <= l[0] && out[j] < 0.0) {
                clamps.push(Clamp::JointLimit {
                    joint: j,
                    requested: out[j],
                    applied: 0.0,
                });
                out[j] = 0.0;
            }
        }
        (out, clamps)
    }

    pub fn clamp_gripper(&self, pulses: i32, clamps: &mut Vec<Clamp>) -> i32 {
        let c = pulses.clamp(self.cfg.gripper.min_pulses, self.cfg.gripper.max_pulses);
        if c != pulses {
            clamps.push(Clamp::Gripper {
                requested: pulses,
                applied: c,
            });
        }
        c
    }
}

fn cap(v: f64, max: f64, clamps: &mut Vec<Clamp>) -> f64 {
    if !v.is_finite() || v <= 0.0 {
        clamps.push(Clamp::Speed {
            requested: v,
            applied: max.min(1.0),
        });
        return max.min(1.0);
    }
    if v > max {
        clamps.push(Clamp::Speed {
            requested: v,
            applied: max,
        });
        return max;
    }
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> SafetyConfig {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/robots/xarm6.yaml");
        SafetyConfig::load(&path).unwrap()
    }

    #[test]
    fn shipped_config_loads() {
        let c = cfg();
        assert_eq!(c.robot, "xarm6");
        assert_eq!(c.joint_limits.len(), 6);
    }

    #[test]
    fn bad_config_is_rejected_with_the_field() {
        let bad = std::fs::read_to_string(
            Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/robots/xarm6.yaml"),
        )
        .unwrap()
        .replace("max_tcp_speed:", "max_tcp_speed: -1 #");
        let err = format!("{:#}", SafetyConfig::from_yaml_str(&bad).unwrap_err());
        assert!(err.contains("max_tcp_speed"), "{err}");
    }
}
