//! Episode replay in servo mode against the simulator, through the library and the CLI glue.

use std::path::{Path, PathBuf};
use std::time::Duration;

use unimem::cli::xarm::{load_actions_file, run, XarmArgs, XarmCommand, XarmConnArgs};
use unimem::robots::xarm::gripper::pulses_from_unit;
use unimem::robots::xarm::protocol::reg;
use unimem::robots::xarm::replay::{replay, ReplayAction, ReplayOptions};
use unimem::robots::xarm::report::ReportKind;
use unimem::robots::xarm::sim::{self, SimConfig};
use unimem::robots::xarm::{ClientConfig, SafeArm, Safety, SafetyConfig, XArmClient};

const PI: f64 = std::f64::consts::PI;

/// The shipped limits with a watchdog that a loaded CI box never trips: these tests are about
/// replay, and the watchdog has its own tests in xarm_sim.rs.
fn config_path() -> PathBuf {
    let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/robots/xarm6.yaml");
    let text = std::fs::read_to_string(&shipped).unwrap();
    let relaxed = text
        .replace("hold_after_ms: 30", "hold_after_ms: 2000")
        .replace("stop_after_ms: 45", "stop_after_ms: 3000");
    assert_ne!(
        text,
        relaxed,
        "watchdog keys not found in {}",
        shipped.display()
    );
    // One file per call: the tests of this binary run in parallel, and one's write must not
    // truncate the file another is reading.
    static CALLS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let n = CALLS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let p = std::env::temp_dir().join(format!(
        "unimem-xarm6-relaxed-{}-{n}.yaml",
        std::process::id()
    ));
    std::fs::write(&p, relaxed).unwrap();
    p
}

/// A 30 mm circle around (420, 0, 300) with the gripper closing, 20 fps.
fn circle(frames: usize) -> Vec<ReplayAction> {
    (0..frames)
        .map(|i| {
            let a = 2.0 * PI * i as f64 / frames as f64;
            ReplayAction {
                pose: [
                    420.0 + 30.0 * a.cos() - 30.0,
                    30.0 * a.sin(),
                    300.0,
                    PI,
                    0.0,
                    0.0,
                ],
                gripper: Some(i as f64 / (frames - 1) as f64),
            }
        })
        .collect()
}

fn tmp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("unimem-xarm-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn replay_streams_every_frame_at_the_servo_rate() {
    let h = sim::start(SimConfig::ephemeral()).unwrap();
    let mut cfg = ClientConfig::new("127.0.0.1");
    cfg.port = h.addrs().command.port();
    cfg.report = Some((ReportKind::Real, h.addrs().real.unwrap().port()));
    let arm = SafeArm::new(
        XArmClient::connect(&cfg).unwrap(),
        Safety::new(SafetyConfig::load(&config_path()).unwrap()),
    );
    let actions = circle(40);
    let opts = ReplayOptions {
        fps: 20.0,
        servo_hz: 40.0,
        approach_speed: 200.0,
        max_steps: None,
    };
    let stats = replay(&arm, &actions, &opts).unwrap();
    assert_eq!(stats.frames, 40);
    assert_eq!(stats.servo_commands, 80);
    assert_eq!(
        stats.clamped_commands, 0,
        "a 94 mm/s circle is inside every limit"
    );
    std::thread::sleep(Duration::from_millis(100));
    let s = h.snapshot();
    let last = actions.last().unwrap().pose;
    assert!(
        (0..3).all(|i| (s.pose[i] - last[i]).abs() < 0.1),
        "{:?} vs {last:?}",
        s.pose
    );
    assert_eq!(s.gripper_target, pulses_from_unit(1.0));
    assert_eq!(s.mode, 1);
    let servo = h
        .requests()
        .iter()
        .filter(|r| r.register == reg::SERVO_CART)
        .count();
    assert_eq!(servo, 80);
    // The stream ended on purpose: the watchdog must not stop the arm afterwards.
    std::thread::sleep(Duration::from_millis(150));
    assert!(arm.trip_reason().is_none());
    assert_eq!(h.snapshot().state, 2);
}

#[test]
fn replay_of_a_jump_is_clamped_not_executed() {
    let h = sim::start(SimConfig::ephemeral()).unwrap();
    let mut cfg = ClientConfig::new("127.0.0.1");
    cfg.port = h.addrs().command.port();
    cfg.report = None;
    let safety = Safety::new(SafetyConfig::load(&config_path()).unwrap());
    let arm = SafeArm::new(XArmClient::connect(&cfg).unwrap(), safety);
    let a = |x: f64| ReplayAction {
        pose: [x, 0.0, 300.0, PI, 0.0, 0.0],
        gripper: None,
    };
    let actions = vec![a(400.0), a(500.0)];
    let stats = replay(
        &arm,
        &actions,
        &ReplayOptions {
            approach_speed: 200.0,
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(stats.clamped_commands, 2);
    std::thread::sleep(Duration::from_millis(100));
    let x = h.snapshot().pose[0];
    // Two capped steps of 6.25 mm (250 mm/s at 40 Hz), not the 100 mm jump.
    assert!((x - 412.5).abs() < 0.1, "x = {x}");
}

#[test]
fn cli_replays_an_actions_file_and_rejects_bad_rows() {
    let dir = tmp_dir("cli");
    let file = dir.join("episode.json");
    let rows: Vec<Vec<f64>> = circle(20)
        .iter()
        .map(|a| a.pose.iter().copied().chain([a.gripper.unwrap()]).collect())
        .collect();
    std::fs::write(
        &file,
        serde_json::json!({"fps": 20.0, "actions": rows}).to_string(),
    )
    .unwrap();
    let (acts, fps) = load_actions_file(&file).unwrap();
    assert_eq!((acts.len(), fps), (20, 20.0));

    let h = sim::start(SimConfig::ephemeral()).unwrap();
    let args = XarmArgs {
        conn: XarmConnArgs {
            host: "127.0.0.1".into(),
            port: h.addrs().command.port(),
            report_port: h.addrs().real.unwrap().port(),
            safety: config_path(),
        },
        command: XarmCommand::Replay {
            dataset: None,
            episode: None,
            actions: Some(file.clone()),
            fps: None,
            servo_hz: 40.0,
            max_steps: Some(10),
            realtime: false,
        },
    };
    run(&args, None).unwrap();
    let servo = h
        .requests()
        .iter()
        .filter(|r| r.register == reg::SERVO_CART)
        .count();
    assert_eq!(servo, 20, "10 frames x 2 set points");

    // --dataset without a loader is a clear error, not a silent no-op.
    let ds = XarmArgs {
        command: XarmCommand::Replay {
            dataset: Some(dir.clone()),
            episode: Some(0),
            actions: None,
            fps: None,
            servo_hz: 40.0,
            max_steps: None,
            realtime: false,
        },
        ..args.clone()
    };
    let err = format!("{:#}", run(&ds, None).unwrap_err());
    assert!(err.contains("not wired to a dataset loader"), "{err}");

    let bad = dir.join("bad.json");
    std::fs::write(&bad, r#"{"fps": 20, "actions": [[1,2,3,4,5,6],[1,2,3]]}"#).unwrap();
    let err = format!("{:#}", load_actions_file(&bad).unwrap_err());
    assert!(err.contains("action 1 has 3 values"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}
