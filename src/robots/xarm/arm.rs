//! `SafeArm`: the client behind the safety limits and a command watchdog.
//!
//! Every streamed or planned command is clamped by [`Safety`]. A watchdog thread holds the arm
//! when no fresh command came for `hold_after_ms` and stops it (set_state 4) after
//! `stop_after_ms`. A lost link, a controller error or an e-stop trips the arm: further motion
//! is refused with the reason until [`SafeArm::reset`].

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::{self, JoinHandle};
use std::time::{Duration, Instant};

use super::client::{XArmClient, XArmError, XResult};
use super::protocol::Mode;
use super::safety::{Clamp, Safety};

/// Why the arm was stopped by the driver.
#[derive(Debug, Clone, PartialEq)]
pub enum Trip {
    /// No fresh command for `idle` (a stalled policy).
    Watchdog {
        idle: Duration,
    },
    LinkLost(String),
    Controller {
        code: u8,
        meaning: &'static str,
    },
    EStop,
}

impl std::fmt::Display for Trip {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Trip::Watchdog { idle } => {
                write!(f, "watchdog: no command for {} ms", idle.as_millis())
            }
            Trip::LinkLost(w) => write!(f, "link lost: {w}"),
            Trip::Controller { code, meaning } => write!(f, "controller error {code}: {meaning}"),
            Trip::EStop => write!(f, "emergency stop"),
        }
    }
}

/// What the watchdog saw, for logs and tests.
#[derive(Debug, Clone, Default)]
pub struct WatchdogEvents {
    pub held_at: Option<Instant>,
    pub stopped_at: Option<Instant>,
    pub last_command_at: Option<Instant>,
}

struct Guard {
    last_cmd: Option<Instant>,
    armed: bool,
    held: bool,
    trip: Option<Trip>,
    mode: Option<Mode>,
    last_pose: Option<[f64; 6]>,
    last_joints: Option<[f64; 6]>,
    events: WatchdogEvents,
}

struct Inner {
    client: Arc<XArmClient>,
    safety: Safety,
    guard: Mutex<Guard>,
    stop: AtomicBool,
}

pub struct SafeArm {
    inner: Arc<Inner>,
    watchdog: Option<JoinHandle<()>>,
}

/// A cheap handle that can stop the arm from any thread (Ctrl-C, an operator key).
#[derive(Clone)]
pub struct EStop {
    inner: Arc<Inner>,
}

impl EStop {
    pub fn trigger(&self) -> XResult<()> {
        trip(&self.inner, Trip::EStop);
        self.inner.client.emergency_stop()
    }
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

fn trip(inner: &Inner, t: Trip) {
    let mut g = lock(&inner.guard);
    g.armed = false;
    if g.trip.is_none() {
        g.trip = Some(t);
    }
}

/// Stops the arm after a driver-side trip. set_state(4) works in every mode.
fn stop_arm(inner: &Inner) {
    let _ = inner.client.set_state(4);
}

impl SafeArm {
    pub fn new(client: Arc<XArmClient>, safety: Safety) -> SafeArm {
        let inner = Arc::new(Inner {
            client,
            safety,
            guard: Mutex::new(Guard {
                last_cmd: None,
                armed: false,
                held: false,
                trip: None,
                mode: None,
                last_pose: None,
                last_joints: None,
                events: WatchdogEvents::default(),
            }),
            stop: AtomicBool::new(false),
        });
        let w = inner.clone();
        let watchdog = thread::Builder::new()
            .name("xarm-watchdog".into())
            .spawn(move || watchdog_loop(w))
            .ok();
        SafeArm { inner, watchdog }
    }

    pub fn client(&self) -> &Arc<XArmClient> {
        &self.inner.client
    }

    pub fn safety(&self) -> &Safety {
        &self.inner.safety
    }

    pub fn estop_handle(&self) -> EStop {
        EStop {
            inner: self.inner.clone(),
        }
    }

    pub fn trip_reason(&self) -> Option<Trip> {
        lock(&self.inner.guard).trip.clone()
    }

    pub fn watchdog_events(&self) -> WatchdogEvents {
        lock(&self.inner.guard).events.clone()
    }

    /// E-stop now.
    pub fn emergency_stop(&self) -> XResult<()> {
        self.estop_handle().trigger()
    }

    /// Clears a trip and runs the start-up sequence in `mode`.
    pub fn reset(&self, mode: Mode) -> XResult<()> {
        if let Some(why) = self.inner.client.link_lost() {
            return Err(XArmError::Disconnected(why));
        }
        self.inner.client.startup(mode)?;
        let mut g = lock(&self.inner.guard);
        g.trip = None;
        g.armed = false;
        g.held = false;
        g.mode = Some(mode);
        g.last_pose = None;
        g.last_joints = None;
        g.events = WatchdogEvents::default();
        Ok(())
    }

    /// Start-up into `mode` (clean, enable, set mode, set state 0).
    pub fn start(&self, mode: Mode) -> XResult<()> {
        self.reset(mode)
    }

    fn check(&self) -> XResult<()> {
        match self.trip_reason() {
            Some(Trip::LinkLost(why)) => return Err(XArmError::Disconnected(why)),
            Some(t) => return Err(XArmError::SafetyStop(t.to_string())),
            None => {}
        }
        if let Some(why) = self.inner.client.link_lost() {
            trip(&self.inner, Trip::LinkLost(why.clone()));
            return Err(XArmError::Disconnected(why));
        }
        Ok(())
    }

    /// Maps a failed send to a trip: lost link or controller error.
    fn after<T>(&self, r: XResult<T>) -> XResult<T> {
        match &r {
            Err(XArmError::Disconnected(w)) => trip(&self.inner, Trip::LinkLost(w.clone())),
            Err(XArmError::Controller { code, meaning }) => trip(
                &self.inner,
                Trip::Controller {
                    code: *code,
                    meaning,
                },
            ),
            _ => {}
        }
        r
    }

    fn fed(&self, streaming: bool) {
        let mut g = lock(&self.inner.guard);
        let now = Instant::now();
        g.last_cmd = Some(now);
        g.events.last_command_at = Some(now);
        g.held = false;
        if streaming {
            g.armed = true;
        } else {
            // A planned move changes where the arm is: the next stream steps from a fresh read.
            g.last_pose = None;
            g.last_joints = None;
        }
    }

    /// Ends a stream on purpose: the watchdog stops watching (the arm holds its last set point).
    pub fn end_stream(&self) {
        lock(&self.inner.guard).armed = false;
    }

    /// Streams a Cartesian set point (mode 1) after the workspace, step and speed clamps.
    pub fn servo_cartesian(&self, pose: [f64; 6]) -> XResult<([f64; 6], Vec<Clamp>)> {
        self.check()?;
        let reference = match lock(&self.inner.guard).last_pose {
            Some(p) => p,
            None => self.after(self.inner.client.get_position())?,
        };
        let (p, clamps) = self.inner.safety.clamp_servo_pose(pose, reference);
        let speed = self.inner.safety.cfg.max_tcp_speed;
        let acc = self.inner.safety.cfg.max_tcp_acc;
        self.after(self.inner.client.servo_cartesian(p, speed, acc))?;
        {
            let mut g = lock(&self.inner.guard);
            g.last_pose = Some(p);
            g.last_joints = None;
        }
        self.fed(true);
        Ok((p, clamps))
    }

    /// Streams a joint set point (mode 1) after the joint-limit and step clamps.
    pub fn servo_joint(&self, joints: [f64; 6]) -> XResult<([f64; 6], Vec<Clamp>)> {
        self.check()?;
        let reference = match lock(&self.inner.guard).last_joints {
            Some(q) => q,
            None => self.after(self.inner.client.get_joints())?,
        };
        let (q, clamps) = self.inner.safety.clamp_servo_joints(joints, reference);
        let (v, a) = (
            self.inner.safety.cfg.max_joint_speed,
            self.inner.safety.cfg.max_joint_acc,
        );
        self.after(self.inner.client.servo_joint(q, v, a))?;
        {
            let mut g = lock(&self.inner.guard);
            g.last_joints = Some(q);
            g.last_pose = None;
        }
        self.fed(true);
        Ok((q, clamps))
    }

    /// Cartesian velocity (mode 5). The command carries a duration of `stop_after_ms`, so the
    /// controller stops on its own even if this process or the link dies.
    pub fn cartesian_velocity(&self, v: [f64; 6]) -> XResult<Vec<Clamp>> {
        self.check()?;
        let pose = self.after(self.inner.client.get_position())?;
        let (v, clamps) = self.inner.safety.clamp_cartesian_velocity(v, pose);
        let d = self.inner.safety.cfg.watchdog.stop_after_ms as f64 / 1000.0;
        self.after(self.inner.client.vc_cartesian_velocity(v, d))?;
        {
            let mut g = lock(&self.inner.guard);
            g.mode = Some(Mode::CartesianVelocity);
            (g.last_pose, g.last_joints) = (None, None);
        }
        self.fed(true);
        Ok(clamps)
    }

    /// Joint velocity (mode 4), same duration guard as [`Self::cartesian_velocity`].
    pub fn joint_velocity(&self, v: [f64; 6]) -> XResult<Vec<Clamp>> {
        self.check()?;
        let q = self.after(self.inner.client.get_joints())?;
        let (v, clamps) = self.inner.safety.clamp_joint_velocity(v, q);
        let d = self.inner.safety.cfg.watchdog.stop_after_ms as f64 / 1000.0;
        self.after(self.inner.client.vc_joint_velocity(v, d))?;
        {
            let mut g = lock(&self.inner.guard);
            g.mode = Some(Mode::JointVelocity);
            (g.last_pose, g.last_joints) = (None, None);
        }
        self.fed(true);
        Ok(clamps)
    }

    /// Planned linear move (mode 0) inside the workspace box, speed capped; waits if asked.
    pub fn move_line(
        &self,
        pose: [f64; 6],
        speed: f64,
        wait: Option<Duration>,
    ) -> XResult<Vec<Clamp>> {
        self.check()?;
        let mut clamps = Vec::new();
        // Unspecified (+inf / NaN) coordinates keep the current value, which is checked too.
        let cur = self.after(self.inner.client.get_position())?;
        let full: [f64; 6] =
            std::array::from_fn(|i| if pose[i].is_finite() { pose[i] } else { cur[i] });
        let p = self.inner.safety.clamp_workspace(full, &mut clamps);
        let v = self.inner.safety.cap_tcp_speed(speed, &mut clamps);
        self.after(
            self.inner
                .client
                .move_line(p, v, self.inner.safety.cfg.max_tcp_acc),
        )?;
        self.fed(false);
        if let Some(t) = wait {
            self.after(self.inner.client.wait_motion(t))?;
        }
        Ok(clamps)
    }

    /// Planned joint move (mode 0) inside the joint limits, speed capped.
    pub fn move_joint(
        &self,
        joints: [f64; 6],
        speed: f64,
        wait: Option<Duration>,
    ) -> XResult<Vec<Clamp>> {
        self.check()?;
        let mut clamps = Vec::new();
        let q = self.inner.safety.clamp_joint_limits(joints, &mut clamps);
        let v = self.inner.safety.cap_joint_speed(speed, &mut clamps);
        self.after(
            self.inner
                .client
                .move_joint(q, v, self.inner.safety.cfg.max_joint_acc),
        )?;
        self.fed(false);
        if let Some(t) = wait {
            self.after(self.inner.client.wait_motion(t))?;
        }
        Ok(clamps)
    }

    /// Gripper target in pulses, clamped to the configured range.
    pub fn gripper_position(&self, pulses: i32) -> XResult<Vec<Clamp>> {
        self.check()?;
        let mut clamps = Vec::new();
        let p = self.inner.safety.clamp_gripper(pulses, &mut clamps);
        self.after(self.inner.client.gripper_set_position(p))?;
        Ok(clamps)
    }

    /// Enables the gripper in position mode at a capped speed.
    pub fn gripper_setup(&self, speed_rpm: u16) -> XResult<()> {
        self.check()?;
        let c = &self.inner.client;
        self.after(c.gripper_enable(true))?;
        self.after(c.gripper_mode(0))?;
        self.after(c.gripper_speed(speed_rpm.min(self.inner.safety.cfg.gripper.max_speed_rpm)))
    }
}

impl Drop for SafeArm {
    fn drop(&mut self) {
        self.inner.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.watchdog.take() {
            let _ = t.join();
        }
    }
}

fn watchdog_loop(inner: Arc<Inner>) {
    let wd = inner.safety.cfg.watchdog.clone();
    let hold = Duration::from_millis(wd.hold_after_ms);
    let stop = Duration::from_millis(wd.stop_after_ms);
    let poll = Duration::from_millis(wd.poll_ms);
    while !inner.stop.load(Ordering::Relaxed) {
        thread::sleep(poll);
        let (idle, armed, held, mode) = {
            let g = lock(&inner.guard);
            (g.last_cmd.map(|t| t.elapsed()), g.armed, g.held, g.mode)
        };
        if let Some(why) = inner.client.link_lost() {
            if armed {
                trip(&inner, Trip::LinkLost(why));
            }
            continue;
        }
        let (Some(idle), true) = (idle, armed) else {
            continue;
        };
        if idle >= stop {
            trip(&inner, Trip::Watchdog { idle });
            stop_arm(&inner);
            lock(&inner.guard).events.stopped_at = Some(Instant::now());
        } else if idle >= hold && !held {
            // Hold: velocity modes get an explicit zero; servo mode holds its last set point.
            match mode {
                Some(Mode::CartesianVelocity) => {
                    let _ = inner.client.vc_cartesian_velocity([0.0; 6], 0.0);
                }
                Some(Mode::JointVelocity) => {
                    let _ = inner.client.vc_joint_velocity([0.0; 6], 0.0);
                }
                _ => {}
            }
            let mut g = lock(&inner.guard);
            g.held = true;
            g.events.held_at = Some(Instant::now());
        }
    }
}
