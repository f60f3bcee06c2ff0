//! The encoder reproduces, byte for byte, every request frame the official SDK 1.18.4 sent in
//! the golden wire log (tests/fixtures/xarm/sdk-wire-log.txt, a copy of
//! tests/fixtures/xarm/sdk-wire-log.txt), and the client sends the same bytes for the same calls.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Duration;

use unimem::robots::xarm::gripper;
use unimem::robots::xarm::protocol::Command;
use unimem::robots::xarm::sim::{self, SimConfig};
use unimem::robots::xarm::{ClientConfig, Mode, XArmClient};

/// `tid -> (register, protocol, bytes)` of every logged request.
fn wire_log() -> BTreeMap<u16, (u8, u16, Vec<u8>)> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/xarm/sdk-wire-log.txt");
    let text = std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("reading {}: {e}", path.display()));
    let mut out = BTreeMap::new();
    for line in text.lines() {
        let t = line.trim_start();
        let Some(rest) = t.strip_prefix("reg ") else {
            continue;
        };
        let (head, hex) = rest.split_once(':').expect("reg line has a colon");
        let mut it = head.split_whitespace();
        let reg: u8 = it.next().unwrap().parse().unwrap();
        assert_eq!(it.next(), Some("prot"));
        let prot: u16 = it.next().unwrap().parse().unwrap();
        let bytes: Vec<u8> = hex
            .split_whitespace()
            .map(|b| u8::from_str_radix(b, 16).unwrap())
            .collect();
        let tid = u16::from_be_bytes([bytes[0], bytes[1]]);
        assert!(
            out.insert(tid, (reg, prot, bytes)).is_none(),
            "duplicate tid {tid}"
        );
    }
    out
}

const PI: f32 = std::f32::consts::PI;
const Q: [f32; 7] = [0.0, -0.3, -0.5, 0.0, 0.8, 0.0, 0.0];
/// 500 deg/s^2, the SDK's default joint acceleration, in rad.
const JACC: f32 = 8.726_646;

fn line(x: f32, y: f32, z: f32, r: f32, p: f32, yw: f32, speed: f32) -> Command {
    Command::MoveLine {
        pose: [x, y, z, r, p, yw],
        speed,
        acc: 2000.0,
        mvtime: 0.0,
        radius: -1.0,
        coord: 0,
        is_axis_angle: false,
        only_check_type: 0,
    }
}

fn servo_cart(x: f32) -> Command {
    // The SDK's roll here is -pi one ulp past f32 pi (it came from the mock's get_position).
    let roll = f32::from_bits(0xc049_0fdc);
    Command::ServoCartesian {
        pose: [x, 17.129_072, 274.576_63, roll, 0.0, 0.05],
        speed: 100.0,
        acc: 1000.0,
        tool_coord: false,
    }
}

fn rtu(pdu: Vec<u8>) -> Command {
    Command::Rs485Rtu {
        host_id: gripper::HOST_ID,
        pdu,
    }
}

/// What the SDK call behind each logged frame means, as our Command. The servo-Cartesian x values
/// are the SDK's own f32 values, written out in full.
#[allow(clippy::excessive_precision)]
fn expected_commands() -> Vec<(u16, Command)> {
    let inf = f32::INFINITY;
    use Command::*;
    vec![
        (0x01, GetVersion),
        (0x02, CleanWarn),
        (0x03, CleanError),
        (
            0x05,
            MotionEnable {
                joint: 8,
                enable: true,
            },
        ),
        (0x07, SetFeedbackType(2)),
        (0x08, FeedbackCheck),
        (0x09, SetFeedbackType(0)),
        (0x0b, SetCollisionSensitivity(1)),
        (0x0c, SetState(0)),
        (
            0x0e,
            SetMode {
                mode: 0,
                detection: 0,
            },
        ),
        (0x0f, SetState(0)),
        (0x11, GetPosition),
        (0x12, GetServoAngle(None)),
        (0x13, SetFeedbackType(2)),
        (0x14, line(300.0, 0.0, 300.0, PI, 0.0, 0.0, 200.0)),
        (0x15, SetFeedbackType(0)),
        (0x2c, GetPosition),
        (0x2d, SetFeedbackType(2)),
        (0x2e, line(inf, inf, 250.0, inf, inf, inf, 100.0)),
        (0x2f, SetFeedbackType(0)),
        (0x3b, GetPosition),
        (0x3c, SetFeedbackType(2)),
        (
            0x3d,
            MoveJoint {
                joints: Q,
                speed: 0.8,
                acc: JACC,
                mvtime: 0.0,
            },
        ),
        (0x3e, SetFeedbackType(0)),
        (0x45, GetServoAngle(None)),
        (0x46, GetServoAngle(Some(3))),
        (0x47, GetFk(Q)),
        (
            0x48,
            SetMode {
                mode: 1,
                detection: 0,
            },
        ),
        (0x49, SetState(0)),
        (
            0x4b,
            ServoJ {
                joints: [0.05, -0.3, -0.5, 0.0, 0.8, 0.0, 0.0],
                speed: 0.8,
                acc: JACC,
                mvtime: 0.0,
            },
        ),
        (0x4c, GetPosition),
        (0x4d, servo_cart(344.295_93)),
        (0x4e, servo_cart(344.295_96)),
        (0x4f, servo_cart(344.801_64)),
        (0x50, servo_cart(345.332_24)),
        (0x51, servo_cart(345.860_63)),
        (0x52, servo_cart(346.390_99)),
        (0x53, servo_cart(346.931_21)),
        (0x54, servo_cart(347.464_14)),
        (0x55, servo_cart(347.995_48)),
        (
            0x75,
            SetMode {
                mode: 4,
                detection: 0,
            },
        ),
        (0x76, SetState(0)),
        (
            0x78,
            VcJointVelocity {
                speeds: [0.2, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
                sync: true,
                duration: Some(0.5),
            },
        ),
        (
            0x79,
            SetMode {
                mode: 5,
                detection: 0,
            },
        ),
        (0x7a, SetState(0)),
        (
            0x7c,
            VcCartesianVelocity {
                speeds: [20.0, 0.0, 0.0, 0.0, 0.0, 0.0],
                tool_coord: false,
                duration: Some(0.5),
            },
        ),
        (
            0x7d,
            SetMode {
                mode: 7,
                detection: 0,
            },
        ),
        (0x7e, SetState(0)),
        (0x80, line(320.0, inf, 280.0, inf, inf, inf, 100.0)),
        (
            0x81,
            SetMode {
                mode: 0,
                detection: 0,
            },
        ),
        (0x82, SetState(0)),
        (
            0x84,
            ToolRead16 {
                addr: gripper::ADDR_BAUD,
            },
        ),
        (0x85, rtu(gripper::enable(true))),
        (0x86, rtu(gripper::get_error())),
        (0x87, rtu(gripper::set_mode(0))),
        (0x88, rtu(gripper::get_error())),
        (0x89, rtu(gripper::set_speed(3000))),
        (0x8a, rtu(gripper::get_error())),
        (0x8c, rtu(gripper::set_position(400))),
        (0x8d, rtu(gripper::get_error())),
        (0x8e, rtu(gripper::get_position())),
        (0x8f, rtu(gripper::get_error())),
        (0x90, rtu(gripper::get_error())),
        (0x91, ToolRead16 { addr: 0x0A14 }),
        (0x92, ToolRead16 { addr: 0x0A16 }),
        (
            0x93,
            ToolWrite16 {
                addr: 0x0A15,
                value: 257.0,
                sync: Some(1),
            },
        ),
        (0x94, SetState(4)),
    ]
}

#[test]
fn encoder_reproduces_every_logged_sdk_frame() {
    let log = wire_log();
    let expected = expected_commands();
    // Every logged frame is covered: nothing is silently skipped.
    let logged: Vec<u16> = log.keys().copied().collect();
    let covered: Vec<u16> = expected.iter().map(|(t, _)| *t).collect();
    assert_eq!(
        logged, covered,
        "the table must name every frame of the wire log"
    );
    for (tid, cmd) in expected {
        let (reg, prot, bytes) = &log[&tid];
        assert_eq!(cmd.register(), *reg, "tid {tid:#x}: register");
        let ours = cmd.encode(tid, *prot);
        assert_eq!(
            ours, *bytes,
            "tid {tid:#x} ({cmd:?}):\n ours {ours:02x?}\n sdk  {bytes:02x?}"
        );
    }
}

/// Our client, against our simulator, runs the SDK script's sequence and sends the SDK's bytes
/// for the same calls. Transaction ids match for the handshake; later ones differ where the SDK
/// interleaves its own polls, feedback-mask frames and gripper error reads, so the rest is
/// compared from byte 2 on (protocol, length, register, params).
#[test]
#[allow(clippy::excessive_precision)]
fn client_runs_the_sdk_sequence_with_the_same_bytes() {
    let h = sim::start(SimConfig {
        control_port: None,
        ..SimConfig::ephemeral()
    })
    .unwrap();
    let a = h.addrs();
    let mut cfg = ClientConfig::new("127.0.0.1");
    cfg.port = a.command.port();
    cfg.report = None;
    let c = XArmClient::connect(&cfg).unwrap();
    let wait = || c.wait_motion(Duration::from_secs(10)).unwrap();
    let f = |v: f32| v as f64;
    c.clean_warn().unwrap();
    c.clean_error().unwrap();
    c.motion_enable(true).unwrap();
    c.set_collision_sensitivity(1).unwrap();
    c.set_mode(Mode::Position).unwrap();
    c.set_state(0).unwrap();
    c.get_position().unwrap();
    c.get_joints().unwrap();
    c.move_line([300.0, 0.0, 300.0, f(PI), 0.0, 0.0], 200.0, 2000.0)
        .unwrap();
    wait();
    c.get_position().unwrap();
    c.move_line(
        [
            f64::INFINITY,
            f64::INFINITY,
            250.0,
            f64::NAN,
            f64::NAN,
            f64::NAN,
        ],
        100.0,
        2000.0,
    )
    .unwrap();
    wait();
    c.get_position().unwrap();
    let q = Q.map(f);
    let q6 = [q[0], q[1], q[2], q[3], q[4], q[5]];
    c.move_joint(q6, f(0.8), f(JACC)).unwrap();
    wait();
    c.get_joints().unwrap();
    let states = c.get_joint_states().unwrap();
    assert!((states[0][1] - q6[1]).abs() < 1e-6);
    c.forward_kinematics(q6).unwrap();
    c.set_mode(Mode::Servo).unwrap();
    c.set_state(0).unwrap();
    c.servo_joint([f(0.05), q[1], q[2], 0.0, q[4], 0.0], f(0.8), f(JACC))
        .unwrap();
    c.get_position().unwrap();
    let xs = [
        344.295_93f32,
        344.295_96,
        344.801_64,
        345.332_24,
        345.860_63,
        346.390_99,
        346.931_21,
        347.464_14,
        347.995_48,
    ];
    for x in xs {
        let pose = [
            f(x),
            f(17.129_072),
            f(274.576_63),
            f(f32::from_bits(0xc049_0fdc)),
            0.0,
            f(0.05),
        ];
        c.servo_cartesian(pose, 100.0, 1000.0).unwrap();
        std::thread::sleep(Duration::from_millis(25));
    }
    c.set_mode(Mode::JointVelocity).unwrap();
    c.set_state(0).unwrap();
    c.vc_joint_velocity([f(0.2), 0.0, 0.0, 0.0, 0.0, 0.0], 0.5)
        .unwrap();
    c.set_mode(Mode::CartesianVelocity).unwrap();
    c.set_state(0).unwrap();
    c.vc_cartesian_velocity([20.0, 0.0, 0.0, 0.0, 0.0, 0.0], 0.5)
        .unwrap();
    c.set_mode(Mode::CartesianOnline).unwrap();
    c.set_state(0).unwrap();
    c.move_line(
        [
            320.0,
            f64::INFINITY,
            280.0,
            f64::INFINITY,
            f64::INFINITY,
            f64::INFINITY,
        ],
        100.0,
        2000.0,
    )
    .unwrap();
    c.set_mode(Mode::Position).unwrap();
    c.set_state(0).unwrap();
    c.gripper_enable(true).unwrap();
    c.gripper_mode(0).unwrap();
    c.gripper_speed(3000).unwrap();
    c.gripper_set_position(400).unwrap();
    c.gripper_position().unwrap();
    c.gripper_error().unwrap();
    assert_eq!(c.get_tool_inputs().unwrap(), 0);
    assert_eq!(c.get_tool_analog(0).unwrap(), 0.0);
    c.set_tool_output(0, true).unwrap();
    c.emergency_stop().unwrap();

    let log = wire_log();
    let ours: Vec<Vec<u8>> = h
        .requests()
        .into_iter()
        .filter(|r| r.register != 13 && r.register != 15) // our polls (get_state, get_err_warn)
        .map(|r| r.bytes())
        .collect();
    #[rustfmt::skip]
    let sdk_tids: Vec<u16> = vec![
        0x01, 0x02, 0x03, 0x05, 0x0b, 0x0e, 0x0f, 0x11, 0x12, 0x14, 0x2c, 0x2e, 0x3b, 0x3d, 0x45, 0x46, 0x47,
        0x48, 0x49, 0x4b, 0x4c, 0x4d, 0x4e, 0x4f, 0x50, 0x51, 0x52, 0x53, 0x54, 0x55,
        0x75, 0x76, 0x78, 0x79, 0x7a, 0x7c, 0x7d, 0x7e, 0x80, 0x81, 0x82,
        0x84, 0x85, 0x87, 0x89, 0x8c, 0x8e, 0x90, 0x91, 0x92, 0x93, 0x94,
    ];
    // The log shows only the first 8 of the SDK's 40 stream frames; we sent 9 (0x4d + 8).
    assert_eq!(ours.len(), sdk_tids.len(), "requests: {ours:02x?}");
    for (i, (o, tid)) in ours.iter().zip(&sdk_tids).enumerate() {
        let sdk = &log[tid].2;
        if i < 3 {
            assert_eq!(o, sdk, "handshake frame {i}");
        } else {
            assert_eq!(
                o[2..],
                sdk[2..],
                "frame {i} vs sdk tid {tid:#x}:\n ours {o:02x?}\n sdk  {sdk:02x?}"
            );
        }
    }
    assert!(h.unhandled_registers().is_empty());
}
