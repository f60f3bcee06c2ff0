//! The runtime's robots: the xArm6 driver (behind its safety layer) as a [`Robot`] for the
//! real-time loop, and the robosuite tasks through the sim env server, scored per episode.

use std::sync::Arc;

use anyhow::{ensure, Context, Result};
use serde::Serialize;

use super::deploy::{EventLog, Robot};
use super::image::Frame;
use super::policy::{EncoderPath, Observation, PolicyModel, Session};
use crate::robots::robosuite::{Image, SimEnvClient};
use crate::robots::xarm::{gripper, Mode, SafeArm};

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
    pub quiet: bool,
}

#[derive(Debug, Clone, Serialize)]
pub struct SimEpisode {
    pub episode: usize,
    pub seed: i64,
    pub steps: u64,
    pub success: bool,
    pub metric: f64,
    pub details: String,
    /// Events the env tracked (ground truth).
    pub env_events: Vec<String>,
    /// Events the policy's memory accepted.
    pub policy_events: Vec<EventLog>,
    pub history: String,
    pub calls: usize,
    pub mean_call_ms: f64,
}

fn frame(i: &Image) -> Frame {
    Frame {
        width: i.width as u32,
        height: i.height as u32,
        data: i.data.clone(),
    }
}

/// Runs `episodes` rollouts of a robosuite task through `python -m unimem_sim serve-env` at
/// `addr`, with the memory loop in this process, and scores each with the task's own rules.
pub fn run_sim(model: Arc<PolicyModel>, addr: &str, opts: &SimOptions) -> Result<Vec<SimEpisode>> {
    let mut env = SimEnvClient::connect(addr).with_context(|| format!("connecting to the sim env server at {addr} (start it with `sim/.venv/bin/python -m unimem_sim serve-env`)"))?;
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
        let r = env.reset(&opts.task, seed, opts.camera_size)?;
        session.reset()?;
        let max = opts.max_steps.map_or(r.max_steps, |m| m.min(r.max_steps));
        let mut obs = r.obs;
        let mut step = 0u64;
        let mut calls = 0usize;
        let mut ms = 0.0;
        let mut events = Vec::new();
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
            if let Some(id) = res.decision.accepted {
                let name = p.event_name(id).to_string();
                if !opts.quiet {
                    eprintln!(
                        "episode {ep} step {step}: event {name} -> {}",
                        session.memory.history_string()
                    );
                }
                events.push(EventLog {
                    step: step as usize,
                    id,
                    name,
                    p: res.decision.best.map_or(0.0, |b| b.1),
                    history: session.memory.history_string(),
                });
            }
            for a in res.actions.chunks(p.action_dim).take(opts.replan.max(1)) {
                if step >= max {
                    break;
                }
                let clipped: Vec<f32> = a.iter().map(|x| x.clamp(-1.0, 1.0)).collect();
                obs = env.step(&clipped)?.obs;
                step += 1;
            }
        }
        let sc = env.score()?;
        if !opts.quiet {
            eprintln!(
                "episode {ep} (seed {seed}): success {} metric {:.3} after {step} steps",
                sc.success, sc.metric
            );
        }
        out.push(SimEpisode {
            episode: ep,
            seed,
            steps: step,
            success: sc.success,
            metric: sc.metric,
            details: sc.details,
            env_events: sc.events.iter().map(|e| e.event.clone()).collect(),
            policy_events: events,
            history: session.memory.history_string(),
            calls,
            mean_call_ms: ms / calls.max(1) as f64,
        });
    }
    let _ = env.close();
    Ok(out)
}
