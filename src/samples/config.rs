//! Sample settings (`configs/samples/<Task>.yaml`): K, keyframe window, mode, dropout, padding,
//! decisive ranges and loader limits. See docs/samples.md for every key.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::label::locate::{yaml_error, RuleError};

/// What the model is given besides the current frame. One code path builds all of them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    /// History text + keyframes (UniMem).
    Full,
    /// History text, current frame only.
    TextOnly,
    /// Keyframes, History replaced by "History: none".
    KeyframeOnly,
    /// Current frame, "History: none".
    NoMemory,
    /// Fixed-stride frames ending at t, no History (the video baseline).
    Video,
}

impl Mode {
    pub const ALL: [Mode; 5] = [
        Mode::Full,
        Mode::TextOnly,
        Mode::KeyframeOnly,
        Mode::NoMemory,
        Mode::Video,
    ];
    pub fn uses_text(self) -> bool {
        matches!(self, Mode::Full | Mode::TextOnly)
    }
    pub fn uses_keyframes(self) -> bool {
        matches!(self, Mode::Full | Mode::KeyframeOnly)
    }
    pub fn as_str(self) -> &'static str {
        match self {
            Mode::Full => "full",
            Mode::TextOnly => "text_only",
            Mode::KeyframeOnly => "keyframe_only",
            Mode::NoMemory => "no_memory",
            Mode::Video => "video",
        }
    }
    pub fn parse(s: &str) -> Option<Mode> {
        Mode::ALL
            .into_iter()
            .find(|m| m.as_str() == s.replace('-', "_"))
    }
}

impl std::fmt::Display for Mode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// How empty memory slots are filled.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Padding {
    /// Black frames (the reference training code and its inference clients).
    Black,
    /// The episode's first frame (the paper: "initialize H_t with the initial scene image").
    Initial,
}

/// How the action chunk is filled past the episode end (the mask is false there either way).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ActionPad {
    /// Repeat the last action (LeRobot's clamp of out-of-episode queries).
    RepeatLast,
    /// Zeros (the reference's stop-padding wrapper).
    Zero,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Resize {
    /// Keep the aspect ratio, pad with black (openpi's resize_with_pad).
    Letterbox,
    Stretch,
}

/// "The `frames` frames starting `offset` after the end of each run of event `after`" get
/// sampling weight × `factor`.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct DecisiveRange {
    pub after: String,
    #[serde(default)]
    pub offset: i64,
    pub frames: usize,
    #[serde(default = "default_factor")]
    pub factor: f64,
}

fn default_factor() -> f64 {
    4.0
}

#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct LoaderConfig {
    pub batch_size: usize,
    /// Decode threads; 0 = one per core.
    pub threads: usize,
    /// Batches decoded ahead of the consumer.
    pub prefetch: usize,
    /// Budget of the decoded-frame cache (frames at the video's size) in MiB.
    pub cache_mib: usize,
    /// Budget of the cache of frames resized to `image_size` (before letterbox padding) in MiB.
    pub resized_cache_mib: usize,
}

impl Default for LoaderConfig {
    fn default() -> Self {
        LoaderConfig {
            batch_size: 32,
            threads: 0,
            prefetch: 2,
            cache_mib: 256,
            resized_cache_mib: 256,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct SamplesConfig {
    /// Task file (tasks/<task>.yaml) whose events the decisive ranges name.
    pub task: Option<String>,
    pub mode: Mode,
    /// K: frames per camera = K-1 past events + the current frame.
    pub num_frames: usize,
    /// A keyframe is drawn from the first `keyframe_window` labeled frames of its window.
    pub keyframe_window: usize,
    pub padding: Padding,
    pub text_dropout: f64,
    pub keyframe_dropout: f64,
    /// H of the action chunk a[t:t+H].
    pub action_horizon: usize,
    pub action_pad: ActionPad,
    /// Video baseline: seconds between frames, and frames (default K).
    pub video_stride_s: f64,
    pub video_frames: Option<usize>,
    /// [width, height] of every output image.
    pub image_size: [u32; 2],
    pub resize: Resize,
    /// Random shift augmentation: each camera of a training sample is translated by up to ±
    /// `shift_px` pixels in x and y (edge pixels repeated), the same shift for all its slots. 0 =
    /// off. Evaluation plans never shift, and neither does the runtime.
    pub shift_px: u32,
    /// Camera features; default: every video feature.
    pub cameras: Option<Vec<String>>,
    /// State columns, concatenated; default `observation.state` or `state`.
    pub state: Option<Vec<String>>,
    /// Action column; default `action` or `actions`.
    pub action: Option<String>,
    pub label_column: String,
    pub history_column: String,
    /// Video timestamp tolerance (LeRobot's tolerance_s).
    pub tolerance_s: f64,
    pub seed: u64,
    pub decisive: Vec<DecisiveRange>,
    pub loader: LoaderConfig,
    #[serde(skip)]
    pub source: Option<(PathBuf, String)>,
}

impl Default for SamplesConfig {
    fn default() -> Self {
        SamplesConfig {
            task: None,
            mode: Mode::Full,
            num_frames: 4,
            keyframe_window: 1,
            padding: Padding::Black,
            text_dropout: 0.0,
            keyframe_dropout: 0.0,
            action_horizon: 50,
            action_pad: ActionPad::RepeatLast,
            video_stride_s: 6.0,
            video_frames: None,
            image_size: [224, 224],
            resize: Resize::Letterbox,
            shift_px: 0,
            cameras: None,
            state: None,
            action: None,
            label_column: "labels".into(),
            history_column: "phase_history".into(),
            tolerance_s: 1e-4,
            seed: 0,
            decisive: Vec::new(),
            loader: LoaderConfig::default(),
            source: None,
        }
    }
}

impl SamplesConfig {
    pub fn load(path: &Path) -> Result<SamplesConfig, RuleError> {
        let text = std::fs::read_to_string(path).map_err(|e| RuleError::io(path, &e))?;
        SamplesConfig::parse(&text, path)
    }

    pub fn parse(text: &str, path: &Path) -> Result<SamplesConfig, RuleError> {
        let mut c: SamplesConfig =
            serde_norway::from_str(text).map_err(|e| yaml_error(path, text, &e))?;
        c.source = Some((path.to_path_buf(), text.to_string()));
        c.check()?;
        Ok(c)
    }

    /// An error at the key path of the config file (or without a position for built configs).
    pub fn error_at(&self, keys: &[&str], message: String) -> RuleError {
        match &self.source {
            Some((p, t)) => RuleError::at(p, t, keys, message),
            None => RuleError {
                path: PathBuf::from("<config>"),
                line: 0,
                column: 0,
                message,
            },
        }
    }

    /// Range and consistency checks that need no dataset.
    pub fn check(&self) -> Result<(), RuleError> {
        if self.num_frames == 0 {
            return Err(self.error_at(&["num_frames"], "num_frames (K) must be >= 1".into()));
        }
        if self.shift_px.saturating_mul(2) >= self.image_size[0].min(self.image_size[1]) {
            return Err(self.error_at(
                &["shift_px"],
                format!(
                    "shift_px {} would move the whole {}x{} image out of view; it must be under half the image size",
                    self.shift_px, self.image_size[0], self.image_size[1]
                ),
            ));
        }
        if self.keyframe_window == 0 {
            return Err(self.error_at(&["keyframe_window"], "keyframe_window must be >= 1".into()));
        }
        for (k, p) in [
            ("text_dropout", self.text_dropout),
            ("keyframe_dropout", self.keyframe_dropout),
        ] {
            if !(0.0..=1.0).contains(&p) {
                return Err(self.error_at(
                    &[k],
                    format!("{k} must be a probability in [0, 1], got {p}"),
                ));
            }
        }
        if self.action_horizon == 0 {
            return Err(self.error_at(&["action_horizon"], "action_horizon must be >= 1".into()));
        }
        if self.video_stride_s.is_nan()
            || self.video_stride_s <= 0.0
            || !self.video_stride_s.is_finite()
        {
            return Err(self.error_at(
                &["video_stride_s"],
                format!("video_stride_s must be > 0, got {}", self.video_stride_s),
            ));
        }
        if self.video_frames == Some(0) {
            return Err(self.error_at(&["video_frames"], "video_frames must be >= 1".into()));
        }
        if self.image_size[0] == 0
            || self.image_size[1] == 0
            || self.image_size[0] > 4096
            || self.image_size[1] > 4096
        {
            return Err(self.error_at(
                &["image_size"],
                format!("image_size {:?} must be within 1..=4096", self.image_size),
            ));
        }
        if self.tolerance_s.is_nan() || self.tolerance_s < 0.0 {
            return Err(self.error_at(&["tolerance_s"], "tolerance_s must be >= 0".into()));
        }
        for (i, d) in self.decisive.iter().enumerate() {
            let idx = i.to_string();
            if d.frames == 0 {
                return Err(self.error_at(
                    &["decisive", idx.as_str(), "frames"],
                    format!("decisive range {i}: frames must be >= 1"),
                ));
            }
            if d.factor.is_nan() || d.factor <= 0.0 || !d.factor.is_finite() {
                return Err(self.error_at(
                    &["decisive", idx.as_str(), "factor"],
                    format!("decisive range {i}: factor must be > 0, got {}", d.factor),
                ));
            }
        }
        if self.loader.batch_size == 0 {
            return Err(self.error_at(
                &["loader", "batch_size"],
                "loader.batch_size must be >= 1".into(),
            ));
        }
        Ok(())
    }

    /// Every decisive range must name an event of the vocabulary (`(name, id)` pairs).
    pub fn check_events(&self, vocabulary: &[(String, i64)], from: &str) -> Result<(), RuleError> {
        for (i, d) in self.decisive.iter().enumerate() {
            if !vocabulary.iter().any(|(n, _)| *n == d.after) {
                let known: Vec<&str> = vocabulary.iter().map(|(n, _)| n.as_str()).collect();
                return Err(self.error_at(
                    &["decisive", i.to_string().as_str(), "after"],
                    format!(
                        "decisive range {i} names unknown event `{}` (events of {from}: {})",
                        d.after,
                        known.join(", ")
                    ),
                ));
            }
        }
        Ok(())
    }

    /// Frames per camera in the configured mode.
    pub fn frames_per_camera(&self) -> usize {
        match self.mode {
            Mode::Full | Mode::KeyframeOnly => self.num_frames,
            Mode::TextOnly | Mode::NoMemory => 1,
            Mode::Video => self.video_frames.unwrap_or(self.num_frames),
        }
    }
}
