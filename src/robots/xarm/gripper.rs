//! xArm Gripper over the tool RS485 Modbus-RTU passthrough (reg 124). The request params are
//! `0x09` (robot-side RS485 host id) then an RTU PDU without CRC; the gripper is slave 0x08.
//! The reply params echo the host id then the slave's RTU reply without CRC.

/// Robot-side RS485 host id.
pub const HOST_ID: u8 = 0x09;
/// Modbus slave id of the xArm Gripper.
pub const GRIPPER_ID: u8 = 0x08;
/// Tool-board register holding the RS485 baud index (read via reg 128).
pub const ADDR_BAUD: u16 = 0x0A0B;
/// Baud index 11 = 2 Mbps, what the SDK expects.
pub const BAUD_2M_INDEX: i32 = 11;

pub mod addr {
    pub const STATUS: u16 = 0x0000;
    pub const ERROR: u16 = 0x000F;
    pub const ENABLE: u16 = 0x0100;
    pub const MODE: u16 = 0x0101;
    pub const SPEED: u16 = 0x0303;
    pub const TARGET: u16 = 0x0700;
    pub const POSITION: u16 = 0x0702;
    pub const VERSION: u16 = 0x0801;
}

/// Fully open, in pulses (UniMem's client maps `850 - 860 g`).
pub const OPEN_PULSES: i32 = 850;
/// Lowest commandable position, in pulses (the gripper range is about -10..850).
pub const CLOSED_PULSES: i32 = -10;

/// FC 0x10 write of 16-bit registers.
pub fn pdu_write_regs(addr: u16, regs: &[u16]) -> Vec<u8> {
    let mut p = vec![0x10];
    p.extend_from_slice(&addr.to_be_bytes());
    p.extend_from_slice(&(regs.len() as u16).to_be_bytes());
    p.push((regs.len() * 2) as u8);
    for r in regs {
        p.extend_from_slice(&r.to_be_bytes());
    }
    p
}

/// FC 0x03 read of holding registers.
pub fn pdu_read_regs(addr: u16, count: u16) -> Vec<u8> {
    let mut p = vec![0x03];
    p.extend_from_slice(&addr.to_be_bytes());
    p.extend_from_slice(&count.to_be_bytes());
    p
}

/// `slave id | pdu` as carried by reg 124 after the host id.
pub fn rtu(pdu: Vec<u8>) -> Vec<u8> {
    let mut v = vec![GRIPPER_ID];
    v.extend(pdu);
    v
}

pub fn enable(on: bool) -> Vec<u8> {
    rtu(pdu_write_regs(addr::ENABLE, &[on as u16]))
}
pub fn set_mode(mode: u16) -> Vec<u8> {
    rtu(pdu_write_regs(addr::MODE, &[mode]))
}
pub fn set_speed(rpm: u16) -> Vec<u8> {
    rtu(pdu_write_regs(addr::SPEED, &[rpm]))
}
pub fn set_position(pulses: i32) -> Vec<u8> {
    let b = pulses.to_be_bytes();
    rtu(pdu_write_regs(
        addr::TARGET,
        &[
            u16::from_be_bytes([b[0], b[1]]),
            u16::from_be_bytes([b[2], b[3]]),
        ],
    ))
}
pub fn get_position() -> Vec<u8> {
    rtu(pdu_read_regs(addr::POSITION, 2))
}
pub fn get_error() -> Vec<u8> {
    rtu(pdu_read_regs(addr::ERROR, 1))
}
pub fn get_status() -> Vec<u8> {
    rtu(pdu_read_regs(addr::STATUS, 1))
}

/// Why a gripper reply was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum GripperReplyError {
    #[error("gripper reply has {got} bytes, expected {want}")]
    Length { got: usize, want: usize },
    #[error("gripper reply header {0:02x?} does not match the request")]
    Header(Vec<u8>),
    #[error("gripper returned Modbus exception code {0}")]
    Exception(u8),
}

fn check_header(reply: &[u8], fc: u8, want_len: usize) -> Result<(), GripperReplyError> {
    if reply.len() >= 3 && reply[0] == HOST_ID && reply[1] == GRIPPER_ID && reply[2] == fc | 0x80 {
        return Err(GripperReplyError::Exception(
            reply.get(3).copied().unwrap_or(0),
        ));
    }
    if reply.len() != want_len {
        return Err(GripperReplyError::Length {
            got: reply.len(),
            want: want_len,
        });
    }
    if reply[0] != HOST_ID || reply[1] != GRIPPER_ID || reply[2] != fc {
        return Err(GripperReplyError::Header(reply[..3].to_vec()));
    }
    Ok(())
}

/// A write reply echoes `09 08 10 addr(2) count(2)`.
pub fn parse_write_reply(reply: &[u8]) -> Result<(), GripperReplyError> {
    check_header(reply, 0x10, 7)
}

/// A 2-register read reply `09 08 03 04 <i32 BE>`.
pub fn parse_read_i32(reply: &[u8]) -> Result<i32, GripperReplyError> {
    check_header(reply, 0x03, 8)?;
    Ok(i32::from_be_bytes([reply[4], reply[5], reply[6], reply[7]]))
}

/// A 1-register read reply `09 08 03 02 <u16 BE>`.
pub fn parse_read_u16(reply: &[u8]) -> Result<u16, GripperReplyError> {
    check_header(reply, 0x03, 6)?;
    Ok(u16::from_be_bytes([reply[4], reply[5]]))
}

/// Maps a policy gripper value g in [0, 1] (0 open) to pulses, as UniMem's client does.
pub fn pulses_from_unit(g: f32) -> i32 {
    (OPEN_PULSES as f32 - 860.0 * g.clamp(0.0, 1.0)).round() as i32
}

/// Inverse of [`pulses_from_unit`].
pub fn unit_from_pulses(p: i32) -> f32 {
    (p - OPEN_PULSES) as f32 / -860.0
}

/// Simulated gripper: a register file with a position that moves toward the target at `speed`.
#[derive(Debug, Clone)]
pub struct SimGripper {
    pub enabled: bool,
    pub mode: u16,
    /// r/min; the sim moves `speed` pulses per second (a full stroke takes 0.86 s at 1000).
    pub speed: u16,
    pub target: i32,
    pub position: f64,
    pub error: u16,
}

impl Default for SimGripper {
    fn default() -> Self {
        SimGripper {
            enabled: false,
            mode: 0,
            speed: 1500,
            target: OPEN_PULSES,
            position: OPEN_PULSES as f64,
            error: 0,
        }
    }
}

impl SimGripper {
    pub fn step(&mut self, dt: f64) {
        if !self.enabled {
            return;
        }
        let rate = (self.speed as f64).max(1.0);
        let d = self.target as f64 - self.position;
        let max = rate * dt;
        self.position += d.clamp(-max, max);
    }

    pub fn moving(&self) -> bool {
        self.enabled && (self.target as f64 - self.position).abs() > 0.5
    }

    /// Serves one RTU request (slave id + PDU, no CRC). Returns the reply without the host id,
    /// or `None` when the slave id is not ours (a real bus would time out).
    pub fn handle(&mut self, rtu: &[u8]) -> Option<Vec<u8>> {
        if rtu.len() < 2 || rtu[0] != GRIPPER_ID {
            return None;
        }
        let fc = rtu[1];
        let exception = |code: u8| Some(vec![GRIPPER_ID, fc | 0x80, code]);
        match fc {
            0x03 => {
                if rtu.len() < 6 {
                    return exception(3);
                }
                let a = u16::from_be_bytes([rtu[2], rtu[3]]);
                let n = u16::from_be_bytes([rtu[4], rtu[5]]);
                let mut regs = Vec::new();
                for i in 0..n {
                    regs.push(self.read_reg(a.wrapping_add(i))?);
                }
                let mut out = vec![GRIPPER_ID, 0x03, (n * 2) as u8];
                for r in regs {
                    out.extend_from_slice(&r.to_be_bytes());
                }
                Some(out)
            }
            0x10 => {
                if rtu.len() < 7 {
                    return exception(3);
                }
                let a = u16::from_be_bytes([rtu[2], rtu[3]]);
                let n = u16::from_be_bytes([rtu[4], rtu[5]]) as usize;
                let data = &rtu[7..];
                if data.len() < n * 2 {
                    return exception(3);
                }
                let vals: Vec<u16> = (0..n)
                    .map(|i| u16::from_be_bytes([data[2 * i], data[2 * i + 1]]))
                    .collect();
                if !self.write_regs(a, &vals) {
                    return exception(2);
                }
                Some(vec![GRIPPER_ID, 0x10, rtu[2], rtu[3], rtu[4], rtu[5]])
            }
            _ => exception(1),
        }
    }

    fn read_reg(&self, a: u16) -> Option<u16> {
        let pos = self.position.round() as i32;
        Some(match a {
            addr::STATUS => {
                // bits 0-1: 0 idle, 1 moving, 2 reached/holding.
                if self.moving() {
                    1
                } else if self.enabled {
                    2
                } else {
                    0
                }
            }
            addr::ERROR => self.error,
            addr::ENABLE => self.enabled as u16,
            addr::MODE => self.mode,
            addr::SPEED => self.speed,
            0x0700 => (self.target >> 16) as u16,
            0x0701 => self.target as u16,
            0x0702 => (pos >> 16) as u16,
            0x0703 => pos as u16,
            0x0801 => 3,
            0x0802 => 4,
            0x0803 => 1,
            _ => 0,
        })
    }

    fn write_regs(&mut self, a: u16, vals: &[u16]) -> bool {
        match (a, vals) {
            (addr::ENABLE, [v]) => self.enabled = *v != 0,
            (addr::MODE, [v]) => self.mode = *v,
            (addr::SPEED, [v]) => self.speed = *v,
            (addr::TARGET, [hi, lo]) => {
                let t = ((*hi as u32) << 16 | *lo as u32) as i32;
                self.target = t.clamp(CLOSED_PULSES, OPEN_PULSES);
            }
            (addr::ERROR, [_]) => self.error = 0,
            _ => return false,
        }
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sim_answers_position_read_in_sdk_shape() {
        let mut g = SimGripper {
            position: 400.0,
            ..Default::default()
        };
        let mut reply = vec![HOST_ID];
        reply.extend(g.handle(&get_position()).unwrap());
        assert_eq!(reply, [0x09, 0x08, 0x03, 0x04, 0, 0, 0x01, 0x90]);
        assert_eq!(parse_read_i32(&reply).unwrap(), 400);
    }

    #[test]
    fn write_reply_echoes_and_target_clamps() {
        let mut g = SimGripper::default();
        let mut reply = vec![HOST_ID];
        reply.extend(g.handle(&set_position(5000)).unwrap());
        assert_eq!(reply, [0x09, 0x08, 0x10, 0x07, 0x00, 0x00, 0x02]);
        parse_write_reply(&reply).unwrap();
        assert_eq!(g.target, OPEN_PULSES);
    }

    #[test]
    fn bad_replies_are_typed_errors() {
        assert_eq!(
            parse_read_i32(&[9, 8, 3, 4, 0]),
            Err(GripperReplyError::Length { got: 5, want: 8 })
        );
        assert_eq!(
            parse_write_reply(&[9, 8, 0x90, 2]),
            Err(GripperReplyError::Exception(2))
        );
    }

    #[test]
    fn unit_mapping() {
        assert_eq!(pulses_from_unit(0.0), 850);
        assert_eq!(pulses_from_unit(1.0), -10);
        assert!((unit_from_pulses(420) - 0.5).abs() < 1e-6);
    }
}
