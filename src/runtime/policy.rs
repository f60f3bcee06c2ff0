//! The policy runtime: a bundle (shared, read-only) and per-rollout sessions. Each call
//! preprocesses the observation, runs the current frame through the cached keyframe encoder, the
//! event head and the action expert in one prefix pass, then runs the memory loop: a confident new
//! event appends its phrase to the History and captures the frame as a keyframe (sliding out the
//! oldest). The History of call k holds the events detected up to call k−1 (as the reference).

use std::collections::VecDeque;
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{ensure, Context, Result};
use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use rand::SeedableRng;
use serde::Serialize;

use super::image::{resize_with_pad, Frame};
use super::memory::{Decision, Memory};
use super::rtc::{guided_sample, prefix_weights, RtcConfig};
use crate::model::cache::{KeyframeCache, SlideMode};
use crate::model::flow::{euler_times, sample_noise};
use crate::model::unimem::traced_prefix;
use crate::model::video::prefix_from_tower;
use crate::policy::net::HostInputs;
use crate::policy::preprocess::SampleIn;
use crate::policy::Bundle;
use crate::samples::rng::hash3;

/// A loaded bundle on a device. Sessions share it.
pub struct PolicyModel {
    pub bundle: Bundle,
    pub device: Device,
}

impl PolicyModel {
    /// Loads and verifies a bundle. `autodiff` puts it on an autodiff device with frozen
    /// parameters, which guided real-time chunking needs (one VJP per denoising step).
    pub fn load(dir: &Path, autodiff: bool) -> Result<Arc<PolicyModel>> {
        Self::load_on(dir, autodiff, "cpu")
    }

    /// [`Self::load`] on a named device (`cpu`, or `cuda:N` in CUDA builds).
    pub fn load_on(dir: &Path, autodiff: bool, device: &str) -> Result<Arc<PolicyModel>> {
        Self::load_held(dir, autodiff, device, None)
    }

    /// [`Self::load_on`] with the weights held in `hold` in memory ([`Bundle::load_held`]).
    pub fn load_held(
        dir: &Path,
        autodiff: bool,
        device: &str,
        hold: Option<burn::tensor::FloatDType>,
    ) -> Result<Arc<PolicyModel>> {
        let base = crate::model::device::parse(device)?;
        let device = if autodiff { base.autodiff() } else { base };
        let mut bundle = Bundle::load_held(dir, &device, hold)?;
        if autodiff {
            bundle.net = bundle.net.no_grad();
        }
        Ok(Arc::new(PolicyModel { bundle, device }))
    }

    pub fn num_frames(&self) -> usize {
        self.bundle.policy.num_frames
    }

    pub fn cameras(&self) -> &[String] {
        &self.bundle.policy.cameras
    }
}

/// How the keyframe memory reaches the encoder.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum EncoderPath {
    /// The current frame alone against the cached keyframe states (the runtime default).
    Cached,
    /// Re-encode `[keyframes…, current]` every call (the reference's behaviour; benchmarks).
    Uncached,
    /// The current frame only, no keyframes (pi0.5 without memory; the latency baseline).
    SingleFrame,
}

/// One observation: frames in the bundle's camera order, the raw state, the task prompt.
#[derive(Debug, Clone)]
pub struct Observation {
    pub frames: Vec<Frame>,
    pub state: Vec<f32>,
    pub prompt: String,
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct Timing {
    pub preprocess_ms: f64,
    pub model_ms: f64,
    pub memory_ms: f64,
    pub total_ms: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct StepOut {
    /// `H × action_dim` raw (unnormalised) actions.
    pub actions: Vec<f32>,
    /// `H × model action_dim`, normalised: what real-time chunking feeds back.
    pub actions_model: Vec<f32>,
    pub probs: Vec<f32>,
    pub decision: Decision,
    /// The History this call was conditioned on.
    pub history: String,
    /// Keyframes in memory after this call (pads excluded).
    pub keyframes: usize,
    pub timing: Timing,
}

/// Guidance input of one call: the previous chunk's leftover in model space, shifted to the new
/// chunk's indices, and the inference delay `d` in actions.
#[derive(Debug, Clone)]
pub struct RtcPrev {
    pub leftover: Vec<f32>,
    pub delay: usize,
}

pub struct Session {
    pub model: Arc<PolicyModel>,
    pub memory: Memory,
    pub path: EncoderPath,
    pub rtc: Option<RtcConfig>,
    seed: u64,
    calls: u64,
    /// Uncached path: per slot (oldest first) the per-camera S×S frames; starts as K−1 pads.
    window: VecDeque<Vec<Vec<u8>>>,
    cache: Option<KeyframeCache>,
    real_keyframes: usize,
}

impl Session {
    pub fn new(model: Arc<PolicyModel>, path: EncoderPath, seed: u64) -> Result<Session> {
        let p = &model.bundle.policy;
        let head = &model.bundle.model.event_head;
        let memory = Memory::new(
            p.events.clone(),
            p.history.clone(),
            p.event_threshold,
            head.num_events,
        );
        let cache = match (&model.bundle.model.video, path) {
            (Some(v), EncoderPath::Cached) if p.num_frames > 1 => Some(KeyframeCache::new(
                v.clone(),
                p.num_frames - 1,
                SlideMode::Recompute,
                model.bundle.model.pi05.siglip.depth,
            )?),
            _ => None,
        };
        let mut s = Session {
            model,
            memory,
            path,
            rtc: None,
            seed,
            calls: 0,
            window: VecDeque::new(),
            cache,
            real_keyframes: 0,
        };
        s.reset()?;
        Ok(s)
    }

    fn size(&self) -> usize {
        self.model.bundle.policy.image_size
    }

    fn ncams(&self) -> usize {
        self.model.bundle.policy.cameras.len()
    }

    /// Starts a rollout: empty History, K−1 black keyframe slots (what training pads with).
    pub fn reset(&mut self) -> Result<()> {
        self.memory.reset();
        self.calls = 0;
        self.real_keyframes = 0;
        let k = self.model.num_frames();
        let black = vec![0u8; self.size() * self.size() * 3];
        self.window = (0..k.saturating_sub(1))
            .map(|_| vec![black.clone(); self.ncams()])
            .collect();
        if let Some(mut cache) = self.cache.take() {
            let model = self.model.clone();
            let siglip = &model.bundle.net.pi05.siglip;
            let filled = self
                .frame_tensor(&vec![black; self.ncams()])
                .and_then(|pad| {
                    cache.reset();
                    for _ in 0..k - 1 {
                        let e = cache.encode(siglip, pad.clone())?;
                        cache.add_keyframe(&e)?;
                    }
                    Ok(())
                });
            self.cache = Some(cache);
            filled?;
        }
        Ok(())
    }

    pub fn keyframes(&self) -> usize {
        self.real_keyframes
    }

    /// `[num_cameras, 3, S, S]` of one slot through the training preprocessing (absent camera
    /// slots are zeros, as in training).
    fn frame_tensor(&self, cams: &[Vec<u8>]) -> Result<Tensor<4>> {
        let (h, _) = self.inputs(
            &[cams.to_vec()],
            "",
            None,
            &vec![0.0; self.model.bundle.policy.state_dim],
        )?;
        let c = &self.model.bundle.model.pi05;
        let (nc, s) = (c.num_cameras, c.siglip.image_size);
        Ok(Tensor::from_data(
            TensorData::new(h.frames, [nc, 3, s, s]),
            &self.model.device,
        ))
    }

    /// HostInputs with `slots[t][cam]` frames.
    fn inputs(
        &self,
        slots: &[Vec<Vec<u8>>],
        task: &str,
        history: Option<&str>,
        state: &[f32],
    ) -> Result<(HostInputs, crate::policy::preprocess::PromptInfo)> {
        let ncams = self.ncams();
        let images: Vec<Vec<&[u8]>> = (0..ncams)
            .map(|c| slots.iter().map(|s| s[c].as_slice()).collect())
            .collect();
        self.model.bundle.pre.inputs(&[SampleIn {
            images,
            task,
            history,
            state,
        }])
    }

    /// One policy call.
    pub fn step(&mut self, obs: &Observation, prev: Option<&RtcPrev>) -> Result<StepOut> {
        let t0 = Instant::now();
        let m = self.model.clone();
        let b = &m.bundle;
        let c = &b.model.pi05;
        ensure!(
            obs.frames.len() == self.ncams(),
            "observation has {} camera frames, the policy takes {} ({})",
            obs.frames.len(),
            self.ncams(),
            b.policy.cameras.join(", ")
        );
        ensure!(
            obs.state.len() == b.policy.state_dim,
            "observation state has {} values, the policy takes {}",
            obs.state.len(),
            b.policy.state_dim
        );
        ensure!(
            obs.state.iter().all(|x| x.is_finite()),
            "observation state has NaN/inf values"
        );
        let s = self.size();
        let cur: Vec<Vec<u8>> = obs
            .frames
            .iter()
            .enumerate()
            .map(|(i, f)| {
                resize_with_pad(f, s)
                    .with_context(|| format!("camera {i} ({})", b.policy.cameras[i]))
            })
            .collect::<Result<_>>()?;
        let history = self.memory.history_string();
        let hist_opt = if b.policy.mode.uses_text() {
            Some(history.as_str())
        } else if b.policy.mode == crate::samples::Mode::Video {
            None
        } else {
            Some(b.policy.history.none.as_str())
        };
        let t1 = Instant::now();
        let dev = &m.device;
        let net = &b.net;
        // prefix: cached current frame, or the full window
        let prefix = match &self.cache {
            Some(cache) => {
                let (h, _) = self.inputs(
                    std::slice::from_ref(&cur),
                    &obs.prompt,
                    hist_opt,
                    &obs.state,
                )?;
                let frame = Tensor::<4>::from_data(
                    TensorData::new(h.frames.clone(), [c.num_cameras, 3, s, s]),
                    dev,
                );
                let enc = cache.encode(&net.pi05.siglip, frame.clone())?;
                let [nc, c3, hh, ww] = frame.dims();
                let inp = h.pi05_inputs(frame.reshape([1, nc, c3, hh, ww]), dev);
                prefix_from_tower(&net.pi05, enc.tower, &inp)?
            }
            None => {
                let mut slots: Vec<Vec<Vec<u8>>> = if self.path == EncoderPath::SingleFrame {
                    Vec::new()
                } else {
                    self.window.iter().cloned().collect()
                };
                slots.push(cur.clone());
                let (h, _) = self.inputs(&slots, &obs.prompt, hist_opt, &obs.state)?;
                net.prefix(&h, dev)?
            }
        };
        let (actions_model, probs_v) = self.sample(&prefix, prev)?;
        let raw = b.pre.unnormalize_actions(&actions_model)?;
        let t2 = Instant::now();
        // memory loop
        let decision = self.memory.observe(&probs_v);
        if decision.accepted.is_some()
            && b.policy.mode.uses_keyframes()
            && self.model.num_frames() > 1
        {
            self.capture(&cur)?;
        }
        let t3 = Instant::now();
        let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
        Ok(StepOut {
            actions: raw,
            actions_model,
            probs: probs_v,
            decision,
            history,
            keyframes: self.real_keyframes,
            timing: Timing {
                preprocess_ms: ms(t0, t1),
                model_ms: ms(t1, t2),
                memory_ms: ms(t2, t3),
                total_ms: ms(t0, t3),
            },
        })
    }

    /// Actions (model space, `H × action_dim`) and event probabilities from a built prefix: one
    /// prefix pass fills the KV cache and gives z_t; then the Euler steps (guided under RTC).
    fn sample(
        &mut self,
        prefix: &crate::model::pi05::Prefix,
        prev: Option<&RtcPrev>,
    ) -> Result<(Vec<f32>, Vec<f32>)> {
        let m = self.model.clone();
        let c = &m.bundle.model.pi05;
        let net = &m.bundle.net;
        let dev = &m.device;
        let (ah, ad) = (c.action_horizon, c.expert.action_dim);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(hash3(self.seed, self.calls, 0x5eed));
        self.calls += 1;
        let noise = sample_noise(&mut rng, [1, ah, ad], dev);
        let (z, cache_kv) = traced_prefix(&net.pi05, prefix)?;
        let probs = net.head.probs(z);
        let steps = c.flow.num_steps;
        let actions = match (prev, &self.rtc) {
            (Some(p), Some(r)) => {
                let s_exec = r.execution_horizon.min(ah);
                let w = prefix_weights(p.delay, ah.saturating_sub(s_exec), ah, r.schedule);
                guided_sample(
                    &net.pi05,
                    &cache_kv,
                    noise,
                    steps,
                    &p.leftover,
                    &w,
                    r.max_guidance_weight,
                )?
            }
            _ => {
                let dt = -1.0f32 / steps as f32;
                let mut x = noise;
                for t in euler_times(steps) {
                    let v = net.pi05.denoise_step(&cache_kv, x.clone(), &[t])?;
                    x = x + v.mul_scalar(dt);
                }
                x
            }
        };
        let probs_v = probs
            .into_data()
            .convert::<f32>()
            .try_into_vec::<f32>()
            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        let actions_model = actions
            .into_data()
            .convert::<f32>()
            .try_into_vec::<f32>()
            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        Ok((actions_model, probs_v))
    }

    /// One call with the memory kept by the client (the reference's clients): `slots[t][camera]`
    /// frames, oldest first and the current last (K of them), and the History string. The
    /// session's own memory is neither used nor changed.
    pub fn step_window(
        &mut self,
        slots: &[Vec<Frame>],
        state: &[f32],
        prompt: &str,
        history: Option<&str>,
    ) -> Result<StepOut> {
        let t0 = Instant::now();
        let m = self.model.clone();
        let b = &m.bundle;
        ensure!(
            slots.len() == self.model.num_frames(),
            "{} frames per camera, the policy takes K = {}",
            slots.len(),
            self.model.num_frames()
        );
        ensure!(
            state.len() == b.policy.state_dim && state.iter().all(|x| x.is_finite()),
            "state must be {} finite values",
            b.policy.state_dim
        );
        let s = self.size();
        let mut rs = Vec::with_capacity(slots.len());
        for (t, cams) in slots.iter().enumerate() {
            ensure!(
                cams.len() == self.ncams(),
                "slot {t}: {} camera frames, the policy takes {}",
                cams.len(),
                self.ncams()
            );
            rs.push(
                cams.iter()
                    .map(|f| resize_with_pad(f, s))
                    .collect::<Result<Vec<_>>>()?,
            );
        }
        let (h, _) = self.inputs(&rs, prompt, history, state)?;
        let t1 = Instant::now();
        let prefix = b.net.prefix(&h, &m.device)?;
        let (actions_model, probs) = self.sample(&prefix, None)?;
        let actions = b.pre.unnormalize_actions(&actions_model)?;
        let t2 = Instant::now();
        let mut probe = Memory::new(
            b.policy.events.clone(),
            b.policy.history.clone(),
            b.policy.event_threshold,
            b.model.event_head.num_events,
        );
        let decision = probe.observe(&probs);
        let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
        Ok(StepOut {
            actions,
            actions_model,
            probs,
            decision,
            history: history.unwrap_or("").to_string(),
            keyframes: 0,
            timing: Timing {
                preprocess_ms: ms(t0, t1),
                model_ms: ms(t1, t2),
                memory_ms: 0.0,
                total_ms: ms(t0, t2),
            },
        })
    }

    /// Captures `frames` as the newest keyframe without an event (the reference server's
    /// `new_keyframe` request key).
    pub fn add_keyframe(&mut self, frames: &[Frame]) -> Result<()> {
        ensure!(
            self.model.num_frames() > 1,
            "the policy keeps no keyframes (K = 1)"
        );
        ensure!(
            frames.len() == self.ncams(),
            "{} frames for {} cameras",
            frames.len(),
            self.ncams()
        );
        let s = self.size();
        let cur: Vec<Vec<u8>> = frames
            .iter()
            .map(|f| resize_with_pad(f, s))
            .collect::<Result<_>>()?;
        self.capture(&cur)
    }

    /// Captures the current frames as the newest keyframe, sliding out the oldest.
    fn capture(&mut self, cur: &[Vec<u8>]) -> Result<()> {
        let k1 = self.model.num_frames() - 1;
        if self.window.len() == k1 {
            self.window.pop_front();
        }
        self.window.push_back(cur.to_vec());
        if let Some(mut cache) = self.cache.take() {
            let model = self.model.clone();
            let siglip = &model.bundle.net.pi05.siglip;
            let done = self.frame_tensor(cur).and_then(|frame| {
                if cache.len() == cache.capacity {
                    cache.drop_oldest(siglip)?;
                }
                // encoded against the slid cache: its states depend on the frames before it
                let e = cache.encode(siglip, frame)?;
                cache.add_keyframe(&e)
            });
            self.cache = Some(cache);
            done?;
        }
        self.real_keyframes = (self.real_keyframes + 1).min(k1);
        Ok(())
    }
}
