//! The FFmpeg decoder behind [`super::VideoReader`] (the `video` feature).

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::Once;

use anyhow::{anyhow, bail, Context as _, Result};
use ff::{ffi, format::Pixel, software::scaling, util::frame};
use ffmpeg_next as ff;

use super::{RgbFrame, VideoInfo};

/// A forward jump larger than this (seconds) inside `frames_at` seeks instead of decoding
/// through, when the container index shows a keyframe past the current position.
const SEEK_GAP_S: f64 = 2.0;

struct Decoded {
    pts_s: f64,
    frame: frame::Video,
}

struct Scaler {
    key: (Pixel, u32, u32, u32, u32),
    ctx: scaling::Context,
    out: frame::Video,
}

/// One open video file, its first video stream and a decoder. Not thread-safe; open one per thread.
pub struct VideoReader {
    path: PathBuf,
    ictx: ff::format::context::Input,
    stream_index: usize,
    decoder: ff::decoder::Video,
    tb: f64,
    start_s: f64,
    /// Keyframe timestamps from the container index (seconds, ascending); empty when unknown.
    keyframes_s: Vec<f64>,
    info: VideoInfo,
    scaler: Option<Scaler>,
    /// Decoded frames in pts order: at most the last one at/before the previous query and
    /// the ones after it.
    buf: VecDeque<Decoded>,
    /// `buf[0]` is the first frame of the stream, so nothing earlier exists.
    buf0_is_first: bool,
    /// Decoder state is valid for continuing forward (false before the first seek).
    primed: bool,
    eof_sent: bool,
    drained: bool,
    seeks: u64,
}

// SAFETY: the reader exclusively owns its FFmpeg contexts (format, codec, swscale); none is
// shared, so moving the whole reader to another thread is sound. It is not Sync.
unsafe impl Send for VideoReader {}

impl std::fmt::Debug for VideoReader {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VideoReader")
            .field("path", &self.path)
            .field("info", &self.info)
            .finish_non_exhaustive()
    }
}

fn init_ffmpeg() -> Result<()> {
    static INIT: Once = Once::new();
    let mut res = Ok(());
    INIT.call_once(|| {
        res = ff::init();
        // Our errors carry FFmpeg's message; keep its own logging quiet.
        ff::util::log::set_level(ff::util::log::Level::Fatal);
    });
    res.map_err(|e| anyhow!("FFmpeg init failed: {e}"))
}

fn rational_f64(r: ff::Rational) -> Option<f64> {
    (r.numerator() > 0 && r.denominator() > 0)
        .then(|| r.numerator() as f64 / r.denominator() as f64)
}

impl VideoReader {
    pub fn open(path: &Path) -> Result<Self> {
        let disp = path.display();
        init_ffmpeg()?;
        let file_len = std::fs::metadata(path)
            .with_context(|| format!("video file {disp}: cannot stat (missing?)"))?
            .len();
        if file_len == 0 {
            bail!("video file {disp}: empty file");
        }
        let ictx = ff::format::input(path).map_err(|e| {
            anyhow!("video file {disp}: cannot open container: {e} (truncated or not a video?)")
        })?;
        let stream = ictx
            .streams()
            .best(ff::media::Type::Video)
            .ok_or_else(|| anyhow!("video file {disp}: no video stream"))?;
        let stream_index = stream.index();
        let tb = rational_f64(stream.time_base())
            .ok_or_else(|| anyhow!("video file {disp}: invalid stream time base"))?;
        let start_s = match stream.start_time() {
            ffi::AV_NOPTS_VALUE => 0.0,
            s => s as f64 * tb,
        };
        let params = stream.parameters();
        let codec_name = params.id().name().to_string();
        let fps = rational_f64(stream.avg_frame_rate())
            .or_else(|| rational_f64(stream.rate()))
            .unwrap_or(0.0);
        let frames = (stream.frames() > 0).then(|| stream.frames() as u64);
        let duration_s = if stream.duration() > 0 {
            stream.duration() as f64 * tb
        } else if ictx.duration() > 0 {
            ictx.duration() as f64 / ffi::AV_TIME_BASE as f64
        } else {
            0.0
        };

        // Container index: keyframe times, and where the last sample ends (truncation check).
        let mut keyframes_s = Vec::new();
        let mut data_end: i64 = 0;
        unsafe {
            let st = *(*ictx.as_ptr()).streams.add(stream_index);
            let n = ffi::avformat_index_get_entries_count(st);
            for i in 0..n {
                let e = ffi::avformat_index_get_entry(st, i);
                if e.is_null() {
                    continue;
                }
                let e = &*e;
                if e.pos >= 0 {
                    data_end = data_end.max(e.pos + e.size() as i64);
                }
                if e.flags() as i32 & ffi::AVINDEX_KEYFRAME != 0 {
                    keyframes_s.push(e.timestamp as f64 * tb);
                }
            }
        }
        if data_end as u64 > file_len {
            bail!(
                "video file {disp}: truncated: the index says samples reach byte {data_end} but the file has {file_len} bytes"
            );
        }
        keyframes_s.sort_by(f64::total_cmp);

        let ctx = ff::codec::context::Context::from_parameters(params)
            .with_context(|| format!("video file {disp}: bad codec parameters"))?;
        // `.video()` lets FFmpeg pick the decoder (libdav1d for AV1; the native av1 one needs hwaccel).
        let decoder = ctx.decoder().video().map_err(|e| {
            anyhow!("video file {disp}: no usable decoder for codec '{codec_name}': {e}")
        })?;
        let (width, height) = (decoder.width(), decoder.height());
        if width == 0 || height == 0 {
            bail!("video file {disp}: stream reports size {width}x{height}");
        }
        let info = VideoInfo {
            width,
            height,
            fps,
            codec: codec_name,
            frames,
            duration_s,
        };
        Ok(VideoReader {
            path: path.to_path_buf(),
            ictx,
            stream_index,
            decoder,
            tb,
            start_s,
            keyframes_s,
            info,
            scaler: None,
            buf: VecDeque::new(),
            buf0_is_first: false,
            primed: false,
            eof_sent: false,
            drained: false,
            seeks: 0,
        })
    }

    pub fn info(&self) -> &VideoInfo {
        &self.info
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Keyframe timestamps from the container index (seconds, ascending); empty when unknown.
    pub fn keyframe_times(&self) -> &[f64] {
        &self.keyframes_s
    }

    /// Number of container seeks done so far (for checking that sequential reads stay sequential).
    pub fn seek_count(&self) -> u64 {
        self.seeks
    }

    /// Random access: always seeks, then decodes up to the frame nearest `ts_s`.
    /// For many frames in time order use [`VideoReader::frames_at`], which decodes sequentially.
    pub fn frame_at(
        &mut self,
        ts_s: f64,
        tolerance_s: f64,
        size: Option<(u32, u32)>,
    ) -> Result<RgbFrame> {
        check_ts(&self.path, ts_s, tolerance_s)?;
        let res = self
            .seek_to(ts_s)
            .and_then(|()| self.nearest_rgb(ts_s, tolerance_s, size));
        if res.is_err() {
            self.primed = false;
        }
        res
    }

    /// Frames for ascending `ts_s`, decoded in one forward pass: at most one seek to the first
    /// timestamp (none when the previous call left the decoder just before it), then more only
    /// across forward gaps over `SEEK_GAP_S` that skip a keyframe.
    /// `f(i, frame)` gets the frame for `ts_s[i]`; an error from `f` stops the pass.
    pub fn frames_at(
        &mut self,
        ts_s: &[f64],
        tolerance_s: f64,
        size: Option<(u32, u32)>,
        mut f: impl FnMut(usize, RgbFrame) -> Result<()>,
    ) -> Result<()> {
        for (i, &t) in ts_s.iter().enumerate() {
            check_ts(&self.path, t, tolerance_s)?;
            if i > 0 && t < ts_s[i - 1] {
                bail!(
                    "video file {}: frames_at needs ascending timestamps, but [{}]={} < [{}]={}",
                    self.path.display(),
                    i,
                    t,
                    i - 1,
                    ts_s[i - 1]
                );
            }
        }
        // Decoder state carries over from the previous call, so consecutive episodes of one
        // v3.0 file decode on without a new seek.
        let res = (|| {
            for (i, &t) in ts_s.iter().enumerate() {
                if self.needs_seek(t) {
                    self.seek_to(t)?;
                }
                let frame = self.nearest_rgb(t, tolerance_s, size)?;
                f(i, frame).with_context(|| {
                    format!("video file {}: callback for t={t}", self.path.display())
                })?;
            }
            Ok(())
        })();
        if res.is_err() {
            self.primed = false; // a failed decode may leave the decoder mid-stream
        }
        res
    }

    /// Pts (seconds, ascending) of every packet of the video stream, read from the demuxer
    /// without decoding.
    pub fn read_frame_timestamps(&mut self) -> Result<Vec<f64>> {
        self.seek_raw(self.start_s - 1.0)?;
        self.primed = false;
        let mut out = Vec::new();
        let mut packet = ff::Packet::empty();
        loop {
            match packet.read(&mut self.ictx) {
                Ok(()) => {}
                Err(ff::Error::Eof) => break,
                Err(e) => bail!(
                    "video file {}: read error after {} packets: {e}",
                    self.path.display(),
                    out.len()
                ),
            }
            if packet.stream() != self.stream_index {
                continue;
            }
            let pts = packet.pts().or(packet.dts()).ok_or_else(|| {
                anyhow!(
                    "video file {}: packet {} has no pts/dts",
                    self.path.display(),
                    out.len()
                )
            })?;
            out.push(pts as f64 * self.tb);
        }
        out.sort_by(f64::total_cmp);
        Ok(out)
    }

    fn needs_seek(&self, t: f64) -> bool {
        if !self.primed {
            return true;
        }
        match self.buf.front() {
            None => !(self.drained),
            // An earlier frame could be nearer, but it was dropped (or never decoded).
            Some(front) if t < front.pts_s && !self.buf0_is_first => true,
            _ => {
                let last = self
                    .buf
                    .back()
                    .map(|d| d.pts_s)
                    .unwrap_or(f64::NEG_INFINITY);
                if self.drained || t - last <= SEEK_GAP_S {
                    return false;
                }
                // Seek only if a keyframe lies past what is decoded; else the seek would go back.
                // Without an index, trust the gap.
                if self.keyframes_s.is_empty() {
                    return true;
                }
                let k = self.keyframes_s.partition_point(|&k| k <= t);
                k > 0 && self.keyframes_s[k - 1] > last
            }
        }
    }

    fn seek_raw(&mut self, target_s: f64) -> Result<()> {
        let us = (target_s * ffi::AV_TIME_BASE as f64).floor();
        let us = us.clamp(-(1i64 << 52) as f64, (1i64 << 52) as f64) as i64;
        self.ictx.seek(us, ..us).map_err(|e| {
            anyhow!(
                "video file {}: seek to {target_s:.6}s failed: {e}",
                self.path.display()
            )
        })?;
        self.decoder.flush();
        self.buf.clear();
        self.buf0_is_first = false;
        self.eof_sent = false;
        self.drained = false;
        self.seeks += 1;
        Ok(())
    }

    /// Positions the decoder so that its first frame is at/before `t`, or is the stream's first.
    fn seek_to(&mut self, t: f64) -> Result<()> {
        // mp4 seeks by dts; with reordering the landed keyframe's pts can exceed t, so back off.
        let mut margin = 0.0;
        loop {
            let target = t - margin;
            let at_start = target < self.start_s;
            self.seek_raw(if at_start { self.start_s - 1.0 } else { target })?;
            self.primed = true;
            match self.pull()? {
                None if at_start => bail!(
                    "video file {}: no frame decodes after seeking to the start (truncated or corrupt?)",
                    self.path.display()
                ),
                // Landed past the last keyframe's data (inexact seekers, e.g. MPEG-TS): back off.
                None => {}
                Some(d) => {
                    let ok = d.pts_s <= t || at_start;
                    self.buf.push_back(d);
                    if ok {
                        self.buf0_is_first = at_start;
                        return Ok(());
                    }
                }
            }
            margin = if margin == 0.0 { 1.0 } else { margin * 2.0 };
        }
    }

    /// Next decoded frame in presentation order, or None at end of stream.
    fn pull(&mut self) -> Result<Option<Decoded>> {
        let mut frame = frame::Video::empty();
        loop {
            match self.decoder.receive_frame(&mut frame) {
                Ok(()) => {
                    let pts = frame.timestamp().or(frame.pts()).ok_or_else(|| {
                        anyhow!(
                            "video file {}: decoded frame has no timestamp",
                            self.path.display()
                        )
                    })?;
                    return Ok(Some(Decoded {
                        pts_s: pts as f64 * self.tb,
                        frame,
                    }));
                }
                Err(ff::Error::Eof) => {
                    self.drained = true;
                    return Ok(None);
                }
                Err(ff::Error::Other { errno }) if errno == ff::util::error::EAGAIN => {}
                Err(e) => bail!("video file {}: decode error: {e}", self.path.display()),
            }
            if self.eof_sent {
                // Decoder wants input after EOF: treat as drained.
                self.drained = true;
                return Ok(None);
            }
            let mut packet = ff::Packet::empty();
            match packet.read(&mut self.ictx) {
                Ok(()) => {
                    if packet.stream() == self.stream_index {
                        self.decoder.send_packet(&packet).map_err(|e| {
                            anyhow!(
                                "video file {}: decoder rejected packet at pts {:?}: {e}",
                                self.path.display(),
                                packet.pts()
                            )
                        })?;
                    }
                }
                Err(ff::Error::Eof) => {
                    self.decoder.send_eof().map_err(|e| {
                        anyhow!("video file {}: flushing decoder: {e}", self.path.display())
                    })?;
                    self.eof_sent = true;
                }
                Err(e) => bail!("video file {}: read error: {e}", self.path.display()),
            }
        }
    }

    /// Decodes forward until the frames around `t` are buffered, then converts the nearest.
    fn nearest_rgb(
        &mut self,
        t: f64,
        tolerance_s: f64,
        size: Option<(u32, u32)>,
    ) -> Result<RgbFrame> {
        while self.buf.back().is_none_or(|d| d.pts_s <= t) && !self.drained {
            match self.pull()? {
                Some(d) => {
                    if let Some(b) = self.buf.back() {
                        if d.pts_s <= b.pts_s {
                            bail!(
                                "video file {}: frame pts not increasing ({} after {})",
                                self.path.display(),
                                d.pts_s,
                                b.pts_s
                            );
                        }
                    }
                    self.buf.push_back(d);
                }
                None => break,
            }
            while self.buf.len() >= 2 && self.buf[1].pts_s <= t {
                self.buf.pop_front();
                self.buf0_is_first = false;
            }
        }
        while self.buf.len() >= 2 && self.buf[1].pts_s <= t {
            self.buf.pop_front();
            self.buf0_is_first = false;
        }
        let best = match (self.buf.front(), self.buf.get(1)) {
            (None, _) => bail!("video file {}: no decodable frames", self.path.display()),
            (Some(a), Some(b)) if (b.pts_s - t).abs() < (a.pts_s - t).abs() => b,
            (Some(a), _) => a,
        };
        let dist = (best.pts_s - t).abs();
        if dist > tolerance_s {
            bail!(
                "video file {}: no frame within tolerance_s={tolerance_s} of t={t:.6}s: nearest frame is at {:.6}s ({dist:.6}s away)",
                self.path.display(),
                best.pts_s
            );
        }
        let (w, h) = size.unwrap_or((self.info.width, self.info.height));
        if w == 0 || h == 0 {
            bail!(
                "video file {}: requested size {w}x{h} is empty",
                self.path.display()
            );
        }
        to_rgb(&mut self.scaler, &best.frame, best.pts_s, w, h).with_context(|| {
            format!(
                "video file {}: converting frame at {:.6}s to RGB",
                self.path.display(),
                best.pts_s
            )
        })
    }
}

fn check_ts(path: &Path, t: f64, tol: f64) -> Result<()> {
    if !t.is_finite() || !tol.is_finite() || tol < 0.0 {
        bail!(
            "video file {}: bad query t={t}, tolerance_s={tol}",
            path.display()
        );
    }
    Ok(())
}

fn to_rgb(
    cache: &mut Option<Scaler>,
    src: &frame::Video,
    pts_s: f64,
    w: u32,
    h: u32,
) -> Result<RgbFrame> {
    let key = (src.format(), src.width(), src.height(), w, h);
    if cache.as_ref().is_none_or(|s| s.key != key) {
        let ctx = scaling::Context::get(
            key.0,
            key.1,
            key.2,
            Pixel::RGB24,
            w,
            h,
            scaling::Flags::BILINEAR,
        )
        .map_err(|e| {
            anyhow!(
                "swscale {:?} {}x{} -> rgb24 {w}x{h}: {e}",
                key.0,
                key.1,
                key.2
            )
        })?;
        *cache = Some(Scaler {
            key,
            ctx,
            out: frame::Video::new(Pixel::RGB24, w, h),
        });
    }
    let s = cache.as_mut().expect("scaler set above");
    s.ctx
        .run(src, &mut s.out)
        .map_err(|e| anyhow!("swscale run: {e}"))?;
    let stride = s.out.stride(0);
    let row = w as usize * 3;
    let plane = s.out.data(0);
    let mut data = Vec::with_capacity(row * h as usize);
    for y in 0..h as usize {
        data.extend_from_slice(&plane[y * stride..y * stride + row]);
    }
    Ok(RgbFrame {
        width: w,
        height: h,
        data,
        pts_s,
    })
}
