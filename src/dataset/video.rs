//! Camera frames from LeRobot mp4 files (AV1 via libdav1d, H.264, anything FFmpeg decodes) as RGB24.
//!
//! Timestamps are absolute seconds inside the file: for v3.0 the caller adds the episode's
//! `from_timestamp` to the row's `timestamp`. A query maps to the frame whose pts is nearest,
//! and fails when that frame is more than `tolerance_s` away (lerobot's rule, `<=` as on HEAD).

//!
//! Decoding is FFmpeg's (the `video` feature, on by default, links libavcodec/libavformat). A
//! build without it (`--no-default-features`, e.g. the GPU benchmark binary, whose machine may
//! lack the FFmpeg libraries) has the same API, and opening a video fails with a message saying
//! so: everything that reads no video (synthetic inputs, safetensors frames) still runs.

use std::path::Path;

use anyhow::{bail, Result};

#[cfg(feature = "video")]
mod ffmpeg;
#[cfg(feature = "video")]
pub use ffmpeg::VideoReader;
#[cfg(not(feature = "video"))]
mod unavailable;
#[cfg(not(feature = "video"))]
pub use unavailable::VideoReader;

/// One decoded frame, packed HWC RGB24 (no row padding).
#[derive(Debug, Clone, PartialEq)]
pub struct RgbFrame {
    pub width: u32,
    pub height: u32,
    pub data: Vec<u8>,
    /// Presentation time of the decoded frame in seconds (not the requested time).
    pub pts_s: f64,
}

#[derive(Debug, Clone, PartialEq)]
pub struct VideoInfo {
    pub width: u32,
    pub height: u32,
    pub fps: f64,
    /// FFmpeg's canonical codec name, as lerobot writes it in info.json ("av1", "h264", ...).
    pub codec: String,
    pub frames: Option<u64>,
    pub duration_s: f64,
}

/// Timing of one decode benchmark run (see [`bench_decode`]).
#[derive(Debug, Clone)]
pub struct DecodeBench {
    pub frames: usize,
    pub sequential_s: f64,
    pub sequential_seeks: u64,
    pub per_frame_seek_s: f64,
    pub per_frame_seeks: u64,
}

impl DecodeBench {
    pub fn sequential_fps(&self) -> f64 {
        self.frames as f64 / self.sequential_s
    }
    pub fn per_frame_seek_fps(&self) -> f64 {
        self.frames as f64 / self.per_frame_seek_s
    }
}

/// Decodes the first `max_frames` frames of `path` twice, to RGB at `size`: once with
/// `frames_at` (sequential) and once with one `frame_at` (seek) per frame. Checks that both
/// give identical pixels.
pub fn bench_decode(
    path: &Path,
    size: Option<(u32, u32)>,
    max_frames: usize,
) -> Result<DecodeBench> {
    let mut r = VideoReader::open(path)?;
    let mut ts = r.read_frame_timestamps()?;
    ts.truncate(max_frames);
    let tol = 1e-4;

    let mut sums = Vec::with_capacity(ts.len());
    let s0 = r.seek_count();
    let t0 = std::time::Instant::now();
    r.frames_at(&ts, tol, size, |_, f| {
        sums.push(checksum(&f.data));
        Ok(())
    })?;
    let sequential_s = t0.elapsed().as_secs_f64();
    let sequential_seeks = r.seek_count() - s0;

    let s0 = r.seek_count();
    let t0 = std::time::Instant::now();
    for (i, &t) in ts.iter().enumerate() {
        let f = r.frame_at(t, tol, size)?;
        if checksum(&f.data) != sums[i] {
            bail!(
                "video file {}: frame {i} differs between sequential and seeking decode",
                path.display()
            );
        }
    }
    let per_frame_seek_s = t0.elapsed().as_secs_f64();
    Ok(DecodeBench {
        frames: ts.len(),
        sequential_s,
        sequential_seeks,
        per_frame_seek_s,
        per_frame_seeks: r.seek_count() - s0,
    })
}

fn checksum(data: &[u8]) -> u64 {
    // FNV-1a: only to compare two decodes of the same frame.
    data.iter().fold(0xcbf29ce484222325u64, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x100000001b3)
    })
}
