//! Threaded client for the xArm command port (502) and one report port.
//!
//! One request is in flight at a time (the controller answers in order); methods take `&self`
//! so a watchdog or an e-stop can share the client across threads.

use std::io::{BufReader, ErrorKind, Read};
use std::net::{TcpStream, ToSocketAddrs};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, Weak};
use std::thread;
use std::time::{Duration, Instant};

use super::gripper::{self, GripperReplyError};
use super::protocol::{
    self, controller_error_meaning, reg, state_bits, ArmState, Command, Mode, ResponseFrame,
    VersionInfo, PROTOCOL_PRIVATE, PROTOCOL_PRIVATE_HEARTBEAT, REG_FEEDBACK_FRAME,
};
use super::report::{self, FrameReader, Report, ReportKind};

/// Errors of the driver. Callers match on the kind to decide whether to stop, retry or clear.
#[derive(Debug, thiserror::Error)]
pub enum XArmError {
    #[error("cannot connect to the xArm at {addr}: {source}")]
    Connect {
        addr: String,
        source: std::io::Error,
    },
    #[error("lost the connection to the xArm: {0}")]
    Disconnected(String),
    #[error("no reply to register {register} within {after:?}")]
    Timeout { register: u8, after: Duration },
    #[error("protocol error: {0}")]
    Protocol(String),
    #[error("controller error {code}: {meaning}")]
    Controller { code: u8, meaning: &'static str },
    #[error("controller warning {code}: {meaning}")]
    Warning { code: u8, meaning: &'static str },
    #[error("the arm is not ready to move (state {state:?}); enable it, set the mode, then set_state(0)")]
    NotReady { state: ArmState },
    #[error("the arm stopped while waiting for motion (state {state:?})")]
    Stopped { state: ArmState },
    #[error("gripper: {0}")]
    Gripper(#[from] GripperReplyError),
    #[error(
        "tool RS485 baud index is {0}, the gripper needs 11 (2 Mbps); set it with UFACTORY Studio"
    )]
    GripperBaud(i32),
    #[error("the version reply {0:?} cannot be parsed")]
    BadVersion(String),
    #[error("the report stream is stalled: last frame {age:?} ago")]
    ReportStalled { age: Duration },
    #[error("no report stream is connected")]
    NoReport,
    #[error("no report frame has arrived yet")]
    NoReportYet,
    #[error("safety stop: {0}")]
    SafetyStop(String),
}

pub type XResult<T> = std::result::Result<T, XArmError>;

/// How to connect.
#[derive(Debug, Clone)]
pub struct ClientConfig {
    pub host: String,
    pub port: u16,
    /// Report stream to follow, with its port; `None` for command-port only.
    pub report: Option<(ReportKind, u16)>,
    /// Reply timeout of ordinary requests (the SDK uses 2 s).
    pub timeout: Duration,
    pub connect_timeout: Duration,
    /// Send a get_state when the link was idle this long (the SDK: 30 s; we poll sooner).
    pub keepalive: Duration,
}

impl ClientConfig {
    pub fn new(host: &str) -> ClientConfig {
        ClientConfig {
            host: host.to_string(),
            port: 502,
            report: Some((ReportKind::Real, report::PORT_REAL)),
            timeout: Duration::from_secs(2),
            connect_timeout: Duration::from_secs(3),
            keepalive: Duration::from_secs(5),
        }
    }
}

struct Conn {
    writer: TcpStream,
    reader: TcpStream,
    /// Bytes received but not yet framed.
    rx: Vec<u8>,
    next_tid: u16,
    protocol: u16,
    last_comm: Instant,
}

/// Latest report frame and when it came.
#[derive(Debug, Clone)]
pub struct ReportSample {
    pub report: Report,
    pub at: Instant,
    pub frames: u64,
}

struct ReportState {
    latest: Mutex<Option<ReportSample>>,
    closed: AtomicBool,
    error: Mutex<Option<String>>,
}

pub struct XArmClient {
    conn: Mutex<Conn>,
    dead: Mutex<Option<String>>,
    version: VersionInfo,
    report: Option<Arc<ReportState>>,
    timeout: Duration,
    gripper_baud_ok: AtomicBool,
    last_warning: Mutex<u8>,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

fn connect_tcp(host: &str, port: u16, timeout: Duration) -> XResult<TcpStream> {
    let addr = format!("{host}:{port}");
    let mut last = std::io::Error::new(ErrorKind::NotFound, "no address");
    let addrs = addr.to_socket_addrs().map_err(|e| XArmError::Connect {
        addr: addr.clone(),
        source: e,
    })?;
    for a in addrs {
        match TcpStream::connect_timeout(&a, timeout) {
            Ok(s) => {
                let _ = s.set_nodelay(true);
                return Ok(s);
            }
            Err(e) => last = e,
        }
    }
    Err(XArmError::Connect { addr, source: last })
}

impl XArmClient {
    /// Connects, reads the version with protocol 2, then switches to protocol 3 (fw >= 1.8.6),
    /// as SDK 1.18.4 does; opens the report stream if configured.
    pub fn connect(cfg: &ClientConfig) -> XResult<Arc<XArmClient>> {
        let stream = connect_tcp(&cfg.host, cfg.port, cfg.connect_timeout)?;
        let reader = stream
            .try_clone()
            .map_err(|e| XArmError::Disconnected(e.to_string()))?;
        let mut conn = Conn {
            writer: stream,
            reader,
            rx: Vec::with_capacity(1024),
            next_tid: 1,
            protocol: PROTOCOL_PRIVATE,
            last_comm: Instant::now(),
        };
        let resp = exchange(&mut conn, &Command::GetVersion, cfg.timeout)?;
        let version = VersionInfo::parse(&resp.params).ok_or_else(|| {
            XArmError::BadVersion(String::from_utf8_lossy(&resp.params).into_owned())
        })?;
        if version.firmware_at_least(1, 8, 6) {
            conn.protocol = PROTOCOL_PRIVATE_HEARTBEAT;
        }
        let report = match cfg.report {
            Some((kind, port)) => Some(start_report(&cfg.host, port, kind, cfg.connect_timeout)?),
            None => None,
        };
        let client = Arc::new(XArmClient {
            conn: Mutex::new(conn),
            dead: Mutex::new(None),
            version,
            report,
            timeout: cfg.timeout,
            gripper_baud_ok: AtomicBool::new(false),
            last_warning: Mutex::new(0),
        });
        start_keepalive(Arc::downgrade(&client), cfg.keepalive);
        Ok(client)
    }

    pub fn version(&self) -> &VersionInfo {
        &self.version
    }

    /// `Some(reason)` once the link is gone; every later call fails with `Disconnected`.
    pub fn link_lost(&self) -> Option<String> {
        lock(&self.dead).clone()
    }

    /// The last warning code seen in a reply (warnings do not fail calls).
    pub fn last_warning(&self) -> u8 {
        *lock(&self.last_warning)
    }

    /// Sends one command and returns the raw reply (state byte not interpreted).
    pub fn request(&self, cmd: &Command, timeout: Duration) -> XResult<ResponseFrame> {
        if let Some(why) = self.link_lost() {
            return Err(XArmError::Disconnected(why));
        }
        let r = exchange(&mut lock(&self.conn), cmd, timeout);
        if let Err(XArmError::Disconnected(why)) = &r {
            *lock(&self.dead) = Some(why.clone());
        }
        r
    }

    /// Sends a command and turns an error bit into `Controller`, and (for motion) a not-ready
    /// bit into `NotReady`.
    fn call(&self, cmd: &Command, motion: bool) -> XResult<ResponseFrame> {
        let r = self.request(cmd, self.timeout)?;
        if r.state & state_bits::ERROR != 0 {
            let (err, _) = self.get_err_warn()?;
            return Err(XArmError::Controller {
                code: err,
                meaning: controller_error_meaning(err),
            });
        }
        if r.state & state_bits::WARNING != 0 && *lock(&self.last_warning) == 0 {
            if let Ok(resp) = self.request(&Command::GetErrWarn, self.timeout) {
                if let Some(&w) = resp.params.get(1) {
                    *lock(&self.last_warning) = w;
                }
            }
        }
        if motion && r.state & state_bits::NOT_READY != 0 {
            let state = self.get_state()?;
            return Err(XArmError::NotReady { state });
        }
        Ok(r)
    }

    // ---- system and state ----------------------------------------------------------------

    pub fn get_state_raw(&self) -> XResult<u8> {
        let r = self.request(&Command::GetState, self.timeout)?;
        r.params
            .first()
            .copied()
            .ok_or_else(|| XArmError::Protocol("get_state reply without a state byte".into()))
    }

    pub fn get_state(&self) -> XResult<ArmState> {
        self.get_state_raw().map(ArmState::from_u8)
    }

    /// `(error, warning)` codes.
    pub fn get_err_warn(&self) -> XResult<(u8, u8)> {
        let r = self.request(&Command::GetErrWarn, self.timeout)?;
        match r.params[..] {
            [e, w, ..] => Ok((e, w)),
            _ => Err(XArmError::Protocol(
                "get_err_warn reply shorter than 2 bytes".into(),
            )),
        }
    }

    /// The error as a typed value, `Ok(())` when there is none.
    pub fn check_error(&self) -> XResult<()> {
        let (e, w) = self.get_err_warn()?;
        *lock(&self.last_warning) = w;
        if e != 0 {
            return Err(XArmError::Controller {
                code: e,
                meaning: controller_error_meaning(e),
            });
        }
        Ok(())
    }

    pub fn get_cmdnum(&self) -> XResult<u16> {
        let r = self.request(&Command::GetCmdNum, self.timeout)?;
        match r.params[..] {
            [a, b, ..] => Ok(u16::from_be_bytes([a, b])),
            _ => Err(XArmError::Protocol(
                "get_cmdnum reply shorter than 2 bytes".into(),
            )),
        }
    }

    pub fn clean_error(&self) -> XResult<()> {
        self.request(&Command::CleanError, self.timeout).map(drop)
    }

    pub fn clean_warn(&self) -> XResult<()> {
        *lock(&self.last_warning) = 0;
        self.request(&Command::CleanWarn, self.timeout).map(drop)
    }

    pub fn motion_enable(&self, on: bool) -> XResult<()> {
        self.request(
            &Command::MotionEnable {
                joint: 8,
                enable: on,
            },
            self.timeout.max(Duration::from_secs(5)),
        )
        .map(drop)
    }

    pub fn set_mode(&self, mode: Mode) -> XResult<()> {
        self.call(
            &Command::SetMode {
                mode: mode as u8,
                detection: 0,
            },
            false,
        )
        .map(drop)
    }

    pub fn set_state(&self, state: u8) -> XResult<()> {
        self.call(&Command::SetState(state), false).map(drop)
    }

    pub fn set_collision_sensitivity(&self, s: u8) -> XResult<()> {
        self.call(&Command::SetCollisionSensitivity(s.min(5)), false)
            .map(drop)
    }

    /// The canonical start-up: clean_error, clean_warn, motion_enable, set_mode, set_state(0),
    /// then waits until the state is below 4.
    pub fn startup(&self, mode: Mode) -> XResult<()> {
        self.clean_error()?;
        self.clean_warn()?;
        self.motion_enable(true)?;
        self.set_mode(mode)?;
        self.set_state(0)?;
        let until = Instant::now() + Duration::from_secs(2);
        loop {
            let s = self.get_state()?;
            if s.can_move() {
                return self.check_error();
            }
            if Instant::now() > until {
                self.check_error()?;
                return Err(XArmError::NotReady { state: s });
            }
            thread::sleep(Duration::from_millis(20));
        }
    }

    /// E-stop as the SDK does it: set_state(4) until the state reads 4.
    pub fn emergency_stop(&self) -> XResult<()> {
        let mut last = None;
        for _ in 0..5 {
            let _ = self.request(&Command::SetState(4), self.timeout);
            match self.get_state() {
                Ok(ArmState::Stopped) => return Ok(()),
                Ok(s) => last = Some(XArmError::Stopped { state: s }),
                Err(e) => last = Some(e),
            }
        }
        Err(last.unwrap_or_else(|| XArmError::Protocol("emergency stop did not take".into())))
    }

    // ---- reads -----------------------------------------------------------------------------

    /// `[x, y, z (mm), roll, pitch, yaw (rad)]`.
    pub fn get_position(&self) -> XResult<[f64; 6]> {
        let r = self.request(&Command::GetPosition, self.timeout)?;
        protocol::get_f32s::<6>(&r.params, 0)
            .map(|a| a.map(|v| v as f64))
            .ok_or_else(|| {
                XArmError::Protocol(format!(
                    "get_position reply has {} bytes, need 24",
                    r.params.len()
                ))
            })
    }

    /// Six joint angles, rad.
    pub fn get_joints(&self) -> XResult<[f64; 6]> {
        let r = self.request(&Command::GetServoAngle(None), self.timeout)?;
        protocol::get_f32s::<6>(&r.params, 0)
            .map(|a| a.map(|v| v as f64))
            .ok_or_else(|| {
                XArmError::Protocol(format!(
                    "get_servo_angle reply has {} bytes, need 24",
                    r.params.len()
                ))
            })
    }

    /// Positions, velocities and efforts of the six joints (reg 42 with n = 3).
    pub fn get_joint_states(&self) -> XResult<[[f64; 6]; 3]> {
        let r = self.request(&Command::GetServoAngle(Some(3)), self.timeout)?;
        let mut out = [[0.0; 6]; 3];
        for (k, row) in out.iter_mut().enumerate() {
            let v = protocol::get_f32s::<6>(&r.params, 7 * k).ok_or_else(|| {
                XArmError::Protocol(format!(
                    "get_joint_states reply has {} bytes, need 84",
                    r.params.len()
                ))
            })?;
            *row = v.map(|x| x as f64);
        }
        Ok(out)
    }

    /// Forward kinematics computed by the controller.
    pub fn forward_kinematics(&self, joints: [f64; 6]) -> XResult<[f64; 6]> {
        let mut q = [0f32; 7];
        for i in 0..6 {
            q[i] = joints[i] as f32;
        }
        let r = self.call(&Command::GetFk(q), false)?;
        protocol::get_f32s::<6>(&r.params, 0)
            .map(|a| a.map(|v| v as f64))
            .ok_or_else(|| XArmError::Protocol("get_fk reply shorter than 24 bytes".into()))
    }

    // ---- motion ----------------------------------------------------------------------------

    /// Queued linear move (mode 0). Non-finite coordinates are sent as +inf = keep.
    pub fn move_line(&self, pose: [f64; 6], speed: f64, acc: f64) -> XResult<()> {
        let p = pose.map(|v| {
            if v.is_finite() {
                v as f32
            } else {
                f32::INFINITY
            }
        });
        self.call(
            &Command::MoveLine {
                pose: p,
                speed: speed as f32,
                acc: acc as f32,
                mvtime: 0.0,
                radius: -1.0,
                coord: 0,
                is_axis_angle: false,
                only_check_type: 0,
            },
            true,
        )
        .map(drop)
    }

    /// Queued joint move (mode 0), speed rad/s, acc rad/s^2.
    pub fn move_joint(&self, joints: [f64; 6], speed: f64, acc: f64) -> XResult<()> {
        let mut q = [0f32; 7];
        for i in 0..6 {
            q[i] = joints[i] as f32;
        }
        self.call(
            &Command::MoveJoint {
                joints: q,
                speed: speed as f32,
                acc: acc as f32,
                mvtime: 0.0,
            },
            true,
        )
        .map(drop)
    }

    pub fn move_home(&self, speed: f64, acc: f64) -> XResult<()> {
        self.call(
            &Command::MoveGohome {
                speed: speed as f32,
                acc: acc as f32,
                mvtime: 0.0,
            },
            true,
        )
        .map(drop)
    }

    /// Waits until queued motion ends: state leaves 1 and the queue is empty.
    pub fn wait_motion(&self, timeout: Duration) -> XResult<()> {
        let until = Instant::now() + timeout;
        let mut idle = 0;
        loop {
            let raw = self.get_state_raw()?;
            match ArmState::from_u8(raw) {
                ArmState::Ready => {
                    idle += 1;
                    if idle >= 2 {
                        return self.check_error();
                    }
                }
                ArmState::Moving | ArmState::Paused => idle = 0,
                s => {
                    self.check_error()?;
                    return Err(XArmError::Stopped { state: s });
                }
            }
            if Instant::now() > until {
                return Err(XArmError::Timeout {
                    register: reg::GET_STATE,
                    after: timeout,
                });
            }
            thread::sleep(Duration::from_millis(10));
        }
    }

    /// Servo joint set point (mode 1): newest wins. Speed and acc are reserved by the
    /// controller; the SDK sends its last joint speed/acc there.
    pub fn servo_joint(&self, joints: [f64; 6], speed: f64, acc: f64) -> XResult<()> {
        let mut q = [0f32; 7];
        for i in 0..6 {
            q[i] = joints[i] as f32;
        }
        self.call(
            &Command::ServoJ {
                joints: q,
                speed: speed as f32,
                acc: acc as f32,
                mvtime: 0.0,
            },
            true,
        )
        .map(drop)
    }

    /// Servo Cartesian set point (mode 1) in the base frame.
    pub fn servo_cartesian(&self, pose: [f64; 6], speed: f64, acc: f64) -> XResult<()> {
        self.call(
            &Command::ServoCartesian {
                pose: pose.map(|v| v as f32),
                speed: speed as f32,
                acc: acc as f32,
                tool_coord: false,
            },
            true,
        )
        .map(drop)
    }

    /// Joint velocities (mode 4), rad/s; `duration` > 0 makes the controller stop by itself.
    pub fn vc_joint_velocity(&self, v: [f64; 6], duration: f64) -> XResult<()> {
        let mut s = [0f32; 7];
        for i in 0..6 {
            s[i] = v[i] as f32;
        }
        self.call(
            &Command::VcJointVelocity {
                speeds: s,
                sync: true,
                duration: Some(duration as f32),
            },
            true,
        )
        .map(drop)
    }

    /// Cartesian velocity (mode 5), mm/s and rad/s in the base frame.
    pub fn vc_cartesian_velocity(&self, v: [f64; 6], duration: f64) -> XResult<()> {
        self.call(
            &Command::VcCartesianVelocity {
                speeds: v.map(|x| x as f32),
                tool_coord: false,
                duration: Some(duration as f32),
            },
            true,
        )
        .map(drop)
    }

    // ---- gripper (RS485 passthrough) -----------------------------------------------------

    fn rtu(&self, rtu: Vec<u8>) -> XResult<Vec<u8>> {
        if !self.gripper_baud_ok.load(Ordering::Relaxed) {
            let r = self.call(
                &Command::ToolRead16 {
                    addr: gripper::ADDR_BAUD,
                },
                false,
            )?;
            let baud = match r.params[..] {
                [a, b, c, d, ..] => i32::from_be_bytes([a, b, c, d]),
                _ => {
                    return Err(XArmError::Protocol(
                        "tool baud read reply shorter than 4 bytes".into(),
                    ))
                }
            };
            if baud != gripper::BAUD_2M_INDEX {
                return Err(XArmError::GripperBaud(baud));
            }
            self.gripper_baud_ok.store(true, Ordering::Relaxed);
        }
        let r = self.call(
            &Command::Rs485Rtu {
                host_id: gripper::HOST_ID,
                pdu: rtu,
            },
            false,
        )?;
        Ok(r.params)
    }

    fn gripper_write(&self, rtu: Vec<u8>) -> XResult<()> {
        gripper::parse_write_reply(&self.rtu(rtu)?)?;
        Ok(())
    }

    pub fn gripper_enable(&self, on: bool) -> XResult<()> {
        self.gripper_write(gripper::enable(on))
    }
    pub fn gripper_mode(&self, mode: u16) -> XResult<()> {
        self.gripper_write(gripper::set_mode(mode))
    }
    pub fn gripper_speed(&self, rpm: u16) -> XResult<()> {
        self.gripper_write(gripper::set_speed(rpm))
    }
    pub fn gripper_set_position(&self, pulses: i32) -> XResult<()> {
        self.gripper_write(gripper::set_position(pulses))
    }
    pub fn gripper_position(&self) -> XResult<i32> {
        Ok(gripper::parse_read_i32(
            &self.rtu(gripper::get_position())?,
        )?)
    }
    pub fn gripper_error(&self) -> XResult<u16> {
        Ok(gripper::parse_read_u16(&self.rtu(gripper::get_error())?)?)
    }

    // ---- tool IO -----------------------------------------------------------------------

    /// Sets tool digital output `io` (0 or 1).
    pub fn set_tool_output(&self, io: u8, on: bool) -> XResult<()> {
        if io > 1 {
            return Err(XArmError::Protocol(format!(
                "tool output {io} does not exist (0 or 1)"
            )));
        }
        let bit = 1u32 << io;
        let value = (bit << 8) | if on { bit } else { 0 };
        self.call(
            &Command::ToolWrite16 {
                addr: 0x0A15,
                value: value as f32,
                sync: Some(1),
            },
            false,
        )
        .map(drop)
    }

    fn tool_read(&self, addr: u16) -> XResult<i32> {
        let r = self.call(&Command::ToolRead16 { addr }, false)?;
        match r.params[..] {
            [a, b, c, d, ..] => Ok(i32::from_be_bytes([a, b, c, d])),
            _ => Err(XArmError::Protocol(format!(
                "tool register {addr:#06x} reply shorter than 4 bytes"
            ))),
        }
    }

    /// Tool digital inputs as bits (bit i = input i).
    pub fn get_tool_inputs(&self) -> XResult<u32> {
        self.tool_read(0x0A14).map(|v| v as u32)
    }

    /// Tool analog input `n` (0 or 1) in volts (0..4095 counts = 0..3.3 V).
    pub fn get_tool_analog(&self, n: u8) -> XResult<f64> {
        let addr = match n {
            0 => 0x0A16,
            1 => 0x0A17,
            _ => {
                return Err(XArmError::Protocol(format!(
                    "tool analog input {n} does not exist (0 or 1)"
                )))
            }
        };
        self.tool_read(addr).map(|v| v as f64 * 3.3 / 4095.0)
    }

    // ---- report ------------------------------------------------------------------------

    /// The newest report frame; `ReportStalled` if older than `max_age`.
    pub fn report(&self, max_age: Duration) -> XResult<ReportSample> {
        let r = self.report.as_ref().ok_or(XArmError::NoReport)?;
        let s = lock(&r.latest).clone();
        if r.closed.load(Ordering::Relaxed) {
            let why = lock(&r.error)
                .clone()
                .unwrap_or_else(|| "report stream closed".into());
            return Err(XArmError::Disconnected(why));
        }
        match s {
            Some(s) if s.at.elapsed() <= max_age => Ok(s),
            Some(s) => Err(XArmError::ReportStalled {
                age: s.at.elapsed(),
            }),
            None => Err(XArmError::NoReportYet),
        }
    }

    /// Closes the sockets; the keep-alive and report threads end.
    pub fn close(&self) {
        let c = lock(&self.conn);
        let _ = c.writer.shutdown(std::net::Shutdown::Both);
        *lock(&self.dead) = Some("closed by the client".into());
    }
}

impl Drop for XArmClient {
    fn drop(&mut self) {
        if let Some(r) = &self.report {
            r.closed.store(true, Ordering::Relaxed);
        }
        let c = lock(&self.conn);
        let _ = c.writer.shutdown(std::net::Shutdown::Both);
    }
}

/// Writes one request and reads until the matching reply. Feedback frames and replies to
/// other transaction ids are skipped, as the SDK does.
fn exchange(conn: &mut Conn, cmd: &Command, timeout: Duration) -> XResult<ResponseFrame> {
    let tid = conn.next_tid;
    conn.next_tid = if conn.next_tid == u16::MAX {
        1
    } else {
        conn.next_tid + 1
    };
    let frame = cmd.encode(tid, conn.protocol);
    protocol::write_all(&mut conn.writer, &frame)
        .map_err(|e| XArmError::Disconnected(format!("write: {e}")))?;
    let deadline = Instant::now() + timeout;
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return Err(XArmError::Timeout {
                register: cmd.register(),
                after: timeout,
            });
        }
        let resp = match protocol::take_response(&mut conn.rx) {
            Ok(Some(r)) => r,
            Ok(None) => {
                let _ = conn.reader.set_read_timeout(Some(left));
                let mut chunk = [0u8; 2048];
                match conn.reader.read(&mut chunk) {
                    Ok(0) => return Err(XArmError::Disconnected("read: connection closed".into())),
                    Ok(n) => conn.rx.extend_from_slice(&chunk[..n]),
                    Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {
                        return Err(XArmError::Timeout {
                            register: cmd.register(),
                            after: timeout,
                        });
                    }
                    Err(e) if e.kind() == ErrorKind::Interrupted => {}
                    Err(e) => return Err(XArmError::Disconnected(format!("read: {e}"))),
                }
                continue;
            }
            // The byte stream can no longer be framed: treat the link as gone.
            Err(e) => return Err(XArmError::Disconnected(format!("unframeable reply: {e}"))),
        };
        conn.last_comm = Instant::now();
        if resp.register == REG_FEEDBACK_FRAME || resp.tid != tid {
            continue;
        }
        if resp.protocol != conn.protocol {
            return Err(XArmError::Protocol(format!(
                "reply protocol {} != {}",
                resp.protocol, conn.protocol
            )));
        }
        if resp.register != cmd.register() {
            return Err(XArmError::Protocol(format!(
                "reply register {} != {}",
                resp.register,
                cmd.register()
            )));
        }
        return Ok(resp);
    }
}

fn start_report(
    host: &str,
    port: u16,
    kind: ReportKind,
    timeout: Duration,
) -> XResult<Arc<ReportState>> {
    let stream = connect_tcp(host, port, timeout)?;
    let st = Arc::new(ReportState {
        latest: Mutex::new(None),
        closed: AtomicBool::new(false),
        error: Mutex::new(None),
    });
    let s2 = st.clone();
    let _ = thread::Builder::new()
        .name("xarm-report".into())
        .spawn(move || {
            let _ = stream.set_read_timeout(Some(Duration::from_millis(500)));
            let mut rd = FrameReader::new(BufReader::new(stream));
            let mut frames = 0u64;
            while !s2.closed.load(Ordering::Relaxed) {
                match rd.next_frame() {
                    Ok(f) => match report::decode(&f) {
                        Ok(r) => {
                            frames += 1;
                            *lock(&s2.latest) = Some(ReportSample {
                                report: r,
                                at: Instant::now(),
                                frames,
                            });
                        }
                        Err(e) => {
                            *lock(&s2.error) = Some(format!("{kind:?} report: {e}"));
                            break;
                        }
                    },
                    // A read timeout is a stall, not a loss: the age check reports it.
                    Err(report::ReportError::Io(e))
                        if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) =>
                    {
                        continue;
                    }
                    Err(e) => {
                        *lock(&s2.error) = Some(format!("{kind:?} report: {e}"));
                        break;
                    }
                }
            }
            s2.closed.store(true, Ordering::Relaxed);
        });
    Ok(st)
}

fn start_keepalive(client: Weak<XArmClient>, every: Duration) {
    let _ = thread::Builder::new()
        .name("xarm-keepalive".into())
        .spawn(move || loop {
            thread::sleep(Duration::from_millis(200).min(every));
            let Some(c) = client.upgrade() else { return };
            if c.link_lost().is_some() {
                return;
            }
            let idle = match c.conn.try_lock() {
                Ok(g) => g.last_comm.elapsed(),
                Err(_) => continue,
            };
            if idle >= every {
                let _ = c.get_state();
            }
        });
}
