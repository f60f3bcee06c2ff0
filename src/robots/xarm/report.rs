//! Report streams on ports 30001 ("normal", 145 B, 5 Hz), 30002 ("rich", 587 B, 5 Hz),
//! 30003 ("real", 135 B, 100 Hz) and 30000 ("real-time", 804 B, 250 Hz, its own layout). Each frame starts with its total length as u32 BE; byte 4 is
//! `state | mode << 4`, bytes 5-6 the command count (u16 BE); floats are f32 LE.

use std::io::{self, Read};

pub const PORT_REALTIME: u16 = 30000;
pub const PORT_NORMAL: u16 = 30001;
pub const PORT_RICH: u16 = 30002;
pub const PORT_REAL: u16 = 30003;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReportKind {
    /// 30000, 804 B: timestamps, target and actual q/qd/qdd and TCP pose/speed.
    RealTime,
    /// 30003, 135 B.
    Real,
    /// 30001, 145 B.
    Normal,
    /// 30002, 587 B.
    Rich,
}

impl ReportKind {
    pub fn frame_len(self) -> usize {
        match self {
            ReportKind::RealTime => REALTIME_LEN,
            ReportKind::Real => 135,
            ReportKind::Normal => 145,
            ReportKind::Rich => 587,
        }
    }
    pub fn default_port(self) -> u16 {
        match self {
            ReportKind::RealTime => PORT_REALTIME,
            ReportKind::Real => PORT_REAL,
            ReportKind::Normal => PORT_NORMAL,
            ReportKind::Rich => PORT_RICH,
        }
    }
    /// Nominal rate of the real controller.
    pub fn rate_hz(self) -> f64 {
        match self {
            ReportKind::RealTime => 250.0,
            ReportKind::Real => 100.0,
            ReportKind::Normal | ReportKind::Rich => 5.0,
        }
    }
}

/// The robot state carried by a report frame (the fields the driver and the SDK use).
#[derive(Debug, Clone, PartialEq)]
pub struct Report {
    pub state: u8,
    pub mode: u8,
    pub cmdnum: u16,
    pub joints: [f32; 7],
    pub pose: [f32; 6],
    pub torques: [f32; 7],
    /// Only in normal/rich frames (zero in real frames).
    pub brake_bits: u8,
    pub enable_bits: u8,
    pub error_code: u8,
    pub warn_code: u8,
    pub collision_sens: u8,
    pub teach_sens: u8,
    /// Rich only: target TCP speed then 7 joint speeds.
    pub tcp_speed: f32,
    pub joint_speeds: [f32; 7],
    /// Rich only: incrementing counter.
    pub counter: u32,
    /// Real-time (30000) only: controller timestamp, microseconds.
    pub timestamp_us: u64,
}

impl Default for Report {
    fn default() -> Self {
        Report {
            state: 4,
            mode: 0,
            cmdnum: 0,
            joints: [0.0; 7],
            pose: [0.0; 6],
            torques: [0.0; 7],
            brake_bits: 0,
            enable_bits: 0,
            error_code: 0,
            warn_code: 0,
            collision_sens: 0,
            teach_sens: 0,
            tcp_speed: 0.0,
            joint_speeds: [0.0; 7],
            counter: 0,
            timestamp_us: 0,
        }
    }
}

/// Static controller facts written into rich frames.
#[derive(Debug, Clone)]
pub struct RichStatic {
    pub robot_type: u8,
    pub axis: u8,
    pub firmware: String,
    /// TCP jerk, min acc, max acc, min speed, max speed (mm units).
    pub tcp_limits: [f32; 5],
    /// Joint jerk, min acc, max acc, min speed, max speed (rad units).
    pub joint_limits: [f32; 5],
}

impl Default for RichStatic {
    fn default() -> Self {
        RichStatic {
            robot_type: 6,
            axis: 6,
            firmware: "v2.5.0".into(),
            tcp_limits: [100_000.0, 1.0, 50_000.0, 0.1, 1000.0],
            joint_limits: [500.0, 0.01, 20.0, 0.0001, std::f32::consts::PI],
        }
    }
}

fn put(buf: &mut [u8], off: usize, vals: &[f32]) {
    for (i, v) in vals.iter().enumerate() {
        buf[off + 4 * i..off + 4 * i + 4].copy_from_slice(&v.to_le_bytes());
    }
}

fn get<const N: usize>(buf: &[u8], off: usize) -> [f32; N] {
    std::array::from_fn(|i| {
        let s = &buf[off + 4 * i..off + 4 * i + 4];
        f32::from_le_bytes([s[0], s[1], s[2], s[3]])
    })
}

/// Size of a 30000 frame (the SDK's `_Report30000DataStructure`).
pub const REALTIME_LEN: usize = 804;

/// 30000 layout: 4 u64 BE timestamp, 12 state|mode, 13 cmdnum, 32 target q/qd/qdd, 116 actual
/// q/qd/qdd, 200 currents, 228 torques, 424 target pose, 448 target TCP speed, 472 actual pose,
/// 496 actual TCP speed, ... 784 IO block. The simulator reports target = actual.
fn encode_realtime(r: &Report) -> Vec<u8> {
    let mut b = vec![0u8; REALTIME_LEN];
    b[0..4].copy_from_slice(&(REALTIME_LEN as u32).to_be_bytes());
    b[4..12].copy_from_slice(&r.timestamp_us.to_be_bytes());
    b[12] = (r.state & 0x0F) | (r.mode << 4);
    b[13..15].copy_from_slice(&r.cmdnum.to_be_bytes());
    for base in [32, 116] {
        put(&mut b, base, &r.joints);
        put(&mut b, base + 28, &r.joint_speeds);
    }
    put(&mut b, 228, &r.torques);
    put(&mut b, 424, &r.pose);
    put(&mut b, 472, &r.pose);
    b
}

fn decode_realtime(b: &[u8]) -> Report {
    Report {
        state: b[12] & 0x0F,
        mode: b[12] >> 4,
        cmdnum: u16::from_be_bytes([b[13], b[14]]),
        joints: get(b, 116),
        joint_speeds: get(b, 144),
        torques: get(b, 228),
        pose: get(b, 472),
        timestamp_us: u64::from_be_bytes(b[4..12].try_into().unwrap_or([0; 8])),
        ..Report::default()
    }
}

/// Encodes one frame of `kind`. The frame always has the kind's fixed size.
pub fn encode(kind: ReportKind, r: &Report, rich: &RichStatic) -> Vec<u8> {
    if kind == ReportKind::RealTime {
        return encode_realtime(r);
    }
    let len = kind.frame_len();
    let mut b = vec![0u8; len];
    b[0..4].copy_from_slice(&(len as u32).to_be_bytes());
    b[4] = (r.state & 0x0F) | (r.mode << 4);
    b[5..7].copy_from_slice(&r.cmdnum.to_be_bytes());
    put(&mut b, 7, &r.joints);
    put(&mut b, 35, &r.pose);
    put(&mut b, 59, &r.torques);
    if kind == ReportKind::Real {
        // F/T filtered and raw stay zero: no sensor.
        return b;
    }
    b[87] = r.brake_bits;
    b[88] = r.enable_bits;
    b[89] = r.error_code;
    b[90] = r.warn_code;
    // 91: TCP offset (6 f32), 115: payload (4 f32), left zero.
    b[131] = r.collision_sens.min(5);
    b[132] = r.teach_sens.min(5);
    put(&mut b, 133, &[0.0, 0.0, -1.0]);
    if kind == ReportKind::Normal {
        return b;
    }
    b[145] = rich.robot_type;
    b[146] = rich.axis;
    b[147] = 0xAA;
    b[148] = 0x55;
    let fw = rich.firmware.as_bytes();
    let n = fw.len().min(30);
    b[151..151 + n].copy_from_slice(&fw[..n]);
    put(&mut b, 181, &rich.tcp_limits);
    put(&mut b, 201, &rich.joint_limits);
    // 221: rotation jerk and max rotation acc.
    put(&mut b, 221, &[500.0, 20.0]);
    // 229: servo status/error pairs, 243: tool codes: zero.
    for i in 0..7 {
        b[245 + i] = 30; // temperatures, deg C
    }
    let mut speeds = [0f32; 8];
    speeds[0] = r.tcp_speed;
    speeds[1..].copy_from_slice(&r.joint_speeds);
    put(&mut b, 252, &speeds);
    b[284..288].copy_from_slice(&r.counter.to_be_bytes());
    // 314: is_simulation_robot must be 0, or the SDK skips gripper and enable calls.
    b[314] = 0;
    for i in 0..7 {
        b[341 + 2 * i..343 + 2 * i].copy_from_slice(&4800u16.to_be_bytes());
    }
    b
}

/// Why a report frame was refused.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error("report frame length field {field} does not match the first frame's {expected}")]
    SizeChanged { field: usize, expected: usize },
    #[error("report frame of {0} bytes is too short (need at least 87)")]
    TooShort(usize),
    #[error("report io: {0}")]
    Io(#[from] io::Error),
}

/// Decodes a frame of any kind (fields beyond the frame's size stay default). An 804-byte frame
/// is read with the 30000 layout.
pub fn decode(b: &[u8]) -> Result<Report, ReportError> {
    if b.len() < 87 {
        return Err(ReportError::TooShort(b.len()));
    }
    if b.len() == REALTIME_LEN {
        return Ok(decode_realtime(b));
    }
    let mut r = Report {
        state: b[4] & 0x0F,
        mode: b[4] >> 4,
        cmdnum: u16::from_be_bytes([b[5], b[6]]),
        joints: get(b, 7),
        pose: get(b, 35),
        torques: get(b, 59),
        ..Report::default()
    };
    if b.len() >= 145 {
        r.brake_bits = b[87];
        r.enable_bits = b[88];
        r.error_code = b[89];
        r.warn_code = b[90];
        r.collision_sens = b[131];
        r.teach_sens = b[132];
    }
    if b.len() >= 288 {
        let s: [f32; 8] = get(b, 252);
        r.tcp_speed = s[0];
        r.joint_speeds.copy_from_slice(&s[1..]);
        r.counter = u32::from_be_bytes([b[284], b[285], b[286], b[287]]);
    }
    Ok(r)
}

/// Reads constant-size frames from a report socket, as the SDK does: the first frame's length
/// fixes the size for the connection.
pub struct FrameReader<R: Read> {
    inner: R,
    size: Option<usize>,
}

impl<R: Read> FrameReader<R> {
    pub fn new(inner: R) -> Self {
        FrameReader { inner, size: None }
    }

    pub fn next_frame(&mut self) -> Result<Vec<u8>, ReportError> {
        let mut head = [0u8; 4];
        self.inner.read_exact(&mut head)?;
        let field = u32::from_be_bytes(head) as usize;
        let expected = *self.size.get_or_insert(field);
        if field != expected || !(87..=4096).contains(&field) {
            return Err(ReportError::SizeChanged { field, expected });
        }
        let mut buf = vec![0u8; field];
        buf[..4].copy_from_slice(&head);
        self.inner.read_exact(&mut buf[4..])?;
        Ok(buf)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_have_fixed_sizes_and_roundtrip() {
        let r = Report {
            state: 2,
            mode: 1,
            cmdnum: 3,
            joints: [0.1, -0.2, -0.3, 0.0, 0.5, 0.0, 0.0],
            pose: [300.0, 1.0, 250.0, 3.0, 0.0, 0.0],
            enable_bits: 0x3F,
            error_code: 22,
            counter: 9,
            ..Default::default()
        };
        let r = Report {
            timestamp_us: 123_456,
            ..r
        };
        for kind in [
            ReportKind::RealTime,
            ReportKind::Real,
            ReportKind::Normal,
            ReportKind::Rich,
        ] {
            let f = encode(kind, &r, &RichStatic::default());
            assert_eq!(f.len(), kind.frame_len());
            assert_eq!(
                u32::from_be_bytes([f[0], f[1], f[2], f[3]]) as usize,
                f.len()
            );
            let d = decode(&f).unwrap();
            assert_eq!(
                (d.state, d.mode, d.cmdnum, d.joints, d.pose),
                (2, 1, 3, r.joints, r.pose)
            );
            if kind == ReportKind::RealTime {
                assert_eq!(d.timestamp_us, 123_456);
            } else if kind != ReportKind::Real {
                assert_eq!((d.enable_bits, d.error_code), (0x3F, 22));
            }
        }
    }

    #[test]
    fn reader_rejects_size_change() {
        let a = encode(ReportKind::Real, &Report::default(), &RichStatic::default());
        let b = encode(
            ReportKind::Normal,
            &Report::default(),
            &RichStatic::default(),
        );
        let mut stream = a.clone();
        stream.extend_from_slice(&b);
        let mut rd = FrameReader::new(&stream[..]);
        assert_eq!(rd.next_frame().unwrap(), a);
        assert!(matches!(
            rd.next_frame(),
            Err(ReportError::SizeChanged {
                field: 145,
                expected: 135
            })
        ));
    }
}
