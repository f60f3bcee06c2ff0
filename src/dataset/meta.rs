//! LeRobot metadata: `meta/info.json`, episodes (v2.1 jsonl | v3.0 parquet), tasks, version detection.
//!
//! Format facts: lerobot's `src/lerobot/datasets/lerobot_dataset.py` and `utils.py` (v0.6.1 for v3.0, v0.3.3 for v2.1).

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use arrow::array::{Array, ArrayRef, AsArray, RecordBatch};
use arrow::datatypes::{DataType, Float64Type, Int64Type};
use serde_json::{Map, Value};

use super::parquet_io;

/// The two on-disk layouts unimem reads and writes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Version {
    V21,
    V30,
}

impl Version {
    pub fn parse(s: &str) -> Option<Version> {
        match s {
            "v2.1" => Some(Version::V21),
            "v3.0" => Some(Version::V30),
            _ => None,
        }
    }
    pub fn as_str(self) -> &'static str {
        match self {
            Version::V21 => "v2.1",
            Version::V30 => "v3.0",
        }
    }
}

impl std::fmt::Display for Version {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// One entry of `info.json["features"]`.
#[derive(Clone, Debug)]
pub struct Feature {
    pub name: String,
    pub dtype: String,
    pub shape: Vec<usize>,
    /// The raw JSON entry, kept so that a rewrite preserves keys unimem does not interpret.
    pub raw: Value,
}

impl Feature {
    pub fn is_video(&self) -> bool {
        self.dtype == "video"
    }
    pub fn is_image(&self) -> bool {
        self.dtype == "image"
    }
    pub fn is_camera(&self) -> bool {
        self.is_video() || self.is_image()
    }
    pub fn is_string(&self) -> bool {
        self.dtype == "string"
    }
    pub fn is_numeric(&self) -> bool {
        matches!(
            self.dtype.as_str(),
            "float16"
                | "float32"
                | "float64"
                | "int8"
                | "int16"
                | "int32"
                | "int64"
                | "uint8"
                | "uint16"
                | "uint32"
                | "uint64"
                | "bool"
        )
    }
    /// Number of values per frame (product of the shape).
    pub fn dim(&self) -> usize {
        self.shape.iter().product::<usize>().max(1)
    }
    /// Per-dimension names when given as a flat list of the right length.
    pub fn dim_names(&self) -> Option<Vec<String>> {
        let names = self.raw.get("names")?;
        let list = match names {
            Value::Array(a) => a.clone(),
            Value::Object(o) if o.len() == 1 => o.values().next()?.as_array()?.clone(),
            _ => return None,
        };
        let out: Vec<String> = list
            .iter()
            .filter_map(|v| v.as_str().map(str::to_string))
            .collect();
        (out.len() == self.dim()).then_some(out)
    }
}

/// `meta/info.json`, typed where unimem needs it, raw everywhere else.
#[derive(Clone, Debug)]
pub struct Info {
    pub version: Version,
    pub fps: f64,
    pub robot_type: Option<String>,
    pub features: Vec<Feature>,
    pub total_episodes: usize,
    pub total_frames: usize,
    pub chunks_size: usize,
    pub data_path: String,
    pub video_path: Option<String>,
    pub raw: Map<String, Value>,
}

impl Info {
    pub fn load(path: &Path) -> Result<Info> {
        let text = fs::read_to_string(path).with_context(|| {
            format!(
                "{}: cannot read info.json (is this a LeRobot dataset folder?)",
                path.display()
            )
        })?;
        let raw: Map<String, Value> = serde_json::from_str(&text)
            .with_context(|| format!("{}: not valid JSON", path.display()))?;
        Info::from_raw(raw).with_context(|| format!("{}", path.display()))
    }

    pub fn from_raw(raw: Map<String, Value>) -> Result<Info> {
        let v = raw
            .get("codebase_version")
            .and_then(Value::as_str)
            .ok_or_else(|| anyhow!("missing \"codebase_version\""))?;
        let version = Version::parse(v).ok_or_else(|| {
            anyhow!("unknown codebase_version {v:?}: unimem reads \"v2.1\" and \"v3.0\" (convert older datasets with lerobot first)")
        })?;
        let fps = raw
            .get("fps")
            .and_then(Value::as_f64)
            .ok_or_else(|| anyhow!("missing or non-numeric \"fps\""))?;
        if fps.is_nan() || fps <= 0.0 {
            bail!("\"fps\" must be > 0, got {fps}");
        }
        let feats = raw
            .get("features")
            .and_then(Value::as_object)
            .ok_or_else(|| anyhow!("missing \"features\""))?;
        let mut features = Vec::with_capacity(feats.len());
        for (name, f) in feats {
            let dtype = f
                .get("dtype")
                .and_then(Value::as_str)
                .ok_or_else(|| anyhow!("feature {name:?} has no \"dtype\""))?
                .to_string();
            let shape = f
                .get("shape")
                .and_then(Value::as_array)
                .ok_or_else(|| anyhow!("feature {name:?} has no \"shape\""))?
                .iter()
                .map(|d| {
                    d.as_u64()
                        .map(|d| d as usize)
                        .ok_or_else(|| anyhow!("feature {name:?}: bad shape entry {d}"))
                })
                .collect::<Result<Vec<_>>>()?;
            features.push(Feature {
                name: name.clone(),
                dtype,
                shape,
                raw: f.clone(),
            });
        }
        let get_usize = |k: &str, default: usize| {
            raw.get(k)
                .and_then(Value::as_u64)
                .map(|x| x as usize)
                .unwrap_or(default)
        };
        let data_path = raw
            .get("data_path")
            .and_then(Value::as_str)
            .map(str::to_string)
            .unwrap_or_else(|| default_data_path(version).to_string());
        let video_path = raw
            .get("video_path")
            .and_then(Value::as_str)
            .map(str::to_string);
        Ok(Info {
            version,
            fps,
            robot_type: raw
                .get("robot_type")
                .and_then(Value::as_str)
                .map(str::to_string),
            total_episodes: get_usize("total_episodes", 0),
            total_frames: get_usize("total_frames", 0),
            chunks_size: get_usize("chunks_size", 1000).max(1),
            features,
            data_path,
            video_path,
            raw,
        })
    }

    pub fn feature(&self, name: &str) -> Option<&Feature> {
        self.features.iter().find(|f| f.name == name)
    }
    pub fn video_keys(&self) -> Vec<String> {
        self.features
            .iter()
            .filter(|f| f.is_video())
            .map(|f| f.name.clone())
            .collect()
    }
    pub fn camera_keys(&self) -> Vec<String> {
        self.features
            .iter()
            .filter(|f| f.is_camera())
            .map(|f| f.name.clone())
            .collect()
    }
}

fn default_data_path(v: Version) -> &'static str {
    match v {
        Version::V21 => "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        Version::V30 => "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
    }
}

/// Fills a Python `str.format` template such as `episode_{episode_index:06d}` (only `{k}` and `{k:0Nd}`).
pub fn format_template(
    template: &str,
    vars: &[(&str, &str)],
    ints: &[(&str, i64)],
) -> Result<String> {
    let mut out = String::with_capacity(template.len() + 16);
    let mut rest = template;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let close = rest[open..]
            .find('}')
            .ok_or_else(|| anyhow!("unclosed '{{' in path template {template:?}"))?
            + open;
        let field = &rest[open + 1..close];
        let (key, spec) = field.split_once(':').unwrap_or((field, ""));
        if let Some((_, v)) = vars.iter().find(|(k, _)| *k == key) {
            out.push_str(v);
        } else if let Some((_, v)) = ints.iter().find(|(k, _)| *k == key) {
            let width: usize = spec
                .trim_start_matches('0')
                .trim_end_matches('d')
                .parse()
                .unwrap_or(0);
            out.push_str(&format!("{v:0width$}"));
        } else {
            bail!("path template {template:?} uses unknown field {key:?}");
        }
        rest = &rest[close + 1..];
    }
    out.push_str(rest);
    Ok(out)
}

/// Where one camera's frames of one episode live.
#[derive(Clone, Debug, PartialEq)]
pub struct VideoSegment {
    /// Relative to the dataset root.
    pub path: PathBuf,
    /// Seconds inside the mp4 where the episode starts (0 for v2.1).
    pub from_timestamp: f64,
    pub to_timestamp: f64,
}

/// One episode as the metadata describes it.
#[derive(Clone, Debug)]
pub struct EpisodeMeta {
    pub index: i64,
    pub length: usize,
    pub tasks: Vec<String>,
    /// Data parquet holding the episode, relative to the dataset root.
    pub data_path: PathBuf,
    /// Global `index` range `[from, to)`.
    pub from_index: i64,
    pub to_index: i64,
    /// First row of this episode inside `data_path`.
    pub file_row_offset: usize,
    pub videos: BTreeMap<String, VideoSegment>,
}

/// Everything under `meta/`, loaded once.
#[derive(Clone, Debug)]
pub struct Meta {
    pub root: PathBuf,
    pub info: Info,
    /// Task strings by `task_index`.
    pub tasks: Vec<String>,
    pub episodes: Vec<EpisodeMeta>,
}

impl Meta {
    pub fn load(root: &Path) -> Result<Meta> {
        if !root.is_dir() {
            bail!("{}: no such dataset folder", root.display());
        }
        let info = Info::load(&root.join("meta/info.json"))?;
        let (tasks, episodes) = match info.version {
            Version::V21 => (load_tasks_v21(root)?, load_episodes_v21(root, &info)?),
            Version::V30 => {
                let tasks = load_tasks_v30(root)?;
                (tasks, load_episodes_v30(root, &info)?)
            }
        };
        for (pos, ep) in episodes.iter().enumerate() {
            if ep.index != pos as i64 {
                bail!(
                    "{}: episodes must be dense and sorted: position {pos} holds episode_index {}",
                    root.join("meta").display(),
                    ep.index
                );
            }
        }
        if info.total_episodes != 0 && info.total_episodes != episodes.len() {
            bail!(
                "{}: info.json says total_episodes = {}, but the episode metadata lists {}",
                root.join("meta/info.json").display(),
                info.total_episodes,
                episodes.len()
            );
        }
        let frames: usize = episodes.iter().map(|e| e.length).sum();
        if info.total_frames != 0 && info.total_frames != frames {
            bail!(
                "{}: info.json says total_frames = {}, but the episode lengths add up to {frames}",
                root.join("meta/info.json").display(),
                info.total_frames
            );
        }
        Ok(Meta {
            root: root.to_path_buf(),
            info,
            tasks,
            episodes,
        })
    }

    pub fn total_frames(&self) -> usize {
        self.episodes.iter().map(|e| e.length).sum()
    }
}

fn read_jsonl(path: &Path) -> Result<Vec<Map<String, Value>>> {
    let text =
        fs::read_to_string(path).with_context(|| format!("{}: cannot read", path.display()))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            serde_json::from_str(l)
                .with_context(|| format!("{}:{}: not a JSON object", path.display(), i + 1))
        })
        .collect()
}

fn load_tasks_v21(root: &Path) -> Result<Vec<String>> {
    let path = root.join("meta/tasks.jsonl");
    let mut rows: Vec<(i64, String)> = read_jsonl(&path)?
        .into_iter()
        .enumerate()
        .map(|(i, m)| {
            let idx = m.get("task_index").and_then(Value::as_i64);
            let task = m.get("task").and_then(Value::as_str);
            match (idx, task) {
                (Some(idx), Some(t)) => Ok((idx, t.to_string())),
                _ => Err(anyhow!(
                    "{}:{}: needs \"task_index\" and \"task\"",
                    path.display(),
                    i + 1
                )),
            }
        })
        .collect::<Result<_>>()?;
    rows.sort_by_key(|r| r.0);
    dense_tasks(&path, rows)
}

fn dense_tasks(path: &Path, rows: Vec<(i64, String)>) -> Result<Vec<String>> {
    rows.into_iter()
        .enumerate()
        .map(|(pos, (idx, t))| {
            if idx != pos as i64 {
                bail!(
                    "{}: task indices must be dense from 0; position {pos} has task_index {idx}",
                    path.display()
                );
            }
            Ok(t)
        })
        .collect()
}

fn load_episodes_v21(root: &Path, info: &Info) -> Result<Vec<EpisodeMeta>> {
    let path = root.join("meta/episodes.jsonl");
    let mut rows = read_jsonl(&path)?;
    rows.sort_by_key(|m| {
        m.get("episode_index")
            .and_then(Value::as_i64)
            .unwrap_or(i64::MAX)
    });
    let video_keys = info.video_keys();
    let mut from = 0i64;
    let mut out = Vec::with_capacity(rows.len());
    for (line, m) in rows.iter().enumerate() {
        let index = m
            .get("episode_index")
            .and_then(Value::as_i64)
            .ok_or_else(|| {
                anyhow!(
                    "{}: entry {} has no episode_index",
                    path.display(),
                    line + 1
                )
            })?;
        let length = m
            .get("length")
            .and_then(Value::as_u64)
            .ok_or_else(|| anyhow!("{}: episode {index} has no length", path.display()))?
            as usize;
        let tasks = m
            .get("tasks")
            .and_then(Value::as_array)
            .map(|a| {
                a.iter()
                    .filter_map(|t| t.as_str().map(str::to_string))
                    .collect()
            })
            .unwrap_or_default();
        let chunk = index / info.chunks_size as i64;
        let data_path = format_template(
            &info.data_path,
            &[],
            &[("episode_chunk", chunk), ("episode_index", index)],
        )?;
        let mut videos = BTreeMap::new();
        if let Some(vp) = &info.video_path {
            for key in &video_keys {
                let p = format_template(
                    vp,
                    &[("video_key", key)],
                    &[("episode_chunk", chunk), ("episode_index", index)],
                )?;
                videos.insert(
                    key.clone(),
                    VideoSegment {
                        path: p.into(),
                        from_timestamp: 0.0,
                        to_timestamp: length as f64 / info.fps,
                    },
                );
            }
        }
        out.push(EpisodeMeta {
            index,
            length,
            tasks,
            data_path: data_path.into(),
            from_index: from,
            to_index: from + length as i64,
            file_row_offset: 0,
            videos,
        });
        from += length as i64;
    }
    Ok(out)
}

fn load_tasks_v30(root: &Path) -> Result<Vec<String>> {
    let path = root.join("meta/tasks.parquet");
    let batches = parquet_io::read_all(&path)?;
    let mut rows = Vec::new();
    for b in &batches {
        let idx = column(b, "task_index", &path)?;
        let task = column(b, "task", &path)?;
        let idx =
            as_i64_vec(&idx).with_context(|| format!("{}: column task_index", path.display()))?;
        let task =
            as_string_vec(&task).with_context(|| format!("{}: column task", path.display()))?;
        rows.extend(idx.into_iter().zip(task));
    }
    rows.sort_by_key(|r| r.0);
    dense_tasks(&path, rows)
}

/// Per camera: key, chunk and file indices, from and to timestamps (v3.0 episode columns).
type VideoColumns = (String, Vec<i64>, Vec<i64>, Vec<f64>, Vec<f64>);
fn load_episodes_v30(root: &Path, info: &Info) -> Result<Vec<EpisodeMeta>> {
    let files = parquet_io::glob_sorted(&root.join("meta/episodes"))?;
    if files.is_empty() {
        bail!(
            "{}: no episode metadata files (meta/episodes/chunk-*/file-*.parquet)",
            root.join("meta/episodes").display()
        );
    }
    let video_keys = info.video_keys();
    let mut out = Vec::new();
    for path in &files {
        for b in parquet_io::read_all(path)? {
            let get_i64 = |name: &str| -> Result<Vec<i64>> {
                as_i64_vec(&column(&b, name, path)?)
                    .with_context(|| format!("{}: column {name}", path.display()))
            };
            let index = get_i64("episode_index")?;
            let length = get_i64("length")?;
            let chunk = get_i64("data/chunk_index")?;
            let file = get_i64("data/file_index")?;
            let from = get_i64("dataset_from_index")?;
            let to = get_i64("dataset_to_index")?;
            let tasks = as_list_string_vec(&column(&b, "tasks", path)?)
                .with_context(|| format!("{}: column tasks", path.display()))?;
            let mut vids: Vec<VideoColumns> = Vec::new();
            if let Some(vp) = &info.video_path {
                let _ = vp;
                for key in &video_keys {
                    let pre = format!("videos/{key}/");
                    vids.push((
                        key.clone(),
                        get_i64(&format!("{pre}chunk_index"))?,
                        get_i64(&format!("{pre}file_index"))?,
                        as_f64_vec(&column(&b, &format!("{pre}from_timestamp"), path)?)?,
                        as_f64_vec(&column(&b, &format!("{pre}to_timestamp"), path)?)?,
                    ));
                }
            }
            for r in 0..b.num_rows() {
                let data_path = format_template(
                    &info.data_path,
                    &[],
                    &[("chunk_index", chunk[r]), ("file_index", file[r])],
                )?;
                let mut videos = BTreeMap::new();
                for (key, c, f, from_ts, to_ts) in &vids {
                    let vp = info.video_path.as_deref().unwrap_or_default();
                    let p = format_template(
                        vp,
                        &[("video_key", key)],
                        &[("chunk_index", c[r]), ("file_index", f[r])],
                    )?;
                    videos.insert(
                        key.clone(),
                        VideoSegment {
                            path: p.into(),
                            from_timestamp: from_ts[r],
                            to_timestamp: to_ts[r],
                        },
                    );
                }
                if length[r] < 0 || to[r] - from[r] != length[r] {
                    bail!(
                        "{}: episode {}: length {} disagrees with dataset_from_index..dataset_to_index = {}..{}",
                        path.display(),
                        index[r],
                        length[r],
                        from[r],
                        to[r]
                    );
                }
                out.push(EpisodeMeta {
                    index: index[r],
                    length: length[r] as usize,
                    tasks: tasks[r].clone(),
                    data_path: data_path.into(),
                    from_index: from[r],
                    to_index: to[r],
                    file_row_offset: 0,
                    videos,
                });
            }
        }
    }
    out.sort_by_key(|e| e.index);
    // Row offset inside a shared data file: episodes of one file are contiguous in global index.
    let mut first_in_file: BTreeMap<PathBuf, i64> = BTreeMap::new();
    for e in &out {
        let v = first_in_file
            .entry(e.data_path.clone())
            .or_insert(e.from_index);
        *v = (*v).min(e.from_index);
    }
    for e in &mut out {
        e.file_row_offset = (e.from_index - first_in_file[&e.data_path]) as usize;
    }
    Ok(out)
}

pub(crate) fn column(b: &RecordBatch, name: &str, path: &Path) -> Result<ArrayRef> {
    b.column_by_name(name)
        .cloned()
        .ok_or_else(|| anyhow!("{}: missing column {name:?}", path.display()))
}

pub(crate) fn as_i64_vec(a: &ArrayRef) -> Result<Vec<i64>> {
    let c = arrow::compute::cast(a, &DataType::Int64)?;
    let c = c.as_primitive::<Int64Type>();
    if c.null_count() > 0 {
        bail!("has nulls");
    }
    Ok(c.values().to_vec())
}

pub(crate) fn as_f64_vec(a: &ArrayRef) -> Result<Vec<f64>> {
    let c = arrow::compute::cast(a, &DataType::Float64)?;
    let c = c.as_primitive::<Float64Type>();
    if c.null_count() > 0 {
        bail!("has nulls");
    }
    Ok(c.values().to_vec())
}

pub(crate) fn as_string_vec(a: &ArrayRef) -> Result<Vec<String>> {
    let c = arrow::compute::cast(a, &DataType::Utf8)?;
    let c = c.as_string::<i32>();
    Ok((0..c.len()).map(|i| c.value(i).to_string()).collect())
}

fn as_list_string_vec(a: &ArrayRef) -> Result<Vec<Vec<String>>> {
    let mut out = Vec::with_capacity(a.len());
    match a.data_type() {
        DataType::List(_) => {
            let l = a.as_list::<i32>();
            for i in 0..l.len() {
                out.push(as_string_vec(&l.value(i))?);
            }
        }
        DataType::LargeList(_) => {
            let l = a.as_list::<i64>();
            for i in 0..l.len() {
                out.push(as_string_vec(&l.value(i))?);
            }
        }
        other => bail!("expected a list of strings, found {other}"),
    }
    Ok(out)
}
