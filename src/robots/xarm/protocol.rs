//! Framing of the xArm private Modbus-TCP protocol on port 502.
//!
//! Request: `tid u16 BE | protocol u16 BE | len u16 BE (= 1 + params) | register u8 | params`.
//! Response: `tid | protocol | len (= 2 + params) | register | state u8 | params`.
//! Floats and i32 in params are little-endian; header fields are big-endian.
//! Source: the private TCP protocol docs and the SDK 1.18.4 wire log (spec part A2/A4).

use std::io::{self, Read, Write};

/// Protocol id of the private protocol before the switch.
pub const PROTOCOL_PRIVATE: u16 = 2;
/// "Private with heartbeat": what the SDK switches to on firmware >= 1.8.6.
pub const PROTOCOL_PRIVATE_HEARTBEAT: u16 = 3;
/// Register byte of unsolicited motion-feedback frames.
pub const REG_FEEDBACK_FRAME: u8 = 0xFF;
/// Largest frame we accept; real frames are far smaller.
pub const MAX_FRAME_PARAMS: usize = 4096;

/// Register (command code) numbers used by the driver and the simulator.
pub mod reg {
    pub const GET_VERSION: u8 = 1;
    pub const GET_ROBOT_SN: u8 = 2;
    pub const CHECK_VERIFY: u8 = 3;
    pub const MOTION_ENABLE: u8 = 11;
    pub const SET_STATE: u8 = 12;
    pub const GET_STATE: u8 = 13;
    pub const GET_CMDNUM: u8 = 14;
    pub const GET_ERR_WARN: u8 = 15;
    pub const CLEAN_ERR: u8 = 16;
    pub const CLEAN_WARN: u8 = 17;
    pub const SET_MODE: u8 = 19;
    pub const MOVE_LINE: u8 = 21;
    pub const MOVE_JOINT: u8 = 23;
    pub const MOVE_HOME: u8 = 25;
    pub const SERVO_J: u8 = 29;
    pub const SERVO_CART: u8 = 30;
    pub const SET_COLLISION_SENS: u8 = 37;
    pub const GET_TCP_POSE: u8 = 41;
    pub const GET_JOINT_POS: u8 = 42;
    pub const GET_IK: u8 = 43;
    pub const GET_FK: u8 = 44;
    pub const VC_JOINT_VELOCITY: u8 = 81;
    pub const VC_CART_VELOCITY: u8 = 82;
    pub const RS485_RTU: u8 = 124;
    pub const TGPIO_W16: u8 = 127;
    pub const TGPIO_R16: u8 = 128;
    pub const FEEDBACK_CHECK: u8 = 253;
    pub const SET_FEEDBACK_TYPE: u8 = 254;
}

/// Bits of the response state byte.
pub mod state_bits {
    /// Invalid (the SDK maps it to code 10).
    pub const INVALID: u8 = 0x08;
    /// "Cannot move": stopped, reset or not enabled.
    pub const NOT_READY: u8 = 0x10;
    pub const WARNING: u8 = 0x20;
    pub const ERROR: u8 = 0x40;
}

/// Robot mode (reg 19).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum Mode {
    Position = 0,
    Servo = 1,
    JointTeach = 2,
    JointVelocity = 4,
    CartesianVelocity = 5,
    JointOnline = 6,
    CartesianOnline = 7,
}

impl Mode {
    pub fn from_u8(v: u8) -> Option<Mode> {
        Some(match v {
            0 => Mode::Position,
            1 => Mode::Servo,
            2 => Mode::JointTeach,
            4 => Mode::JointVelocity,
            5 => Mode::CartesianVelocity,
            6 => Mode::JointOnline,
            7 => Mode::CartesianOnline,
            _ => return None,
        })
    }
}

/// Controller state (reg 13).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ArmState {
    /// 0 and 1: executing motion (the SDK treats 0 like 1).
    Moving,
    /// 2: idle, ready for commands.
    Ready,
    /// 3: paused.
    Paused,
    /// 4: stopped.
    Stopped,
    /// 5: system reset (after enable / mode change).
    Reset,
    Other(u8),
}

impl ArmState {
    pub fn from_u8(v: u8) -> ArmState {
        match v {
            0 | 1 => ArmState::Moving,
            2 => ArmState::Ready,
            3 => ArmState::Paused,
            4 => ArmState::Stopped,
            5 => ArmState::Reset,
            o => ArmState::Other(o),
        }
    }
    pub fn can_move(self) -> bool {
        matches!(self, ArmState::Moving | ArmState::Ready)
    }
}

/// One decoded request frame.
#[derive(Debug, Clone, PartialEq)]
pub struct RequestFrame {
    pub tid: u16,
    pub protocol: u16,
    pub register: u8,
    pub params: Vec<u8>,
}

/// One decoded response frame (or a 0xFF feedback frame, whose byte 7 is the state).
#[derive(Debug, Clone, PartialEq)]
pub struct ResponseFrame {
    pub tid: u16,
    pub protocol: u16,
    pub register: u8,
    pub state: u8,
    pub params: Vec<u8>,
}

pub fn encode_request(tid: u16, protocol: u16, register: u8, params: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(7 + params.len());
    out.extend_from_slice(&tid.to_be_bytes());
    out.extend_from_slice(&protocol.to_be_bytes());
    out.extend_from_slice(&((params.len() + 1) as u16).to_be_bytes());
    out.push(register);
    out.extend_from_slice(params);
    out
}

pub fn encode_response(tid: u16, protocol: u16, register: u8, state: u8, params: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(8 + params.len());
    out.extend_from_slice(&tid.to_be_bytes());
    out.extend_from_slice(&protocol.to_be_bytes());
    out.extend_from_slice(&((params.len() + 2) as u16).to_be_bytes());
    out.push(register);
    out.push(state);
    out.extend_from_slice(params);
    out
}

/// Reads the 6-byte header and the body of one frame. Returns `(tid, protocol, body)`.
fn read_raw<R: Read>(r: &mut R) -> io::Result<(u16, u16, Vec<u8>)> {
    let mut head = [0u8; 6];
    r.read_exact(&mut head)?;
    let tid = u16::from_be_bytes([head[0], head[1]]);
    let prot = u16::from_be_bytes([head[2], head[3]]);
    let len = u16::from_be_bytes([head[4], head[5]]) as usize;
    if len > MAX_FRAME_PARAMS {
        return Err(io::Error::new(
            io::ErrorKind::InvalidData,
            format!("frame length {len} too large"),
        ));
    }
    let mut body = vec![0u8; len];
    r.read_exact(&mut body)?;
    Ok((tid, prot, body))
}

/// Reads one request frame (server side). A heartbeat (`tid 0, prot 1, len 2`) comes back as
/// register 0 with one zero param.
pub fn read_request<R: Read>(r: &mut R) -> io::Result<RequestFrame> {
    let (tid, protocol, body) = read_raw(r)?;
    if body.is_empty() {
        return Err(io::Error::new(
            io::ErrorKind::InvalidData,
            "request frame with length 0",
        ));
    }
    Ok(RequestFrame {
        tid,
        protocol,
        register: body[0],
        params: body[1..].to_vec(),
    })
}

/// Reads one response frame (client side).
pub fn read_response<R: Read>(r: &mut R) -> io::Result<ResponseFrame> {
    let (tid, protocol, body) = read_raw(r)?;
    if body.len() < 2 {
        return Err(io::Error::new(
            io::ErrorKind::InvalidData,
            format!("response frame with length {} (< 2)", body.len()),
        ));
    }
    Ok(ResponseFrame {
        tid,
        protocol,
        register: body[0],
        state: body[1],
        params: body[2..].to_vec(),
    })
}

/// Takes one complete response frame off the front of `buf`, if there is one. Keeps partial
/// frames intact across read timeouts, so a late reply never desynchronizes the stream.
pub fn take_response(buf: &mut Vec<u8>) -> io::Result<Option<ResponseFrame>> {
    if buf.len() < 6 {
        return Ok(None);
    }
    let len = u16::from_be_bytes([buf[4], buf[5]]) as usize;
    if !(2..=MAX_FRAME_PARAMS).contains(&len) {
        return Err(io::Error::new(
            io::ErrorKind::InvalidData,
            format!("response frame length {len} out of range"),
        ));
    }
    if buf.len() < 6 + len {
        return Ok(None);
    }
    let f = ResponseFrame {
        tid: u16::from_be_bytes([buf[0], buf[1]]),
        protocol: u16::from_be_bytes([buf[2], buf[3]]),
        register: buf[6],
        state: buf[7],
        params: buf[8..6 + len].to_vec(),
    };
    buf.drain(..6 + len);
    Ok(Some(f))
}

pub fn write_all<W: Write>(w: &mut W, bytes: &[u8]) -> io::Result<()> {
    w.write_all(bytes)?;
    w.flush()
}

// ---- little helpers for params -------------------------------------------------------------

pub fn put_f32s(out: &mut Vec<u8>, vals: &[f32]) {
    for v in vals {
        out.extend_from_slice(&v.to_le_bytes());
    }
}

pub fn get_f32(params: &[u8], idx: usize) -> Option<f32> {
    let s = params.get(idx * 4..idx * 4 + 4)?;
    Some(f32::from_le_bytes([s[0], s[1], s[2], s[3]]))
}

pub fn get_f32s<const N: usize>(params: &[u8], start: usize) -> Option<[f32; N]> {
    let mut out = [0f32; N];
    for (i, o) in out.iter_mut().enumerate() {
        *o = get_f32(params, start + i)?;
    }
    Some(out)
}

/// A high-level command, encoded to `(register, params)` exactly as SDK 1.18.4 does against
/// firmware >= 2.4.101.
#[derive(Debug, Clone, PartialEq)]
pub enum Command {
    GetVersion,
    GetRobotSn,
    /// joint 1..=7, or 8 for all.
    MotionEnable {
        joint: u8,
        enable: bool,
    },
    SetState(u8),
    GetState,
    GetCmdNum,
    GetErrWarn,
    CleanError,
    CleanWarn,
    SetMode {
        mode: u8,
        detection: u8,
    },
    SetCollisionSensitivity(u8),
    /// The "common" move_line form (fw >= 1.11.100). A NaN-free `+inf` coordinate means "keep".
    MoveLine {
        pose: [f32; 6],
        speed: f32,
        acc: f32,
        mvtime: f32,
        radius: f32,
        coord: u8,
        is_axis_angle: bool,
        only_check_type: u8,
    },
    MoveJoint {
        joints: [f32; 7],
        speed: f32,
        acc: f32,
        mvtime: f32,
    },
    MoveGohome {
        speed: f32,
        acc: f32,
        mvtime: f32,
    },
    ServoJ {
        joints: [f32; 7],
        speed: f32,
        acc: f32,
        mvtime: f32,
    },
    ServoCartesian {
        pose: [f32; 6],
        speed: f32,
        acc: f32,
        tool_coord: bool,
    },
    VcJointVelocity {
        speeds: [f32; 7],
        sync: bool,
        duration: Option<f32>,
    },
    VcCartesianVelocity {
        speeds: [f32; 6],
        tool_coord: bool,
        duration: Option<f32>,
    },
    GetPosition,
    /// `None`: positions only; `Some(n)`: n blocks of 7 (position, velocity, effort).
    GetServoAngle(Option<u8>),
    GetIk([f32; 6]),
    GetFk([f32; 7]),
    FeedbackCheck,
    SetFeedbackType(u8),
    /// Modbus-RTU passthrough: host id, then an RTU PDU without CRC.
    Rs485Rtu {
        host_id: u8,
        pdu: Vec<u8>,
    },
    ToolRead16 {
        addr: u16,
    },
    ToolWrite16 {
        addr: u16,
        value: f32,
        sync: Option<u8>,
    },
}

impl Command {
    pub fn register(&self) -> u8 {
        use Command::*;
        match self {
            GetVersion => reg::GET_VERSION,
            GetRobotSn => reg::GET_ROBOT_SN,
            MotionEnable { .. } => reg::MOTION_ENABLE,
            SetState(_) => reg::SET_STATE,
            GetState => reg::GET_STATE,
            GetCmdNum => reg::GET_CMDNUM,
            GetErrWarn => reg::GET_ERR_WARN,
            CleanError => reg::CLEAN_ERR,
            CleanWarn => reg::CLEAN_WARN,
            SetMode { .. } => reg::SET_MODE,
            SetCollisionSensitivity(_) => reg::SET_COLLISION_SENS,
            MoveLine { .. } => reg::MOVE_LINE,
            MoveJoint { .. } => reg::MOVE_JOINT,
            MoveGohome { .. } => reg::MOVE_HOME,
            ServoJ { .. } => reg::SERVO_J,
            ServoCartesian { .. } => reg::SERVO_CART,
            VcJointVelocity { .. } => reg::VC_JOINT_VELOCITY,
            VcCartesianVelocity { .. } => reg::VC_CART_VELOCITY,
            GetPosition => reg::GET_TCP_POSE,
            GetServoAngle(_) => reg::GET_JOINT_POS,
            GetIk(_) => reg::GET_IK,
            GetFk(_) => reg::GET_FK,
            FeedbackCheck => reg::FEEDBACK_CHECK,
            SetFeedbackType(_) => reg::SET_FEEDBACK_TYPE,
            Rs485Rtu { .. } => reg::RS485_RTU,
            ToolRead16 { .. } => reg::TGPIO_R16,
            ToolWrite16 { .. } => reg::TGPIO_W16,
        }
    }

    pub fn params(&self) -> Vec<u8> {
        use Command::*;
        let mut p = Vec::new();
        match self {
            GetVersion | GetRobotSn | GetState | GetCmdNum | GetErrWarn | CleanError
            | CleanWarn | GetPosition | FeedbackCheck => {}
            MotionEnable { joint, enable } => p.extend_from_slice(&[*joint, *enable as u8]),
            SetState(s) => p.push(*s),
            SetMode { mode, detection } => p.extend_from_slice(&[*mode, *detection]),
            SetCollisionSensitivity(s) => p.push(*s),
            MoveLine {
                pose,
                speed,
                acc,
                mvtime,
                radius,
                coord,
                is_axis_angle,
                only_check_type,
            } => {
                put_f32s(&mut p, pose);
                put_f32s(&mut p, &[*speed, *acc, *mvtime, *radius]);
                p.extend_from_slice(&[*coord, *is_axis_angle as u8, *only_check_type]);
            }
            MoveJoint {
                joints,
                speed,
                acc,
                mvtime,
            }
            | ServoJ {
                joints,
                speed,
                acc,
                mvtime,
            } => {
                put_f32s(&mut p, joints);
                put_f32s(&mut p, &[*speed, *acc, *mvtime]);
            }
            MoveGohome { speed, acc, mvtime } => put_f32s(&mut p, &[*speed, *acc, *mvtime]),
            ServoCartesian {
                pose,
                speed,
                acc,
                tool_coord,
            } => {
                put_f32s(&mut p, pose);
                put_f32s(&mut p, &[*speed, *acc, if *tool_coord { 1.0 } else { 0.0 }]);
            }
            VcJointVelocity {
                speeds,
                sync,
                duration,
            } => {
                put_f32s(&mut p, speeds);
                p.push(*sync as u8);
                if let Some(d) = duration {
                    put_f32s(&mut p, &[*d]);
                }
            }
            VcCartesianVelocity {
                speeds,
                tool_coord,
                duration,
            } => {
                put_f32s(&mut p, speeds);
                p.push(*tool_coord as u8);
                if let Some(d) = duration {
                    put_f32s(&mut p, &[*d]);
                }
            }
            GetServoAngle(n) => {
                if let Some(n) = n {
                    p.push(*n);
                }
            }
            GetIk(pose) => put_f32s(&mut p, pose),
            GetFk(joints) => put_f32s(&mut p, joints),
            SetFeedbackType(m) => p.push(*m),
            Rs485Rtu { host_id, pdu } => {
                p.push(*host_id);
                p.extend_from_slice(pdu);
            }
            ToolRead16 { addr } => {
                p.push(0x09);
                p.extend_from_slice(&addr.to_be_bytes());
            }
            ToolWrite16 { addr, value, sync } => {
                p.push(0x09);
                p.extend_from_slice(&addr.to_be_bytes());
                put_f32s(&mut p, &[*value]);
                if let Some(s) = sync {
                    p.push(*s);
                }
            }
        }
        p
    }

    pub fn encode(&self, tid: u16, protocol: u16) -> Vec<u8> {
        encode_request(tid, protocol, self.register(), &self.params())
    }
}

/// Parses the version string returned by reg 1, e.g. `6,6,XS1305,AC1303,v2.5.0`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct VersionInfo {
    pub raw: String,
    pub axis: u8,
    pub robot_type: u8,
    pub arm_sn: String,
    pub box_sn: String,
    pub firmware: (u32, u32, u32),
}

impl VersionInfo {
    pub fn parse(bytes: &[u8]) -> Option<VersionInfo> {
        let end = bytes.iter().position(|&b| b == 0).unwrap_or(bytes.len());
        let raw = std::str::from_utf8(&bytes[..end]).ok()?.trim().to_string();
        let parts: Vec<&str> = raw.split(',').collect();
        if parts.len() < 5 {
            return None;
        }
        let axis = parts[0].trim().parse().ok()?;
        let robot_type = parts[1].trim().parse().ok()?;
        let fw = parts[4].trim().trim_start_matches(['v', 'V']);
        let nums: Vec<u32> = fw
            .split('.')
            .map(|s| s.parse().ok())
            .collect::<Option<Vec<_>>>()?;
        if nums.len() < 3 {
            return None;
        }
        Some(VersionInfo {
            raw: raw.clone(),
            axis,
            robot_type,
            arm_sn: parts[2].to_string(),
            box_sn: parts[3].to_string(),
            firmware: (nums[0], nums[1], nums[2]),
        })
    }

    pub fn firmware_at_least(&self, a: u32, b: u32, c: u32) -> bool {
        self.firmware >= (a, b, c)
    }
}

/// Meaning of a controller error code (reg 15 byte 0), from the SDK's code table.
pub fn controller_error_meaning(code: u8) -> &'static str {
    match code {
        0 => "no error",
        1 => "controller emergency stop button pushed",
        2 => "control box emergency IO triggered",
        3 => "three-state switch emergency stop pressed",
        10 => "servo motor error",
        11..=17 => "servo motor error on one joint (code - 10 = joint)",
        18 => "force torque sensor communication error",
        19 => "end effector communication error",
        21 => "kinematic error",
        22 => "self-collision error",
        23 => "joint angle exceeds limit",
        24 => "speed exceeds limit",
        25 => "planning error",
        26 => "linux RT error",
        27 => "command reply error",
        28 => "end module communication error",
        30 => "feedback speed exceeds limit",
        31 => "collision caused abnormal current",
        32 => "three-point circle calculation error",
        33 => "controller GPIO error",
        34 => "recording timeout",
        35 => "safety boundary limit",
        36 => "too many delay commands",
        37 => "abnormal movement in manual mode",
        38 => "abnormal joint angle",
        39 => "power board master/slave IC communication error",
        40 => "joint trajectory solution failure",
        41 => "invalid friction file",
        42 => "invalid calibration file",
        50..=53 => "six-axis force torque sensor error",
        60 => "linear speed exceeded limit in servo_j mode",
        110 => "arm base board communication error",
        111 => "control box external RS485 device communication error",
        _ => "other controller error",
    }
}

/// Meaning of a controller warning code (reg 15 byte 1).
pub fn controller_warn_meaning(code: u8) -> &'static str {
    match code {
        0 => "no warning",
        11 => "controller command cache full",
        12 => "command parameter error",
        13 => "command code does not exist",
        14 => "command has no solution",
        15 => "modbus command cache full",
        _ => "other controller warning",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn enable_all_matches_docs_example() {
        let b = Command::MotionEnable {
            joint: 8,
            enable: true,
        }
        .encode(1, 2);
        assert_eq!(b, [0x00, 0x01, 0x00, 0x02, 0x00, 0x03, 0x0B, 0x08, 0x01]);
    }

    #[test]
    fn response_roundtrip() {
        let b = encode_response(7, 3, 41, 0x20, &[1, 2, 3]);
        let r = read_response(&mut &b[..]).unwrap();
        assert_eq!(
            r,
            ResponseFrame {
                tid: 7,
                protocol: 3,
                register: 41,
                state: 0x20,
                params: vec![1, 2, 3]
            }
        );
    }

    #[test]
    fn take_response_waits_for_whole_frames() {
        let a = encode_response(1, 3, 13, 0, &[2]);
        let b = encode_response(2, 3, 41, 0, &[9; 24]);
        let mut buf = a.clone();
        buf.extend_from_slice(&b[..10]);
        assert_eq!(take_response(&mut buf).unwrap().unwrap().tid, 1);
        assert_eq!(
            take_response(&mut buf).unwrap(),
            None,
            "partial frame stays buffered"
        );
        buf.extend_from_slice(&b[10..]);
        assert_eq!(
            take_response(&mut buf).unwrap().unwrap().params,
            vec![9; 24]
        );
        assert!(buf.is_empty());
        let mut bad = vec![0, 1, 0, 3, 0, 1, 13];
        assert!(take_response(&mut bad).is_err());
    }

    #[test]
    fn version_parse() {
        let mut b = b"6,6,XS1305,AC1303,v2.5.0".to_vec();
        b.resize(40, 0);
        let v = VersionInfo::parse(&b).unwrap();
        assert_eq!(v.axis, 6);
        assert_eq!(v.firmware, (2, 5, 0));
        assert!(v.firmware_at_least(2, 4, 101));
        assert!(!v.firmware_at_least(2, 5, 1));
        assert!(VersionInfo::parse(b"garbage").is_none());
    }

    #[test]
    fn short_response_is_an_error_not_a_panic() {
        let b = [0u8, 1, 0, 3, 0, 1, 13];
        assert!(read_response(&mut &b[..]).is_err());
        let b = [0u8, 1, 0, 3, 0xff, 0xff];
        assert!(read_request(&mut &b[..]).is_err());
    }
}
