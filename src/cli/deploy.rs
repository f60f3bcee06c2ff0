use std::fmt::Write as _;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};

use crate::robots::xarm::{SafeArm, Safety, SafetyConfig};
use crate::runtime::deploy::{self, percentile, DeployOptions};
use crate::runtime::robots::{run_sim, SimOptions, SimReport, XArmRobot};
use crate::runtime::rtc::RtcConfig;
use crate::runtime::serve::{serve, ServeConfig};
use crate::runtime::source::ReplaySource;
use crate::runtime::{EncoderPath, Session};

#[derive(Args, Debug)]
#[command(after_help = "Examples:\n  \
unimem serve --bundle out/bundles/tiny-cpu                 # ws://127.0.0.1:8000, openpi protocol\n  \
unimem serve --bundle B --host 0.0.0.0 --port 8000         # reachable from other machines\n\n\
Clients: openpi-client's WebsocketClientPolicy, or any openpi-protocol client. Each connection keeps \
its own memory (History + keyframes) on the server: send `reset_cache: true` with the first \
observation of a rollout. Images go under the dataset camera names or observation/image, \
observation/wrist_image; the state under observation/state; the task under prompt. Replies carry \
actions (H, D), event_id (class probabilities, null last), event, phase_history and timings. \
See docs/deploy.md.")]
pub struct ServeArgs {
    /// Export bundle (`unimem export`).
    #[arg(long, value_name = "DIR")]
    pub bundle: PathBuf,
    /// Interface to bind. Default: loopback only.
    #[arg(long, default_value = "127.0.0.1")]
    pub host: String,
    #[arg(long, default_value_t = 8000)]
    pub port: u16,
    /// Largest accepted message, MiB.
    #[arg(long, default_value_t = 32)]
    pub max_message_mib: usize,
    #[arg(long, default_value_t = 8)]
    pub max_clients: usize,
    /// Re-encode the keyframe window every call instead of using the cache (for comparisons).
    #[arg(long)]
    pub uncached: bool,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// `cpu`, or `cuda:N` in a build with `--features cuda`.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Keep linear weights and the token embedding in this dtype in memory: `bf16` halves an f32
    /// bundle's resident weights (computed in f32), `f32` widens a bf16 one. Default: as stored.
    #[arg(long, value_enum, value_name = "DTYPE")]
    pub hold: Option<super::infer::DtypeArg>,
}

pub fn run_serve(a: ServeArgs) -> Result<()> {
    let model = super::infer::load_policy(&a.bundle, false, &a.device, a.hold)?;
    let cfg = ServeConfig {
        addr: format!("{}:{}", a.host, a.port),
        limits: crate::wire::Limits {
            max_message: a.max_message_mib << 20,
            ..Default::default()
        },
        max_clients: a.max_clients,
        seed: a.seed,
        path: if a.uncached {
            EncoderPath::Uncached
        } else {
            EncoderPath::Cached
        },
    };
    let stop = Arc::new(AtomicBool::new(false));
    let flag = crate::util::interrupt_flag();
    let s2 = stop.clone();
    std::thread::spawn(move || loop {
        if flag.load(Ordering::Relaxed) {
            s2.store(true, Ordering::SeqCst);
            return;
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
    });
    let p = &model.bundle.policy;
    let info = format!(
        "task {}, {} events, K = {}, cameras {}",
        p.task,
        p.events.len(),
        p.num_frames,
        p.cameras.join(", ")
    );
    serve(model.clone(), cfg, stop, |addr| {
        eprintln!(
            "serving {} on ws://{addr} ({info}); Ctrl-C stops",
            a.bundle.display()
        )
    })
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum RobotKind {
    Xarm6,
    Robosuite,
}

#[derive(Args, Debug)]
#[command(after_help = "Examples:\n  \
unimem xarm-sim &                                            # the simulator first (docs/deploy.md)\n  \
unimem deploy --robot xarm6 --bundle out/bundles/tiny-cpu --steps 200\n  \
unimem deploy --robot xarm6 --bundle B --host 192.168.1.208 --camera replay:DATASET:3 --rtc\n  \
sim/.venv/bin/python -m unimem_sim serve-env --port 8100 &\n  \
unimem deploy --robot robosuite --bundle B --task UpDown --episodes 5\n  \
unimem deploy --robot robosuite --bundle B --task UpDown --episodes 20 --report r.json --rerun runs/\n\n\
xarm6: the real-time loop (actions at the dataset rate, interpolated to --servo-hz, the next chunk \
computed while the current one executes) through the safety layer of configs/robots/xarm6.yaml; \
Ctrl-C or any fault stops the arm. robosuite: the same memory loop on the sim tasks, scored with \
each task's rules; the policy's accepted events are matched to the env's true events \
(--event-tolerance) for precision and recall, and --rerun DIR records the first episodes. \
See docs/deploy.md.")]
pub struct DeployArgs {
    #[arg(long, value_enum)]
    pub robot: RobotKind,
    #[arg(long, value_name = "DIR")]
    pub bundle: PathBuf,
    #[command(flatten)]
    pub xarm: super::xarm::XarmConnArgs,
    /// Frame source: `replay:DATASET[:EPISODE]` (a LeRobot dataset's videos). Live cameras
    /// (V4L2/RealSense) are not built into this binary.
    #[arg(long, default_value = "replay:out/labeled/xarm_tapscooppour_v21:0")]
    pub camera: String,
    /// Action steps to run (xarm6).
    #[arg(long, default_value_t = 200)]
    pub steps: usize,
    /// Action rate, Hz (default: the bundle's dataset fps).
    #[arg(long)]
    pub control_hz: Option<f64>,
    /// Set-point rate, Hz (the watchdog in the safety file expects 40).
    #[arg(long, default_value_t = 40.0)]
    pub servo_hz: f64,
    /// Actions executed per chunk (s).
    #[arg(long, default_value_t = 5)]
    pub execution_horizon: usize,
    /// Guided real-time chunking (a VJP per denoising step) instead of plain chunk switching.
    #[arg(long)]
    pub rtc: bool,
    #[arg(long, default_value_t = 5.0)]
    pub rtc_max_guidance: f64,
    #[arg(long)]
    pub no_gripper: bool,
    /// Rerun recordings. xarm6: one file (FILE.rrd) with the History, events and latency.
    /// robosuite: a folder that gets DIR/episode_NNN.rrd for the first --rerun-episodes episodes
    /// (both cameras, actions, event probabilities, accepted events, History, score; timeline
    /// `step`). Open with `rerun DIR/episode_000.rrd`.
    #[arg(long, value_name = "FILE.rrd|DIR")]
    pub rerun: Option<PathBuf>,
    /// robosuite: how many episodes (the first ones) --rerun records.
    #[arg(long, value_name = "N", default_value_t = 2)]
    pub rerun_episodes: usize,
    /// robosuite: the sim env server (`python -m unimem_sim serve-env`).
    #[arg(long, default_value = "127.0.0.1:8100")]
    pub sim: String,
    /// robosuite task.
    #[arg(long)]
    pub task: Option<String>,
    #[arg(long, default_value_t = 1)]
    pub episodes: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: i64,
    #[arg(long, default_value_t = 128)]
    pub camera_size: u32,
    /// robosuite: env steps per episode (default: the task's).
    #[arg(long)]
    pub max_steps: Option<u64>,
    /// robosuite: an accepted event is a hit if a true event of the same name (the env's own,
    /// from privileged state) lies within ±N env steps of the call that accepted it. Calls come
    /// only every --execution-horizon steps, and the env's grab and place come 7-12 steps after
    /// the labels' gripper close and open (docs/deploy.md), so a small N is strict.
    #[arg(long, value_name = "N", default_value_t = 2)]
    pub event_tolerance: usize,
    /// Also score the events within a window `BACK:FORWARD` steps around each true event: the
    /// task's label window (UpDown: 25:15), where the head is trained to fire. It fires at the
    /// window's start, so the ±tolerance score of a working head can be 0.
    #[arg(long, value_name = "BACK:FORWARD", value_parser = parse_window)]
    pub event_window: Option<(usize, usize)>,
    /// Write the report (JSON) here. robosuite: {task, bundle, seed, episodes, event_tolerance,
    /// summary (success, event precision/recall, episodes without events), rollouts}.
    #[arg(long, value_name = "FILE")]
    pub report: Option<PathBuf>,
    /// `cpu`, or `cuda:N` in a build with `--features cuda`.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Keep linear weights and the token embedding in this dtype in memory: `bf16` halves an f32
    /// bundle's resident weights (computed in f32), `f32` widens a bf16 one. Default: as stored.
    #[arg(long, value_enum, value_name = "DTYPE")]
    pub hold: Option<super::infer::DtypeArg>,
    #[arg(long, short)]
    pub quiet: bool,
}

fn replay_source(spec: &str, cameras: &[String]) -> Result<ReplaySource> {
    let Some(rest) = spec.strip_prefix("replay:") else {
        bail!("--camera {spec:?}: only `replay:DATASET[:EPISODE]` is built in; live camera backends (V4L2, RealSense) are not compiled into this binary (docs/deploy.md)");
    };
    let (path, ep) = match rest.rsplit_once(':') {
        Some((p, e)) if e.parse::<usize>().is_ok() => (p, e.parse().unwrap_or(0)),
        _ => (rest, 0),
    };
    ReplaySource::open(std::path::Path::new(path), ep, Some(cameras))
        .with_context(|| format!("--camera {spec}"))
}

fn rate(r: Option<f64>) -> String {
    r.map_or_else(|| "n/a".into(), |v| format!("{:.1} %", 100.0 * v))
}

/// `BACK:FORWARD` (steps) of `--event-window`.
fn parse_window(v: &str) -> std::result::Result<(usize, usize), String> {
    let (b, f) = v
        .split_once(':')
        .ok_or_else(|| format!("{v:?}: expected BACK:FORWARD, e.g. 25:15"))?;
    let n = |x: &str| {
        x.trim()
            .parse::<usize>()
            .map_err(|_| format!("{v:?}: {x:?} is not a step count"))
    };
    Ok((n(b)?, n(f)?))
}

/// The human summary of a robosuite run.
fn sim_summary(text: &mut String, r: &SimReport) -> Result<()> {
    let s = &r.summary;
    writeln!(
        text,
        "{}: success {}/{} ({}), mean metric {}, {} per policy call",
        r.task,
        s.successes,
        r.episodes,
        rate(s.success_rate),
        s.mean_metric
            .map_or_else(|| "n/a".into(), |m| format!("{m:.3}")),
        s.mean_call_ms
            .map_or_else(|| "n/a".into(), |m| format!("{m:.1} ms"))
    )?;
    writeln!(
        text,
        "events (within {} steps of the env's): precision {}, recall {} ({} hits, {} false, {} missed)",
        r.event_tolerance,
        rate(s.event_precision),
        rate(s.event_recall),
        s.true_positives,
        s.false_positives,
        s.false_negatives
    )?;
    if let (Some([b, f]), Some(w)) = (r.event_window, &s.window) {
        writeln!(
            text,
            "events (within {b} steps before to {f} after the env's): precision {}, recall {} ({} hits, {} false, {} missed)",
            rate(w.precision),
            rate(w.recall),
            w.true_positives,
            w.false_positives,
            w.false_negatives
        )?;
    }
    if s.episodes_without_events > 0 {
        writeln!(
            text,
            "memory never filled (no accepted event) in {} of {} episodes",
            s.episodes_without_events, r.episodes
        )?;
    }
    for e in &r.rollouts {
        let m = &e.event_match;
        writeln!(
            text,
            "  episode {} seed {}: success {} metric {:.3}; env events [{}]; policy [{}]; {} hits {} false {} missed; {}",
            e.episode,
            e.seed,
            e.success,
            e.metric,
            e.env_events
                .iter()
                .map(|v| format!("{}@{}", v.event, v.frame))
                .collect::<Vec<_>>()
                .join(", "),
            e.policy_events
                .iter()
                .map(|v| format!("{}@{}", v.phrase, v.step))
                .collect::<Vec<_>>()
                .join(", "),
            m.true_positives,
            m.false_positives,
            m.false_negatives,
            e.history
        )?;
        if let Some(p) = &e.rerun {
            writeln!(text, "    recording: {}", p.display())?;
        }
    }
    Ok(())
}

pub fn run_deploy(a: DeployArgs) -> Result<()> {
    let model = super::infer::load_policy(&a.bundle, a.rtc, &a.device, a.hold)?;
    // The summary is printed after the report file is written: a reader that closes stdout
    // early (`| head`) ends the command, and must not cost the report that was asked for.
    let mut text = String::new();
    let report_json = match a.robot {
        RobotKind::Robosuite => {
            let task = a
                .task
                .clone()
                .unwrap_or_else(|| model.bundle.policy.task.clone());
            let opts = SimOptions {
                task: task.clone(),
                episodes: a.episodes,
                seed: a.seed,
                camera_size: a.camera_size,
                replan: a.execution_horizon,
                max_steps: a.max_steps,
                event_tolerance: a.event_tolerance,
                event_window: a.event_window,
                rerun: a.rerun.clone(),
                rerun_episodes: a.rerun_episodes,
                quiet: a.quiet,
            };
            let eps = run_sim(model, &a.sim, &opts)?;
            let report = SimReport::new(&a.bundle, &opts, eps);
            sim_summary(&mut text, &report)?;
            serde_json::to_string_pretty(&report)?
        }
        RobotKind::Xarm6 => {
            let cams = model.cameras().to_vec();
            let mut src = replay_source(&a.camera, &cams)?;
            let task = src.task.clone();
            let safety = Safety::new(SafetyConfig::load(&a.xarm.safety)?);
            let client =
                super::xarm::connect_xarm(&a.xarm.host, a.xarm.port, Some(a.xarm.report_port))?;
            let arm = SafeArm::new(client, safety);
            let mut robot = XArmRobot::start(arm, !a.no_gripper)?;
            let mut session = Session::new(model.clone(), EncoderPath::Cached, 0)?;
            if a.rtc {
                session.rtc = Some(RtcConfig {
                    execution_horizon: a.execution_horizon,
                    max_guidance_weight: a.rtc_max_guidance,
                    ..RtcConfig::default()
                });
            }
            let opts = DeployOptions {
                control_hz: a.control_hz.unwrap_or(model.bundle.policy.fps),
                servo_hz: a.servo_hz,
                execution_horizon: a.execution_horizon,
                max_steps: a.steps,
                stall_after_calls: None,
                quiet: a.quiet,
                rerun: a.rerun.clone(),
            };
            let stop = crate::util::interrupt_flag();
            let r = deploy::run(session, &mut robot, &mut src, &task, &opts, stop)?;
            writeln!(
                text,
                "{} steps, {} set points, {} policy calls; latency p50 {:.1} ms p99 {:.1} ms; set-point jitter p50 {:.0} us p99 {:.0} us; delay d p50 {:.0}; {} starved steps",
                r.steps,
                r.commands,
                r.calls,
                percentile(&r.latency_ms, 0.5),
                percentile(&r.latency_ms, 0.99),
                percentile(&r.jitter_us, 0.5),
                percentile(&r.jitter_us, 0.99),
                percentile(&r.delays.iter().map(|&d| d as f64).collect::<Vec<_>>(), 0.5),
                r.starved_steps
            )?;
            writeln!(
                text,
                "events: {}",
                r.events
                    .iter()
                    .map(|e| format!("{}@{}", e.name, e.step))
                    .collect::<Vec<_>>()
                    .join(", ")
            )?;
            writeln!(
                text,
                "{}",
                if r.history.is_empty() {
                    "History: none"
                } else {
                    &r.history
                }
            )?;
            if let Some(s) = &r.stopped {
                writeln!(text, "stopped: {s}")?;
            }
            serde_json::to_string_pretty(&r)?
        }
    };
    if let Some(p) = &a.report {
        crate::util::atomic::write_file(p, report_json.as_bytes())?;
    }
    write!(super::stdout(), "{text}")?;
    Ok(())
}
