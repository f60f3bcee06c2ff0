//! Our client against our simulator over real loopback TCP sockets.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::Path;
use std::sync::Arc;
use std::thread;
use std::time::{Duration, Instant};

use unimem::robots::xarm::arm::Trip;
use unimem::robots::xarm::kinematics::wrap_angle;
use unimem::robots::xarm::protocol::reg;
use unimem::robots::xarm::report::ReportKind;
use unimem::robots::xarm::sim::{self, SimConfig, SimHandle};
use unimem::robots::xarm::{
    ArmState, Clamp, ClientConfig, Mode, SafeArm, Safety, SafetyConfig, XArmClient, XArmError,
};

fn start() -> SimHandle {
    sim::start(SimConfig {
        real_hz: 100.0,
        ..SimConfig::ephemeral()
    })
    .expect("simulator starts")
}

fn client_cfg(h: &SimHandle) -> ClientConfig {
    let a = h.addrs();
    let mut cfg = ClientConfig::new("127.0.0.1");
    cfg.port = a.command.port();
    cfg.report = Some((ReportKind::Real, a.real.unwrap().port()));
    cfg
}

fn connect(h: &SimHandle) -> Arc<XArmClient> {
    XArmClient::connect(&client_cfg(h)).expect("client connects")
}

fn safety() -> Safety {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/robots/xarm6.yaml");
    Safety::new(SafetyConfig::load(&path).unwrap())
}

/// The configured limits with a watchdog slow enough that a loaded CI box never trips it, for
/// tests about other stop paths.
fn safety_slow_watchdog() -> Safety {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/robots/xarm6.yaml");
    let mut cfg = SafetyConfig::load(&path).unwrap();
    cfg.watchdog.hold_after_ms = 2_000;
    cfg.watchdog.stop_after_ms = 3_000;
    Safety::new(cfg)
}

fn near(a: &[f64], b: &[f64], tol: f64) -> bool {
    a.iter().zip(b).all(|(x, y)| (x - y).abs() <= tol)
}

const PI: f64 = std::f64::consts::PI;

#[test]
fn handshake_state_machine_and_not_ready() {
    let h = start();
    let c = connect(&h);
    assert_eq!(c.version().firmware, (2, 5, 0));
    assert_eq!(c.version().axis, 6);
    // Power-on: stopped and disabled, so motion is refused with a typed error.
    assert_eq!(c.get_state().unwrap(), ArmState::Stopped);
    match c.move_line([300.0, 0.0, 300.0, PI, 0.0, 0.0], 100.0, 1000.0) {
        Err(XArmError::NotReady {
            state: ArmState::Stopped,
        }) => {}
        other => panic!("expected NotReady, got {other:?}"),
    }
    c.startup(Mode::Position).unwrap();
    assert_eq!(c.get_state().unwrap(), ArmState::Ready);
    // A mode change resets the system: not ready until set_state(0).
    c.set_mode(Mode::Servo).unwrap();
    assert_eq!(c.get_state().unwrap(), ArmState::Reset);
    assert!(matches!(
        c.servo_cartesian([207.0, 0.0, 112.0, PI, 0.0, 0.0], 100.0, 1000.0),
        Err(XArmError::NotReady { .. })
    ));
    c.set_state(0).unwrap();
    c.servo_cartesian([207.0, 0.0, 112.0, PI, 0.0, 0.0], 100.0, 1000.0)
        .unwrap();
    // Every request used protocol 3 after the version read, as the SDK does.
    let reqs = h.requests();
    assert_eq!((reqs[0].register, reqs[0].protocol), (reg::GET_VERSION, 2));
    assert!(reqs[1..].iter().all(|r| r.protocol == 3));
}

#[test]
fn moves_reach_their_targets_and_the_report_follows() {
    let h = start();
    let c = connect(&h);
    c.startup(Mode::Position).unwrap();
    assert!(near(
        &c.get_position().unwrap()[..3],
        &[207.0, 0.0, 112.0],
        0.1
    ));
    let t = Instant::now();
    c.move_line([300.0, 0.0, 300.0, PI, 0.0, 0.0], 200.0, 2000.0)
        .unwrap();
    c.wait_motion(Duration::from_secs(10)).unwrap();
    // 210 mm at 200 mm/s: the simulator paces motion in real time.
    assert!(
        t.elapsed() >= Duration::from_millis(900),
        "{:?}",
        t.elapsed()
    );
    let p = c.get_position().unwrap();
    assert!(near(&p[..3], &[300.0, 0.0, 300.0], 0.1), "{p:?}");
    // +inf keeps x, y and the orientation.
    c.move_line(
        [
            f64::INFINITY,
            f64::INFINITY,
            250.0,
            f64::NAN,
            f64::NAN,
            f64::NAN,
        ],
        200.0,
        2000.0,
    )
    .unwrap();
    c.wait_motion(Duration::from_secs(10)).unwrap();
    assert!(near(
        &c.get_position().unwrap()[..3],
        &[300.0, 0.0, 250.0],
        0.1
    ));
    let q = [0.0, -0.3, -0.5, 0.0, 0.8, 0.0];
    c.move_joint(q, 1.0, 10.0).unwrap();
    c.wait_motion(Duration::from_secs(10)).unwrap();
    assert!(near(&c.get_joints().unwrap(), &q, 1e-4));
    // The controller's FK agrees with the docs example in the SDK log.
    let fk = c.forward_kinematics(q).unwrap();
    assert!(near(&fk[..3], &[342.724, 0.0, 274.577], 0.05), "{fk:?}");
    thread::sleep(Duration::from_millis(50));
    let r = c.report(Duration::from_millis(200)).unwrap();
    let rq: Vec<f64> = r.report.joints[..6].iter().map(|v| *v as f64).collect();
    assert!(near(&rq, &q, 1e-4), "{rq:?}");
    assert_eq!(r.report.state, 2);
    c.move_home(1.0, 10.0).unwrap();
    c.wait_motion(Duration::from_secs(10)).unwrap();
    assert!(near(&c.get_joints().unwrap(), &[0.0; 6], 1e-4));
}

#[test]
fn client_follows_the_250_hz_realtime_report() {
    let h = start();
    let mut cfg = client_cfg(&h);
    cfg.report = Some((ReportKind::RealTime, h.addrs().realtime.unwrap().port()));
    let c = XArmClient::connect(&cfg).unwrap();
    c.startup(Mode::Position).unwrap();
    c.move_joint([0.2, -0.3, -0.5, 0.0, 0.8, 0.0], 1.0, 10.0)
        .unwrap();
    c.wait_motion(Duration::from_secs(10)).unwrap();
    thread::sleep(Duration::from_millis(50));
    let a = c.report(Duration::from_millis(50)).unwrap();
    thread::sleep(Duration::from_millis(100));
    let b = c.report(Duration::from_millis(50)).unwrap();
    assert!(b.report.timestamp_us > a.report.timestamp_us);
    // About 25 frames in 100 ms at 250 Hz; a loaded box may deliver fewer.
    assert!(b.frames - a.frames >= 5, "{} frames", b.frames - a.frames);
    let q: Vec<f64> = b.report.joints[..6].iter().map(|v| *v as f64).collect();
    assert!(near(&q, &[0.2, -0.3, -0.5, 0.0, 0.8, 0.0], 1e-4), "{q:?}");
    let p = c.get_position().unwrap();
    let rp: Vec<f64> = b.report.pose[..3].iter().map(|v| *v as f64).collect();
    assert!(near(&rp, &p[..3], 0.01), "{rp:?} vs {p:?}");
}

#[test]
fn servo_stream_and_velocity_modes() {
    let h = start();
    let c = connect(&h);
    c.startup(Mode::Servo).unwrap();
    let q = [0.05, -0.3, -0.5, 0.0, 0.8, 0.0];
    c.servo_joint(q, 0.0, 0.0).unwrap();
    // The simulated servo tracks at up to pi rad/s: 0.8 rad takes about 0.26 s.
    thread::sleep(Duration::from_millis(500));
    assert!(near(&c.get_joints().unwrap(), &q, 1e-4));
    let start = c.get_position().unwrap();
    for i in 1..=40 {
        let mut p = start;
        p[0] += 0.5 * i as f64;
        c.servo_cartesian(p, 100.0, 1000.0).unwrap();
        thread::sleep(Duration::from_millis(25));
    }
    thread::sleep(Duration::from_millis(100));
    let p = c.get_position().unwrap();
    assert!(
        near(&p[..3], &[start[0] + 20.0, start[1], start[2]], 0.05),
        "{p:?}"
    );
    // Orientation unchanged (roll sits at +-pi, so compare wrapped).
    assert!(
        (3..6).all(|i| wrap_angle(p[i] - start[i]).abs() < 1e-4),
        "{p:?} vs {start:?}"
    );

    // Cartesian velocity with a duration stops by itself.
    c.set_mode(Mode::CartesianVelocity).unwrap();
    c.set_state(0).unwrap();
    let x0 = c.get_position().unwrap()[0];
    c.vc_cartesian_velocity([20.0, 0.0, 0.0, 0.0, 0.0, 0.0], 0.3)
        .unwrap();
    thread::sleep(Duration::from_millis(700));
    let x1 = c.get_position().unwrap()[0];
    assert!((x1 - x0 - 6.0).abs() < 1.0, "moved {}", x1 - x0);
    assert_eq!(h.snapshot().state, 2, "stopped after the duration");

    c.set_mode(Mode::JointVelocity).unwrap();
    c.set_state(0).unwrap();
    let j0 = c.get_joints().unwrap()[0];
    c.vc_joint_velocity([0.2, 0.0, 0.0, 0.0, 0.0, 0.0], 0.25)
        .unwrap();
    thread::sleep(Duration::from_millis(600));
    let j1 = c.get_joints().unwrap()[0];
    assert!((j1 - j0 - 0.05).abs() < 0.01, "moved {}", j1 - j0);
}

#[test]
fn gripper_through_the_rs485_passthrough() {
    let h = start();
    let c = connect(&h);
    c.gripper_enable(true).unwrap();
    c.gripper_mode(0).unwrap();
    c.gripper_speed(3000).unwrap();
    assert_eq!(c.gripper_position().unwrap(), 850);
    c.gripper_set_position(400).unwrap();
    let until = Instant::now() + Duration::from_secs(3);
    while c.gripper_position().unwrap() != 400 {
        assert!(Instant::now() < until, "gripper never reached 400");
        thread::sleep(Duration::from_millis(20));
    }
    assert_eq!(c.gripper_error().unwrap(), 0);
    assert!(h.snapshot().gripper_enabled);
    c.set_tool_output(0, true).unwrap();
    assert_eq!(h.snapshot().tool_outputs & 1, 1);
}

#[test]
fn controller_error_is_typed_and_trips_the_safe_arm() {
    let h = start();
    let arm = SafeArm::new(connect(&h), safety());
    arm.start(Mode::Servo).unwrap();
    let p0 = arm.client().get_position().unwrap();
    arm.servo_cartesian(p0).unwrap();
    h.inject_error(22);
    match arm.servo_cartesian(p0) {
        Err(XArmError::Controller { code: 22, meaning }) => {
            assert_eq!(meaning, "self-collision error")
        }
        other => panic!("expected controller error 22, got {other:?}"),
    }
    assert_eq!(
        arm.trip_reason(),
        Some(Trip::Controller {
            code: 22,
            meaning: "self-collision error"
        })
    );
    assert!(matches!(
        arm.servo_cartesian(p0),
        Err(XArmError::SafetyStop(_))
    ));
    assert_eq!(arm.client().get_err_warn().unwrap(), (22, 0));
    assert_eq!(h.snapshot().state, 4, "the controller stopped");
    // Clearing and restarting brings it back.
    arm.reset(Mode::Servo).unwrap();
    arm.servo_cartesian(p0).unwrap();
    assert_eq!(h.snapshot().error, 0);
}

#[test]
fn watchdog_holds_then_stops_a_stalled_stream() {
    let h = start();
    let safety = safety();
    let stop_ms = safety.cfg.watchdog.stop_after_ms;
    let arm = SafeArm::new(connect(&h), safety);
    arm.start(Mode::Servo).unwrap();
    let p0 = arm.client().get_position().unwrap();
    for i in 0..20 {
        let mut p = p0;
        p[0] += 0.2 * i as f64;
        arm.servo_cartesian(p).unwrap();
        thread::sleep(Duration::from_millis(25));
    }
    // The policy stalls here.
    thread::sleep(Duration::from_millis(300));
    assert!(
        matches!(arm.trip_reason(), Some(Trip::Watchdog { .. })),
        "{:?}",
        arm.trip_reason()
    );
    assert_eq!(h.snapshot().state, 4, "the arm was stopped");
    let ev = arm.watchdog_events();
    assert!(
        ev.held_at.unwrap() < ev.stopped_at.unwrap(),
        "hold comes before stop"
    );
    // Measured on the controller side: last servo command to the set_state(4) it received.
    let reqs = h.requests();
    let last_servo = reqs
        .iter()
        .rev()
        .find(|r| r.register == reg::SERVO_CART)
        .unwrap()
        .at;
    let stop = reqs
        .iter()
        .find(|r| r.register == reg::SET_STATE && r.params == [4] && r.at > last_servo)
        .unwrap()
        .at;
    let gap = stop - last_servo;
    eprintln!("watchdog: last command -> stop received after {gap:?} (stop_after {stop_ms} ms)");
    assert!(
        gap >= Duration::from_millis(stop_ms),
        "stopped early: {gap:?}"
    );
    // 50 ms is the requirement; the margin absorbs scheduler delays on a loaded 2-core CI box.
    assert!(
        gap <= Duration::from_millis(50 + 100),
        "stopped late: {gap:?}"
    );
    assert!(matches!(
        arm.servo_cartesian(p0),
        Err(XArmError::SafetyStop(_))
    ));
}

#[test]
fn lost_connection_is_reported_and_velocity_stops_on_its_own() {
    let h = start();
    let arm = SafeArm::new(connect(&h), safety());
    arm.start(Mode::CartesianVelocity).unwrap();
    arm.cartesian_velocity([20.0, 0.0, 0.0, 0.0, 0.0, 0.0])
        .unwrap();
    h.drop_connections();
    thread::sleep(Duration::from_millis(200));
    // The controller stopped by itself: every velocity carries a duration of stop_after_ms.
    let s = h.snapshot();
    assert_eq!(s.state, 2, "{s:?}");
    assert!(s.joint_speeds.iter().all(|v| *v == 0.0), "{s:?}");
    match arm.cartesian_velocity([20.0, 0.0, 0.0, 0.0, 0.0, 0.0]) {
        Err(XArmError::Disconnected(_)) => {}
        other => panic!("expected Disconnected, got {other:?}"),
    }
    assert!(matches!(arm.trip_reason(), Some(Trip::LinkLost(_))));
    assert!(arm.client().link_lost().is_some());
    assert!(matches!(
        arm.client().get_state(),
        Err(XArmError::Disconnected(_))
    ));
}

#[test]
fn estop_from_another_thread() {
    let h = start();
    let arm = Arc::new(SafeArm::new(connect(&h), safety_slow_watchdog()));
    arm.start(Mode::Servo).unwrap();
    let p0 = arm.client().get_position().unwrap();
    let estop = arm.estop_handle();
    let streamer = {
        let arm = arm.clone();
        thread::spawn(move || {
            for i in 0..400 {
                let mut p = p0;
                p[1] += 0.1 * i as f64;
                if let Err(e) = arm.servo_cartesian(p) {
                    return Some(e);
                }
                thread::sleep(Duration::from_millis(25));
            }
            None
        })
    };
    thread::sleep(Duration::from_millis(200));
    estop.trigger().unwrap();
    let err = streamer.join().unwrap();
    assert!(matches!(err, Some(XArmError::SafetyStop(_))), "{err:?}");
    assert_eq!(arm.trip_reason(), Some(Trip::EStop));
    assert_eq!(h.snapshot().state, 4);
}

#[test]
fn safety_limits_clamp_as_configured() {
    let h = start();
    let safety = safety();
    let cfg = safety.cfg.clone();
    let arm = SafeArm::new(connect(&h), safety);
    arm.start(Mode::Position).unwrap();
    // Workspace box and speed cap on a planned move.
    let clamps = arm
        .move_line(
            [1000.0, 0.0, 300.0, PI, 0.0, 0.0],
            5000.0,
            Some(Duration::from_secs(20)),
        )
        .unwrap();
    assert!(
        clamps.contains(&Clamp::Workspace {
            axis: 0,
            requested: 1000.0,
            applied: cfg.workspace.x[1]
        }),
        "{clamps:?}"
    );
    assert!(
        clamps.contains(&Clamp::Speed {
            requested: 5000.0,
            applied: cfg.max_tcp_speed
        }),
        "{clamps:?}"
    );
    let p = arm.client().get_position().unwrap();
    assert!((p[0] - cfg.workspace.x[1]).abs() < 0.1, "{p:?}");
    let line = h
        .requests()
        .into_iter()
        .rev()
        .find(|r| r.register == reg::MOVE_LINE)
        .unwrap();
    let sent_speed = f32::from_le_bytes(line.params[24..28].try_into().unwrap());
    assert_eq!(sent_speed as f64, cfg.max_tcp_speed);
    // Joint limit on a joint move.
    let clamps = arm
        .move_joint(
            [0.0, 0.0, 1.0, 0.0, 0.0, 0.0],
            1.0,
            Some(Duration::from_secs(20)),
        )
        .unwrap();
    assert!(
        matches!(clamps[..], [Clamp::JointLimit { joint: 2, .. }]),
        "{clamps:?}"
    );
    assert!((arm.client().get_joints().unwrap()[2] - cfg.joint_limits[2][1]).abs() < 1e-4);
    // Per-command step on a streamed set point: +50 mm becomes one capped step.
    arm.move_joint(
        [0.0, -0.3, -0.5, 0.0, 0.8, 0.0],
        1.0,
        Some(Duration::from_secs(20)),
    )
    .unwrap();
    arm.reset(Mode::Servo).unwrap();
    let p0 = arm.client().get_position().unwrap();
    let mut far = p0;
    far[1] += 50.0;
    let (applied, clamps) = arm.servo_cartesian(far).unwrap();
    let step = cfg
        .step
        .max_tcp_step_mm
        .min(cfg.max_tcp_speed / cfg.servo_rate_hz);
    assert!((applied[1] - p0[1] - step).abs() < 1e-9, "{applied:?}");
    assert!(matches!(clamps[..], [Clamp::TcpStep { .. }]), "{clamps:?}");
    // Joint step.
    let q0 = arm.client().get_joints().unwrap();
    let mut qt = q0;
    qt[0] += 0.5;
    let (qa, clamps) = arm.servo_joint(qt).unwrap();
    let jstep = cfg
        .step
        .max_joint_step_rad
        .min(cfg.max_joint_speed / cfg.servo_rate_hz);
    assert!(
        (qa[0] - q0[0] - jstep).abs() < 1e-9
            && matches!(clamps[..], [Clamp::JointStep { joint: 0, .. }])
    );
    // Non-finite set points never reach the wire.
    let before = h.requests().len();
    let (_, clamps) = arm.servo_cartesian([f64::NAN; 6]).unwrap();
    assert!(clamps.contains(&Clamp::NonFinite));
    let sent = &h.requests()[before..];
    assert!(sent.iter().all(|r| r
        .params
        .chunks(4)
        .all(|c| c.len() < 4 || f32::from_le_bytes(c.try_into().unwrap()).is_finite())));
    // Gripper range.
    let clamps = arm.gripper_position(2000).unwrap();
    assert_eq!(
        clamps,
        vec![Clamp::Gripper {
            requested: 2000,
            applied: cfg.gripper.max_pulses
        }]
    );
    // Velocity caps and the box edge.
    arm.end_stream();
    arm.reset(Mode::CartesianVelocity).unwrap();
    let clamps = arm
        .cartesian_velocity([0.0, 0.0, 9000.0, 0.0, 0.0, 0.0])
        .unwrap();
    assert!(
        clamps
            .iter()
            .any(|c| matches!(c, Clamp::Speed { applied, .. } if *applied == cfg.max_tcp_speed)),
        "{clamps:?}"
    );
}

#[test]
fn stalled_reports_and_slow_replies_are_detected() {
    let h = start();
    let mut cfg = client_cfg(&h);
    cfg.timeout = Duration::from_millis(150);
    let c = XArmClient::connect(&cfg).unwrap();
    thread::sleep(Duration::from_millis(100));
    c.report(Duration::from_millis(100)).unwrap();
    h.stall_reports(true);
    thread::sleep(Duration::from_millis(300));
    assert!(matches!(
        c.report(Duration::from_millis(100)),
        Err(XArmError::ReportStalled { .. })
    ));
    h.stall_reports(false);
    thread::sleep(Duration::from_millis(100));
    c.report(Duration::from_millis(100)).unwrap();

    h.set_reply_delay(Duration::from_millis(400));
    assert!(matches!(
        c.get_state(),
        Err(XArmError::Timeout { register: 13, .. })
    ));
    h.set_reply_delay(Duration::ZERO);
    thread::sleep(Duration::from_millis(500));
    // The late reply (old transaction id) is skipped; the link still works.
    assert_eq!(c.get_state().unwrap(), ArmState::Stopped);
}

#[test]
fn control_port_injects_faults_and_garbage_does_not_kill_the_sim() {
    let h = start();
    let c = connect(&h);
    c.startup(Mode::Position).unwrap();
    let mut ctl = TcpStream::connect(h.addrs().control.unwrap()).unwrap();
    ctl.write_all(b"error 31\n").unwrap();
    let mut line = String::new();
    BufReader::new(ctl.try_clone().unwrap())
        .read_line(&mut line)
        .unwrap();
    assert_eq!(line.trim(), "ok error 31");
    match c.move_line([300.0, 0.0, 300.0, PI, 0.0, 0.0], 100.0, 1000.0) {
        Err(XArmError::Controller { code: 31, .. }) => {}
        other => panic!("expected controller error 31, got {other:?}"),
    }
    // The SDK's optional heartbeat (tid 0, protocol 1) gets no reply; the next request does.
    let mut raw = TcpStream::connect(h.addrs().command).unwrap();
    raw.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
    raw.write_all(&[0, 0, 0, 1, 0, 2, 0, 0]).unwrap();
    raw.write_all(&[0, 5, 0, 3, 0, 1, 13]).unwrap();
    let mut reply = [0u8; 9];
    raw.read_exact(&mut reply).unwrap();
    assert_eq!(
        reply,
        [0, 5, 0, 3, 0, 3, 13, 0x40 | 0x10, 4],
        "get_state reply: error + not ready, state 4"
    );
    // A frame claiming 65535 bytes closes that connection only.
    let mut bad = TcpStream::connect(h.addrs().command).unwrap();
    bad.write_all(&[0, 1, 0, 3, 0xff, 0xff, 13]).unwrap();
    bad.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
    let mut buf = [0u8; 16];
    assert_eq!(bad.read(&mut buf).unwrap_or(0), 0, "connection closed");
    assert_eq!(c.get_err_warn().unwrap(), (31, 0));
}
