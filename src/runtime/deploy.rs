//! The deploy loop with real-time chunking: a control thread executes actions from the current
//! chunk at the action rate (interpolated to the servo rate) while an inference thread computes
//! the next chunk from a fresh observation; the new chunk starts where the delay left it. Memory
//! (History + keyframes) is updated by every call in the same process. A stalled policy stops
//! sending set points, which the robot's watchdog turns into a hold and a stop.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use serde::Serialize;

use super::policy::{Observation, RtcPrev, Session, StepOut};
use super::source::FrameSource;

/// What the loop needs from a robot (a driver or a simulator).
pub trait Robot: Send {
    /// The current state, in the dataset's units and layout.
    fn state(&mut self) -> Result<Vec<f32>>;
    /// Sends one set point (an action in the dataset's units).
    fn send(&mut self, action: &[f32]) -> Result<()>;
    /// Action dims that are angles in degrees (interpolated the short way round).
    fn angular_dims(&self) -> Vec<usize> {
        Vec::new()
    }
    /// Why the robot stopped on its own (watchdog, lost link, controller error), if it did.
    fn fault(&self) -> Option<String>;
    /// Stops motion cleanly (end of run, Ctrl-C, a fault).
    fn stop(&mut self) -> Result<()>;
}

#[derive(Debug, Clone)]
pub struct DeployOptions {
    /// Action rate (the dataset's fps).
    pub control_hz: f64,
    /// Set-point rate; each action step is split into `servo_hz / control_hz` interpolated points.
    pub servo_hz: f64,
    /// Actions executed per chunk before the next chunk takes over (s).
    pub execution_horizon: usize,
    /// Stop after this many action steps.
    pub max_steps: usize,
    /// Test hook: the inference thread stops answering after this many calls.
    pub stall_after_calls: Option<u64>,
    pub quiet: bool,
    /// Also log History, events and latency to this Rerun file.
    pub rerun: Option<PathBuf>,
}

#[derive(Debug, Clone, Serialize)]
pub struct EventLog {
    pub step: usize,
    pub id: i64,
    pub name: String,
    pub p: f32,
    pub history: String,
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct DeployReport {
    pub steps: usize,
    pub commands: usize,
    pub calls: usize,
    /// Send times of the set points relative to their schedule, µs.
    pub jitter_us: Vec<f64>,
    /// Observation -> chunk, per call, ms.
    pub latency_ms: Vec<f64>,
    /// Action steps between a request and its chunk (the measured inference delay d).
    pub delays: Vec<usize>,
    pub events: Vec<EventLog>,
    pub history: String,
    pub keyframes: usize,
    /// Action steps with no action left to send (the policy was late).
    pub starved_steps: usize,
    pub stopped: Option<String>,
}

struct Request {
    step: usize,
    obs: Observation,
    prev: Option<RtcPrev>,
}

struct Reply {
    step: usize,
    latency_ms: f64,
    out: Result<StepOut>,
    history_after: String,
    keyframes: usize,
}

fn inference_thread(
    mut session: Session,
    rx: mpsc::Receiver<Request>,
    tx: mpsc::Sender<Reply>,
    stall_after: Option<u64>,
    stop: &AtomicBool,
) {
    let mut calls = 0u64;
    while let Ok(req) = rx.recv() {
        if stall_after.is_some_and(|n| calls >= n) {
            // an artificially stalled policy: never answer again
            while !stop.load(Ordering::Relaxed) {
                if let Err(mpsc::RecvTimeoutError::Disconnected) =
                    rx.recv_timeout(Duration::from_millis(5))
                {
                    return;
                }
            }
            return;
        }
        calls += 1;
        let t = Instant::now();
        let out = session.step(&req.obs, req.prev.as_ref());
        let reply = Reply {
            step: req.step,
            latency_ms: t.elapsed().as_secs_f64() * 1e3,
            out,
            history_after: session.memory.history_string(),
            keyframes: session.keyframes(),
        };
        if tx.send(reply).is_err() {
            return;
        }
    }
}

fn lerp(a: &[f32], b: &[f32], f: f32, angular: &[usize]) -> Vec<f32> {
    a.iter()
        .zip(b)
        .enumerate()
        .map(|(i, (&x, &y))| {
            if angular.contains(&i) {
                let d = (y - x + 540.0).rem_euclid(360.0) - 180.0;
                x + f * d
            } else {
                x + f * (y - x)
            }
        })
        .collect()
}

/// Runs the memory loop on `robot` with frames from `cams` until `max_steps`, a fault or `stop`.
pub fn run(
    session: Session,
    robot: &mut dyn Robot,
    cams: &mut dyn FrameSource,
    task: &str,
    opts: &DeployOptions,
    stop: &AtomicBool,
) -> Result<DeployReport> {
    let pol = session.model.bundle.policy.clone();
    let (h, ad) = (pol.action_horizon, pol.action_dim);
    let model_ad = session.model.bundle.model.pi05.expert.action_dim;
    let s = opts.execution_horizon.clamp(1, h);
    anyhow::ensure!(
        opts.control_hz > 0.0 && opts.servo_hz >= opts.control_hz,
        "need control_hz > 0 and servo_hz >= control_hz ({} / {})",
        opts.control_hz,
        opts.servo_hz
    );
    let sub = (opts.servo_hz / opts.control_hz).round().max(1.0) as usize;
    let period = Duration::from_secs_f64(1.0 / (opts.control_hz * sub as f64));
    let angular = robot.angular_dims();
    let rec = match &opts.rerun {
        Some(p) => Some(
            rerun::RecordingStreamBuilder::new("unimem_deploy")
                .save(p)
                .with_context(|| format!("creating {}", p.display()))?,
        ),
        None => None,
    };
    let (req_tx, req_rx) = mpsc::channel::<Request>();
    let (rep_tx, rep_rx) = mpsc::channel::<Reply>();
    let mut report = DeployReport::default();
    let result = std::thread::scope(|scope| -> Result<()> {
        // owned here, so every return closes the channel and ends the inference thread
        let req_tx = req_tx;
        let stall = opts.stall_after_calls;
        scope.spawn(move || inference_thread(session, req_rx, rep_tx, stall, stop));
        let observe = |robot: &mut dyn Robot,
                       cams: &mut dyn FrameSource,
                       step: usize|
         -> Result<Observation> {
            Ok(Observation {
                frames: cams.grab(step)?,
                state: robot.state()?,
                prompt: task.to_string(),
            })
        };
        // first chunk: nothing moves until it is there
        req_tx
            .send(Request {
                step: 0,
                obs: observe(robot, cams, 0)?,
                prev: None,
            })
            .ok()
            .context("inference thread ended")?;
        let mut chunk: Vec<f32>;
        let mut chunk_model: Vec<f32>;
        let mut next: usize; // index in the chunk of the next action to execute
        loop {
            if stop.load(Ordering::Relaxed) {
                report.stopped = Some("stopped by the operator".into());
                return Ok(());
            }
            match rep_rx.recv_timeout(Duration::from_millis(50)) {
                Ok(r) => {
                    let out = r.out.context("policy call 1")?;
                    report.calls += 1;
                    report.latency_ms.push(r.latency_ms);
                    chunk = out.actions;
                    chunk_model = out.actions_model;
                    next = 0;
                    break;
                }
                Err(mpsc::RecvTimeoutError::Timeout) => continue,
                Err(_) => bail!("the inference thread ended before the first chunk"),
            }
        }
        let mut last_sent: Vec<f32> = chunk[..ad].to_vec();
        let mut in_flight: Option<usize> = None;
        let mut delay_est = 0usize;
        let t0 = Instant::now();
        let mut last_status = Instant::now();
        let mut k = 0u64; // set-point counter
        for step in 0..opts.max_steps {
            if stop.load(Ordering::Relaxed) {
                report.stopped = Some("stopped by the operator (Ctrl-C)".into());
                break;
            }
            if let Some(f) = robot.fault() {
                report.stopped = Some(f);
                break;
            }
            // a finished chunk?
            while let Ok(r) = rep_rx.try_recv() {
                in_flight = None;
                let out = r
                    .out
                    .with_context(|| format!("policy call {}", report.calls + 1))?;
                report.calls += 1;
                report.latency_ms.push(r.latency_ms);
                let d = step - r.step;
                report.delays.push(d);
                delay_est = d;
                if let Some(id) = out.decision.accepted {
                    let (_, p) = out.decision.best.unwrap_or((id, 0.0));
                    let name = pol.event_name(id).to_string();
                    if !opts.quiet {
                        eprintln!(
                            "step {step}: event {name} (p {p:.2}) -> {}",
                            r.history_after
                        );
                    }
                    if let Some(rec) = &rec {
                        rec.set_time_sequence("step", step as i64);
                        let _ = rec.log(
                            "deploy/events",
                            &rerun::TextLog::new(format!("{name} (p {p:.2})")),
                        );
                        let _ = rec.log(
                            "deploy/history",
                            &rerun::TextDocument::new(r.history_after.clone()),
                        );
                    }
                    report.events.push(EventLog {
                        step,
                        id,
                        name,
                        p,
                        history: r.history_after.clone(),
                    });
                }
                report.history = r.history_after;
                report.keyframes = r.keyframes;
                if let Some(rec) = &rec {
                    rec.set_time_sequence("step", step as i64);
                    let _ = rec.log("deploy/latency_ms", &rerun::Scalars::new([r.latency_ms]));
                }
                chunk = out.actions;
                chunk_model = out.actions_model;
                next = d.min(h);
            }
            // every s actions a new call starts; its chunk's index 0 is this step, and it takes
            // over d steps later at index d
            if in_flight.is_none() && next >= s {
                let prev = {
                    let mut left = vec![0f32; h * model_ad];
                    for j in 0..h {
                        let src = next + j;
                        if src < h {
                            left[j * model_ad..(j + 1) * model_ad].copy_from_slice(
                                &chunk_model[src * model_ad..(src + 1) * model_ad],
                            );
                        }
                    }
                    RtcPrev {
                        leftover: left,
                        delay: delay_est.min(h),
                    }
                };
                let obs = observe(robot, cams, step)?;
                if req_tx
                    .send(Request {
                        step,
                        obs,
                        prev: Some(prev),
                    })
                    .is_ok()
                {
                    in_flight = Some(step);
                }
            }
            // execute one action step as `sub` set points
            if next < h {
                let target = chunk[next * ad..(next + 1) * ad].to_vec();
                for j in 1..=sub {
                    let due = t0 + period * k as u32;
                    k += 1;
                    let now = Instant::now();
                    if due > now {
                        std::thread::sleep(due - now);
                    }
                    let sent = Instant::now();
                    report
                        .jitter_us
                        .push(sent.saturating_duration_since(due).as_secs_f64() * 1e6);
                    let a = lerp(&last_sent, &target, j as f32 / sub as f32, &angular);
                    if let Err(e) = robot.send(&a) {
                        report.stopped = Some(robot.fault().unwrap_or_else(|| format!("{e:#}")));
                        return Ok(());
                    }
                    report.commands += 1;
                }
                last_sent = target;
                next += 1;
            } else {
                // starved: send nothing, so the robot's watchdog holds and then stops it
                report.starved_steps += 1;
                k += sub as u64;
                let due = t0 + period * k as u32;
                let now = Instant::now();
                if due > now {
                    std::thread::sleep(due - now);
                }
            }
            report.steps = step + 1;
            if !opts.quiet && last_status.elapsed() >= Duration::from_secs(1) {
                last_status = Instant::now();
                let lat = report.latency_ms.last().copied().unwrap_or(f64::NAN);
                let hist = if report.history.is_empty() {
                    "History: none"
                } else {
                    report.history.as_str()
                };
                eprintln!("step {:>5}  calls {:>4}  latency {lat:6.1} ms  delay d {delay_est}  starved {}  {hist}", step + 1, report.calls, report.starved_steps);
            }
        }
        Ok(())
    });
    let stop_res = robot.stop();
    stop.store(true, Ordering::Relaxed);
    result?;
    if let Err(e) = stop_res {
        if report.stopped.is_none() {
            report.stopped = Some(format!("stopping the robot failed: {e:#}"));
        }
    }
    Ok(report)
}

pub fn percentile(v: &[f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    s[((s.len() - 1) as f64 * q).round() as usize]
}
