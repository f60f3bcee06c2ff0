//! Loopback simulator of an xArm6 controller (firmware 2.5.0 behaviour): the private protocol on
//! the command port, report ports 30000/30001/30002/30003, xArm6 kinematics, modes and states, joint
//! limits, a motion queue with feedback frames, the RS485 gripper, and fault injection.
//!
//! Threads: one physics tick thread, one accept thread per port, one thread per connection.

#![allow(clippy::needless_range_loop)] // parallel fixed-size arrays read better indexed

use std::collections::{BTreeSet, HashMap, VecDeque};
use std::io::{BufRead, BufReader, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::{self, JoinHandle};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};

use super::gripper::{self, SimGripper};
use super::kinematics::{self, Mat3, XARM6_JOINT_LIMITS};
use super::protocol::{self, reg, state_bits, RequestFrame, REG_FEEDBACK_FRAME};
use super::report::{self, Report, ReportKind, RichStatic};

/// How the simulator listens and what it claims to be.
#[derive(Debug, Clone)]
pub struct SimConfig {
    pub host: String,
    /// Command port (502 on a real controller). 0 picks a free port.
    pub port: u16,
    /// Report ports; `None` disables one, 0 picks a free port.
    pub realtime_port: Option<u16>,
    pub real_port: Option<u16>,
    pub normal_port: Option<u16>,
    pub rich_port: Option<u16>,
    /// Optional line-based fault-injection port (see [`SimHandle::apply_control_line`]).
    pub control_port: Option<u16>,
    /// Reply of GET_VERSION.
    pub version: String,
    pub robot_sn: String,
    pub control_box_sn: String,
    /// Physics tick rate.
    pub tick_hz: f64,
    /// Rates of the report streams.
    pub realtime_hz: f64,
    pub real_hz: f64,
    pub normal_hz: f64,
    pub rich_hz: f64,
    /// Run the physics and connection threads on SCHED_FIFO (root), so that benchmarks on a
    /// loaded box measure the driver and not the simulator's scheduling.
    pub realtime: bool,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            host: "127.0.0.1".into(),
            port: 502,
            realtime_port: Some(report::PORT_REALTIME),
            real_port: Some(report::PORT_REAL),
            normal_port: Some(report::PORT_NORMAL),
            rich_port: Some(report::PORT_RICH),
            control_port: None,
            version: "6,6,XS1305,AC1303,v2.5.0".into(),
            robot_sn: "XS130500000000".into(),
            control_box_sn: "AC130300000000".into(),
            tick_hz: 250.0,
            realtime_hz: 250.0,
            real_hz: 100.0,
            normal_hz: 5.0,
            rich_hz: 5.0,
            realtime: false,
        }
    }
}

impl SimConfig {
    /// All ports picked by the OS (for tests running side by side).
    pub fn ephemeral() -> SimConfig {
        SimConfig {
            port: 0,
            realtime_port: Some(0),
            real_port: Some(0),
            normal_port: Some(0),
            rich_port: Some(0),
            control_port: Some(0),
            ..SimConfig::default()
        }
    }
}

/// One request as the simulator received it.
#[derive(Debug, Clone)]
pub struct LoggedRequest {
    /// Since the simulator started.
    pub at: Duration,
    pub tid: u16,
    pub protocol: u16,
    pub register: u8,
    pub params: Vec<u8>,
}

impl LoggedRequest {
    pub fn bytes(&self) -> Vec<u8> {
        protocol::encode_request(self.tid, self.protocol, self.register, &self.params)
    }
}

/// A copy of the simulated arm's state.
#[derive(Debug, Clone, PartialEq)]
pub struct SimSnapshot {
    pub state: u8,
    pub mode: u8,
    pub error: u8,
    pub warn: u8,
    pub enabled: bool,
    pub joints: [f64; 6],
    pub pose: [f64; 6],
    pub joint_speeds: [f64; 6],
    pub queued: usize,
    pub collision_sens: u8,
    pub gripper_enabled: bool,
    pub gripper_position: f64,
    pub gripper_target: i32,
    pub tool_outputs: u16,
}

#[derive(Debug, Clone, Copy)]
struct FeedbackReq {
    conn: u64,
    tid: u16,
    protocol: u16,
    register: u8,
    mask: u8,
}

#[derive(Debug, Clone)]
enum MotionKind {
    /// Target pose; +inf components mean "keep".
    Line([f64; 6]),
    Joint([f64; 6]),
    /// Completes when it reaches the head of the queue (reg 253).
    Check,
}

#[derive(Debug, Clone)]
struct Motion {
    kind: MotionKind,
    /// mm/s for lines, rad/s for joints.
    speed: f64,
    feedback: Option<FeedbackReq>,
}

#[derive(Debug, Clone)]
struct Active {
    motion: Motion,
    q0: [f64; 6],
    r0: Mat3,
    p0: [f64; 3],
    /// Rotation from start to end, as a rotation vector in the start frame.
    rot: [f64; 3],
    p1: [f64; 3],
    q1: [f64; 6],
    duration: f64,
    elapsed: f64,
}

#[derive(Debug, Clone, Copy)]
enum Velocity {
    Joint([f64; 6]),
    Cartesian { v: [f64; 6], tool: bool },
}

struct Arm {
    state: u8,
    mode: u8,
    error: u8,
    warn: u8,
    enabled: bool,
    q: [f64; 6],
    qd: [f64; 6],
    queue: VecDeque<Motion>,
    active: Option<Active>,
    servo_target: Option<[f64; 6]>,
    velocity: Option<(Velocity, Option<Instant>)>,
    collision_sens: u8,
    teach_sens: u8,
    gripper: SimGripper,
    tool_do: u16,
    counter: u32,
    /// Feedback mask per connection (reg 254), latched into motions when queued.
    feedback_mask: HashMap<u64, u8>,
    outbox: Vec<(u64, Vec<u8>)>,
    epoch: Instant,
}

const SIM_MAX_JOINT_SPEED: f64 = std::f64::consts::PI;
const SIM_ROT_SPEED: f64 = 1.0;

impl Arm {
    fn new(epoch: Instant) -> Arm {
        Arm {
            state: 4,
            mode: 0,
            error: 0,
            warn: 0,
            enabled: false,
            q: [0.0; 6],
            qd: [0.0; 6],
            queue: VecDeque::new(),
            active: None,
            servo_target: None,
            velocity: None,
            collision_sens: 3,
            teach_sens: 3,
            gripper: SimGripper::default(),
            tool_do: 0,
            counter: 0,
            feedback_mask: HashMap::new(),
            outbox: Vec::new(),
            epoch,
        }
    }

    fn pose(&self) -> [f64; 6] {
        kinematics::fk(&self.q)
    }

    fn ready(&self) -> bool {
        self.error == 0 && self.enabled && self.state < 4
    }

    fn state_byte(&self) -> u8 {
        let mut b = 0;
        if self.error != 0 {
            b |= state_bits::ERROR;
        }
        if self.warn != 0 {
            b |= state_bits::WARNING;
        }
        if !self.ready() {
            b |= state_bits::NOT_READY;
        }
        b
    }

    fn halt_motion(&mut self) {
        // Pending feedback is reported as discarded (code 2).
        let pending: Vec<Motion> = self
            .active
            .take()
            .map(|a| a.motion)
            .into_iter()
            .chain(self.queue.drain(..))
            .collect();
        for m in pending {
            self.push_feedback(&m, 2, 2);
        }
        self.servo_target = None;
        self.velocity = None;
        self.qd = [0.0; 6];
    }

    /// Motion enable, mode change and clean_error reset the system: queue cleared, state 5.
    fn system_reset(&mut self) {
        self.halt_motion();
        self.state = 5;
    }

    fn raise_error(&mut self, code: u8) {
        self.error = code;
        self.halt_motion();
        self.state = 4;
    }

    fn push_feedback(&mut self, m: &Motion, fb_type: u8, code: u8) {
        let Some(f) = m.feedback else { return };
        if f.mask & fb_type == 0 {
            return;
        }
        let ts = self.epoch.elapsed().as_micros() as u64;
        let mut params = vec![fb_type, f.register, 0, 0, code];
        params.extend_from_slice(&ts.to_be_bytes());
        let frame = protocol::encode_response(
            f.tid,
            f.protocol,
            REG_FEEDBACK_FRAME,
            self.state_byte(),
            &params,
        );
        self.outbox.push((f.conn, frame));
    }

    fn start_next(&mut self) {
        while self.active.is_none() {
            let Some(m) = self.queue.pop_front() else {
                return;
            };
            self.push_feedback(&m, 1, 0);
            let (r0, p0) = kinematics::fk_mat(&self.q);
            let mut a = Active {
                motion: m.clone(),
                q0: self.q,
                r0,
                p0,
                rot: [0.0; 3],
                p1: p0,
                q1: self.q,
                duration: 0.0,
                elapsed: 0.0,
            };
            match &m.kind {
                MotionKind::Check => {
                    self.push_feedback(&m, 2, 0);
                    continue;
                }
                MotionKind::Joint(t) => {
                    let mut q1 = *t;
                    for (j, q) in q1.iter_mut().enumerate() {
                        if !q.is_finite() {
                            *q = self.q[j];
                        }
                    }
                    if q1.iter().enumerate().any(|(j, v)| {
                        *v < XARM6_JOINT_LIMITS[j][0] || *v > XARM6_JOINT_LIMITS[j][1]
                    }) {
                        self.push_feedback(&m, 2, 1);
                        self.raise_error(23);
                        return;
                    }
                    let dmax = (0..6)
                        .map(|j| (q1[j] - self.q[j]).abs())
                        .fold(0.0, f64::max);
                    a.q1 = q1;
                    a.duration = dmax / m.speed.max(1e-4);
                }
                MotionKind::Line(t) => {
                    let cur = kinematics::fk(&self.q);
                    let mut target = *t;
                    for i in 0..6 {
                        if !target[i].is_finite() {
                            target[i] = cur[i];
                        }
                    }
                    let Some(q1) = kinematics::ik(&target, &self.q, &XARM6_JOINT_LIMITS) else {
                        // Unreachable target: "no solution" warning, motion discarded.
                        self.warn = 14;
                        self.push_feedback(&m, 2, 1);
                        continue;
                    };
                    let r1 = kinematics::rpy_to_mat(target[3], target[4], target[5]);
                    let rel = mat_mul_t(&r0, &r1);
                    a.rot = kinematics::mat_to_rotvec(&rel);
                    a.p1 = [target[0], target[1], target[2]];
                    a.q1 = q1;
                    let dist = ((a.p1[0] - p0[0]).powi(2)
                        + (a.p1[1] - p0[1]).powi(2)
                        + (a.p1[2] - p0[2]).powi(2))
                    .sqrt();
                    let ang = norm3(&a.rot);
                    a.duration = (dist / m.speed.max(1e-3)).max(ang / SIM_ROT_SPEED);
                }
            }
            self.active = Some(a);
        }
    }

    fn step(&mut self, dt: f64, now: Instant) {
        self.counter = self.counter.wrapping_add(1);
        self.gripper.step(dt);
        let prev = self.q;
        if self.error != 0 || !self.enabled || self.state >= 3 {
            self.qd = [0.0; 6];
            return;
        }
        let mut moving = false;
        match self.mode {
            0 | 6 | 7 => {
                self.start_next();
                if let Some(mut a) = self.active.take() {
                    a.elapsed += dt;
                    let s = if a.duration <= 0.0 {
                        1.0
                    } else {
                        (a.elapsed / a.duration).min(1.0)
                    };
                    match a.motion.kind {
                        MotionKind::Joint(_) => {
                            for j in 0..6 {
                                self.q[j] = a.q0[j] + s * (a.q1[j] - a.q0[j]);
                            }
                        }
                        MotionKind::Line(_) => {
                            if s >= 1.0 {
                                self.q = a.q1;
                            } else {
                                let p = [
                                    a.p0[0] + s * (a.p1[0] - a.p0[0]),
                                    a.p0[1] + s * (a.p1[1] - a.p0[1]),
                                    a.p0[2] + s * (a.p1[2] - a.p0[2]),
                                ];
                                let r = mat_mul(
                                    &a.r0,
                                    &kinematics::rotvec_to_mat(&[
                                        a.rot[0] * s,
                                        a.rot[1] * s,
                                        a.rot[2] * s,
                                    ]),
                                );
                                let rpy = kinematics::mat_to_rpy(&r);
                                let pose = [p[0], p[1], p[2], rpy[0], rpy[1], rpy[2]];
                                match kinematics::ik(&pose, &self.q, &XARM6_JOINT_LIMITS) {
                                    Some(q) => self.q = q,
                                    None => {
                                        let m = a.motion.clone();
                                        self.push_feedback(&m, 2, 1);
                                        self.raise_error(21);
                                        return;
                                    }
                                }
                            }
                        }
                        MotionKind::Check => {}
                    }
                    if s >= 1.0 {
                        let m = a.motion.clone();
                        self.push_feedback(&m, 2, 0);
                    } else {
                        self.active = Some(a);
                    }
                    moving = true;
                }
            }
            1 => {
                if let Some(t) = self.servo_target {
                    let max = SIM_MAX_JOINT_SPEED * dt;
                    for j in 0..6 {
                        let d = t[j] - self.q[j];
                        self.q[j] += d.clamp(-max, max);
                    }
                    if (0..6).all(|j| (t[j] - self.q[j]).abs() < 1e-9) {
                        self.servo_target = None;
                    }
                    moving = true;
                }
            }
            4 | 5 => {
                if let Some((v, until)) = self.velocity {
                    // Integrate only up to the deadline, so a late tick does not overshoot.
                    let step = match until {
                        Some(u) => {
                            let start = now.checked_sub(Duration::from_secs_f64(dt)).unwrap_or(now);
                            u.saturating_duration_since(start).as_secs_f64().min(dt)
                        }
                        None => dt,
                    };
                    if step > 0.0 {
                        moving = self.apply_velocity(v, step);
                    }
                    if until.is_some_and(|u| now >= u) {
                        self.velocity = None;
                    }
                }
            }
            _ => {}
        }
        for j in 0..6 {
            self.qd[j] = (self.q[j] - prev[j]) / dt;
        }
        self.state = if moving { 1 } else { 2 };
    }

    fn apply_velocity(&mut self, v: Velocity, dt: f64) -> bool {
        match v {
            Velocity::Joint(w) => {
                for j in 0..6 {
                    let l = XARM6_JOINT_LIMITS[j];
                    self.q[j] = (self.q[j] + w[j] * dt).clamp(l[0], l[1]);
                }
                w.iter().any(|x| *x != 0.0)
            }
            Velocity::Cartesian { v, tool } => {
                if v.iter().all(|x| *x == 0.0) {
                    return false;
                }
                let (r, p) = kinematics::fk_mat(&self.q);
                let (lin, ang) = if tool {
                    (
                        mat_vec(&r, &[v[0], v[1], v[2]]),
                        mat_vec(&r, &[v[3], v[4], v[5]]),
                    )
                } else {
                    ([v[0], v[1], v[2]], [v[3], v[4], v[5]])
                };
                let r1 = mat_mul(
                    &kinematics::rotvec_to_mat(&[ang[0] * dt, ang[1] * dt, ang[2] * dt]),
                    &r,
                );
                let rpy = kinematics::mat_to_rpy(&r1);
                let pose = [
                    p[0] + lin[0] * dt,
                    p[1] + lin[1] * dt,
                    p[2] + lin[2] * dt,
                    rpy[0],
                    rpy[1],
                    rpy[2],
                ];
                match kinematics::ik(&pose, &self.q, &XARM6_JOINT_LIMITS) {
                    Some(q) => self.q = q,
                    None => self.raise_error(21),
                }
                true
            }
        }
    }

    fn report(&self) -> Report {
        let pose = self.pose();
        let mut joints = [0f32; 7];
        let mut speeds = [0f32; 7];
        for j in 0..6 {
            joints[j] = self.q[j] as f32;
            speeds[j] = self.qd[j] as f32;
        }
        Report {
            state: self.state,
            mode: self.mode,
            cmdnum: (self.queue.len() + self.active.is_some() as usize) as u16,
            joints,
            pose: pose.map(|v| v as f32),
            torques: [0.0; 7],
            brake_bits: if self.enabled { 0x3F } else { 0 },
            enable_bits: if self.enabled { 0x3F } else { 0 },
            error_code: self.error,
            warn_code: self.warn,
            collision_sens: self.collision_sens,
            teach_sens: self.teach_sens,
            tcp_speed: 0.0,
            joint_speeds: speeds,
            counter: self.counter,
            timestamp_us: self.epoch.elapsed().as_micros() as u64,
        }
    }

    fn snapshot(&self) -> SimSnapshot {
        SimSnapshot {
            state: self.state,
            mode: self.mode,
            error: self.error,
            warn: self.warn,
            enabled: self.enabled,
            joints: self.q,
            pose: self.pose(),
            joint_speeds: self.qd,
            queued: self.queue.len() + self.active.is_some() as usize,
            collision_sens: self.collision_sens,
            gripper_enabled: self.gripper.enabled,
            gripper_position: self.gripper.position,
            gripper_target: self.gripper.target,
            tool_outputs: self.tool_do,
        }
    }
}

fn mat_mul(a: &Mat3, b: &Mat3) -> Mat3 {
    std::array::from_fn(|i| std::array::from_fn(|j| (0..3).map(|k| a[i][k] * b[k][j]).sum()))
}
/// aᵀ b
fn mat_mul_t(a: &Mat3, b: &Mat3) -> Mat3 {
    std::array::from_fn(|i| std::array::from_fn(|j| (0..3).map(|k| a[k][i] * b[k][j]).sum()))
}
fn mat_vec(a: &Mat3, v: &[f64; 3]) -> [f64; 3] {
    std::array::from_fn(|i| (0..3).map(|k| a[i][k] * v[k]).sum())
}
fn norm3(v: &[f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

#[derive(Debug, Default)]
struct Faults {
    reply_delay: Duration,
    stall_reports: bool,
    /// Swallow requests without replying (a hung controller).
    mute: bool,
}

type Writer = Arc<Mutex<TcpStream>>;

struct Shared {
    cfg: SimConfig,
    arm: Mutex<Arm>,
    faults: Mutex<Faults>,
    conns: Mutex<HashMap<u64, Writer>>,
    report_conns: Mutex<Vec<TcpStream>>,
    log: Mutex<VecDeque<LoggedRequest>>,
    unhandled: Mutex<BTreeSet<u8>>,
    shutdown: AtomicBool,
    next_conn: AtomicU64,
    epoch: Instant,
}

const LOG_CAP: usize = 200_000;

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // A panicked thread must not take the simulator down with it.
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// Bound addresses of a running simulator.
#[derive(Debug, Clone)]
pub struct SimAddrs {
    pub command: SocketAddr,
    pub realtime: Option<SocketAddr>,
    pub real: Option<SocketAddr>,
    pub normal: Option<SocketAddr>,
    pub rich: Option<SocketAddr>,
    pub control: Option<SocketAddr>,
}

/// A running simulator. Dropping it shuts it down.
pub struct SimHandle {
    shared: Arc<Shared>,
    addrs: SimAddrs,
    threads: Vec<JoinHandle<()>>,
}

fn bind(host: &str, port: u16, what: &str) -> Result<TcpListener> {
    let l = TcpListener::bind((host, port))
        .with_context(|| format!("binding the {what} port {host}:{port}"))?;
    l.set_nonblocking(true)
        .with_context(|| format!("setting the {what} listener non-blocking"))?;
    Ok(l)
}

/// Starts the simulator on its own threads and returns at once.
pub fn start(cfg: SimConfig) -> Result<SimHandle> {
    let epoch = Instant::now();
    let cmd = bind(&cfg.host, cfg.port, "command")?;
    let realtime = cfg
        .realtime_port
        .map(|p| bind(&cfg.host, p, "real-time report"))
        .transpose()?;
    let real = cfg
        .real_port
        .map(|p| bind(&cfg.host, p, "real report"))
        .transpose()?;
    let normal = cfg
        .normal_port
        .map(|p| bind(&cfg.host, p, "normal report"))
        .transpose()?;
    let rich = cfg
        .rich_port
        .map(|p| bind(&cfg.host, p, "rich report"))
        .transpose()?;
    let control = cfg
        .control_port
        .map(|p| bind(&cfg.host, p, "control"))
        .transpose()?;
    let addrs = SimAddrs {
        command: cmd.local_addr()?,
        realtime: realtime.as_ref().map(|l| l.local_addr()).transpose()?,
        real: real.as_ref().map(|l| l.local_addr()).transpose()?,
        normal: normal.as_ref().map(|l| l.local_addr()).transpose()?,
        rich: rich.as_ref().map(|l| l.local_addr()).transpose()?,
        control: control.as_ref().map(|l| l.local_addr()).transpose()?,
    };
    let shared = Arc::new(Shared {
        cfg: cfg.clone(),
        arm: Mutex::new(Arm::new(epoch)),
        faults: Mutex::new(Faults::default()),
        conns: Mutex::new(HashMap::new()),
        report_conns: Mutex::new(Vec::new()),
        log: Mutex::new(VecDeque::new()),
        unhandled: Mutex::new(BTreeSet::new()),
        shutdown: AtomicBool::new(false),
        next_conn: AtomicU64::new(1),
        epoch,
    });
    let mut threads = Vec::new();
    {
        let s = shared.clone();
        threads.push(
            thread::Builder::new()
                .name("xarm-sim-physics".into())
                .spawn(move || physics_loop(s))?,
        );
    }
    {
        let s = shared.clone();
        threads.push(
            thread::Builder::new()
                .name("xarm-sim-502".into())
                .spawn(move || {
                    accept_loop(&s, cmd, |s, stream| {
                        let s = s.clone();
                        let _ = thread::Builder::new()
                            .name("xarm-sim-conn".into())
                            .spawn(move || command_conn(s, stream));
                    })
                })?,
        );
    }
    for (l, kind, hz) in [
        (real, ReportKind::Real, cfg.real_hz),
        (realtime, ReportKind::RealTime, cfg.realtime_hz),
        (normal, ReportKind::Normal, cfg.normal_hz),
        (rich, ReportKind::Rich, cfg.rich_hz),
    ] {
        let Some(l) = l else { continue };
        let s = shared.clone();
        threads.push(
            thread::Builder::new()
                .name("xarm-sim-report".into())
                .spawn(move || {
                    accept_loop(&s, l, move |s, stream| {
                        let s = s.clone();
                        let _ = thread::Builder::new()
                            .name("xarm-sim-report-conn".into())
                            .spawn(move || report_conn(s, stream, kind, hz));
                    })
                })?,
        );
    }
    if let Some(l) = control {
        let s = shared.clone();
        threads.push(
            thread::Builder::new()
                .name("xarm-sim-control".into())
                .spawn(move || {
                    accept_loop(&s, l, |s, stream| {
                        let s = s.clone();
                        let _ = thread::Builder::new()
                            .name("xarm-sim-control-conn".into())
                            .spawn(move || control_conn(s, stream));
                    })
                })?,
        );
    }
    Ok(SimHandle {
        shared,
        addrs,
        threads,
    })
}

/// Runs the simulator until the process is stopped (the `unimem xarm-sim` entry point).
pub fn run_simulator(cfg: SimConfig) -> Result<()> {
    let h = start(cfg)?;
    let a = h.addrs();
    eprintln!(
        "xarm-sim: command {} | real-time {:?} | real {:?} | normal {:?} | rich {:?} | control {:?} | {}",
        a.command, a.realtime, a.real, a.normal, a.rich, a.control, h.shared.cfg.version
    );
    while !h.shared.shutdown.load(Ordering::Relaxed) {
        thread::sleep(Duration::from_millis(200));
    }
    Ok(())
}

fn accept_loop(s: &Arc<Shared>, l: TcpListener, on_conn: impl Fn(&Arc<Shared>, TcpStream)) {
    while !s.shutdown.load(Ordering::Relaxed) {
        match l.accept() {
            Ok((stream, _)) => {
                if stream.set_nonblocking(false).is_ok() {
                    let _ = stream.set_nodelay(true);
                    on_conn(s, stream);
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                thread::sleep(Duration::from_millis(5))
            }
            Err(_) => thread::sleep(Duration::from_millis(20)),
        }
    }
}

fn flush_outbox(s: &Shared, out: Vec<(u64, Vec<u8>)>) {
    if out.is_empty() {
        return;
    }
    let conns = lock(&s.conns);
    for (conn, frame) in out {
        if let Some(w) = conns.get(&conn) {
            let _ = protocol::write_all(&mut *lock(w), &frame);
        }
    }
}

fn maybe_realtime(s: &Shared, prio: i32) {
    if s.cfg.realtime {
        if let Err(e) = super::rt::set_realtime_priority(prio) {
            eprintln!("xarm-sim: {e}");
        }
    }
}

fn physics_loop(s: Arc<Shared>) {
    maybe_realtime(&s, 70);
    let period = Duration::from_secs_f64(1.0 / s.cfg.tick_hz.max(1.0));
    let mut next = Instant::now() + period;
    let mut last = Instant::now();
    while !s.shutdown.load(Ordering::Relaxed) {
        let now = Instant::now();
        if next > now {
            thread::sleep(next - now);
        }
        next += period;
        let now = Instant::now();
        if now > next + period * 10 {
            next = now + period; // fell far behind: do not try to catch up
        }
        let dt = (now - last).as_secs_f64().min(0.1);
        last = now;
        let out = {
            let mut arm = lock(&s.arm);
            arm.step(dt, now);
            std::mem::take(&mut arm.outbox)
        };
        flush_outbox(&s, out);
    }
}

fn command_conn(s: Arc<Shared>, stream: TcpStream) {
    maybe_realtime(&s, 75);
    let id = s.next_conn.fetch_add(1, Ordering::Relaxed);
    let Ok(wr) = stream.try_clone() else { return };
    let writer: Writer = Arc::new(Mutex::new(wr));
    lock(&s.conns).insert(id, writer.clone());
    let mut rd = std::io::BufReader::new(stream);
    while !s.shutdown.load(Ordering::Relaxed) {
        let req = match protocol::read_request(&mut rd) {
            Ok(r) => r,
            Err(_) => break,
        };
        {
            let mut log = lock(&s.log);
            if log.len() >= LOG_CAP {
                log.pop_front();
            }
            log.push_back(LoggedRequest {
                at: s.epoch.elapsed(),
                tid: req.tid,
                protocol: req.protocol,
                register: req.register,
                params: req.params.clone(),
            });
        }
        let (delay, mute) = {
            let f = lock(&s.faults);
            (f.reply_delay, f.mute)
        };
        // Heartbeat (protocol 1) and standard Modbus (protocol 0) get no reply here.
        if req.protocol != protocol::PROTOCOL_PRIVATE
            && req.protocol != protocol::PROTOCOL_PRIVATE_HEARTBEAT
        {
            continue;
        }
        let (reply, out) = {
            let mut arm = lock(&s.arm);
            let r = handle_request(&s, &mut arm, id, &req);
            (r, std::mem::take(&mut arm.outbox))
        };
        if mute {
            continue;
        }
        if !delay.is_zero() {
            thread::sleep(delay);
        }
        if protocol::write_all(&mut *lock(&writer), &reply).is_err() {
            break;
        }
        flush_outbox(&s, out);
    }
    lock(&s.conns).remove(&id);
    lock(&s.arm).feedback_mask.remove(&id);
}

fn f32s<const N: usize>(p: &[u8]) -> Option<[f64; N]> {
    protocol::get_f32s::<N>(p, 0).map(|a| a.map(|v| v as f64))
}

fn nul_padded(s: &str, n: usize) -> Vec<u8> {
    let mut b = s.as_bytes().to_vec();
    b.truncate(n);
    b.resize(n, 0);
    b
}

/// Handles one request and returns the full reply frame.
fn handle_request(s: &Shared, arm: &mut Arm, conn: u64, req: &RequestFrame) -> Vec<u8> {
    let p = &req.params[..];
    let mut out: Vec<u8> = Vec::new();
    let motion_ok = arm.ready();
    let fb = |arm: &Arm| {
        let mask = arm.feedback_mask.get(&conn).copied().unwrap_or(0);
        (mask != 0).then_some(FeedbackReq {
            conn,
            tid: req.tid,
            protocol: req.protocol,
            register: req.register,
            mask,
        })
    };
    let mut bad_params = false;
    match req.register {
        reg::GET_VERSION => out = nul_padded(&s.cfg.version, 40),
        reg::GET_ROBOT_SN => {
            let mut b = s.cfg.robot_sn.as_bytes().to_vec();
            b.push(0);
            b.extend_from_slice(s.cfg.control_box_sn.as_bytes());
            b.truncate(40);
            b.resize(40, 0);
            out = b;
        }
        reg::CHECK_VERIFY => out = vec![0],
        reg::MOTION_ENABLE => match p {
            [joint, on] if (1..=8).contains(joint) => {
                arm.enabled = *on != 0;
                arm.system_reset();
                if !arm.enabled {
                    arm.state = 4;
                }
            }
            _ => bad_params = true,
        },
        reg::SET_STATE => match p {
            [0] => {
                if arm.error == 0 && arm.enabled {
                    arm.state = if arm.active.is_some() || !arm.queue.is_empty() {
                        1
                    } else {
                        2
                    };
                }
            }
            [3] => {
                if arm.state == 1 || arm.state == 2 {
                    arm.state = 3;
                }
            }
            [4] => {
                arm.halt_motion();
                arm.state = 4;
            }
            _ => bad_params = true,
        },
        reg::GET_STATE => out = vec![arm.state],
        reg::GET_CMDNUM => {
            out = ((arm.queue.len() + arm.active.is_some() as usize) as u16)
                .to_be_bytes()
                .to_vec()
        }
        reg::GET_ERR_WARN => out = vec![arm.error, arm.warn],
        reg::CLEAN_ERR => {
            if arm.error != 0 {
                arm.error = 0;
                arm.system_reset();
            }
        }
        reg::CLEAN_WARN => arm.warn = 0,
        reg::SET_MODE => match p.first() {
            Some(&m) if protocol::Mode::from_u8(m).is_some() => {
                arm.mode = m;
                arm.system_reset();
            }
            _ => bad_params = true,
        },
        reg::SET_COLLISION_SENS => match p {
            [v] if *v <= 5 => arm.collision_sens = *v,
            _ => bad_params = true,
        },
        reg::SET_FEEDBACK_TYPE => match p {
            [m] => {
                arm.feedback_mask.insert(conn, *m);
            }
            _ => bad_params = true,
        },
        reg::FEEDBACK_CHECK => {
            let f = fb(arm);
            arm.queue.push_back(Motion {
                kind: MotionKind::Check,
                speed: 0.0,
                feedback: f,
            });
        }
        reg::MOVE_LINE => {
            // Old form: 9 f32; common form: 10 f32 + 3 or 4 bytes.
            let pose = f32s::<6>(p);
            let speed = protocol::get_f32(p, 6);
            match (pose, speed) {
                (Some(pose), Some(speed)) if p.len() == 36 || p.len() == 43 || p.len() == 44 => {
                    if p.len() >= 43 && (p[40] != 0 || p[41] != 0) {
                        // Tool-frame and axis-angle forms are not modelled.
                        arm.warn = 12;
                    } else if motion_ok && matches!(arm.mode, 0 | 6 | 7) {
                        let f = fb(arm);
                        if arm.mode != 0 {
                            arm.halt_motion();
                        }
                        arm.queue.push_back(Motion {
                            kind: MotionKind::Line(pose),
                            speed: speed as f64,
                            feedback: f,
                        });
                        arm.state = 1;
                    }
                    out = if p.len() >= 43 {
                        vec![0, 0, 0]
                    } else {
                        vec![0, 0]
                    };
                }
                _ => bad_params = true,
            }
        }
        reg::MOVE_JOINT | reg::MOVE_HOME => {
            let parsed = if req.register == reg::MOVE_JOINT {
                f32s::<7>(p)
                    .zip(protocol::get_f32(p, 7))
                    .map(|(j, v)| ([j[0], j[1], j[2], j[3], j[4], j[5]], v))
            } else {
                protocol::get_f32(p, 0).map(|v| ([0.0; 6], v))
            };
            match parsed {
                Some((joints, speed)) => {
                    if motion_ok && matches!(arm.mode, 0 | 6 | 7) {
                        let f = fb(arm);
                        if arm.mode != 0 {
                            arm.halt_motion();
                        }
                        arm.queue.push_back(Motion {
                            kind: MotionKind::Joint(joints),
                            speed: speed as f64,
                            feedback: f,
                        });
                        arm.state = 1;
                    }
                    // A trailing only_check_type byte selects the 3-byte reply.
                    out = if p.len() % 4 == 1 {
                        vec![0, 0, 0]
                    } else {
                        vec![0, 0]
                    };
                }
                None => bad_params = true,
            }
        }
        reg::SERVO_J => match f32s::<7>(p) {
            Some(j) if p.len() >= 40 => {
                if motion_ok && arm.mode == 1 {
                    let t = [j[0], j[1], j[2], j[3], j[4], j[5]];
                    if t.iter().enumerate().any(|(i, v)| {
                        *v < XARM6_JOINT_LIMITS[i][0] || *v > XARM6_JOINT_LIMITS[i][1]
                    }) {
                        arm.raise_error(23);
                    } else {
                        arm.servo_target = Some(t);
                    }
                }
            }
            _ => bad_params = true,
        },
        reg::SERVO_CART => match (f32s::<6>(p), protocol::get_f32(p, 8)) {
            (Some(pose), Some(tool)) => {
                if motion_ok && arm.mode == 1 {
                    let seed = arm.servo_target.unwrap_or(arm.q);
                    let target = if tool != 0.0 {
                        let (r, pp) = kinematics::fk_mat(&seed);
                        let d = mat_vec(&r, &[pose[0], pose[1], pose[2]]);
                        let r1 = mat_mul(&r, &kinematics::rpy_to_mat(pose[3], pose[4], pose[5]));
                        let rpy = kinematics::mat_to_rpy(&r1);
                        [
                            pp[0] + d[0],
                            pp[1] + d[1],
                            pp[2] + d[2],
                            rpy[0],
                            rpy[1],
                            rpy[2],
                        ]
                    } else {
                        pose
                    };
                    match kinematics::ik(&target, &seed, &XARM6_JOINT_LIMITS) {
                        Some(q) => arm.servo_target = Some(q),
                        None => arm.warn = 14,
                    }
                }
            }
            _ => bad_params = true,
        },
        reg::VC_JOINT_VELOCITY => match f32s::<7>(p) {
            Some(v) if p.len() >= 29 => {
                let dur = protocol::get_f32(&p[29..], 0).map(|d| d as f64);
                if motion_ok && arm.mode == 4 {
                    let until = dur
                        .filter(|d| *d > 0.0)
                        .map(|d| Instant::now() + Duration::from_secs_f64(d));
                    arm.velocity =
                        Some((Velocity::Joint([v[0], v[1], v[2], v[3], v[4], v[5]]), until));
                }
            }
            _ => bad_params = true,
        },
        reg::VC_CART_VELOCITY => match f32s::<6>(p) {
            Some(v) if p.len() >= 25 => {
                let tool = p[24] != 0;
                let dur = protocol::get_f32(&p[25..], 0).map(|d| d as f64);
                if motion_ok && arm.mode == 5 {
                    let until = dur
                        .filter(|d| *d > 0.0)
                        .map(|d| Instant::now() + Duration::from_secs_f64(d));
                    arm.velocity = Some((Velocity::Cartesian { v, tool }, until));
                }
            }
            _ => bad_params = true,
        },
        reg::GET_TCP_POSE => {
            let pose = arm.pose();
            protocol::put_f32s(&mut out, &pose.map(|v| v as f32));
        }
        reg::GET_JOINT_POS => {
            let n = p
                .first()
                .map(|n| (n & 0x0F) as usize)
                .unwrap_or(1)
                .clamp(1, 3);
            let mut q = [0f32; 7];
            let mut qd = [0f32; 7];
            for j in 0..6 {
                q[j] = arm.q[j] as f32;
                qd[j] = arm.qd[j] as f32;
            }
            protocol::put_f32s(&mut out, &q);
            if n >= 2 {
                protocol::put_f32s(&mut out, &qd);
            }
            if n >= 3 {
                protocol::put_f32s(&mut out, &[0.0; 7]);
            }
        }
        reg::GET_FK => match f32s::<6>(p) {
            Some(q) => protocol::put_f32s(&mut out, &kinematics::fk(&q).map(|v| v as f32)),
            None => bad_params = true,
        },
        reg::GET_IK => match f32s::<6>(p) {
            Some(pose) => match kinematics::ik(&pose, &arm.q, &XARM6_JOINT_LIMITS) {
                Some(q) => {
                    let mut j = [0f32; 7];
                    for i in 0..6 {
                        j[i] = q[i] as f32;
                    }
                    protocol::put_f32s(&mut out, &j);
                }
                None => {
                    arm.warn = 14;
                    protocol::put_f32s(&mut out, &[0.0; 7]);
                }
            },
            None => bad_params = true,
        },
        reg::RS485_RTU => match p.split_first() {
            Some((&host, rtu)) if host == gripper::HOST_ID => {
                out.push(host);
                // No such slave: a real bus times out; reply with the host id only.
                if let Some(r) = arm.gripper.handle(rtu) {
                    out.extend(r);
                }
            }
            _ => bad_params = true,
        },
        reg::TGPIO_R16 => match p {
            [0x09, hi, lo] => {
                let addr = u16::from_be_bytes([*hi, *lo]);
                let val: i32 = match addr {
                    gripper::ADDR_BAUD => gripper::BAUD_2M_INDEX,
                    0x0A14 => 0,
                    0x0A16 | 0x0A17 => 0,
                    0x0A18 => arm.tool_do as i32,
                    _ => 0,
                };
                // Four bytes read as a big-endian i32 (uxbus_cmd.py tgpio_addr_r16); no host id.
                out.extend_from_slice(&val.to_be_bytes());
            }
            _ => bad_params = true,
        },
        reg::TGPIO_W16 => match p {
            [0x09, hi, lo, rest @ ..] if rest.len() >= 4 => {
                let addr = u16::from_be_bytes([*hi, *lo]);
                let v = protocol::get_f32(rest, 0).unwrap_or(0.0) as u32;
                if addr == 0x0A15 || addr == 0x1A15 {
                    // value = mask << 8 | bits
                    let mask = (v >> 8) as u16;
                    let bits = (v & 0xFF) as u16;
                    arm.tool_do = (arm.tool_do & !mask) | (bits & mask);
                }
            }
            _ => bad_params = true,
        },
        other => {
            lock(&s.unhandled).insert(other);
        }
    }
    if bad_params {
        arm.warn = 12;
    }
    protocol::encode_response(req.tid, req.protocol, req.register, arm.state_byte(), &out)
}

fn report_conn(s: Arc<Shared>, mut stream: TcpStream, kind: ReportKind, hz: f64) {
    maybe_realtime(&s, 60);
    if let Ok(c) = stream.try_clone() {
        lock(&s.report_conns).push(c);
    }
    let rich = RichStatic {
        firmware: s
            .cfg
            .version
            .rsplit(',')
            .next()
            .unwrap_or("v2.5.0")
            .to_string(),
        ..RichStatic::default()
    };
    let period = Duration::from_secs_f64(1.0 / hz.max(0.1));
    let mut next = Instant::now();
    while !s.shutdown.load(Ordering::Relaxed) {
        if !lock(&s.faults).stall_reports {
            let frame = report::encode(kind, &lock(&s.arm).report(), &rich);
            if stream.write_all(&frame).is_err() {
                break;
            }
        }
        next += period;
        let now = Instant::now();
        if next > now {
            thread::sleep(next - now);
        } else {
            next = now;
        }
    }
}

fn control_conn(s: Arc<Shared>, stream: TcpStream) {
    let Ok(mut w) = stream.try_clone() else {
        return;
    };
    let rd = BufReader::new(stream);
    for line in rd.lines() {
        let Ok(line) = line else { break };
        let reply = match apply_control(&s, line.trim()) {
            Ok(msg) => format!("ok {msg}\n"),
            Err(e) => format!("err {e}\n"),
        };
        if w.write_all(reply.as_bytes()).is_err() {
            break;
        }
    }
}

fn apply_control(s: &Shared, line: &str) -> Result<String, String> {
    let mut it = line.split_whitespace();
    let cmd = it.next().unwrap_or("");
    let arg = it.next();
    let num = |a: Option<&str>| {
        a.and_then(|v| v.parse::<u64>().ok())
            .ok_or_else(|| format!("'{cmd}' needs a number"))
    };
    match cmd {
        "error" => {
            let c = num(arg)?;
            lock(&s.arm).raise_error(c.min(255) as u8);
            Ok(format!("error {c}"))
        }
        "warn" => {
            let c = num(arg)?;
            lock(&s.arm).warn = c.min(255) as u8;
            Ok(format!("warn {c}"))
        }
        "delay" => {
            let ms = num(arg)?;
            lock(&s.faults).reply_delay = Duration::from_millis(ms);
            Ok(format!("delay {ms} ms"))
        }
        "mute" | "stall" => {
            let on = match arg {
                Some("on") => true,
                Some("off") => false,
                _ => return Err(format!("'{cmd}' needs on|off")),
            };
            if cmd == "mute" {
                lock(&s.faults).mute = on;
            } else {
                lock(&s.faults).stall_reports = on;
            }
            Ok(format!("{cmd} {on}"))
        }
        "drop" => {
            drop_all(s);
            Ok("dropped".into())
        }
        "status" => {
            let a = lock(&s.arm).snapshot();
            Ok(format!("state {} mode {} error {} warn {} joints {:?}", a.state, a.mode, a.error, a.warn, a.joints))
        }
        _ => Err(format!("unknown command '{cmd}' (error N | warn N | delay MS | mute on|off | stall on|off | drop | status)")),
    }
}

fn drop_all(s: &Shared) {
    for (_, w) in lock(&s.conns).drain() {
        let _ = lock(&w).shutdown(std::net::Shutdown::Both);
    }
    for c in lock(&s.report_conns).drain(..) {
        let _ = c.shutdown(std::net::Shutdown::Both);
    }
}

impl SimHandle {
    pub fn addrs(&self) -> SimAddrs {
        self.addrs.clone()
    }
    pub fn snapshot(&self) -> SimSnapshot {
        lock(&self.shared.arm).snapshot()
    }
    /// Every request received so far (newest last, capped).
    pub fn requests(&self) -> Vec<LoggedRequest> {
        lock(&self.shared.log).iter().cloned().collect()
    }
    pub fn clear_requests(&self) {
        lock(&self.shared.log).clear();
    }
    /// Registers the simulator received but does not implement.
    pub fn unhandled_registers(&self) -> Vec<u8> {
        lock(&self.shared.unhandled).iter().copied().collect()
    }
    /// Puts the controller into an error state (as a real fault would).
    pub fn inject_error(&self, code: u8) {
        lock(&self.shared.arm).raise_error(code);
    }
    pub fn inject_warning(&self, code: u8) {
        lock(&self.shared.arm).warn = code;
    }
    /// Delays every reply by `d`.
    pub fn set_reply_delay(&self, d: Duration) {
        lock(&self.shared.faults).reply_delay = d;
    }
    /// Receives requests but never replies.
    pub fn set_mute(&self, on: bool) {
        lock(&self.shared.faults).mute = on;
    }
    /// Keeps report sockets open but stops sending frames.
    pub fn stall_reports(&self, on: bool) {
        lock(&self.shared.faults).stall_reports = on;
    }
    /// Closes every command and report connection.
    pub fn drop_connections(&self) {
        drop_all(&self.shared);
    }
    /// Applies one fault-injection line, as the control port does.
    pub fn apply_control_line(&self, line: &str) -> Result<String, String> {
        apply_control(&self.shared, line)
    }
    pub fn shutdown(&mut self) {
        self.shared.shutdown.store(true, Ordering::Relaxed);
        drop_all(&self.shared);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

impl Drop for SimHandle {
    fn drop(&mut self) {
        self.shutdown();
    }
}
