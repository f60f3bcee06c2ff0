//! Streaming per-episode frame tables: one episode in memory at a time.

use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use arrow::array::{Array, ArrayRef, AsArray, RecordBatch};
use arrow::datatypes::{DataType, Float64Type};

use super::meta::{as_i64_vec, EpisodeMeta, Meta};
use super::{mp4, parquet_io};

/// An opened LeRobot dataset (v2.1 or v3.0).
#[derive(Clone, Debug)]
pub struct Dataset {
    pub meta: Meta,
}

/// One episode's frames as an Arrow table, in file column order.
#[derive(Clone, Debug)]
pub struct Episode {
    pub meta: EpisodeMeta,
    pub batch: RecordBatch,
}

impl Dataset {
    /// Opens and validates the metadata; checks that every data and video file exists and that
    /// every mp4 is structurally whole (no decoding).
    pub fn open(root: &Path) -> Result<Dataset> {
        let meta = Meta::load(root)?;
        let ds = Dataset { meta };
        for ep in &ds.meta.episodes {
            let p = ds.path(&ep.data_path);
            if !p.is_file() {
                bail!(
                    "{}: data file of episode {} is missing",
                    p.display(),
                    ep.index
                );
            }
            for (key, seg) in &ep.videos {
                let vp = ds.path(&seg.path);
                mp4::check_structure(&vp)
                    .with_context(|| format!("episode {}, camera {key}", ep.index))?;
            }
        }
        Ok(ds)
    }

    pub fn root(&self) -> &Path {
        &self.meta.root
    }
    pub fn path(&self, rel: &Path) -> PathBuf {
        self.meta.root.join(rel)
    }
    pub fn num_episodes(&self) -> usize {
        self.meta.episodes.len()
    }
    pub fn episode_meta(&self, index: usize) -> Result<&EpisodeMeta> {
        self.meta.episodes.get(index).ok_or_else(|| {
            anyhow!(
                "{}: no episode {index} (the dataset has {})",
                self.root().display(),
                self.num_episodes()
            )
        })
    }

    /// Reads one episode and checks it against the metadata: row count, `episode_index`,
    /// `frame_index`, declared features present, and no NaN/inf in numeric features.
    pub fn read_episode(&self, index: usize) -> Result<Episode> {
        self.read_episode_columns(index, None)
    }

    /// Like [`read_episode`](Self::read_episode) but decodes only `columns` (plus the index columns).
    pub fn read_episode_columns(&self, index: usize, columns: Option<&[&str]>) -> Result<Episode> {
        let ep = self.episode_meta(index)?.clone();
        let path = self.path(&ep.data_path);
        let with_index: Option<Vec<&str>> = columns.map(|c| {
            let mut v: Vec<&str> = c.to_vec();
            for k in ["episode_index", "frame_index"] {
                if !v.contains(&k) {
                    v.push(k);
                }
            }
            v
        });
        let batch =
            parquet_io::read_rows(&path, ep.file_row_offset, ep.length, with_index.as_deref())
                .with_context(|| format!("episode {}", ep.index))?;
        let episode = Episode { meta: ep, batch };
        self.validate(&episode, &path, columns)?;
        Ok(episode)
    }

    fn validate(&self, ep: &Episode, path: &Path, columns: Option<&[&str]>) -> Result<()> {
        let e = ep.meta.index;
        if ep.batch.num_rows() != ep.meta.length {
            bail!(
                "{}: episode {e}: metadata says {} frames, the data holds {}",
                path.display(),
                ep.meta.length,
                ep.batch.num_rows()
            );
        }
        let wanted = |name: &str| columns.is_none_or(|c| c.contains(&name));
        for f in &self.meta.info.features {
            if f.is_video() || !wanted(&f.name) {
                continue;
            }
            if ep.batch.column_by_name(&f.name).is_none() {
                bail!("{}: episode {e}: feature {:?} is declared in info.json but absent from the data", path.display(), f.name);
            }
        }
        if let Some(col) = ep.batch.column_by_name("episode_index") {
            let v = as_i64_vec(col)
                .with_context(|| format!("{}: column episode_index", path.display()))?;
            if let Some((row, bad)) = v.iter().enumerate().find(|(_, &x)| x != e) {
                bail!(
                    "{}: episode {e}: frame {row} has episode_index {bad}",
                    path.display()
                );
            }
        }
        if let Some(col) = ep.batch.column_by_name("frame_index") {
            let v = as_i64_vec(col)
                .with_context(|| format!("{}: column frame_index", path.display()))?;
            if let Some((row, bad)) = v.iter().enumerate().find(|(i, &x)| x != *i as i64) {
                bail!(
                    "{}: episode {e}: row {row} has frame_index {bad}, expected {row}",
                    path.display()
                );
            }
        }
        for f in &self.meta.info.features {
            if !f.is_numeric() || !wanted(&f.name) || !f.dtype.starts_with("float") {
                continue;
            }
            let (dim, values) = ep.numeric(&f.name)?;
            if let Some(pos) = values.iter().position(|v| !v.is_finite()) {
                bail!(
                    "{}: episode {e}, column {:?}, frame {}, dim {}: value {} is not finite",
                    path.display(),
                    f.name,
                    pos / dim,
                    pos % dim,
                    values[pos]
                );
            }
        }
        Ok(())
    }

    /// Streams episodes in order.
    pub fn episodes(&self) -> impl Iterator<Item = Result<Episode>> + '_ {
        (0..self.num_episodes()).map(move |i| self.read_episode(i))
    }

    /// Numeric features stored in parquet (not cameras, not strings).
    pub fn numeric_features(&self) -> Vec<String> {
        self.meta
            .info
            .features
            .iter()
            .filter(|f| f.is_numeric())
            .map(|f| f.name.clone())
            .collect()
    }
}

impl Episode {
    pub fn len(&self) -> usize {
        self.batch.num_rows()
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    pub fn column(&self, name: &str) -> Result<&ArrayRef> {
        self.batch
            .column_by_name(name)
            .ok_or_else(|| anyhow!("episode {}: no column {name:?}", self.meta.index))
    }

    /// A numeric column as row-major f64 values and its per-frame width. Scalars, fixed-size
    /// lists and variable lists (of equal length) are all accepted.
    pub fn numeric(&self, name: &str) -> Result<(usize, Vec<f64>)> {
        numeric_values(self.column(name)?)
            .with_context(|| format!("episode {}, column {name:?}", self.meta.index))
    }

    /// The PNG bytes of an image-dtype column at `row`.
    pub fn image_png(&self, name: &str, row: usize) -> Result<&[u8]> {
        let col = self.column(name)?;
        let s = col.as_struct_opt().ok_or_else(|| {
            anyhow!(
                "episode {}, column {name:?}: not an image struct column",
                self.meta.index
            )
        })?;
        let bytes = s.column_by_name("bytes").ok_or_else(|| {
            anyhow!(
                "episode {}, column {name:?}: image struct has no \"bytes\"",
                self.meta.index
            )
        })?;
        let bin = bytes
            .as_binary_opt::<i32>()
            .ok_or_else(|| anyhow!("column {name:?}: \"bytes\" is not binary"))?;
        if row >= bin.len() || bin.is_null(row) {
            bail!(
                "episode {}, column {name:?}, frame {row}: no image",
                self.meta.index
            );
        }
        Ok(bin.value(row))
    }

    /// Decodes the image of an image-dtype column at `row` to RGB8 (HWC).
    pub fn image_rgb(&self, name: &str, row: usize) -> Result<(u32, u32, Vec<u8>)> {
        let bytes = self.image_png(name, row)?;
        crate::util::png::decode_png_rgb(bytes)
            .with_context(|| format!("episode {}, column {name:?}, frame {row}", self.meta.index))
    }
}

/// Flattens a numeric Arrow column to f64 values; returns (per-row width, values).
pub fn numeric_values(col: &ArrayRef) -> Result<(usize, Vec<f64>)> {
    let n = col.len();
    match col.data_type() {
        DataType::FixedSizeList(_, w) => {
            let l = col.as_fixed_size_list();
            if l.null_count() > 0 {
                bail!("has null rows");
            }
            let vals = flat_f64(l.values())?;
            Ok((
                *w as usize,
                vals[l.offset() * *w as usize..(l.offset() + n) * *w as usize].to_vec(),
            ))
        }
        DataType::List(_) | DataType::LargeList(_) => {
            let mut out = Vec::new();
            let mut width = None;
            for i in 0..n {
                let v = if let DataType::List(_) = col.data_type() {
                    col.as_list::<i32>().value(i)
                } else {
                    col.as_list::<i64>().value(i)
                };
                let w = *width.get_or_insert(v.len());
                if v.len() != w {
                    bail!("row {i} has {} values, row 0 has {w}", v.len());
                }
                out.extend(flat_f64(&v)?);
            }
            Ok((width.unwrap_or(1), out))
        }
        _ => Ok((1, flat_f64(col)?)),
    }
}

fn flat_f64(a: &ArrayRef) -> Result<Vec<f64>> {
    if a.null_count() > 0 {
        bail!("has nulls");
    }
    let c = arrow::compute::cast(a, &DataType::Float64)
        .map_err(|e| anyhow!("not numeric ({}): {e}", a.data_type()))?;
    Ok(c.as_primitive::<Float64Type>().values().to_vec())
}

/// What `unimem info --json` prints.
pub fn summary(ds: &Dataset) -> serde_json::Value {
    let m = &ds.meta;
    serde_json::json!({
        "root": ds.root().display().to_string(),
        "codebase_version": m.info.version.as_str(),
        "robot_type": m.info.robot_type,
        "fps": m.info.fps,
        "episodes": m.episodes.len(),
        "frames": m.total_frames(),
        "features": m.info.features.iter().map(|f| serde_json::json!({"name": f.name, "dtype": f.dtype, "shape": f.shape, "names": f.dim_names()})).collect::<Vec<_>>(),
        "cameras": m.info.camera_keys(),
        "tasks": m.tasks,
        "episode_lengths": m.episodes.iter().map(|e| e.length).collect::<Vec<_>>(),
    })
}
