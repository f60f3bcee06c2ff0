//! `deploy --robot xarm6` against the in-process xArm simulator with the replay camera source:
//! set points at the servo rate, events gated and deduplicated, the History and the keyframe
//! window, and the watchdog stopping the arm when inference stalls. `deploy --robot robosuite`
//! against the real sim env server: episodes run and are scored.

mod runtime_support;

use std::path::Path;
use std::sync::atomic::AtomicBool;

use unimem::robots::xarm::arm::Trip;
use unimem::robots::xarm::protocol::reg;
use unimem::robots::xarm::report::ReportKind;
use unimem::robots::xarm::sim::{self, SimConfig};
use unimem::robots::xarm::{ClientConfig, SafeArm, Safety, SafetyConfig, XArmClient};
use unimem::runtime::deploy::{self, DeployOptions};
use unimem::runtime::robots::{run_sim, SimOptions, XArmRobot};
use unimem::runtime::{EncoderPath, PolicyModel, Session};

/// The tests in this file share two cores with each other and with the rest of CI; the loop is
/// timed, so they run one at a time.
static TIMED: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn timed() -> std::sync::MutexGuard<'static, ()> {
    TIMED.lock().unwrap_or_else(|e| e.into_inner())
}

/// `stop_after_ms`: `None` keeps the shipped watchdog (45 ms).
fn arm(h: &sim::SimHandle, stop_after_ms: Option<u64>) -> SafeArm {
    let a = h.addrs();
    let mut cfg = ClientConfig::new("127.0.0.1");
    cfg.port = a.command.port();
    cfg.report = Some((ReportKind::Real, a.real.unwrap().port()));
    let client = XArmClient::connect(&cfg).unwrap();
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/robots/xarm6.yaml");
    let mut safety = SafetyConfig::load(&path).unwrap();
    if let Some(ms) = stop_after_ms {
        safety.watchdog.hold_after_ms = ms / 2;
        safety.watchdog.stop_after_ms = ms;
    }
    SafeArm::new(client, Safety::new(safety))
}

fn opts(steps: usize, stall: Option<u64>) -> DeployOptions {
    DeployOptions {
        control_hz: 20.0,
        servo_hz: 40.0,
        execution_horizon: 5,
        max_steps: steps,
        stall_after_calls: stall,
        quiet: true,
        rerun: None,
    }
}

#[test]
fn xarm_loop_streams_at_the_servo_rate_with_gated_events() {
    let _t = timed();
    let h = sim::start(SimConfig {
        real_hz: 100.0,
        ..SimConfig::ephemeral()
    })
    .unwrap();
    let model = PolicyModel::load(runtime_support::bundle(), false).unwrap();
    // This test is about the stream, not the watchdog (the next test trips that one). A loaded CI
    // runner once descheduled the servo thread for 31 ms, past the shipped 45 ms stop; 250 ms
    // still stops a stream that has really stalled.
    let mut robot = XArmRobot::start(arm(&h, Some(250)), true).unwrap();
    let mut src = runtime_support::replay(0);
    let task = src.task.clone();
    h.clear_requests();
    let session = Session::new(model.clone(), EncoderPath::Cached, 0).unwrap();
    let stop = AtomicBool::new(false);
    let r = deploy::run(session, &mut robot, &mut src, &task, &opts(60, None), &stop).unwrap();
    assert_eq!(r.stopped, None, "{r:?}");
    assert_eq!(r.steps, 60);
    assert_eq!(
        r.starved_steps, 0,
        "the policy fell behind: delays {:?}",
        r.delays
    );
    assert_eq!(r.commands, 120);
    // the simulator saw every set point, spaced at the 40 Hz servo period
    let servo: Vec<f64> = h
        .requests()
        .iter()
        .filter(|q| q.register == reg::SERVO_CART)
        .map(|q| q.at.as_secs_f64())
        .collect();
    assert_eq!(servo.len(), 120);
    let mut gaps: Vec<f64> = servo.windows(2).map(|w| w[1] - w[0]).collect();
    gaps.sort_by(f64::total_cmp);
    let median = gaps[gaps.len() / 2];
    assert!(
        (median - 0.025).abs() < 0.005,
        "median set-point gap {median:.4} s, want 0.025"
    );
    // one call per execution horizon (s = 5) after the first
    assert!(
        r.calls >= 60 / 5 && r.calls <= 60 / 5 + 2,
        "{} calls",
        r.calls
    );
    // events: above the threshold, never the same twice in a row, each grows the History
    let thr = model.bundle.policy.event_threshold;
    for w in r.events.windows(2) {
        assert_ne!(w[0].id, w[1].id, "{:?}", r.events);
    }
    for (i, e) in r.events.iter().enumerate() {
        assert!(e.p > thr);
        assert_eq!(e.history.matches(", ").count(), i, "{}", e.history);
    }
    assert_eq!(r.keyframes, r.events.len().min(model.num_frames() - 1));
    assert!(!r.events.is_empty(), "no event on a training episode");
    assert!(r.jitter_us.len() == 120);
}

#[test]
fn the_watchdog_stops_the_arm_when_inference_stalls() {
    let _t = timed();
    let h = sim::start(SimConfig {
        real_hz: 100.0,
        ..SimConfig::ephemeral()
    })
    .unwrap();
    let model = PolicyModel::load(runtime_support::bundle(), false).unwrap();
    let arm = arm(&h, None);
    let mut robot = XArmRobot::start(arm, false).unwrap();
    let mut src = runtime_support::replay(0);
    let task = src.task.clone();
    let session = Session::new(model, EncoderPath::Cached, 0).unwrap();
    let stop = AtomicBool::new(false);
    // the second call never returns: the first chunk (8 actions) runs out, no set points follow
    let r = deploy::run(
        session,
        &mut robot,
        &mut src,
        &task,
        &opts(60, Some(1)),
        &stop,
    )
    .unwrap();
    let why = r.stopped.clone().expect("the run must stop");
    assert!(why.contains("watchdog"), "{why}");
    assert!(
        matches!(robot.arm.trip_reason(), Some(Trip::Watchdog { .. })),
        "{:?}",
        robot.arm.trip_reason()
    );
    assert!(
        r.commands <= 2 * 8,
        "{} set points from one 8-action chunk",
        r.commands
    );
    assert!(r.starved_steps > 0);
    // the simulator was told to stop
    assert!(h
        .requests()
        .iter()
        .any(|q| q.register == reg::SET_STATE && q.params == [4]));
}

#[test]
fn robosuite_episodes_run_and_are_scored() {
    let _t = timed();
    let dir = tempfile::tempdir().unwrap();
    let bundle = runtime_support::updown_bundle(dir.path(), 60);
    let env = runtime_support::SimEnvServer::start();
    let model = PolicyModel::load(&bundle, false).unwrap();
    let o = SimOptions {
        task: "UpDown".into(),
        episodes: 2,
        seed: 3,
        camera_size: 64,
        replan: 5,
        max_steps: Some(20),
        quiet: true,
        ..SimOptions::default()
    };
    let eps = run_sim(model, &env.addr, &o).unwrap();
    assert_eq!(eps.len(), 2);
    for (i, e) in eps.iter().enumerate() {
        assert_eq!(e.seed, 3 + i as i64);
        assert_eq!(e.steps, 20);
        assert_eq!(e.calls, 4);
        assert!(e.metric.is_finite() && e.details.starts_with('{'), "{e:?}");
        assert!(e.history.starts_with("History: "));
        // the true events keep their frames; the match counts them against the accepted ones
        assert!(
            e.env_events.iter().all(|t| (0..20).contains(&t.frame)),
            "{e:?}"
        );
        let m = &e.event_match;
        assert_eq!(m.true_positives + m.false_positives, e.policy_events.len());
        assert!(m.true_positives + m.false_negatives <= e.env_events.len());
        assert!(e.rerun.is_none());
    }
    // a task the server does not have
    let model = PolicyModel::load(&bundle, false).unwrap();
    let bad = SimOptions {
        task: "NoSuchTask".into(),
        ..o
    };
    assert!(run_sim(model, &env.addr, &bad)
        .unwrap_err()
        .to_string()
        .contains("NoSuchTask"));
}
