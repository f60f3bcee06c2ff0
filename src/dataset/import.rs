//! `unimem import`: a raw episode folder (what the Python recorders write) → a LeRobot dataset
//! through [`DatasetWriter`]. Format: docs/import.md.
//!
//! ```text
//! RAW/manifest.json                 {"format": "unimem-raw/1", "codebase_version", "fps", "robot_type",
//!                                    "features" (lerobot style, index columns left out), "options"}
//! RAW/episode_000000.safetensors    one tensor per feature ([T, D] f32/i64, cameras [T, H, W, 3] u8),
//!                                   the task in the metadata ("task"), string features there too
//!                                   ("string:<feature>": a JSON list of T strings)
//! RAW/extra/…                       copied into the dataset root (e.g. true_events.json)
//! ```

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use serde_json::{Map, Value};

use super::create::{CreateOptions, CreateSummary, DatasetWriter, Frames, VideoCodec};
use super::meta::Version;
use super::writer::ColumnData;
use crate::util::tensor_io::{read_tensors_with_metadata, HostData, HostTensor};

pub const RAW_FORMAT: &str = "unimem-raw/1";

/// A parsed `manifest.json`.
#[derive(Clone, Debug)]
pub struct RawManifest {
    pub version: Version,
    pub fps: u32,
    pub robot_type: Option<String>,
    pub features: Map<String, Value>,
    pub options: CreateOptions,
}

impl RawManifest {
    pub fn load(raw: &Path) -> Result<RawManifest> {
        let path = raw.join("manifest.json");
        let text = std::fs::read_to_string(&path).with_context(|| {
            format!(
                "{}: cannot read (is this a raw episode folder?)",
                path.display()
            )
        })?;
        let m: Map<String, Value> = serde_json::from_str(&text)
            .with_context(|| format!("{}: not a JSON object", path.display()))?;
        RawManifest::from_json(&m).with_context(|| format!("{}", path.display()))
    }

    pub fn from_json(m: &Map<String, Value>) -> Result<RawManifest> {
        for k in m.keys() {
            if !matches!(
                k.as_str(),
                "format" | "codebase_version" | "fps" | "robot_type" | "features" | "options"
            ) {
                bail!("unknown key {k:?}");
            }
        }
        match m.get("format").and_then(Value::as_str) {
            Some(RAW_FORMAT) => {}
            other => bail!("\"format\" must be {RAW_FORMAT:?}, got {other:?}"),
        }
        let v = m
            .get("codebase_version")
            .and_then(Value::as_str)
            .unwrap_or("v3.0");
        let version = Version::parse(v).ok_or_else(|| {
            anyhow!("\"codebase_version\" must be \"v3.0\" or \"v2.1\", got {v:?}")
        })?;
        let fps = m
            .get("fps")
            .and_then(Value::as_u64)
            .filter(|&f| f > 0 && f <= u32::MAX as u64)
            .ok_or_else(|| anyhow!("\"fps\" must be a positive integer"))? as u32;
        let robot_type = match m.get("robot_type") {
            None | Some(Value::Null) => None,
            Some(Value::String(s)) => Some(s.clone()),
            Some(other) => bail!("\"robot_type\" must be a string or null, got {other}"),
        };
        let features = m
            .get("features")
            .and_then(Value::as_object)
            .cloned()
            .ok_or_else(|| anyhow!("missing \"features\" (an object, lerobot style)"))?;
        let mut options = CreateOptions::default();
        if let Some(o) = m.get("options") {
            let o = o
                .as_object()
                .ok_or_else(|| anyhow!("\"options\" must be an object"))?;
            for (k, v) in o {
                let num = || {
                    v.as_f64().filter(|x| *x >= 0.0).ok_or_else(|| {
                        anyhow!("option {k:?} must be a non-negative number, got {v}")
                    })
                };
                match k.as_str() {
                    "video_codec" => {
                        options.video_codec = VideoCodec::parse(v.as_str().unwrap_or_default())
                            .with_context(|| format!("option \"video_codec\" = {v}"))?
                    }
                    "crf" => options.crf = num()? as u32,
                    "g" => options.gop = num()? as u32,
                    "preset" => {
                        options.preset = match v {
                            Value::Null => None,
                            Value::String(s) => Some(s.clone()),
                            Value::Number(n) => Some(n.to_string()),
                            _ => bail!("option \"preset\" must be a string, a number or null"),
                        }
                    }
                    "use_videos" => {
                        options.use_videos = v
                            .as_bool()
                            .ok_or_else(|| anyhow!("option \"use_videos\" must be true or false"))?
                    }
                    "chunks_size" => options.chunks_size = num()? as usize,
                    "data_files_size_in_mb" => options.data_files_size_in_mb = num()?,
                    "video_files_size_in_mb" => options.video_files_size_in_mb = num()?,
                    other => bail!(
                        "unknown option {other:?} (video_codec, crf, g, preset, use_videos, chunks_size, data_files_size_in_mb, video_files_size_in_mb)"
                    ),
                }
            }
        }
        Ok(RawManifest {
            version,
            fps,
            robot_type,
            features,
            options,
        })
    }
}

/// `episode_NNNNNN.safetensors` files, dense from 0.
pub fn raw_episode_files(raw: &Path) -> Result<Vec<PathBuf>> {
    let mut found: BTreeMap<usize, PathBuf> = BTreeMap::new();
    for e in std::fs::read_dir(raw).with_context(|| format!("{}: cannot list", raw.display()))? {
        let p = e?.path();
        let name = p
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        if let Some(num) = name
            .strip_prefix("episode_")
            .and_then(|r| r.strip_suffix(".safetensors"))
        {
            let i: usize = num
                .parse()
                .with_context(|| format!("{}: bad episode file name", p.display()))?;
            found.insert(i, p);
        }
    }
    if found.is_empty() {
        bail!("{}: no episode_NNNNNN.safetensors files", raw.display());
    }
    for (pos, i) in found.keys().enumerate() {
        if *i != pos {
            bail!(
                "{}: episode files must be numbered 0.. without gaps; episode_{pos:06}.safetensors is missing",
                raw.display()
            );
        }
    }
    Ok(found.into_values().collect())
}

/// Files under `RAW/extra/`, relative paths and bytes.
fn extra_files(raw: &Path) -> Result<Vec<(PathBuf, Vec<u8>)>> {
    fn walk(base: &Path, dir: &Path, out: &mut Vec<(PathBuf, Vec<u8>)>) -> Result<()> {
        let mut entries: Vec<PathBuf> = std::fs::read_dir(dir)
            .with_context(|| format!("{}: cannot list", dir.display()))?
            .map(|e| e.map(|e| e.path()))
            .collect::<std::io::Result<_>>()?;
        entries.sort();
        for p in entries {
            if p.is_dir() {
                walk(base, &p, out)?;
            } else {
                let bytes =
                    std::fs::read(&p).with_context(|| format!("{}: cannot read", p.display()))?;
                out.push((p.strip_prefix(base).unwrap().to_path_buf(), bytes));
            }
        }
        Ok(())
    }
    let dir = raw.join("extra");
    let mut out = Vec::new();
    if dir.is_dir() {
        walk(&dir, &dir, &mut out)?;
    }
    Ok(out)
}

fn to_column(name: &str, dtype: &str, dim: usize, t: HostTensor) -> Result<ColumnData> {
    let rows_ok = match t.shape.as_slice() {
        [_] => dim == 1,
        [_, d] => *d == dim,
        _ => false,
    };
    if !rows_ok {
        bail!(
            "tensor {name:?} has shape {:?}, expected [T, {dim}]",
            t.shape
        );
    }
    Ok(match (dtype, t.data) {
        ("float32", HostData::F32(values)) => ColumnData::F32List { dim, values },
        ("int64" | "int32", HostData::I64(values)) => ColumnData::I64List { dim, values },
        ("float64", _) => bail!(
            "feature {name:?}: float64 features are not supported by unimem import yet (store float32)"
        ),
        (d, data) => bail!(
            "tensor {name:?} holds {} values but the feature is {d}",
            match data {
                HostData::F32(_) => "float",
                HostData::I64(_) => "integer",
                HostData::U8(_) => "u8",
            }
        ),
    })
}

fn to_frames(name: &str, t: HostTensor) -> Result<Frames> {
    let [n, h, w, c] = t.shape.as_slice() else {
        bail!(
            "camera tensor {name:?} has shape {:?}, expected [T, H, W, 3]",
            t.shape
        );
    };
    let HostData::U8(data) = t.data else {
        bail!("camera tensor {name:?} must be uint8");
    };
    Ok(Frames {
        frames: *n,
        height: *h,
        width: *w,
        channels: *c,
        data,
    })
}

/// One raw episode: its task, numeric columns and camera frames, by feature name.
pub type RawEpisode = (
    String,
    BTreeMap<String, ColumnData>,
    BTreeMap<String, Frames>,
);

/// Reads one raw episode file.
pub fn read_raw_episode(path: &Path, features: &Map<String, Value>) -> Result<RawEpisode> {
    let (mut tensors, meta) = read_tensors_with_metadata(path)?;
    let task = meta
        .get("task")
        .cloned()
        .ok_or_else(|| anyhow!("no \"task\" in the safetensors metadata"))?;
    let mut cols = BTreeMap::new();
    let mut cams = BTreeMap::new();
    for (name, f) in features {
        let dtype = f.get("dtype").and_then(Value::as_str).unwrap_or_default();
        if dtype == "string" {
            // strings are not tensors: a JSON list of T strings in the metadata
            let key = format!("string:{name}");
            let text = meta
                .get(&key)
                .ok_or_else(|| anyhow!("missing string feature {name:?} (metadata key {key:?})"))?;
            let v: Vec<String> = serde_json::from_str(text).with_context(|| {
                format!("string feature {name:?}: metadata {key:?} must be a JSON list of strings")
            })?;
            cols.insert(name.clone(), ColumnData::Str(v));
            continue;
        }
        let Some(t) = tensors.remove(name) else {
            bail!(
                "missing feature {name:?} (tensors: {})",
                tensors.keys().cloned().collect::<Vec<_>>().join(", ")
            );
        };
        match dtype {
            "video" | "image" => {
                cams.insert(name.clone(), to_frames(name, t)?);
            }
            _ => {
                let dim = f
                    .get("shape")
                    .and_then(Value::as_array)
                    .and_then(|s| s.first())
                    .and_then(Value::as_u64)
                    .unwrap_or(1) as usize;
                cols.insert(name.clone(), to_column(name, dtype, dim, t)?);
            }
        }
    }
    if let Some(k) = tensors.keys().next() {
        bail!("tensor {k:?} is not a declared feature");
    }
    Ok((task, cols, cams))
}

/// The manifest of `raw` and a writer for `out` created from it.
fn open_writer(
    raw: &Path,
    out: &Path,
    overwrite: bool,
    extra: Vec<(PathBuf, Vec<u8>)>,
) -> Result<(RawManifest, DatasetWriter)> {
    let m = RawManifest::load(raw)?;
    let mut opts = m.options.clone();
    opts.overwrite = overwrite;
    opts.extra_files = extra;
    let w = DatasetWriter::create(
        out,
        m.version,
        m.fps,
        m.robot_type.as_deref(),
        &m.features,
        opts,
    )
    .with_context(|| format!("{}: manifest", raw.display()))?;
    Ok((m, w))
}

/// Imports `raw` into a new dataset at `out`. `progress(done, total)` after each episode.
pub fn import_raw(
    raw: &Path,
    out: &Path,
    overwrite: bool,
    progress: &dyn Fn(usize, usize),
) -> Result<CreateSummary> {
    let files = raw_episode_files(raw)?;
    let (m, mut w) = open_writer(raw, out, overwrite, extra_files(raw)?)?;
    for (i, f) in files.iter().enumerate() {
        let (task, cols, cams) =
            read_raw_episode(f, &m.features).with_context(|| format!("{}", f.display()))?;
        w.add_episode(&task, cols, cams)
            .with_context(|| format!("{}", f.display()))?;
        progress(i + 1, files.len());
    }
    w.finish()
}

/// Streaming import: the producer (e.g. the sim recorder) writes `manifest.json` first, then each
/// episode file, and announces it with a line `episode_NNNNNN.safetensors` on `lines`; a line
/// `done` finishes the dataset. Each episode file is deleted once it is written into the dataset,
/// so the raw folder never holds more than a few episodes. The end of `lines` without `done`
/// (the producer died or gave up) abandons the output. `progress(n)` after each episode, and
/// `progress(0)` once the manifest is accepted and the writer created.
pub fn import_follow(
    raw: &Path,
    out: &Path,
    overwrite: bool,
    lines: impl std::io::BufRead,
    progress: &dyn Fn(usize),
) -> Result<CreateSummary> {
    // Extra files are only complete once the producer says `done`.
    let (m, mut w) = open_writer(raw, out, overwrite, Vec::new())?;
    progress(0); // the manifest was accepted
    for line in lines.lines() {
        let line = line.context("reading episode announcements")?;
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        if line == "done" {
            w.set_extra_files(extra_files(raw)?);
            return w.finish();
        }
        let want = format!("episode_{:06}.safetensors", w.num_episodes());
        if line != want {
            bail!("expected the announcement {want:?} or \"done\", got {line:?}");
        }
        let f = raw.join(line);
        let (task, cols, cams) =
            read_raw_episode(&f, &m.features).with_context(|| format!("{}", f.display()))?;
        w.add_episode(&task, cols, cams)
            .with_context(|| format!("{}", f.display()))?;
        std::fs::remove_file(&f).with_context(|| format!("{}: cannot remove", f.display()))?;
        progress(w.num_episodes());
    }
    bail!(
        "the episode stream ended without \"done\" after {} episodes; nothing was written",
        w.num_episodes()
    )
}
