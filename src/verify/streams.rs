//! One `log_*` function per stream of an episode. Entity layout under `/episode_NNNNNN/`:
//! `cameras/<key>` (+ `/keyframe`), `signals`, `raw`, `labels/{event_id,phase,
//! detections,windows}`, `history`, `rules/<step>`, `log/{events,history,warnings,rules}`.

use std::collections::HashMap;
use std::path::PathBuf;

use anyhow::{anyhow, Context as _, Result};
use rerun::{EntityPath, EntityPathPart, RecordingStream, TimeColumn};

use super::EpisodeView;
use crate::dataset::video::VideoReader;
use crate::dataset::{Dataset, Episode};
use crate::label::{Diagnostics, Signals};

/// Codecs the Rerun 0.36 viewer plays from an mp4 asset (AV1 built in, the others through
/// FFmpeg or the browser); anything else falls back to decoded frames.
pub const VIEWER_CODECS: &[&str] = &["av1", "h264", "hevc", "h265", "vp9"];

/// Columns that are indices, not signals.
const INDEX_COLUMNS: &[&str] = &[
    "timestamp",
    "frame_index",
    "episode_index",
    "index",
    "task_index",
];

pub struct Context<'a> {
    pub ds: &'a Dataset,
    pub rec: &'a RecordingStream,
    /// shared mp4 (v3.0) already logged: path → (entity, frame pts in ns from the first frame)
    assets: HashMap<PathBuf, (EntityPath, Vec<i64>)>,
    users: HashMap<PathBuf, usize>,
    pub video_bytes: u64,
}

impl<'a> Context<'a> {
    pub fn new(ds: &'a Dataset, rec: &'a RecordingStream) -> Self {
        Context {
            ds,
            rec,
            assets: HashMap::new(),
            users: super::video_users(ds),
            video_bytes: 0,
        }
    }
}

/// The two timelines of an episode.
pub struct Times {
    pub frame_index: Vec<i64>,
    pub timestamp: Vec<f64>,
}

impl Times {
    pub fn of(ep: &Episode, fps: f64) -> Result<Times> {
        let n = ep.len();
        let timestamp = if ep.batch.column_by_name("timestamp").is_some() {
            ep.numeric("timestamp")?.1
        } else {
            (0..n).map(|i| i as f64 / fps).collect()
        };
        Ok(Times {
            frame_index: (0..n as i64).collect(),
            timestamp,
        })
    }
    pub fn columns(&self) -> [TimeColumn; 2] {
        self.columns_at(&(0..self.frame_index.len()).collect::<Vec<_>>())
    }
    pub fn columns_at(&self, rows: &[usize]) -> [TimeColumn; 2] {
        [
            TimeColumn::new_sequence("frame_index", rows.iter().map(|&r| self.frame_index[r])),
            TimeColumn::new_duration_secs("timestamp", rows.iter().map(|&r| self.timestamp[r])),
        ]
    }
    pub fn set(&self, rec: &RecordingStream, row: usize) {
        rec.set_time_sequence("frame_index", self.frame_index[row]);
        rec.set_duration_secs("timestamp", self.timestamp[row]);
    }
    pub fn len(&self) -> usize {
        self.frame_index.len()
    }
    pub fn is_empty(&self) -> bool {
        self.frame_index.is_empty()
    }
}

pub fn episode_prefix(index: i64) -> EntityPath {
    EntityPath::new(vec![EntityPathPart::new(format!("episode_{index:06}"))])
}

/// `prefix/a/b/…`, each part taken literally (dots, brackets and spaces are escaped).
pub fn child(prefix: &EntityPath, parts: &[&str]) -> EntityPath {
    let mut v: Vec<EntityPathPart> = prefix.iter().cloned().collect();
    v.extend(
        parts
            .iter()
            .filter(|p| !p.is_empty())
            .map(|p| EntityPathPart::new(*p)),
    );
    EntityPath::new(v)
}

fn send_series(
    ctx: &Context,
    path: &EntityPath,
    times: &Times,
    rows: &[usize],
    dim: usize,
    values: &[f64],
    names: Vec<String>,
) -> Result<()> {
    ctx.rec
        .log_static(path.clone(), &rerun::SeriesLines::new().with_names(names))?;
    ctx.rec.send_columns(
        path.clone(),
        times.columns_at(rows),
        rerun::Scalars::update_fields()
            .with_scalars(values.iter().copied())
            .columns(std::iter::repeat_n(dim, rows.len()))?,
    )?;
    Ok(())
}

/// The frames a piecewise-constant series needs so that the viewer's straight lines between
/// points redraw it exactly: the ends, and both sides of every change (NaN runs stay gaps).
pub fn knots(cols: &[&[f64]], n: usize) -> Vec<usize> {
    let same = |a: f64, b: f64| a.to_bits() == b.to_bits() || a == b;
    let changes = |f: usize| cols.iter().any(|c| !same(c[f], c[f - 1]));
    (0..n)
        .filter(|&f| f == 0 || f + 1 == n || changes(f) || changes(f + 1))
        .collect()
}

/// Raw state/action: every numeric feature but the index columns, one line per dimension named
/// `feature/name` from info.json, all in one entity (see [`send_group`] for why).
pub fn log_raw(
    ctx: &Context,
    prefix: &EntityPath,
    ep: &Episode,
    times: &Times,
    skip: &[&str],
) -> Result<()> {
    let mut cols: Vec<(String, Vec<f64>)> = Vec::new();
    for f in &ctx.ds.meta.info.features {
        if !f.is_numeric()
            || INDEX_COLUMNS.contains(&f.name.as_str())
            || skip.contains(&f.name.as_str())
        {
            continue;
        }
        if ep.batch.column_by_name(&f.name).is_none() {
            continue;
        }
        let (dim, values) = ep.numeric(&f.name)?;
        let names = match f.dim_names() {
            Some(n) if n.len() == dim => n.into_iter().map(|d| format!("{}/{d}", f.name)).collect(),
            _ if dim == 1 => vec![f.name.clone()],
            _ => (0..dim)
                .map(|k| format!("{}[{k}]", f.name))
                .collect::<Vec<_>>(),
        };
        for (k, name) in names.into_iter().enumerate() {
            cols.push((name, values.iter().skip(k).step_by(dim).copied().collect()));
        }
    }
    let cols: Vec<(String, &[f64])> = cols
        .iter()
        .map(|(a, b)| (a.clone(), b.as_slice()))
        .collect();
    send_group(ctx, &child(prefix, &["raw"]), times, &cols)
}

/// Several same-length series as one multi-line entity: one row id and time per frame instead of
/// one per series, which keeps the .rrd close to the payload. Only the [`knots`] are sent, so
/// flat stretches (flags, constants, limits) cost two points, not one per frame.
fn send_group(
    ctx: &Context,
    path: &EntityPath,
    times: &Times,
    cols: &[(String, &[f64])],
) -> Result<()> {
    let n = times.len();
    let cols: Vec<&(String, &[f64])> = cols.iter().filter(|(_, v)| v.len() == n).collect();
    if cols.is_empty() {
        return Ok(());
    }
    let rows = knots(&cols.iter().map(|(_, v)| *v).collect::<Vec<_>>(), n);
    let mut flat = Vec::with_capacity(rows.len() * cols.len());
    for &f in &rows {
        flat.extend(cols.iter().map(|(_, v)| v[f]));
    }
    send_series(
        ctx,
        path,
        times,
        &rows,
        cols.len(),
        &flat,
        cols.iter().map(|(name, _)| name.clone()).collect(),
    )
}

/// Every signal the labeler defines, one line each named `name [unit]`, in one entity.
pub fn log_signals(ctx: &Context, prefix: &EntityPath, sig: &Signals, times: &Times) -> Result<()> {
    let cols: Vec<(String, &[f64])> = sig
        .map
        .iter()
        .map(|(name, v)| {
            (
                format!(
                    "{name} [{}]",
                    sig.units.get(name).map(String::as_str).unwrap_or("raw")
                ),
                v.as_slice(),
            )
        })
        .collect();
    send_group(ctx, &child(prefix, &["signals"]), times, &cols)
}

/// The event id per frame (-1 = none), the spans as a state lane (StateTimeline view) and, per
/// event, a thick line over its windows (NaN elsewhere) that sits with the signals, plus a point
/// per detection.
pub fn log_labels(
    ctx: &Context,
    prefix: &EntityPath,
    view: &EpisodeView,
    times: &Times,
) -> Result<()> {
    let n = times.len().min(view.labels.len());
    let ids: Vec<f64> = view.labels[..n].iter().map(|&v| v as f64).collect();
    send_group(
        ctx,
        &child(prefix, &["labels", "event_id"]),
        times,
        &[("event id (-1 = none)".to_string(), ids.as_slice())],
    )?;

    let names = super::id_names(view);
    let name_of = |id: i64| {
        names
            .get(&id)
            .cloned()
            .unwrap_or_else(|| format!("id {id}"))
    };
    let phase = child(prefix, &["labels", "phase"]);
    let mut prev: Option<i64> = None;
    for (f, &id) in view.labels[..n].iter().enumerate() {
        if prev == Some(id) {
            continue;
        }
        prev = Some(id);
        times.set(ctx.rec, f);
        // A null state (documented as a gap) fails `rerun rrd verify` 0.36.3, so "no event" is a lane value.
        let state = if id >= 0 {
            name_of(id)
        } else {
            "(none)".to_string()
        };
        ctx.rec
            .log(phase.clone(), &rerun::StateChange::single(state))?;
    }

    let mut by_event: std::collections::BTreeMap<&str, Vec<f64>> = Default::default();
    for e in &view.events {
        let v = by_event
            .entry(e.event.as_str())
            .or_insert_with(|| vec![f64::NAN; n]);
        if let (Some(a), Some(b)) = (e.window_start, e.window_end) {
            for x in v.iter_mut().take(b.min(n.saturating_sub(1)) + 1).skip(a) {
                *x = e.id as f64;
            }
        }
    }
    if !by_event.is_empty() {
        let p = child(prefix, &["labels", "windows"]);
        let cols: Vec<(String, &[f64])> = by_event
            .iter()
            .map(|(ev, v)| (format!("{ev} window"), v.as_slice()))
            .collect();
        send_group(ctx, &p, times, &cols)?;
        ctx.rec.log_static(
            p,
            &rerun::SeriesLines::new()
                .with_names(cols.iter().map(|c| c.0.clone()))
                .with_widths(vec![6.0f32; cols.len()]),
        )?;
    }

    let det: Vec<usize> = view
        .events
        .iter()
        .map(|e| e.trigger)
        .filter(|&t| t < n)
        .collect();
    if !det.is_empty() {
        let p = child(prefix, &["labels", "detections"]);
        ctx.rec.log_static(
            p.clone(),
            &rerun::SeriesPoints::new()
                .with_names(["detection"])
                .with_marker_sizes([6.0f32]),
        )?;
        let vals: Vec<f64> = view
            .events
            .iter()
            .filter(|e| e.trigger < n)
            .map(|e| e.id as f64)
            .collect();
        ctx.rec.send_columns(
            p,
            times.columns_at(&det),
            rerun::Scalars::update_fields()
                .with_scalars(vals)
                .columns_of_unit_batches()?,
        )?;
    }
    Ok(())
}

/// The text of one detection, e.g. "scooped beans @ 312 (window 307–332)".
pub fn event_text(e: &super::StoredEvent) -> String {
    let what = if e.phrase.is_empty() {
        e.event.as_str()
    } else {
        e.phrase.as_str()
    };
    match (e.window_start, e.window_end) {
        (Some(a), Some(b)) => format!("{what} @ {} (window {a}–{b})", e.trigger),
        _ => format!("{what} @ {} (window clamped away)", e.trigger),
    }
}

/// One INFO text entry per detection, at its trigger frame.
pub fn log_events(
    ctx: &Context,
    prefix: &EntityPath,
    view: &EpisodeView,
    times: &Times,
) -> Result<()> {
    let p = child(prefix, &["log", "events"]);
    for e in &view.events {
        times.set(ctx.rec, e.trigger.min(times.len().saturating_sub(1)));
        ctx.rec.log(
            p.clone(),
            &rerun::TextLog::new(event_text(e)).with_level(rerun::TextLogLevel::INFO),
        )?;
    }
    Ok(())
}

/// The History string: a text entry where it changes, and a text document that always shows
/// the current one.
pub fn log_history(
    ctx: &Context,
    prefix: &EntityPath,
    view: &EpisodeView,
    times: &Times,
) -> Result<()> {
    let log = child(prefix, &["log", "history"]);
    let doc = child(prefix, &["history"]);
    let mut prev: Option<&str> = None;
    for (f, h) in view.history.iter().enumerate().take(times.len()) {
        if prev == Some(h.as_str()) {
            continue;
        }
        prev = Some(h);
        times.set(ctx.rec, f);
        ctx.rec.log(
            log.clone(),
            &rerun::TextLog::new(h.clone()).with_level(rerun::TextLogLevel::INFO),
        )?;
        ctx.rec
            .log(doc.clone(), &rerun::TextDocument::new(h.clone()))?;
    }
    Ok(())
}

/// Missing events and warnings: WARN entries at frame 0 of the episode.
pub fn log_warnings(
    ctx: &Context,
    prefix: &EntityPath,
    warnings: &[String],
    times: &Times,
) -> Result<()> {
    if times.is_empty() {
        return Ok(());
    }
    let p = child(prefix, &["log", "warnings"]);
    times.set(ctx.rec, 0);
    for w in warnings {
        ctx.rec.log(
            p.clone(),
            &rerun::TextLog::new(w.clone()).with_level(rerun::TextLogLevel::WARN),
        )?;
    }
    Ok(())
}

/// The rules' intermediate quantities: per-frame series as lines, scalar values (limits,
/// levels) as constant lines, frames/lists/groups as DEBUG text at the frames they name.
pub fn log_diagnostics(
    ctx: &Context,
    prefix: &EntityPath,
    d: &Diagnostics,
    times: &Times,
) -> Result<()> {
    let n = times.len();
    let split = |name: &str| -> (String, String) {
        match name.split_once('.') {
            Some((a, b)) => (a.to_string(), b.to_string()),
            None => (name.to_string(), "value".to_string()),
        }
    };
    // One entity per step: its per-frame series, then its scalar values as constant lines.
    let mut steps: std::collections::BTreeMap<String, Vec<(String, Vec<f64>)>> = Default::default();
    for (name, vals) in &d.series {
        steps
            .entry(split(name).0)
            .or_default()
            .push((name.clone(), vals.clone()));
    }
    for (name, v) in &d.values {
        if let Some(v) = v.filter(|v| v.is_finite()) {
            steps
                .entry(split(name).0)
                .or_default()
                .push((format!("{name} = {v}"), vec![v; n]));
        }
    }
    for (step, cols) in &steps {
        let cols: Vec<(String, &[f64])> = cols
            .iter()
            .map(|(a, b)| (a.clone(), b.as_slice()))
            .collect();
        send_group(ctx, &child(prefix, &["rules", step]), times, &cols)?;
    }
    let p = child(prefix, &["log", "rules"]);
    for (name, f) in &d.frames {
        let at = f.unwrap_or(0).min(n.saturating_sub(1));
        times.set(ctx.rec, at);
        let text = match f {
            Some(f) => format!("{name} = frame {f}"),
            None => format!("{name} = none"),
        };
        ctx.rec.log(
            p.clone(),
            &rerun::TextLog::new(text).with_level(rerun::TextLogLevel::DEBUG),
        )?;
    }
    if n > 0 {
        times.set(ctx.rec, 0);
        for (name, l) in &d.lists {
            ctx.rec.log(
                p.clone(),
                &rerun::TextLog::new(format!("{name} = frames {l:?}"))
                    .with_level(rerun::TextLogLevel::DEBUG),
            )?;
        }
        for (name, g) in &d.groups {
            let s: Vec<String> = g.iter().map(|[a, b]| format!("{a}–{b}")).collect();
            ctx.rec.log(
                p.clone(),
                &rerun::TextLog::new(format!("{name} = groups [{}]", s.join(", ")))
                    .with_level(rerun::TextLogLevel::DEBUG),
            )?;
        }
    }
    Ok(())
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CameraKind {
    /// mp4 asset + frame references
    Video,
    /// decoded frames (codec the viewer cannot play, or --decode-frames)
    Decoded,
    /// image-dtype feature (PNG per frame)
    Stored,
}

#[derive(Clone, Debug)]
pub struct Camera {
    pub key: String,
    pub entity: EntityPath,
    pub kind: CameraKind,
    pub width: u32,
    pub height: u32,
}

/// Cameras of one episode. Video features become a Rerun video asset (logged once per mp4
/// file: a v3.0 file shared by several episodes lives under `/videos/…` and the episodes'
/// frame references point at it) and one frame reference per row at `from_timestamp +
/// timestamp`. A missing file is a warning; the recording goes on without that camera.
pub fn log_cameras(
    ctx: &mut Context,
    prefix: &EntityPath,
    ep: &Episode,
    times: &Times,
    decode: bool,
    warnings: &mut Vec<String>,
) -> Result<Vec<Camera>> {
    let mut out = Vec::new();
    let fps = ctx.ds.meta.info.fps;
    for f in ctx.ds.meta.info.features.clone() {
        if !f.is_camera() {
            continue;
        }
        let entity = child(prefix, &["cameras", &f.name]);
        let (h, w) = (
            f.shape.first().copied().unwrap_or(0) as u32,
            f.shape.get(1).copied().unwrap_or(0) as u32,
        );
        if f.is_image() {
            for row in 0..times.len() {
                let png = ep.image_png(&f.name, row)?;
                times.set(ctx.rec, row);
                ctx.rec.log(
                    entity.clone(),
                    &rerun::EncodedImage::from_file_contents(png.to_vec()),
                )?;
            }
            out.push(Camera {
                key: f.name.clone(),
                entity,
                kind: CameraKind::Stored,
                width: w,
                height: h,
            });
            continue;
        }
        let Some(seg) = ep.meta.videos.get(&f.name).cloned() else {
            warnings.push(format!(
                "camera {}: no video segment in the metadata; left out",
                f.name
            ));
            continue;
        };
        let path = ctx.ds.path(&seg.path);
        if !path.is_file() {
            warnings.push(format!(
                "camera {}: video file {} is missing; left out",
                f.name,
                path.display()
            ));
            continue;
        }
        let codec = f
            .raw
            .get("info")
            .and_then(|i| i.get("video.codec"))
            .and_then(|c| c.as_str())
            .map(str::to_string);
        let playable = codec.as_deref().is_none_or(|c| VIEWER_CODECS.contains(&c));
        let want: Vec<f64> = times
            .timestamp
            .iter()
            .map(|t| seg.from_timestamp + t)
            .collect();
        if !decode && playable {
            match log_video(ctx, &entity, &f.name, &path, &seg.path, &want, times) {
                Ok(Some(off)) => {
                    if off > 0.5 / fps {
                        warnings.push(format!(
                            "camera {}: frame references are up to {:.3} s from the row timestamps",
                            f.name, off
                        ));
                    }
                    out.push(Camera {
                        key: f.name.clone(),
                        entity,
                        kind: CameraKind::Video,
                        width: w,
                        height: h,
                    });
                    continue;
                }
                Ok(None) => {}
                Err(e) => warnings.push(format!(
                    "camera {}: {e:#}; falling back to decoded frames",
                    f.name
                )),
            }
        } else if !decode {
            warnings.push(format!(
                "camera {}: codec {} does not play in the Rerun viewer; logging decoded frames",
                f.name,
                codec.unwrap_or_default()
            ));
        }
        match log_decoded(ctx, &entity, &path, &want, times, fps) {
            Ok((dw, dh)) => out.push(Camera {
                key: f.name.clone(),
                entity,
                kind: CameraKind::Decoded,
                width: dw,
                height: dh,
            }),
            Err(e) => warnings.push(format!("camera {}: {e:#}; left out", f.name)),
        }
    }
    Ok(out)
}

/// Logs (or reuses) the asset and the frame references. Returns the largest gap between a
/// wanted time and the frame it maps to, or `None` when the asset has no frames.
fn log_video(
    ctx: &mut Context,
    entity: &EntityPath,
    key: &str,
    path: &std::path::Path,
    rel: &std::path::Path,
    want: &[f64],
    times: &Times,
) -> Result<Option<f64>> {
    let shared = ctx.users.get(rel).copied().unwrap_or(1) > 1;
    let (asset_entity, pts) = match ctx.assets.get(rel) {
        Some(a) => a.clone(),
        None => {
            let asset = rerun::AssetVideo::from_file_path(path)
                .with_context(|| format!("reading {}", path.display()))?;
            let pts = asset
                .read_frame_timestamps_nanos()
                .map_err(|e| anyhow!("{}: Rerun cannot parse the mp4: {e}", path.display()))?;
            let ae = if shared {
                // rel is `videos/<key>/chunk-…/file-….mp4` in v3.0; other layouts keep their path.
                let mut parts = vec!["videos".to_string()];
                let rel_parts: Vec<String> = rel
                    .iter()
                    .map(|p| p.to_string_lossy().to_string())
                    .collect();
                let skip = usize::from(rel_parts.first().is_some_and(|p| p == "videos"));
                if rel_parts.get(skip).is_none_or(|p| p != key) {
                    parts.push(key.to_string());
                }
                parts.extend(rel_parts.into_iter().skip(skip));
                EntityPath::new(parts.into_iter().map(EntityPathPart::new).collect())
            } else {
                entity.clone()
            };
            ctx.rec.log_static(ae.clone(), &asset)?;
            ctx.video_bytes += std::fs::metadata(path).map(|m| m.len()).unwrap_or(0);
            ctx.assets
                .insert(rel.to_path_buf(), (ae.clone(), pts.clone()));
            (ae, pts)
        }
    };
    if pts.is_empty() {
        return Ok(None);
    }
    let mut worst = 0.0f64;
    let refs: Vec<i64> = want
        .iter()
        .map(|&t| {
            let ns = (t * 1e9).round() as i64;
            let i = pts.partition_point(|&p| p < ns);
            let cand = [i.saturating_sub(1), i.min(pts.len() - 1)];
            let best = cand
                .into_iter()
                .min_by_key(|&k| (pts[k] - ns).abs())
                .unwrap_or(0);
            worst = worst.max((pts[best] - ns).abs() as f64 / 1e9);
            pts[best]
        })
        .collect();
    let mut fr = rerun::VideoFrameReference::update_fields().with_many_timestamp(
        refs.into_iter()
            .map(rerun::components::VideoTimestamp::from_nanos),
    );
    if asset_entity != *entity {
        fr = fr
            .with_many_video_reference(std::iter::repeat_n(asset_entity.to_string(), times.len()));
    }
    ctx.rec.send_columns(
        entity.clone(),
        times.columns(),
        fr.columns_of_unit_batches()?,
    )?;
    Ok(Some(worst))
}

/// Fallback: decode every frame and log it as an RGB image.
fn log_decoded(
    ctx: &Context,
    entity: &EntityPath,
    path: &std::path::Path,
    want: &[f64],
    times: &Times,
    fps: f64,
) -> Result<(u32, u32)> {
    let mut r = VideoReader::open(path)?;
    let mut size = (0, 0);
    r.frames_at(want, 0.5 / fps, None, |i, f| {
        size = (f.width, f.height);
        times.set(ctx.rec, i);
        ctx.rec.log(
            entity.clone(),
            &rerun::Image::from_rgb24(f.data, [f.width, f.height]),
        )?;
        Ok(())
    })?;
    Ok(size)
}

/// What the sample builder takes for frame `plan.t`: per camera, an outline at each keyframe's
/// frame (cleared on the next frame), and one text entry at t listing the slots.
pub fn log_sample_keyframes(
    ctx: &Context,
    prefix: &EntityPath,
    cams: &[Camera],
    index: &crate::samples::SampleIndex,
    plan: &crate::samples::SamplePlan,
    times: &Times,
) -> Result<()> {
    use crate::samples::Slot;
    let index_cameras = &index.cameras;
    let n = times.len();
    let mut parts = Vec::new();
    for (ci, key) in index_cameras.iter().enumerate() {
        let Some(slots) = plan.slots.get(ci) else {
            continue;
        };
        let cam = cams
            .iter()
            .find(|c| &c.key == key && c.width > 0 && c.height > 0);
        let mut desc = Vec::new();
        for s in slots {
            match *s {
                Slot::Keyframe { frame, event } => {
                    desc.push(format!("{}@{frame}", index.event_name(event)));
                    if let (Some(c), true) = (cam, frame < n) {
                        let p = child(&c.entity, &["sample_keyframe"]);
                        times.set(ctx.rec, frame);
                        let b = rerun::Boxes2D::from_mins_and_sizes(
                            [(2.0f32, 2.0f32)],
                            [(c.width as f32 - 4.0, c.height as f32 - 4.0)],
                        )
                        .with_labels([format!(
                            "keyframe of t={} ({})",
                            plan.t,
                            index.event_name(event)
                        )])
                        .with_colors([rerun::Color::from_rgb(0, 200, 255)]);
                        ctx.rec.log(p.clone(), &b)?;
                        if frame + 1 < n {
                            times.set(ctx.rec, frame + 1);
                            ctx.rec.log(p, &rerun::Clear::flat())?;
                        }
                    }
                }
                Slot::Pad | Slot::Dropped { .. } => desc.push("pad".into()),
                Slot::Initial => desc.push("initial@0".into()),
                Slot::Stride { frame } => desc.push(format!("stride@{frame}")),
                Slot::Current { frame } => desc.push(format!("current@{frame}")),
            }
        }
        parts.push(format!("{key}: [{}]", desc.join(", ")));
    }
    if plan.t < n {
        times.set(ctx.rec, plan.t);
        let text = format!(
            "sample at t={}: {}; {}",
            plan.t,
            parts.join("; "),
            plan.history
                .clone()
                .unwrap_or_else(|| "(no History)".into())
        );
        ctx.rec.log(
            child(prefix, &["log", "sample"]),
            &rerun::TextLog::new(text).with_level(rerun::TextLogLevel::INFO),
        )?;
    }
    Ok(())
}

/// Keyframes: at each detection frame, an outline with the event name over every camera,
/// cleared on the next frame.
pub fn log_keyframes(
    ctx: &Context,
    view: &EpisodeView,
    cams: &[Camera],
    times: &Times,
) -> Result<()> {
    let n = times.len();
    for e in view.events.iter().filter(|e| e.trigger < n) {
        for c in cams.iter().filter(|c| c.width > 0 && c.height > 0) {
            let p = child(&c.entity, &["keyframe"]);
            times.set(ctx.rec, e.trigger);
            let b = rerun::Boxes2D::from_mins_and_sizes(
                [(0.0f32, 0.0f32)],
                [(c.width as f32, c.height as f32)],
            )
            .with_labels([format!("{} @ {}", e.event, e.trigger)])
            .with_colors([rerun::Color::from_rgb(255, 200, 0)]);
            ctx.rec.log(p.clone(), &b)?;
            if e.trigger + 1 < n {
                times.set(ctx.rec, e.trigger + 1);
                ctx.rec.log(p, &rerun::Clear::flat())?;
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::knots;

    /// Straight lines between the knots redraw every frame of a piecewise-constant series.
    #[test]
    fn knots_redraw_steps_exactly() {
        let nan = f64::NAN;
        let a = [nan, nan, 1.0, 1.0, 1.0, nan, 2.0, 2.0, 2.0, 2.0, -1.0];
        let b = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 3.0, 3.0, 3.0, 3.0];
        let k = knots(&[&a, &b], a.len());
        assert!(k.len() < a.len());
        for col in [&a[..], &b[..]] {
            for f in 0..col.len() {
                let j = k.partition_point(|&x| x <= f) - 1;
                let (l, r) = (k[j], k[(j + 1).min(k.len() - 1)]);
                let v = if l == f || l == r {
                    col[l]
                } else {
                    let t = (f - l) as f64 / (r - l) as f64;
                    col[l] + t * (col[r] - col[l])
                };
                assert!(
                    v == col[f] || (v.is_nan() && col[f].is_nan()),
                    "frame {f}: {v} vs {}",
                    col[f]
                );
            }
        }
        let ramp: Vec<f64> = (0..6).map(|x| x as f64).collect();
        assert_eq!(knots(&[&ramp], 6), (0..6).collect::<Vec<_>>());
        assert_eq!(knots(&[&[5.0; 4]], 4), vec![0, 3]);
        assert!(knots(&[], 0).is_empty());
    }
}
