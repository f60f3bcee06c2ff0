//! One sample at frame t: which frame fills each image slot, the History, the label, the state
//! and the action chunk. Pure bookkeeping: nothing is decoded here (the loader does that).

use serde::Serialize;

use super::config::{ActionPad, Mode, Padding, SamplesConfig};
use super::index::{memory_at, SampleIndex};
use super::rng::SampleRng;

/// What fills one image slot of one camera.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Slot {
    /// A black frame in place of an absent memory entry.
    Pad,
    /// The episode's first frame in place of an absent memory entry (`padding: initial`).
    Initial,
    /// A keyframe drawn from the window of event `event` (its id).
    Keyframe { frame: usize, event: i64 },
    /// A keyframe blanked by keyframe dropout (black).
    Dropped { event: i64 },
    /// A frame of the fixed-stride video baseline.
    Stride { frame: usize },
    /// The frame at t.
    Current { frame: usize },
}

impl Slot {
    /// The episode frame to decode, if any.
    pub fn source(&self) -> Option<usize> {
        match *self {
            Slot::Pad | Slot::Dropped { .. } => None,
            Slot::Initial => Some(0),
            Slot::Keyframe { frame, .. } | Slot::Stride { frame } | Slot::Current { frame } => {
                Some(frame)
            }
        }
    }
}

/// Everything about one sample except the pixels.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SamplePlan {
    /// The draw number in the stream (sample i of the sampler).
    pub draw: u64,
    pub episode: usize,
    pub t: usize,
    /// The configured mode.
    pub mode: Mode,
    /// The inputs this sample actually carries after dropout.
    pub effective: Mode,
    pub text_dropped: bool,
    pub keyframes_dropped: bool,
    /// Per camera, oldest slot first; the last is the current frame (stride frames end at t too).
    pub slots: Vec<Vec<Slot>>,
    /// Event ids of the memory windows, oldest first (before dropout).
    pub memory: Vec<i64>,
    /// `None` in the video baseline, which has no History key.
    pub history: Option<String>,
    /// e_t; -1 = null.
    pub label: i64,
    pub state: Vec<f32>,
    /// a[t:t+H], row-major `action_dim` per step.
    pub actions: Vec<f32>,
    /// false for steps past the episode end.
    pub action_mask: Vec<bool>,
    pub task: String,
    pub decisive: bool,
    /// Per camera, the `[dx, dy]` pixel shift of the random shift augmentation (empty when off).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub shift: Vec<[i32; 2]>,
}

/// The sample of draw `draw`: the sampler picks the frame, the same RNG stream the rest.
pub fn plan_draw(index: &SampleIndex, cfg: &SamplesConfig, draw: u64) -> SamplePlan {
    let g = index.draw(cfg.seed, draw);
    let (e, t) = index.locate(g);
    plan_at(index, cfg, e, t, draw)
}

/// The sample at frame `t` of episode `episode`, with the random choices of draw `draw`.
pub fn plan_at(
    index: &SampleIndex,
    cfg: &SamplesConfig,
    episode: usize,
    t: usize,
    draw: u64,
) -> SamplePlan {
    let ep = &index.episodes[episode];
    let mut rng = SampleRng::new(cfg.seed, draw);
    // Both dropouts are drawn in every mode so that a mode change does not shift the other draws.
    let text_roll = rng.unit();
    let kf_roll = rng.unit();
    let mode = cfg.mode;
    let text_dropped = mode.uses_text() && text_roll < cfg.text_dropout;
    let keyframes_dropped = mode.uses_keyframes() && kf_roll < cfg.keyframe_dropout;
    let k = cfg.num_frames;
    let memory = memory_at(&ep.windows, t, k - 1);
    let ncam = index.cameras.len();
    let mut slots = vec![Vec::new(); ncam];
    match mode {
        Mode::Full | Mode::KeyframeOnly => {
            let pad = match cfg.padding {
                Padding::Black => Slot::Pad,
                Padding::Initial => Slot::Initial,
            };
            for s in slots.iter_mut() {
                s.extend(std::iter::repeat_n(pad, k - 1 - memory.len()));
            }
            for w in memory {
                for s in slots.iter_mut() {
                    // Independent draw per camera, as the reference does per image key.
                    let c = w.candidates(t);
                    let frame = c[rng.below(c.len())];
                    s.push(if keyframes_dropped {
                        Slot::Dropped { event: w.id }
                    } else {
                        Slot::Keyframe { frame, event: w.id }
                    });
                }
            }
        }
        Mode::Video => {
            let n = cfg.video_frames.unwrap_or(k);
            for i in 0..n - 1 {
                let back = ((n - 1 - i) as f64 * cfg.video_stride_s * index.fps).round() as usize;
                // LeRobot clamps queries before the episode to its first frame.
                let frame = t.saturating_sub(back);
                for s in slots.iter_mut() {
                    s.push(Slot::Stride { frame });
                }
            }
        }
        Mode::TextOnly | Mode::NoMemory => {}
    }
    for s in slots.iter_mut() {
        s.push(Slot::Current { frame: t });
    }
    let history = match mode {
        Mode::Video => None,
        m if m.uses_text() && !text_dropped => Some(ep.history[t].clone()),
        // The reference puts the "no events yet" text in place of an absent or dropped History.
        _ => Some(index.history_format.none.clone()),
    };
    let effective = match mode {
        Mode::Video => Mode::Video,
        _ => match (
            mode.uses_text() && !text_dropped,
            mode.uses_keyframes() && !keyframes_dropped,
        ) {
            (true, true) => Mode::Full,
            (true, false) => Mode::TextOnly,
            (false, true) => Mode::KeyframeOnly,
            (false, false) => Mode::NoMemory,
        },
    };
    // Drawn last, so that turning the augmentation on changes no other choice of the draw.
    let shift = if cfg.shift_px > 0 {
        let span = 2 * cfg.shift_px as usize + 1;
        let mut one = || rng.below(span) as i32 - cfg.shift_px as i32;
        (0..ncam).map(|_| [one(), one()]).collect()
    } else {
        Vec::new()
    };
    let (sd, ad, h) = (index.state_dim, index.action_dim, cfg.action_horizon);
    let mut actions = Vec::with_capacity(h * ad);
    let mut action_mask = Vec::with_capacity(h);
    for s in 0..h {
        let f = t + s;
        if f < ep.len {
            actions.extend_from_slice(&ep.actions[f * ad..(f + 1) * ad]);
            action_mask.push(true);
        } else {
            match cfg.action_pad {
                ActionPad::RepeatLast => {
                    actions.extend_from_slice(&ep.actions[(ep.len - 1) * ad..ep.len * ad])
                }
                ActionPad::Zero => actions.extend(std::iter::repeat_n(0.0, ad)),
            }
            action_mask.push(false);
        }
    }
    SamplePlan {
        draw,
        episode,
        t,
        mode,
        effective,
        text_dropped,
        keyframes_dropped,
        slots,
        memory: memory.iter().map(|w| w.id).collect(),
        history,
        label: ep.labels[t],
        state: ep.state[t * sd..(t + 1) * sd].to_vec(),
        actions,
        action_mask,
        task: ep.task.clone(),
        decisive: ep.decisive[t],
        shift,
    }
}
