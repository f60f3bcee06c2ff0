//! Fresh LeRobot datasets (v3.0 and v2.1) from per-episode columns and camera frames: the crate's
//! one writer of new datasets (`unimem import`, the sim recorder, data-samples).
//!
//! Layout, parquet types and metadata follow lerobot's dataset code (v0.6.1, v0.3.3) and the lerobot-written
//! fixtures. Videos go through the ffmpeg CLI (rgb24 in, yuv420p, GOP 2, crf 30, CFR, bitexact,
//! encoder threads pinned) so the bytes depend only on the frames and the ffmpeg build. Everything
//! is written into a staging folder beside the output and moved into place by `finish()`; dropping
//! the writer (or an error) removes it, so the output is never half-written.
//!
//! Stats: numeric features as `dataset::stats` computes them (exact quantiles), per episode into
//! the episode metadata and over the whole dataset into `meta/stats.json`; cameras per channel in
//! [0, 1] over lerobot's sampled frames (downsampled from 300 px up), shaped (3, 1, 1).

use std::collections::{BTreeMap, BTreeSet};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc::{sync_channel, SyncSender};
use std::sync::Arc;
use std::thread::JoinHandle;

use anyhow::{anyhow, bail, Context, Result};
use arrow::array::{
    Array, ArrayRef, BinaryArray, FixedSizeListArray, Int64Array, ListArray, RecordBatch,
    StringArray, StructArray,
};
use arrow::buffer::OffsetBuffer;
use arrow::datatypes::{DataType, Field, Fields, Schema, SchemaRef};
use rayon::prelude::*;
use serde_json::{json, Map, Value};

use super::meta::{Feature, Version};
use super::parquet_io::ParquetSink;
use super::reader::{numeric_values, Dataset};
use super::stats::{self, FeatureStats};
use super::writer::{huggingface_metadata, python_json_line, stats_columns, ColumnData};
use crate::util::atomic::{self, StagingDir};

/// Columns every LeRobot dataset has; the writer fills them.
pub const DEFAULT_FEATURES: [(&str, &str); 5] = [
    ("timestamp", "float32"),
    ("frame_index", "int64"),
    ("episode_index", "int64"),
    ("index", "int64"),
    ("task_index", "int64"),
];

const V21_DATA_PATH: &str = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet";
const V21_VIDEO_PATH: &str =
    "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4";
const V30_DATA_PATH: &str = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
const V30_VIDEO_PATH: &str = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4";
/// Episode rows per row group of the v3.0 episodes parquet.
const EPISODES_GROUP: usize = 10;
/// Video files rotate on an estimate of their size (the mp4 is only final when ffmpeg exits):
/// raw rgb24 bytes divided by this, a low AV1/H.264 compression ratio, so files stay under the limit.
const VIDEO_RATIO_ESTIMATE: f64 = 20.0;
const MB: f64 = 1024.0 * 1024.0;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum VideoCodec {
    /// AV1 through SVT-AV1 (lerobot's default).
    SvtAv1,
    /// H.264 through x264.
    X264,
}

impl VideoCodec {
    pub fn parse(s: &str) -> Result<VideoCodec> {
        match s {
            "libsvtav1" => Ok(VideoCodec::SvtAv1),
            "libx264" => Ok(VideoCodec::X264),
            other => bail!("unknown video codec {other:?} (libsvtav1 or libx264)"),
        }
    }
    /// ffmpeg's encoder name.
    pub fn encoder(self) -> &'static str {
        match self {
            VideoCodec::SvtAv1 => "libsvtav1",
            VideoCodec::X264 => "libx264",
        }
    }
    /// The codec name lerobot writes into info.json.
    pub fn codec_name(self) -> &'static str {
        match self {
            VideoCodec::SvtAv1 => "av1",
            VideoCodec::X264 => "h264",
        }
    }
}

#[derive(Clone, Debug)]
pub struct CreateOptions {
    pub video_codec: VideoCodec,
    pub crf: u32,
    /// GOP size (`-g`).
    pub gop: u32,
    /// Encoder preset. None: 8 for libsvtav1 (lerobot 0.6.1's 12 corrupts frames at tiny sizes),
    /// x264's own default for libx264.
    pub preset: Option<String>,
    /// False stores every "video" camera as "image" (PNG in parquet), as lerobot's use_videos=False.
    pub use_videos: bool,
    pub chunks_size: usize,
    pub data_files_size_in_mb: f64,
    pub video_files_size_in_mb: f64,
    pub overwrite: bool,
    /// The ffmpeg CLI; None: `$UNIMEM_FFMPEG`, else `ffmpeg` on PATH.
    pub ffmpeg: Option<PathBuf>,
    /// Extra files written into the output, relative to its root (e.g. `true_events.json`).
    pub extra_files: Vec<(PathBuf, Vec<u8>)>,
}

impl Default for CreateOptions {
    fn default() -> Self {
        CreateOptions {
            video_codec: VideoCodec::SvtAv1,
            crf: 30,
            gop: 2,
            preset: None,
            use_videos: true,
            chunks_size: 1000,
            data_files_size_in_mb: 100.0,
            video_files_size_in_mb: 200.0,
            overwrite: false,
            ffmpeg: None,
            extra_files: Vec::new(),
        }
    }
}

impl CreateOptions {
    fn preset(&self) -> Option<String> {
        self.preset.clone().or(match self.video_codec {
            VideoCodec::SvtAv1 => Some("8".into()),
            VideoCodec::X264 => None,
        })
    }
    fn ffmpeg(&self) -> PathBuf {
        self.ffmpeg
            .clone()
            .or_else(|| std::env::var_os("UNIMEM_FFMPEG").map(PathBuf::from))
            .unwrap_or_else(|| PathBuf::from("ffmpeg"))
    }
}

/// One camera's frames of an episode: `frames × height × width × channels` u8, row-major (RGB).
#[derive(Clone, Debug, PartialEq)]
pub struct Frames {
    pub frames: usize,
    pub height: usize,
    pub width: usize,
    pub channels: usize,
    pub data: Vec<u8>,
}

#[derive(Clone, Debug)]
enum Kind {
    Numeric { arrow: DataType, dim: usize },
    Str,
    Video { h: usize, w: usize },
    Image { h: usize, w: usize },
}

#[derive(Clone, Debug)]
struct Spec {
    name: String,
    kind: Kind,
    /// Filled by the writer (timestamp, frame_index, ...).
    default: bool,
}

impl Spec {
    fn is_camera(&self) -> bool {
        matches!(self.kind, Kind::Video { .. } | Kind::Image { .. })
    }
}

struct VideoLoc {
    chunk: usize,
    file: usize,
    from_s: f64,
    to_s: f64,
}

struct EpisodeRecord {
    task: String,
    length: usize,
    from: usize,
    data_loc: (usize, usize),
    videos: Vec<VideoLoc>,
}

struct DataFile {
    sink: ParquetSink,
    rows: usize,
}

struct VideoFile {
    stream: FfmpegStream,
    frames: usize,
}

/// What `finish` wrote.
#[derive(Clone, Debug)]
pub struct CreateSummary {
    pub root: PathBuf,
    pub episodes: usize,
    pub frames: usize,
    pub data_files: usize,
    pub video_files: usize,
}

/// A new dataset being written. `create` → `add_episode`… → `finish`.
pub struct DatasetWriter {
    // Encoders and open files go before the staging folder: they are dropped (killed) first.
    videos: BTreeMap<String, VideoFile>,
    data: Option<DataFile>,
    stage: StagingDir,
    out: PathBuf,
    version: Version,
    fps: u32,
    robot_type: Option<String>,
    opts: CreateOptions,
    ffmpeg: PathBuf,
    features: Map<String, Value>,
    specs: Vec<Spec>,
    schema: SchemaRef,
    tasks: Vec<String>,
    episodes: Vec<EpisodeRecord>,
    ep_stats: Vec<BTreeMap<String, FeatureStats>>,
    /// Per camera: pixel value counts per channel over every episode's sampled frames, and the
    /// number of sampled frames.
    cam_counts: BTreeMap<String, (Vec<[u64; 256]>, usize)>,
    data_loc: (usize, usize),
    video_loc: BTreeMap<String, (usize, usize)>,
    data_files: usize,
    video_files: usize,
    total_frames: usize,
    failed: Option<String>,
}

fn arrow_type(dtype: &str) -> Option<DataType> {
    Some(match dtype {
        "float32" => DataType::Float32,
        "float64" => DataType::Float64,
        "int64" => DataType::Int64,
        "int32" => DataType::Int32,
        _ => return None,
    })
}

fn next_file(loc: (usize, usize), chunks_size: usize) -> (usize, usize) {
    if loc.1 + 1 >= chunks_size {
        (loc.0 + 1, 0)
    } else {
        (loc.0, loc.1 + 1)
    }
}

fn mb_json(x: f64) -> Value {
    if x.fract() == 0.0 && x.abs() < 1e15 {
        json!(x as i64)
    } else {
        json!(x)
    }
}

impl DatasetWriter {
    /// Starts a dataset at `root` (which must not exist unless `opts.overwrite`). `features` are
    /// the user features in lerobot's style, e.g.
    /// `{"observation.state": {"dtype": "float32", "shape": [8], "names": [...]},
    ///   "observation.images.front": {"dtype": "video", "shape": [H, W, 3]}}`;
    /// the index columns are added.
    pub fn create(
        root: &Path,
        version: Version,
        fps: u32,
        robot_type: Option<&str>,
        features: &Map<String, Value>,
        opts: CreateOptions,
    ) -> Result<DatasetWriter> {
        if fps == 0 {
            bail!("fps must be a positive integer");
        }
        if opts.chunks_size == 0 {
            bail!("chunks_size must be at least 1");
        }
        atomic::check_output(root, opts.overwrite)?;
        let (feats, specs) = normalize_features(features, version, fps, &opts)?;
        let feature_list: Vec<Feature> = feats
            .iter()
            .map(|(name, f)| Feature {
                name: name.clone(),
                dtype: f["dtype"].as_str().unwrap_or_default().to_string(),
                shape: f["shape"]
                    .as_array()
                    .map(|a| {
                        a.iter()
                            .filter_map(|d| d.as_u64())
                            .map(|d| d as usize)
                            .collect()
                    })
                    .unwrap_or_default(),
                raw: f.clone(),
            })
            .collect();
        let ffmpeg = opts.ffmpeg();
        if specs.iter().any(|s| matches!(s.kind, Kind::Video { .. })) {
            check_encoder(&ffmpeg, opts.video_codec)?;
        }
        let mut fields = Vec::new();
        for s in &specs {
            let dt = match &s.kind {
                Kind::Video { .. } => continue,
                Kind::Image { .. } => image_type(),
                Kind::Str => DataType::Utf8,
                Kind::Numeric { arrow, dim } if *dim == 1 => arrow.clone(),
                Kind::Numeric { arrow, dim } => DataType::FixedSizeList(
                    Arc::new(Field::new("element", arrow.clone(), true)),
                    *dim as i32,
                ),
            };
            fields.push(Field::new(&s.name, dt, true));
        }
        let bare = Schema::new(fields.clone());
        let md = [(
            "huggingface".to_string(),
            huggingface_metadata(&bare, &feature_list, version),
        )]
        .into_iter()
        .collect();
        let schema = Arc::new(Schema::new(fields).with_metadata(md));
        if let Some(parent) = root.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent)
                .with_context(|| format!("{}: cannot create folder", parent.display()))?;
        }
        let stage = StagingDir::new(root)?;
        let video_loc = specs
            .iter()
            .filter(|s| matches!(s.kind, Kind::Video { .. }))
            .map(|s| (s.name.clone(), (0, 0)))
            .collect();
        Ok(DatasetWriter {
            videos: BTreeMap::new(),
            data: None,
            stage,
            out: root.to_path_buf(),
            version,
            fps,
            robot_type: robot_type.map(str::to_string),
            opts,
            ffmpeg,
            features: feats,
            specs,
            schema,
            tasks: Vec::new(),
            episodes: Vec::new(),
            ep_stats: Vec::new(),
            cam_counts: BTreeMap::new(),
            data_loc: (0, 0),
            video_loc,
            data_files: 0,
            video_files: 0,
            total_frames: 0,
            failed: None,
        })
    }

    /// Features as written to info.json (user features, then the index columns).
    pub fn features(&self) -> &Map<String, Value> {
        &self.features
    }

    /// Replaces the extra files written into the output root at `finish`.
    pub fn set_extra_files(&mut self, files: Vec<(PathBuf, Vec<u8>)>) {
        self.opts.extra_files = files;
    }

    /// Episodes added so far.
    pub fn num_episodes(&self) -> usize {
        self.episodes.len()
    }

    /// Appends one episode and returns its episode_index. `columns` holds every non-camera user
    /// feature, `images` every camera, all with the same number of frames. Bad input is rejected
    /// before anything is written (the writer stays usable); a failed write poisons the writer.
    pub fn add_episode(
        &mut self,
        task: &str,
        columns: BTreeMap<String, ColumnData>,
        images: BTreeMap<String, Frames>,
    ) -> Result<usize> {
        if let Some(f) = &self.failed {
            bail!("the writer failed earlier ({f}); no more episodes can be added");
        }
        let ep = self.episodes.len();
        let prepared = self
            .prepare(ep, task, columns, &images)
            .with_context(|| format!("episode {ep}"))?;
        let res = self
            .write_episode(ep, task, prepared, images)
            .with_context(|| format!("episode {ep}: writing failed"));
        if let Err(e) = &res {
            self.failed = Some(format!("{e:#}"));
        }
        res
    }

    fn prepare(
        &self,
        ep: usize,
        task: &str,
        mut columns: BTreeMap<String, ColumnData>,
        images: &BTreeMap<String, Frames>,
    ) -> Result<Prepared> {
        let user: Vec<&Spec> = self.specs.iter().filter(|s| !s.default).collect();
        let missing: Vec<&str> = user
            .iter()
            .filter(|s| {
                if s.is_camera() {
                    !images.contains_key(&s.name)
                } else {
                    !columns.contains_key(&s.name)
                }
            })
            .map(|s| s.name.as_str())
            .collect();
        if !missing.is_empty() {
            bail!("missing feature(s) {}", missing.join(", "));
        }
        let is_user =
            |k: &str, camera: bool| user.iter().any(|s| s.name == k && s.is_camera() == camera);
        let extra: Vec<&str> = columns
            .keys()
            .filter(|k| !is_user(k.as_str(), false))
            .chain(images.keys().filter(|k| !is_user(k.as_str(), true)))
            .map(String::as_str)
            .collect();
        if !extra.is_empty() {
            bail!(
                "undeclared feature(s) {} (declared: {})",
                extra.join(", "),
                user.iter()
                    .map(|s| s.name.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        }
        // Frame count: the first feature's; every other must agree.
        let mut n: Option<(usize, &str)> = None;
        for s in &user {
            let rows = if s.is_camera() {
                images[&s.name].frames
            } else {
                let dim = match &s.kind {
                    Kind::Numeric { dim, .. } => *dim,
                    _ => 1,
                };
                let c = &columns[&s.name];
                if !c.len_values().is_multiple_of(dim) {
                    bail!(
                        "feature {:?}: {} values is not a whole number of frames of {dim}",
                        s.name,
                        c.len_values()
                    );
                }
                c.len_values() / dim
            };
            match n {
                None => n = Some((rows, &s.name)),
                Some((m, first)) if m != rows => bail!(
                    "feature {:?} has {rows} frames, feature {first:?} has {m}",
                    s.name
                ),
                _ => {}
            }
        }
        let n = n.map(|x| x.0).unwrap_or(0);
        if n == 0 {
            bail!("empty episode (0 frames)");
        }
        for s in &user {
            if let Kind::Video { h, w } | Kind::Image { h, w } = s.kind {
                let f = &images[&s.name];
                if (f.height, f.width, f.channels) != (h, w, 3) || f.data.len() != n * h * w * 3 {
                    bail!(
                        "camera {:?}: frames must be {n}x{h}x{w}x3 u8, got {}x{}x{}x{} ({} bytes)",
                        s.name,
                        f.frames,
                        f.height,
                        f.width,
                        f.channels,
                        f.data.len()
                    );
                }
            }
        }
        let task_index = self
            .tasks
            .iter()
            .position(|t| t == task)
            .unwrap_or(self.tasks.len());
        let fi: Vec<i64> = (0..n as i64).collect();
        columns.insert(
            "timestamp".into(),
            ColumnData::F32(
                fi.iter()
                    .map(|&i| (i as f64 / self.fps as f64) as f32)
                    .collect(),
            ),
        );
        columns.insert("frame_index".into(), ColumnData::I64(fi.clone()));
        columns.insert("episode_index".into(), ColumnData::I64(vec![ep as i64; n]));
        let from = self.total_frames as i64;
        columns.insert(
            "index".into(),
            ColumnData::I64((from..from + n as i64).collect()),
        );
        columns.insert(
            "task_index".into(),
            ColumnData::I64(vec![task_index as i64; n]),
        );

        let mut arrays: Vec<ArrayRef> = Vec::new();
        let mut stats = BTreeMap::new();
        let mut counts = BTreeMap::new();
        let sep = match self.version {
            Version::V21 => "_",
            Version::V30 => "-",
        };
        for s in &self.specs {
            match &s.kind {
                Kind::Video { .. } | Kind::Image { .. } => {
                    let f = &images[&s.name];
                    let (c, samples) = camera_counts(f);
                    stats.insert(s.name.clone(), stats::u8_counts_stats(&c, samples, 255.0));
                    counts.insert(s.name.clone(), (c, samples));
                    if let Kind::Image { .. } = s.kind {
                        arrays.push(
                            png_column(f, sep).with_context(|| format!("camera {:?}", s.name))?,
                        );
                    }
                }
                Kind::Str => {
                    let c = columns.remove(&s.name).unwrap();
                    let Some(a) = c.string_array() else {
                        bail!(
                            "feature {:?} is declared \"string\" but got numbers",
                            s.name
                        );
                    };
                    arrays.push(Arc::new(a));
                }
                Kind::Numeric { arrow: ty, dim } => {
                    let c = columns.remove(&s.name).unwrap();
                    if c.dtype_shape().0 == "string" {
                        bail!("feature {:?} is numeric but got strings", s.name);
                    }
                    let (_, given_dim) = c.dtype_shape();
                    if given_dim != 1 && given_dim != *dim {
                        bail!(
                            "feature {:?}: declared shape [{dim}], got rows of {given_dim}",
                            s.name
                        );
                    }
                    let flat = arrow::compute::cast(&c.flat_arrow(), ty)
                        .with_context(|| format!("feature {:?}: cannot convert to {ty}", s.name))?;
                    let a: ArrayRef = if *dim == 1 {
                        flat
                    } else {
                        let field = Arc::new(Field::new("element", ty.clone(), true));
                        Arc::new(FixedSizeListArray::new(field, *dim as i32, flat, None))
                    };
                    let (d, values) =
                        numeric_values(&a).with_context(|| format!("feature {:?}", s.name))?;
                    if let Some(p) = values.iter().position(|v| !v.is_finite()) {
                        bail!(
                            "feature {:?}, frame {}, dim {}: value {} is not finite",
                            s.name,
                            p / d,
                            p % d,
                            values[p]
                        );
                    }
                    stats.insert(s.name.clone(), stats::of_values(d, &values));
                    arrays.push(a);
                }
            }
        }
        let batch = RecordBatch::try_new(self.schema.clone(), arrays)
            .context("building the episode's table")?;
        Ok(Prepared {
            n,
            task_index,
            batch,
            stats,
            counts,
        })
    }

    fn write_episode(
        &mut self,
        ep: usize,
        task: &str,
        p: Prepared,
        mut images: BTreeMap<String, Frames>,
    ) -> Result<usize> {
        let n = p.n;
        let root = self.stage.path.clone();
        let mut videos = Vec::new();
        match self.version {
            Version::V30 => {
                let limit = self.opts.data_files_size_in_mb * MB;
                if let Some(d) = &self.data {
                    let cur = d.sink.bytes_written() as f64;
                    let per_frame = cur / d.rows.max(1) as f64;
                    if cur + per_frame * n as f64 >= limit {
                        self.data.take().unwrap().sink.finish()?;
                        self.data_loc = next_file(self.data_loc, self.opts.chunks_size);
                    }
                }
                if self.data.is_none() {
                    let rel = v30_path(V30_DATA_PATH, "", self.data_loc);
                    self.data = Some(DataFile {
                        sink: ParquetSink::create(&root.join(rel), self.schema.clone())?,
                        rows: 0,
                    });
                    self.data_files += 1;
                }
                let d = self.data.as_mut().unwrap();
                d.sink.write_group(&p.batch)?;
                d.rows += n;
                let vlimit = self.opts.video_files_size_in_mb * MB;
                for s in self.specs.clone() {
                    let Kind::Video { h, w } = s.kind else {
                        continue;
                    };
                    let bpf = (h * w * 3) as f64 / VIDEO_RATIO_ESTIMATE;
                    if let Some(v) = self.videos.get(&s.name) {
                        if (v.frames + n) as f64 * bpf >= vlimit {
                            self.videos.remove(&s.name).unwrap().stream.close()?;
                            let loc = self.video_loc[&s.name];
                            self.video_loc
                                .insert(s.name.clone(), next_file(loc, self.opts.chunks_size));
                        }
                    }
                    let loc = self.video_loc[&s.name];
                    if !self.videos.contains_key(&s.name) {
                        let rel = v30_path(V30_VIDEO_PATH, &s.name, loc);
                        let stream = FfmpegStream::spawn(
                            &self.ffmpeg,
                            &root.join(rel),
                            w,
                            h,
                            self.fps,
                            &self.opts,
                        )?;
                        self.videos
                            .insert(s.name.clone(), VideoFile { stream, frames: 0 });
                        self.video_files += 1;
                    }
                    let v = self.videos.get_mut(&s.name).unwrap();
                    let start = v.frames;
                    v.stream.send(images.remove(&s.name).unwrap().data)?;
                    v.frames += n;
                    videos.push(VideoLoc {
                        chunk: loc.0,
                        file: loc.1,
                        from_s: start as f64 / self.fps as f64,
                        to_s: (start + n) as f64 / self.fps as f64,
                    });
                }
            }
            Version::V21 => {
                let chunk = ep / self.opts.chunks_size;
                let rel = v21_path(V21_DATA_PATH, "", chunk, ep);
                let mut sink = ParquetSink::create(&root.join(rel), self.schema.clone())?;
                sink.write_group(&p.batch)?;
                sink.finish()?;
                self.data_files += 1;
                // cameras encode in parallel, one ffmpeg each; all are waited for here
                let mut open = Vec::new();
                for s in &self.specs {
                    let Kind::Video { h, w } = s.kind else {
                        continue;
                    };
                    let rel = v21_path(V21_VIDEO_PATH, &s.name, chunk, ep);
                    let mut stream = FfmpegStream::spawn(
                        &self.ffmpeg,
                        &root.join(rel),
                        w,
                        h,
                        self.fps,
                        &self.opts,
                    )?;
                    stream.send(images.remove(&s.name).unwrap().data)?;
                    open.push(stream);
                    self.video_files += 1;
                }
                for s in open {
                    s.close()?;
                }
            }
        }
        if p.task_index == self.tasks.len() {
            self.tasks.push(task.to_string());
        }
        for (k, (c, samples)) in p.counts {
            let e = self
                .cam_counts
                .entry(k)
                .or_insert_with(|| (vec![[0u64; 256]; c.len()], 0));
            for (acc, h) in e.0.iter_mut().zip(&c) {
                for (a, b) in acc.iter_mut().zip(h) {
                    *a += b;
                }
            }
            e.1 += samples;
        }
        self.episodes.push(EpisodeRecord {
            task: task.to_string(),
            length: n,
            from: self.total_frames,
            data_loc: self.data_loc,
            videos,
        });
        self.ep_stats.push(p.stats);
        self.total_frames += n;
        Ok(ep)
    }

    /// Closes the files, writes the metadata and stats, checks that the staged folder reads back,
    /// and moves it to the output path.
    pub fn finish(mut self) -> Result<CreateSummary> {
        if let Some(f) = &self.failed {
            bail!("the writer failed earlier ({f}); nothing was written");
        }
        if self.episodes.is_empty() {
            bail!("no episodes were added; nothing was written");
        }
        if let Some(d) = self.data.take() {
            d.sink.finish()?;
        }
        for (_, v) in std::mem::take(&mut self.videos) {
            v.stream.close()?;
        }
        let root = self.stage.path.clone();
        match self.version {
            Version::V30 => self.write_meta_v30(&root)?,
            Version::V21 => self.write_meta_v21(&root)?,
        }
        for (rel, bytes) in &self.opts.extra_files {
            let top = rel
                .components()
                .next()
                .map(|c| c.as_os_str().to_string_lossy().into_owned());
            if rel.is_absolute()
                || matches!(top.as_deref(), Some("meta" | "data" | "videos" | ".."))
            {
                bail!(
                    "extra file {}: must be a relative path outside meta/, data/ and videos/",
                    rel.display()
                );
            }
            atomic::write_file(&root.join(rel), bytes)?;
        }
        let staged = Dataset::open(&root).context("the staged output does not read back")?;
        if staged.meta.total_frames() != self.total_frames {
            bail!(
                "staged output has {} frames, {} were written",
                staged.meta.total_frames(),
                self.total_frames
            );
        }
        let summary = CreateSummary {
            root: self.out.clone(),
            episodes: self.episodes.len(),
            frames: self.total_frames,
            data_files: self.data_files,
            video_files: self.video_files,
        };
        let overwrite = self.opts.overwrite;
        let out = self.out.clone();
        self.stage.commit(&out, overwrite)?;
        Ok(summary)
    }

    fn video_keys(&self) -> Vec<&str> {
        self.specs
            .iter()
            .filter(|s| matches!(s.kind, Kind::Video { .. }))
            .map(|s| s.name.as_str())
            .collect()
    }

    fn write_meta_v30(&self, root: &Path) -> Result<()> {
        let n_eps = self.episodes.len();
        let has_video = !self.video_keys().is_empty();
        let info = json!({
            "codebase_version": "v3.0",
            "fps": self.fps,
            "features": self.features,
            "total_episodes": n_eps,
            "total_frames": self.total_frames,
            "total_tasks": self.tasks.len(),
            "chunks_size": self.opts.chunks_size,
            "data_files_size_in_mb": mb_json(self.opts.data_files_size_in_mb),
            "video_files_size_in_mb": mb_json(self.opts.video_files_size_in_mb),
            "data_path": V30_DATA_PATH,
            "video_path": if has_video { json!(V30_VIDEO_PATH) } else { Value::Null },
            "robot_type": self.robot_type,
            "splits": {"train": format!("0:{n_eps}")},
        });
        stats::write_json_pretty(&root.join("meta/info.json"), &info)?;
        self.write_tasks_parquet(&root.join("meta/tasks.parquet"))?;
        self.write_episodes_parquet(&root.join("meta/episodes/chunk-000/file-000.parquet"))?;

        // stats.json: numeric features over the written data (the `unimem stats` path), cameras
        // from the pooled pixel counts of every episode's sampled frames.
        let staged = Dataset::open(root).context("the staged metadata does not read back")?;
        let numeric: Vec<String> = self
            .specs
            .iter()
            .filter(|s| matches!(s.kind, Kind::Numeric { .. }))
            .map(|s| s.name.clone())
            .collect();
        let mut st = stats::dataset_stats(&staged, &numeric, &|| {})?;
        let mut m = Map::new();
        for s in &self.specs {
            if s.is_camera() {
                let (c, samples) = &self.cam_counts[&s.name];
                m.insert(
                    s.name.clone(),
                    stats::u8_counts_stats(c, *samples, 255.0).to_lerobot_camera(true),
                );
            } else if let Some(fs) = st.remove(&s.name) {
                m.insert(s.name.clone(), fs.to_lerobot(false, true));
            }
        }
        stats::write_json_pretty(&root.join("meta/stats.json"), &Value::Object(m))
    }

    fn write_tasks_parquet(&self, path: &Path) -> Result<()> {
        // pandas' index metadata: lerobot loads this file with pandas and indexes it by task
        let pandas = json!({
            "index_columns": ["task"],
            "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode", "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
            "columns": [
                {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": null},
                {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": null},
            ],
            "attributes": {},
            "creator": {"library": "unimem", "version": env!("CARGO_PKG_VERSION")},
            "pandas_version": "2.3.3",
        });
        let schema = Arc::new(
            Schema::new(vec![
                Field::new("task_index", DataType::Int64, true),
                Field::new("task", DataType::Utf8, true),
            ])
            .with_metadata(
                [("pandas".to_string(), pandas.to_string())]
                    .into_iter()
                    .collect(),
            ),
        );
        let batch = RecordBatch::try_new(
            schema.clone(),
            vec![
                Arc::new(Int64Array::from(
                    (0..self.tasks.len() as i64).collect::<Vec<_>>(),
                )),
                Arc::new(StringArray::from(self.tasks.clone())),
            ],
        )?;
        let mut sink = ParquetSink::create(path, schema)?;
        sink.write_group(&batch)?;
        sink.finish()
    }

    fn write_episodes_parquet(&self, path: &Path) -> Result<()> {
        let vkeys = self.video_keys();
        let stat_names: Vec<String> = self
            .specs
            .iter()
            .filter(|s| !matches!(s.kind, Kind::Str))
            .map(|s| s.name.clone())
            .collect();
        let cameras: BTreeSet<String> = self
            .specs
            .iter()
            .filter(|s| s.is_camera())
            .map(|s| s.name.clone())
            .collect();
        let mut sink: Option<ParquetSink> = None;
        for (g, eps) in self.episodes.chunks(EPISODES_GROUP).enumerate() {
            let first = g * EPISODES_GROUP;
            let idx: Vec<usize> = (first..first + eps.len()).collect();
            let i64col = |f: &dyn Fn(usize, &EpisodeRecord) -> i64| -> ArrayRef {
                Arc::new(Int64Array::from(
                    idx.iter()
                        .zip(eps)
                        .map(|(&i, e)| f(i, e))
                        .collect::<Vec<_>>(),
                ))
            };
            let mut fields: Vec<Arc<Field>> = Vec::new();
            let mut arrays: Vec<ArrayRef> = Vec::new();
            let mut put = |name: &str, a: ArrayRef| {
                fields.push(Arc::new(Field::new(name, a.data_type().clone(), true)));
                arrays.push(a);
            };
            put("episode_index", i64col(&|i, _| i as i64));
            let tasks: ArrayRef = Arc::new(StringArray::from(
                eps.iter().map(|e| e.task.clone()).collect::<Vec<_>>(),
            ));
            put(
                "tasks",
                Arc::new(ListArray::new(
                    Arc::new(Field::new("element", DataType::Utf8, true)),
                    OffsetBuffer::<i32>::from_lengths(vec![1; eps.len()]),
                    tasks,
                    None,
                )),
            );
            put("length", i64col(&|_, e| e.length as i64));
            put("data/chunk_index", i64col(&|_, e| e.data_loc.0 as i64));
            put("data/file_index", i64col(&|_, e| e.data_loc.1 as i64));
            put("dataset_from_index", i64col(&|_, e| e.from as i64));
            put(
                "dataset_to_index",
                i64col(&|_, e| (e.from + e.length) as i64),
            );
            for (vi, k) in vkeys.iter().enumerate() {
                put(
                    &format!("videos/{k}/chunk_index"),
                    i64col(&|_, e| e.videos[vi].chunk as i64),
                );
                put(
                    &format!("videos/{k}/file_index"),
                    i64col(&|_, e| e.videos[vi].file as i64),
                );
                let f64col = |f: &dyn Fn(&VideoLoc) -> f64| -> ArrayRef {
                    Arc::new(arrow::array::Float64Array::from(
                        eps.iter().map(|e| f(&e.videos[vi])).collect::<Vec<_>>(),
                    ))
                };
                put(&format!("videos/{k}/from_timestamp"), f64col(&|v| v.from_s));
                put(&format!("videos/{k}/to_timestamp"), f64col(&|v| v.to_s));
            }
            let rows: Vec<Option<&BTreeMap<String, FeatureStats>>> =
                idx.iter().map(|&i| self.ep_stats.get(i)).collect();
            let (sf, sa) = stats_columns(&stat_names, &cameras, &rows);
            for (f, a) in sf.into_iter().zip(sa) {
                put(f.name(), a);
            }
            put("meta/episodes/chunk_index", i64col(&|_, _| 0));
            put("meta/episodes/file_index", i64col(&|_, _| 0));
            let batch = RecordBatch::try_new(Arc::new(Schema::new(fields)), arrays)?;
            if sink.is_none() {
                sink = Some(ParquetSink::create(path, batch.schema())?);
            }
            sink.as_mut().unwrap().write_group(&batch)?;
        }
        match sink {
            Some(s) => s.finish(),
            None => Ok(()),
        }
    }

    fn write_meta_v21(&self, root: &Path) -> Result<()> {
        let n_eps = self.episodes.len();
        let vkeys = self.video_keys();
        let info = json!({
            "codebase_version": "v2.1",
            "robot_type": self.robot_type,
            "total_episodes": n_eps,
            "total_frames": self.total_frames,
            "total_tasks": self.tasks.len(),
            "total_videos": n_eps * vkeys.len(),
            "total_chunks": (n_eps - 1) / self.opts.chunks_size + 1,
            "chunks_size": self.opts.chunks_size,
            "fps": self.fps,
            "splits": {"train": format!("0:{n_eps}")},
            "data_path": V21_DATA_PATH,
            "video_path": if vkeys.is_empty() { Value::Null } else { json!(V21_VIDEO_PATH) },
            "features": self.features,
        });
        stats::write_json_pretty(&root.join("meta/info.json"), &info)?;
        let mut tasks = String::new();
        for (i, t) in self.tasks.iter().enumerate() {
            tasks += &python_json_line(&json!({"task_index": i, "task": t}));
            tasks.push('\n');
        }
        atomic::write_file(&root.join("meta/tasks.jsonl"), tasks.as_bytes())?;
        let mut eps = String::new();
        let mut eps_stats = String::new();
        for (i, (e, st)) in self.episodes.iter().zip(&self.ep_stats).enumerate() {
            eps += &python_json_line(
                &json!({"episode_index": i, "tasks": [e.task], "length": e.length}),
            );
            eps.push('\n');
            let mut m = Map::new();
            for s in &self.specs {
                let Some(fs) = st.get(&s.name) else { continue };
                let v = match &s.kind {
                    Kind::Video { .. } | Kind::Image { .. } => fs.to_lerobot_camera(false),
                    // lerobot 0.3.3 keeps integer features' min/max as integers here
                    Kind::Numeric { arrow: ty, .. } => fs.to_lerobot(ty.is_integer(), false),
                    Kind::Str => continue,
                };
                m.insert(s.name.clone(), v);
            }
            eps_stats += &python_json_line(&json!({"episode_index": i, "stats": m}));
            eps_stats.push('\n');
        }
        atomic::write_file(&root.join("meta/episodes.jsonl"), eps.as_bytes())?;
        atomic::write_file(
            &root.join("meta/episodes_stats.jsonl"),
            eps_stats.as_bytes(),
        )
    }
}

struct Prepared {
    n: usize,
    task_index: usize,
    batch: RecordBatch,
    stats: BTreeMap<String, FeatureStats>,
    counts: BTreeMap<String, (Vec<[u64; 256]>, usize)>,
}

fn v30_path(template: &str, key: &str, loc: (usize, usize)) -> PathBuf {
    super::meta::format_template(
        template,
        &[("video_key", key)],
        &[("chunk_index", loc.0 as i64), ("file_index", loc.1 as i64)],
    )
    .expect("built-in path template")
    .into()
}

fn v21_path(template: &str, key: &str, chunk: usize, ep: usize) -> PathBuf {
    super::meta::format_template(
        template,
        &[("video_key", key)],
        &[
            ("episode_chunk", chunk as i64),
            ("episode_index", ep as i64),
        ],
    )
    .expect("built-in path template")
    .into()
}

fn image_type() -> DataType {
    DataType::Struct(Fields::from(vec![
        Field::new("bytes", DataType::Binary, true),
        Field::new("path", DataType::Utf8, true),
    ]))
}

fn normalize_features(
    features: &Map<String, Value>,
    version: Version,
    fps: u32,
    opts: &CreateOptions,
) -> Result<(Map<String, Value>, Vec<Spec>)> {
    let mut out = Map::new();
    let mut specs = Vec::new();
    for (name, f) in features {
        let bad = |msg: String| anyhow!("feature {name:?}: {msg}");
        if name.contains('/') {
            return Err(bad("LeRobot feature names must not contain '/'".into()));
        }
        if DEFAULT_FEATURES.iter().any(|(d, _)| d == name) {
            return Err(bad("is added by the writer; do not declare it".into()));
        }
        let obj = f
            .as_object()
            .ok_or_else(|| bad("must be an object".into()))?;
        let mut dtype = obj
            .get("dtype")
            .and_then(Value::as_str)
            .ok_or_else(|| bad("has no \"dtype\"".into()))?
            .to_string();
        let shape: Vec<usize> = obj
            .get("shape")
            .and_then(Value::as_array)
            .ok_or_else(|| bad("has no \"shape\"".into()))?
            .iter()
            .map(|d| {
                d.as_u64()
                    .map(|d| d as usize)
                    .ok_or_else(|| bad(format!("bad shape entry {d}")))
            })
            .collect::<Result<_>>()?;
        if dtype == "video" && !opts.use_videos {
            dtype = "image".into();
        }
        let mut names = obj.get("names").cloned().unwrap_or(Value::Null);
        let kind = match dtype.as_str() {
            "video" | "image" => {
                if shape.len() != 3 || shape[2] != 3 {
                    return Err(bad(format!(
                        "camera shape must be [H, W, 3], got {shape:?}"
                    )));
                }
                let (h, w) = (shape[0], shape[1]);
                if dtype == "video" && (h % 2 != 0 || w % 2 != 0) {
                    return Err(bad(format!(
                        "yuv420p video needs even H and W, got {h}x{w}"
                    )));
                }
                if dtype == "video" && opts.video_codec == VideoCodec::SvtAv1 && h.min(w) < 64 {
                    return Err(bad(format!(
                        "libsvtav1 needs H, W >= 64, got {h}x{w} (use libx264 or the image dtype)"
                    )));
                }
                if names.is_null() {
                    names = json!(["height", "width", "channels"]);
                }
                if dtype == "video" {
                    Kind::Video { h, w }
                } else {
                    Kind::Image { h, w }
                }
            }
            "string" => Kind::Str,
            d => {
                let arrow = arrow_type(d).ok_or_else(|| {
                    bad(format!("dtype {d:?} is not supported by unimem's writer yet (float32, float64, int64, int32, string, video, image)"))
                })?;
                if shape.len() != 1 || shape[0] == 0 {
                    return Err(bad(format!(
                        "only 1-D shapes [D] are supported, got {shape:?}"
                    )));
                }
                Kind::Numeric {
                    arrow,
                    dim: shape[0],
                }
            }
        };
        let mut m = Map::new();
        m.insert("dtype".into(), json!(dtype));
        m.insert("shape".into(), json!(shape));
        m.insert("names".into(), names);
        for (k, v) in obj {
            if !matches!(k.as_str(), "dtype" | "shape" | "names" | "info") {
                m.insert(k.clone(), v.clone());
            }
        }
        if let Kind::Video { h, w } = kind {
            m.insert("info".into(), video_info(version, h, w, fps, opts));
        }
        out.insert(name.clone(), Value::Object(m));
        specs.push(Spec {
            name: name.clone(),
            kind,
            default: false,
        });
    }
    for (name, dtype) in DEFAULT_FEATURES {
        out.insert(
            name.into(),
            json!({"dtype": dtype, "shape": [1], "names": null}),
        );
        specs.push(Spec {
            name: name.into(),
            kind: Kind::Numeric {
                arrow: arrow_type(dtype).unwrap(),
                dim: 1,
            },
            default: true,
        });
    }
    Ok((out, specs))
}

fn video_info(version: Version, h: usize, w: usize, fps: u32, opts: &CreateOptions) -> Value {
    let codec = opts.video_codec.codec_name();
    match version {
        Version::V21 => json!({
            "video.height": h, "video.width": w, "video.codec": codec, "video.pix_fmt": "yuv420p",
            "video.is_depth_map": false, "video.fps": fps, "video.channels": 3, "has_audio": false,
        }),
        Version::V30 => {
            let preset = match opts.preset() {
                None => Value::Null,
                Some(p) => p
                    .parse::<i64>()
                    .map(Value::from)
                    .unwrap_or(Value::String(p)),
            };
            json!({
                "video.height": h, "video.width": w, "video.codec": codec, "video.pix_fmt": "yuv420p",
                "video.fps": fps, "video.channels": 3, "has_audio": false, "video.g": opts.gop,
                "video.crf": opts.crf, "video.preset": preset, "video.fast_decode": 0,
                "video.video_backend": "pyav", "video.extra_options": {}, "is_depth_map": false,
            })
        }
    }
}

/// lerobot's `estimate_num_samples` and `sample_indices`: evenly spaced frames, rounded half to even.
pub fn sample_indices(n: usize) -> Vec<usize> {
    if n == 0 {
        return Vec::new();
    }
    let min_samples = 100usize.min(n);
    let k = min_samples.max(((n as f64).powf(0.75) as usize).min(10_000));
    if k == 1 {
        return vec![0];
    }
    let step = (n - 1) as f64 / (k - 1) as f64;
    (0..k)
        .map(|i| {
            if i == k - 1 {
                (n - 1) as f64
            } else {
                i as f64 * step
            }
        })
        .map(|x| x.round_ties_even() as usize)
        .collect()
}

/// Pixel value counts per channel over the sampled frames (lerobot's sampling and downsampling:
/// every f-th row and column when max(H, W) >= 300, f = int(W/150) or int(H/150)).
fn camera_counts(f: &Frames) -> (Vec<[u64; 256]>, usize) {
    let (h, w, c) = (f.height, f.width, f.channels);
    let step = if h.max(w) < 300 {
        1
    } else if w > h {
        (w / 150).max(1)
    } else {
        (h / 150).max(1)
    };
    let idx = sample_indices(f.frames);
    let mut counts = vec![[0u64; 256]; c];
    for &i in &idx {
        let frame = &f.data[i * h * w * c..(i + 1) * h * w * c];
        for y in (0..h).step_by(step) {
            let row = &frame[y * w * c..(y + 1) * w * c];
            for x in (0..w).step_by(step) {
                for (ch, cnt) in counts.iter_mut().enumerate() {
                    cnt[row[x * c + ch] as usize] += 1;
                }
            }
        }
    }
    (counts, idx.len())
}

/// The image column of an episode: struct<bytes: PNG, path: frame-NNNNNN.png> per frame.
fn png_column(f: &Frames, sep: &str) -> Result<ArrayRef> {
    let size = f.height * f.width * 3;
    let pngs: Vec<Vec<u8>> = (0..f.frames)
        .into_par_iter()
        .map(|i| {
            crate::util::png::encode_png_rgb(
                &f.data[i * size..(i + 1) * size],
                f.width as u32,
                f.height as u32,
            )
            .with_context(|| format!("frame {i}: PNG encoding failed"))
        })
        .collect::<Result<_>>()?;
    let bytes: ArrayRef = Arc::new(BinaryArray::from_iter_values(pngs.iter()));
    let paths: ArrayRef = Arc::new(StringArray::from(
        (0..f.frames)
            .map(|i| format!("frame{sep}{i:06}.png"))
            .collect::<Vec<_>>(),
    ));
    let DataType::Struct(fields) = image_type() else {
        unreachable!()
    };
    Ok(Arc::new(StructArray::new(fields, vec![bytes, paths], None)))
}

/// Fails early, with a fix, when the ffmpeg CLI or the encoder is missing.
fn check_encoder(ffmpeg: &Path, codec: VideoCodec) -> Result<()> {
    let out = Command::new(ffmpeg)
        .args(["-hide_banner", "-encoders"])
        .stdin(Stdio::null())
        .output()
        .with_context(|| {
            format!(
                "cannot run the ffmpeg CLI ({}): install it (apt-get install ffmpeg) or set UNIMEM_FFMPEG",
                ffmpeg.display()
            )
        })?;
    let list = String::from_utf8_lossy(&out.stdout);
    if !list.split_whitespace().any(|w| w == codec.encoder()) {
        bail!(
            "{} has no {} encoder (use the other video codec, or an ffmpeg build with it)",
            ffmpeg.display(),
            codec.encoder()
        );
    }
    Ok(())
}

/// One ffmpeg process per (camera, file): raw rgb24 on stdin, a CFR mp4 out. Frames are fed from
/// a thread, so cameras encode in parallel and the caller can prepare the next episode.
struct FfmpegStream {
    path: PathBuf,
    tx: Option<SyncSender<Vec<u8>>>,
    feeder: Option<JoinHandle<std::io::Result<()>>>,
    stderr: Option<JoinHandle<Vec<u8>>>,
    child: Option<Child>,
}

impl FfmpegStream {
    fn spawn(
        ffmpeg: &Path,
        path: &Path,
        w: usize,
        h: usize,
        fps: u32,
        opts: &CreateOptions,
    ) -> Result<FfmpegStream> {
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir)
                .with_context(|| format!("{}: cannot create folder", dir.display()))?;
        }
        let mut cmd = Command::new(ffmpeg);
        cmd.args(["-nostdin", "-hide_banner", "-loglevel", "error", "-y"])
            .args([
                "-f",
                "rawvideo",
                "-pix_fmt",
                "rgb24",
                "-s",
                &format!("{w}x{h}"),
            ])
            .args(["-r", &fps.to_string(), "-i", "pipe:0", "-an"])
            .args([
                "-c:v",
                opts.video_codec.encoder(),
                "-g",
                &opts.gop.to_string(),
            ])
            .args(["-crf", &opts.crf.to_string(), "-pix_fmt", "yuv420p"]);
        match opts.video_codec {
            VideoCodec::SvtAv1 => {
                cmd.args(["-preset", &opts.preset().unwrap_or_else(|| "8".into())])
                    .args(["-svtav1-params", "fast-decode=0:lp=1"]);
            }
            VideoCodec::X264 => {
                if let Some(p) = opts.preset() {
                    cmd.args(["-preset", &p]);
                }
                cmd.args(["-threads", "1"]);
            }
        }
        cmd.args([
            "-fflags",
            "+bitexact",
            "-flags:v",
            "+bitexact",
            "-map_metadata",
            "-1",
        ])
        .args(["-movflags", "+faststart", "-f", "mp4"])
        .arg(path)
        .stdin(Stdio::piped())
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
        let mut child = cmd.spawn().with_context(|| {
            format!(
                "cannot start the ffmpeg CLI ({}) for {}: install it (apt-get install ffmpeg) or set UNIMEM_FFMPEG",
                ffmpeg.display(),
                path.display()
            )
        })?;
        let mut stdin = child.stdin.take().unwrap();
        let mut err = child.stderr.take().unwrap();
        let (tx, rx) = sync_channel::<Vec<u8>>(1);
        let feeder = std::thread::spawn(move || -> std::io::Result<()> {
            for buf in rx {
                stdin.write_all(&buf)?;
            }
            Ok(())
        });
        let stderr = std::thread::spawn(move || {
            let mut v = Vec::new();
            let _ = err.read_to_end(&mut v);
            v
        });
        Ok(FfmpegStream {
            path: path.to_path_buf(),
            tx: Some(tx),
            feeder: Some(feeder),
            stderr: Some(stderr),
            child: Some(child),
        })
    }

    fn send(&mut self, frames: Vec<u8>) -> Result<()> {
        let ok = self.tx.as_ref().is_some_and(|tx| tx.send(frames).is_ok());
        if !ok {
            // the feeder stopped: ffmpeg exited; its message says why
            self.shutdown()?;
            bail!("ffmpeg stopped reading frames for {}", self.path.display());
        }
        Ok(())
    }

    fn shutdown(&mut self) -> Result<()> {
        drop(self.tx.take());
        let fed = self.feeder.take().map(|h| h.join());
        let Some(mut child) = self.child.take() else {
            return Ok(());
        };
        let status = child
            .wait()
            .with_context(|| format!("waiting for ffmpeg ({})", self.path.display()))?;
        let log = self
            .stderr
            .take()
            .and_then(|h| h.join().ok())
            .unwrap_or_default();
        let log = String::from_utf8_lossy(&log);
        let tail: String = log
            .chars()
            .rev()
            .take(2000)
            .collect::<Vec<_>>()
            .into_iter()
            .rev()
            .collect();
        if !status.success() {
            bail!(
                "ffmpeg failed ({status}) writing {}: {}",
                self.path.display(),
                tail.trim()
            );
        }
        match fed {
            Some(Ok(Ok(()))) | None => Ok(()),
            Some(Ok(Err(e))) => bail!("feeding frames to ffmpeg for {}: {e}", self.path.display()),
            Some(Err(_)) => bail!("the frame feeder for {} panicked", self.path.display()),
        }
    }

    fn close(mut self) -> Result<()> {
        self.shutdown()
    }
}

impl Drop for FfmpegStream {
    fn drop(&mut self) {
        // not closed: an error or an abandoned writer; the partial file goes with the staging folder
        drop(self.tx.take());
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
        if let Some(h) = self.feeder.take() {
            let _ = h.join();
        }
        if let Some(h) = self.stderr.take() {
            let _ = h.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sample_indices_follow_lerobot() {
        // numpy: np.round(np.linspace(0, n - 1, estimate_num_samples(n))).astype(int)
        assert_eq!(sample_indices(1), vec![0]);
        assert_eq!(sample_indices(5), vec![0, 1, 2, 3, 4]);
        let s = sample_indices(150);
        assert_eq!(s.len(), 100);
        assert_eq!(&s[..6], &[0, 2, 3, 5, 6, 8]);
        assert_eq!(*s.last().unwrap(), 149);
        let s = sample_indices(100_000);
        assert_eq!(s.len(), 5623);
        // (n, len, sum) from numpy via sim/unimem_sim/lerobot_stats.sample_indices
        for (n, len, sum) in [
            (101, 100, 5000),
            (333, 100, 16600),
            (1000, 177, 88412),
            (4567, 555, 1267065),
            (77777, 4657, 181101416),
        ] {
            let s = sample_indices(n);
            assert_eq!((s.len(), s.iter().sum::<usize>()), (len, sum), "n = {n}");
        }
    }
}
