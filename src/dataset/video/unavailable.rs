//! [`VideoReader`] in a build without the `video` feature: the same API, and [`VideoReader::open`]
//! fails with a message naming the file and the fix. No value of the type can exist, so the
//! other methods are never reached (`match self.never {}`).

use std::path::Path;

use anyhow::{bail, Result};

use super::{RgbFrame, VideoInfo};

enum Never {}

/// One open video file; in this build none can be opened.
pub struct VideoReader {
    never: Never,
}

impl std::fmt::Debug for VideoReader {
    fn fmt(&self, _: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.never {}
    }
}

impl VideoReader {
    pub fn open(path: &Path) -> Result<Self> {
        bail!(
            "cannot decode video file {}: this unimem was built without video decoding (the \
             `video` feature, which links FFmpeg); rebuild with default features, or give the \
             frames another way (synthetic inputs, safetensors)",
            path.display()
        )
    }

    pub fn info(&self) -> &VideoInfo {
        match self.never {}
    }

    pub fn path(&self) -> &Path {
        match self.never {}
    }

    pub fn keyframe_times(&self) -> &[f64] {
        match self.never {}
    }

    pub fn seek_count(&self) -> u64 {
        match self.never {}
    }

    pub fn frame_at(
        &mut self,
        _ts_s: f64,
        _tolerance_s: f64,
        _size: Option<(u32, u32)>,
    ) -> Result<RgbFrame> {
        match self.never {}
    }

    pub fn frames_at(
        &mut self,
        _ts_s: &[f64],
        _tolerance_s: f64,
        _size: Option<(u32, u32)>,
        _f: impl FnMut(usize, RgbFrame) -> Result<()>,
    ) -> Result<()> {
        match self.never {}
    }

    pub fn read_frame_timestamps(&mut self) -> Result<Vec<f64>> {
        match self.never {}
    }
}
