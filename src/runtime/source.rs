//! Where camera frames come from. `FrameSource` is the whole interface a camera backend needs;
//! `ReplaySource` plays a LeRobot episode's cameras, videos or images (and its recorded state and task) for tests,
//! dry runs and the simulator. A V4L2/RealSense backend would implement the same trait.

use std::path::Path;

use anyhow::{bail, ensure, Context, Result};

use super::image::Frame;
use crate::dataset::video::VideoReader;
use crate::dataset::Dataset;

/// Cameras, in the policy's camera order.
pub trait FrameSource: Send {
    /// Camera names (dataset feature keys), in order.
    fn cameras(&self) -> Vec<String>;
    /// The frames of control tick `tick` (a live camera ignores `tick` and returns the newest).
    fn grab(&mut self, tick: usize) -> Result<Vec<Frame>>;
}

/// A recorded episode, decoded up front (frames are small; episodes are short).
pub struct ReplaySource {
    pub cameras: Vec<String>,
    /// `[frame][camera]`.
    pub frames: Vec<Vec<Frame>>,
    /// The recorded `observation.state` per frame (for dry runs without a robot).
    pub states: Vec<Vec<f32>>,
    pub task: String,
    pub fps: f64,
}

impl ReplaySource {
    /// Episode `episode` of `root`; `cameras` = feature keys in policy order (default: all videos).
    pub fn open(root: &Path, episode: usize, cameras: Option<&[String]>) -> Result<ReplaySource> {
        let ds = Dataset::open(root)?;
        let info = &ds.meta.info;
        let cams: Vec<String> = match cameras {
            Some(c) => c.to_vec(),
            None => info.camera_keys(),
        };
        ensure!(!cams.is_empty(), "{}: no cameras to replay", root.display());
        let em = ds
            .episode_meta(episode)
            .with_context(|| format!("{}: episode {episode}", root.display()))?
            .clone();
        let ep = ds.read_episode_columns(episode, Some(&["observation.state", "timestamp"]))?;
        let (sd, sv) = ep
            .numeric("observation.state")
            .with_context(|| format!("{}: episode {episode}: observation.state", root.display()))?;
        let n = ep.len();
        let ts = ep
            .numeric("timestamp")
            .map(|(_, v)| v)
            .unwrap_or_else(|_| (0..n).map(|f| f as f64 / info.fps).collect());
        let states = sv
            .chunks(sd.max(1))
            .map(|r| r.iter().map(|&x| x as f32).collect())
            .collect();
        let mut frames: Vec<Vec<Frame>> = (0..n).map(|_| Vec::with_capacity(cams.len())).collect();
        for c in &cams {
            if info.feature(c).is_some_and(|f| f.is_image()) {
                // PNG frames in the episode's parquet (lerobot's use_videos=False)
                let col = ds.read_episode_columns(episode, Some(&[c.as_str()]))?;
                for (i, f) in frames.iter_mut().enumerate() {
                    let (width, height, data) = col.image_rgb(c, i).with_context(|| {
                        format!("{}: camera {c:?} of episode {episode}", root.display())
                    })?;
                    f.push(Frame {
                        width,
                        height,
                        data,
                    });
                }
                continue;
            }
            let seg = em.videos.get(c).with_context(|| {
                format!(
                    "{}: episode {episode} has no video for camera {c:?} (cameras: {:?})",
                    root.display(),
                    em.videos.keys().collect::<Vec<_>>()
                )
            })?;
            let path = root.join(&seg.path);
            let mut r = VideoReader::open(&path)?;
            let abs: Vec<f64> = ts.iter().map(|t| seg.from_timestamp + t).collect();
            r.frames_at(&abs, 1.0 / info.fps / 2.0, None, |i, f| {
                frames[i].push(Frame {
                    width: f.width,
                    height: f.height,
                    data: f.data,
                });
                Ok(())
            })
            .with_context(|| {
                format!(
                    "{}: decoding camera {c:?} of episode {episode}",
                    path.display()
                )
            })?;
        }
        if frames.iter().any(|f| f.len() != cams.len()) {
            bail!(
                "{}: episode {episode}: some frames did not decode",
                root.display()
            );
        }
        let task = em.tasks.first().cloned().unwrap_or_default();
        Ok(ReplaySource {
            cameras: cams,
            frames,
            states,
            task,
            fps: info.fps,
        })
    }

    pub fn len(&self) -> usize {
        self.frames.len()
    }

    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }
}

impl FrameSource for ReplaySource {
    fn cameras(&self) -> Vec<String> {
        self.cameras.clone()
    }

    fn grab(&mut self, tick: usize) -> Result<Vec<Frame>> {
        ensure!(!self.frames.is_empty(), "the replay episode has no frames");
        Ok(self.frames[tick.min(self.frames.len() - 1)].clone())
    }
}
