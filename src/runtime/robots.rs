//! The runtime's robots: the xArm6 driver (behind its safety layer) as a [`Robot`] for the
//! real-time loop, and the robosuite tasks through the sim env server, scored per episode.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{ensure, Context, Result};
use serde::Serialize;

use super::deploy::Robot;
use super::events::{match_events_within, EventMatch};
use super::image::Frame;
use super::policy::{EncoderPath, Observation, PolicyModel, Session, StepOut};
use crate::policy::bundle::PolicyFile;
use crate::robots::robosuite::{Image, SimEnvClient};
use crate::robots::xarm::{gripper, Mode, SafeArm};
use crate::util::atomic::AtomicFile;

/// xArm6 in servo mode. State and actions in the UniMem xArm layout: x, y, z (mm), roll, pitch,
/// yaw (deg)[, gripper 0 open .. 1 closed].
pub struct XArmRobot {
    pub arm: SafeArm,
    pub use_gripper: bool,
    last_grip: Option<i32>,
}

impl XArmRobot {
    /// Starts the arm in servo mode (clears errors, enables motion).
    pub fn start(arm: SafeArm, use_gripper: bool) -> Result<XArmRobot> {
        if use_gripper {
            arm.gripper_setup(3000).context("gripper setup")?;
        }
        arm.reset(Mode::Servo)
            .context("starting the arm in servo mode")?;
        Ok(XArmRobot {
            arm,
            use_gripper,
            last_grip: None,
        })
    }
}

impl Robot for XArmRobot {
    fn state(&mut self) -> Result<Vec<f32>> {
        let p = self
            .arm
            .client()
            .get_position()
            .context("reading the TCP pose")?;
        Ok(vec![
            p[0] as f32,
            p[1] as f32,
            p[2] as f32,
            p[3].to_degrees() as f32,
            p[4].to_degrees() as f32,
            p[5].to_degrees() as f32,
        ])
    }

    fn send(&mut self, a: &[f32]) -> Result<()> {
        ensure!(
            a.len() >= 6,
            "xArm actions need x, y, z, roll, pitch, yaw; got {} values",
            a.len()
        );
        let pose = [
            a[0] as f64,
            a[1] as f64,
            a[2] as f64,
            (a[3] as f64).to_radians(),
            (a[4] as f64).to_radians(),
            (a[5] as f64).to_radians(),
        ];
        self.arm.servo_cartesian(pose)?;
        if self.use_gripper && a.len() > 6 {
            let p = gripper::pulses_from_unit(a[6]);
            if self.last_grip.is_none_or(|l| (l - p).abs() > 20) {
                self.arm.gripper_position(p)?;
                self.last_grip = Some(p);
            }
        }
        Ok(())
    }

    fn angular_dims(&self) -> Vec<usize> {
        vec![3, 4, 5]
    }

    fn fault(&self) -> Option<String> {
        self.arm
            .trip_reason()
            .map(|t| format!("the arm stopped: {t}"))
    }

    fn stop(&mut self) -> Result<()> {
        self.arm.end_stream();
        // set_state(4): stop; the controller keeps the arm where it is
        self.arm.client().set_state(4).context("stopping the arm")?;
        Ok(())
    }
}

#[derive(Debug, Clone)]
pub struct SimOptions {
    pub task: String,
    pub episodes: usize,
    pub seed: i64,
    pub camera_size: u32,
    /// Actions executed from each chunk before the next call.
    pub replan: usize,
    /// Cap on env steps per episode (default: the task's own).
    pub max_steps: Option<u64>,
    /// Control steps a policy event may sit from a true event of its name and still match it.
    pub event_tolerance: usize,
    /// Also score the events within `[frame - before, frame + after]` of a true event (the task's
    /// label window, which the head is trained to fire in).
    pub event_window: Option<(usize, usize)>,
    /// Folder for one Rerun recording per episode, `episode_NNN.rrd`.
    pub rerun: Option<PathBuf>,
    /// How many episodes (the first ones) get a recording.
    pub rerun_episodes: usize,
    pub quiet: bool,
}

impl Default for SimOptions {
    fn default() -> SimOptions {
        SimOptions {
            task: String::new(),
            episodes: 1,
            seed: 0,
            camera_size: 128,
            replan: 5,
            max_steps: None,
            event_tolerance: 2,
            event_window: None,
            rerun: None,
            rerun_episodes: 2,
            quiet: false,
        }
    }
}

/// A true event of a rollout: the env's tracking from privileged state (`envs.Progress`).
/// `frame` is label-aligned: the env step (0-based) the dataset labels would give it, computed
/// from the rollout's actions and states by the labels' definitions (docs/sim.md); matching uses
/// it. `detected_frame` is where the physical tracking fired (absent from servers that do not
/// send it).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TrueEvent {
    pub event: String,
    pub frame: i64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub detected_frame: Option<i64>,
}

/// An event the policy's memory accepted, at the step of the call that accepted it.
#[derive(Debug, Clone, Serialize)]
pub struct SimPolicyEvent {
    pub step: usize,
    pub id: i64,
    /// The bundle's short name (`grab`).
    pub name: String,
    /// The History phrase (`grabbed box`): the sim names its events by these.
    pub phrase: String,
    pub p: f32,
    /// The History after this event.
    pub history: String,
}

#[derive(Debug, Clone, Serialize)]
pub struct SimEpisode {
    pub episode: usize,
    pub seed: i64,
    pub steps: u64,
    pub success: bool,
    pub metric: f64,
    pub details: String,
    /// Events the env tracked (ground truth), every one, including those the task does not
    /// label (PlateRecall's set-aside "placed box").
    pub env_events: Vec<TrueEvent>,
    /// Events the policy's memory accepted.
    pub policy_events: Vec<SimPolicyEvent>,
    /// `policy_events` against the `env_events` in the policy's vocabulary.
    pub event_match: EventMatch,
    /// The same events scored within `SimOptions::event_window`, when one was given.
    pub window_match: Option<EventMatch>,
    pub history: String,
    pub calls: usize,
    pub mean_call_ms: f64,
    /// This episode's Rerun recording, when one was written.
    pub rerun: Option<PathBuf>,
}

/// Totals over a run's episodes. Rates are `None` where their denominator is 0.
#[derive(Debug, Clone, Serialize)]
pub struct SimSummary {
    pub successes: usize,
    pub success_rate: Option<f64>,
    pub mean_metric: Option<f64>,
    pub true_positives: usize,
    pub false_positives: usize,
    pub false_negatives: usize,
    /// Pooled over the episodes: tp / (tp + fp).
    pub event_precision: Option<f64>,
    /// Pooled over the episodes: tp / (tp + fn).
    pub event_recall: Option<f64>,
    /// Episodes in which the memory never filled (no accepted event).
    pub episodes_without_events: usize,
    /// Pooled event scores within the label window, when one was given.
    pub window: Option<EventMatch>,
    /// Over all policy calls of the run.
    pub mean_call_ms: Option<f64>,
}

impl SimSummary {
    pub fn of(eps: &[SimEpisode]) -> SimSummary {
        let n = eps.len();
        let mean = |sum: f64, den: usize| (den > 0).then(|| sum / den as f64);
        let successes = eps.iter().filter(|e| e.success).count();
        let m = eps
            .iter()
            .fold(EventMatch::default(), |acc, e| acc.add(&e.event_match));
        let calls: usize = eps.iter().map(|e| e.calls).sum();
        SimSummary {
            successes,
            success_rate: mean(successes as f64, n),
            mean_metric: mean(eps.iter().map(|e| e.metric).sum(), n),
            true_positives: m.true_positives,
            false_positives: m.false_positives,
            false_negatives: m.false_negatives,
            event_precision: m.precision,
            event_recall: m.recall,
            episodes_without_events: eps.iter().filter(|e| e.policy_events.is_empty()).count(),
            window: eps
                .iter()
                .map(|e| e.window_match)
                .collect::<Option<Vec<EventMatch>>>()
                .filter(|v| !v.is_empty())
                .map(|v| v.iter().fold(EventMatch::default(), |acc, m| acc.add(m))),
            mean_call_ms: mean(
                eps.iter().map(|e| e.mean_call_ms * e.calls as f64).sum(),
                calls,
            ),
        }
    }
}

/// What `unimem deploy --robot robosuite --report FILE` writes.
#[derive(Debug, Clone, Serialize)]
pub struct SimReport {
    pub task: String,
    pub bundle: String,
    /// Seed of episode 0; episode i uses seed + i.
    pub seed: i64,
    pub episodes: usize,
    pub event_tolerance: usize,
    /// `[before, after]` of the window score, when one was asked for.
    pub event_window: Option<[usize; 2]>,
    pub summary: SimSummary,
    pub rollouts: Vec<SimEpisode>,
}

impl SimReport {
    pub fn new(bundle: &Path, opts: &SimOptions, rollouts: Vec<SimEpisode>) -> SimReport {
        SimReport {
            task: opts.task.clone(),
            bundle: bundle.display().to_string(),
            seed: opts.seed,
            episodes: rollouts.len(),
            event_tolerance: opts.event_tolerance,
            event_window: opts.event_window.map(|(b, a)| [b, a]),
            summary: SimSummary::of(&rollouts),
            rollouts,
        }
    }
}

/// Scores accepted events against the true ones. The sim names events by the reference LIBERO
/// phrases, so policy events are compared by their phrase, and only true events whose name is a
/// phrase of the policy's vocabulary count (the env tracks some the task does not label).
pub fn score_events(
    policy: &PolicyFile,
    accepted: &[SimPolicyEvent],
    truth: &[TrueEvent],
    before: usize,
    after: usize,
) -> EventMatch {
    let known = |n: &str| policy.events.iter().any(|e| e.phrase == n);
    let t: Vec<(usize, &str)> = truth
        .iter()
        .filter(|e| known(&e.event))
        .map(|e| (e.frame.max(0) as usize, e.event.as_str()))
        .collect();
    let p: Vec<(usize, &str)> = accepted
        .iter()
        .map(|e| (e.step, e.phrase.as_str()))
        .collect();
    match_events_within(&p, &t, before, after)
}

fn frame(i: &Image) -> Frame {
    Frame {
        width: i.width as u32,
        height: i.height as u32,
        data: i.data.clone(),
    }
}

const ACTION_NAMES: [&str; 7] = ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"];

fn entity(parts: &[&str]) -> rerun::EntityPath {
    rerun::EntityPath::new(
        parts
            .iter()
            .map(|p| rerun::EntityPathPart::new(*p))
            .collect(),
    )
}

/// One episode's Rerun recording on a `step` timeline (env steps). It goes to a temporary file
/// beside `DIR/episode_NNN.rrd` and is renamed into place by [`EpisodeRecording::finish`]; a
/// recording dropped unfinished (an error) leaves nothing behind.
struct EpisodeRecording {
    rec: rerun::RecordingStream,
    file: AtomicFile,
    dest: PathBuf,
}

impl EpisodeRecording {
    fn create(dir: &Path, ep: usize, policy: &PolicyFile) -> Result<EpisodeRecording> {
        let dest = dir.join(format!("episode_{ep:03}.rrd"));
        let file = AtomicFile::create(&dest)?;
        let rec = rerun::RecordingStreamBuilder::new("unimem_deploy")
            .save(file.temp_path())
            .with_context(|| format!("creating {}", dest.display()))?;
        rec.log_static(
            "action",
            &rerun::SeriesLines::new().with_names(ACTION_NAMES),
        )?;
        for e in &policy.events {
            rec.log_static(
                entity(&["policy", "p", &e.name]),
                &rerun::SeriesLines::new().with_names([format!("{} ({})", e.name, e.phrase)]),
            )?;
        }
        rec.log_static(
            entity(&["policy", "p", "null"]),
            &rerun::SeriesLines::new().with_names(["null"]),
        )?;
        rec.set_time_sequence("step", 0);
        rec.log("policy/history", &rerun::TextDocument::new("History: none"))?;
        Ok(EpisodeRecording { rec, file, dest })
    }

    /// Both cameras of the observation at `step` (before action `step`).
    fn observation(&self, step: u64, obs: &crate::robots::robosuite::Obs) -> Result<()> {
        self.rec.set_time_sequence("step", step as i64);
        for (path, img) in [
            ("camera/agentview", &obs.image),
            ("camera/wrist", &obs.wrist_image),
        ] {
            self.rec.log(
                path,
                &rerun::Image::from_rgb24(img.data.clone(), [img.width as u32, img.height as u32]),
            )?;
        }
        Ok(())
    }

    /// The action executed at `step` (as sent, clipped to [-1, 1]).
    fn action(&self, step: u64, a: &[f32]) -> Result<()> {
        self.rec.set_time_sequence("step", step as i64);
        self.rec.log(
            "action",
            &rerun::Scalars::new(a.iter().map(|&x| f64::from(x))),
        )?;
        Ok(())
    }

    /// One policy call at `step`: every event's probability and null's; an accepted event and
    /// the History after it.
    fn call(
        &self,
        step: u64,
        policy: &PolicyFile,
        res: &StepOut,
        accepted: Option<&SimPolicyEvent>,
    ) -> Result<()> {
        self.rec.set_time_sequence("step", step as i64);
        for e in &policy.events {
            if let Some(&p) = usize::try_from(e.id).ok().and_then(|i| res.probs.get(i)) {
                self.rec.log(
                    entity(&["policy", "p", &e.name]),
                    &rerun::Scalars::new([f64::from(p)]),
                )?;
            }
        }
        self.rec.log(
            entity(&["policy", "p", "null"]),
            &rerun::Scalars::new([f64::from(res.decision.p_null)]),
        )?;
        if let Some(a) = accepted {
            self.rec.log(
                "policy/events",
                &rerun::TextLog::new(format!("{} ({}) p {:.3}", a.name, a.phrase, a.p))
                    .with_level(rerun::TextLogLevel::INFO),
            )?;
            self.rec.log(
                "policy/history",
                &rerun::TextDocument::new(a.history.clone()),
            )?;
        }
        Ok(())
    }

    /// The true events at their frames, the score at the last step; then the file is renamed
    /// into place.
    fn finish(self, ep: &SimEpisode, policy: &PolicyFile) -> Result<PathBuf> {
        let rec = &self.rec;
        for e in &ep.env_events {
            rec.set_time_sequence("step", e.frame);
            let counted = policy.events.iter().any(|x| x.phrase == e.event);
            let mut text = e.event.clone();
            if let Some(d) = e.detected_frame.filter(|&d| d != e.frame) {
                text.push_str(&format!(" (detected at step {d})"));
            }
            if !counted {
                text.push_str(" (not in the policy's vocabulary, not scored)");
            }
            rec.log(
                "env/events",
                &rerun::TextLog::new(text).with_level(rerun::TextLogLevel::INFO),
            )?;
        }
        rec.set_time_sequence("step", ep.steps as i64);
        rec.log(
            "result/success",
            &rerun::Scalars::new([if ep.success { 1.0 } else { 0.0 }]),
        )?;
        rec.log("result/metric", &rerun::Scalars::new([ep.metric]))?;
        let m = &ep.event_match;
        let rate = |r: Option<f64>| r.map_or("n/a".to_string(), |v| format!("{v:.3}"));
        rec.log(
            "result/summary",
            &rerun::TextLog::new(format!(
                "success {} metric {:.3}; events tp {} fp {} fn {} (precision {}, recall {}); {}",
                ep.success,
                ep.metric,
                m.true_positives,
                m.false_positives,
                m.false_negatives,
                rate(m.precision),
                rate(m.recall),
                ep.history
            ))
            .with_level(rerun::TextLogLevel::INFO),
        )?;
        rec.log(
            "result/details",
            &rerun::TextDocument::new(ep.details.clone()),
        )?;
        let EpisodeRecording { rec, file, dest } = self;
        rec.flush_blocking()
            .map_err(|e| anyhow::anyhow!("writing {}: {e}", dest.display()))?;
        // the last handle: dropping it ends the file sink, which writes the footer
        drop(rec);
        file.commit()?;
        Ok(dest)
    }
}

/// Runs `episodes` rollouts of a robosuite task through `python -m unimem_sim serve-env` at
/// `addr`, with the memory loop in this process, and scores each with the task's own rules and
/// its accepted events against the env's true ones.
pub fn run_sim(model: Arc<PolicyModel>, addr: &str, opts: &SimOptions) -> Result<Vec<SimEpisode>> {
    let mut env = SimEnvClient::connect(addr).with_context(|| format!("connecting to the sim env server at {addr} (start it with `sim/.venv/bin/python -m unimem_sim serve-env`)"))?;
    // closed on every outcome, so an error here does not leave the server with a dropped socket
    let out = run_episodes(&mut env, model, opts);
    let _ = env.close();
    out
}

fn run_episodes(
    env: &mut SimEnvClient,
    model: Arc<PolicyModel>,
    opts: &SimOptions,
) -> Result<Vec<SimEpisode>> {
    ensure!(
        env.meta().tasks.iter().any(|t| t == &opts.task),
        "the sim server has no task {:?} (tasks: {})",
        opts.task,
        env.meta().tasks.join(", ")
    );
    let p = &model.bundle.policy;
    ensure!(
        p.cameras.len() == 2,
        "the sim gives 2 cameras (agentview, wrist), the policy takes {}",
        p.cameras.len()
    );
    ensure!(
        p.state_dim == 8 && p.action_dim == 7,
        "the sim's state is 8 values and its action 7; the policy has {} / {}",
        p.state_dim,
        p.action_dim
    );
    let mut out = Vec::new();
    let mut session = Session::new(model.clone(), EncoderPath::Cached, 0)?;
    for ep in 0..opts.episodes {
        let seed = opts.seed + ep as i64;
        let rrd = match &opts.rerun {
            Some(dir) if ep < opts.rerun_episodes => Some(EpisodeRecording::create(dir, ep, p)?),
            _ => None,
        };
        let r = env.reset(&opts.task, seed, opts.camera_size)?;
        session.reset()?;
        let max = opts.max_steps.map_or(r.max_steps, |m| m.min(r.max_steps));
        let mut obs = r.obs;
        let mut step = 0u64;
        let mut calls = 0usize;
        let mut ms = 0.0;
        let mut events = Vec::new();
        if let Some(rrd) = &rrd {
            rrd.observation(0, &obs)?;
        }
        while step < max {
            let o = Observation {
                frames: vec![frame(&obs.image), frame(&obs.wrist_image)],
                state: obs.state.clone(),
                prompt: r.prompt.clone(),
            };
            let res = session
                .step(&o, None)
                .with_context(|| format!("episode {ep}, step {step}"))?;
            calls += 1;
            ms += res.timing.total_ms;
            let accepted = res.decision.accepted.map(|id| {
                let e = p.events.iter().find(|e| e.id == id);
                SimPolicyEvent {
                    step: step as usize,
                    id,
                    name: p.event_name(id).to_string(),
                    phrase: e.map_or(String::new(), |e| e.phrase.clone()),
                    p: res.decision.best.map_or(0.0, |b| b.1),
                    history: session.memory.history_string(),
                }
            });
            if let Some(rrd) = &rrd {
                rrd.call(step, p, &res, accepted.as_ref())?;
            }
            if let Some(e) = accepted {
                if !opts.quiet {
                    eprintln!(
                        "episode {ep} step {step}: event {} (p {:.2}) -> {}",
                        e.name, e.p, e.history
                    );
                }
                events.push(e);
            }
            for a in res.actions.chunks(p.action_dim).take(opts.replan.max(1)) {
                if step >= max {
                    break;
                }
                let clipped: Vec<f32> = a.iter().map(|x| x.clamp(-1.0, 1.0)).collect();
                if let Some(rrd) = &rrd {
                    rrd.action(step, &clipped)?;
                }
                obs = env.step(&clipped)?.obs;
                step += 1;
                if let Some(rrd) = &rrd {
                    rrd.observation(step, &obs)?;
                }
            }
        }
        let sc = env.score()?;
        let env_events: Vec<TrueEvent> = sc
            .events
            .iter()
            .map(|e| TrueEvent {
                event: e.event.clone(),
                frame: e.frame,
                detected_frame: e
                    .extra
                    .iter()
                    .find(|(k, _)| k == "detected_frame")
                    .and_then(|(_, v)| v.as_i64()),
            })
            .collect();
        let tol = opts.event_tolerance;
        let event_match = score_events(p, &events, &env_events, tol, tol);
        let window_match = opts
            .event_window
            .map(|(b, a)| score_events(p, &events, &env_events, b, a));
        if !opts.quiet {
            eprintln!(
                "episode {ep} (seed {seed}): success {} metric {:.3} after {step} steps; events tp {} fp {} fn {}",
                sc.success, sc.metric, event_match.true_positives, event_match.false_positives, event_match.false_negatives
            );
        }
        let mut e = SimEpisode {
            episode: ep,
            seed,
            steps: step,
            success: sc.success,
            metric: sc.metric,
            details: sc.details,
            env_events,
            policy_events: events,
            event_match,
            window_match,
            history: session.memory.history_string(),
            calls,
            mean_call_ms: ms / calls.max(1) as f64,
            rerun: None,
        };
        if let Some(rrd) = rrd {
            e.rerun = Some(rrd.finish(&e, p)?);
        }
        out.push(e);
    }
    Ok(out)
}
