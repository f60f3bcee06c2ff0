//! Same-version output with added per-frame columns. Every existing column, video and metadata
//! file is kept as it was; new columns are declared in info.json and get stats. The output is
//! built in a staging folder beside the destination and moved into place at the end.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::fs;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{anyhow, bail, Context, Result};
use arrow::array::{
    Array, ArrayRef, FixedSizeListArray, Float32Array, Float64Array, Int64Array, ListArray,
    RecordBatch, StringArray,
};
use arrow::buffer::OffsetBuffer;
use arrow::datatypes::{DataType, Field, Schema};
use rayon::prelude::*;
use serde_json::{json, Map, Value};

use super::meta::{Feature, Version};
use super::parquet_io::{self, ParquetSink};
use super::reader::{numeric_values, Dataset, Episode};
use super::stats::{self, FeatureStats, QUANTILES};
use crate::util::atomic::{self, StagingDir};

/// Values of a new per-frame column for one episode.
#[derive(Clone, Debug, PartialEq)]
pub enum ColumnData {
    I64(Vec<i64>),
    F32(Vec<f32>),
    F64(Vec<f64>),
    Str(Vec<String>),
    /// Strings stored once each, and per row the index of its string: a History column has a
    /// few distinct values over thousands of frames, and a `String` per frame was an allocation
    /// (and a copy) per frame.
    StrIndexed {
        values: Vec<String>,
        rows: Vec<u32>,
    },
    /// Row-major, `values.len() == rows * dim`.
    F32List {
        dim: usize,
        values: Vec<f32>,
    },
    /// Row-major, `values.len() == rows * dim`.
    F64List {
        dim: usize,
        values: Vec<f64>,
    },
    /// Row-major, `values.len() == rows * dim`.
    I64List {
        dim: usize,
        values: Vec<i64>,
    },
}

impl ColumnData {
    /// Rows (frames); a list whose length is not a multiple of `dim` rounds down.
    pub fn rows(&self) -> usize {
        match self {
            ColumnData::I64(v) => v.len(),
            ColumnData::F32(v) => v.len(),
            ColumnData::F64(v) => v.len(),
            ColumnData::Str(v) => v.len(),
            ColumnData::StrIndexed { rows, .. } => rows.len(),
            ColumnData::F32List { dim, values } => values.len() / (*dim).max(1),
            ColumnData::F64List { dim, values } => values.len() / (*dim).max(1),
            ColumnData::I64List { dim, values } => values.len() / (*dim).max(1),
        }
    }
    /// Number of values, all rows together.
    pub fn len_values(&self) -> usize {
        match self {
            ColumnData::I64(v) | ColumnData::I64List { values: v, .. } => v.len(),
            ColumnData::F32(v) | ColumnData::F32List { values: v, .. } => v.len(),
            ColumnData::F64(v) | ColumnData::F64List { values: v, .. } => v.len(),
            ColumnData::Str(v) => v.len(),
            ColumnData::StrIndexed { rows, .. } => rows.len(),
        }
    }
    pub fn dtype_shape(&self) -> (&'static str, usize) {
        match self {
            ColumnData::I64(_) => ("int64", 1),
            ColumnData::F32(_) => ("float32", 1),
            ColumnData::F64(_) => ("float64", 1),
            ColumnData::Str(_) | ColumnData::StrIndexed { .. } => ("string", 1),
            ColumnData::F32List { dim, .. } => ("float32", *dim),
            ColumnData::F64List { dim, .. } => ("float64", *dim),
            ColumnData::I64List { dim, .. } => ("int64", *dim),
        }
    }
    /// The values as one flat Arrow array (row-major, no list wrapping).
    pub fn flat_arrow(&self) -> ArrayRef {
        if let Some(a) = self.string_array() {
            return Arc::new(a);
        }
        match self {
            ColumnData::I64(v) | ColumnData::I64List { values: v, .. } => {
                Arc::new(Int64Array::from(v.clone()))
            }
            ColumnData::F32(v) | ColumnData::F32List { values: v, .. } => {
                Arc::new(Float32Array::from(v.clone()))
            }
            ColumnData::F64(v) | ColumnData::F64List { values: v, .. } => {
                Arc::new(Float64Array::from(v.clone()))
            }
            ColumnData::Str(_) | ColumnData::StrIndexed { .. } => unreachable!("returned above"),
        }
    }
    /// A string column as one Arrow array, copied from borrowed values (no `String` per row);
    /// `None` for a numeric column.
    pub fn string_array(&self) -> Option<StringArray> {
        match self {
            ColumnData::Str(v) => Some(StringArray::from_iter_values(v)),
            ColumnData::StrIndexed { values, rows } => Some(StringArray::from_iter_values(
                rows.iter().map(|&i| &values[i as usize]),
            )),
            _ => None,
        }
    }
    fn to_arrow(&self) -> ArrayRef {
        if let Some(a) = self.string_array() {
            return Arc::new(a);
        }
        match self {
            ColumnData::F64List { dim, .. } | ColumnData::I64List { dim, .. } => {
                let flat = self.flat_arrow();
                let field = Arc::new(Field::new("element", flat.data_type().clone(), true));
                Arc::new(FixedSizeListArray::new(field, *dim as i32, flat, None))
            }
            ColumnData::I64(v) => Arc::new(Int64Array::from(v.clone())),
            ColumnData::F32(v) => Arc::new(Float32Array::from(v.clone())),
            ColumnData::F64(v) => Arc::new(Float64Array::from(v.clone())),
            ColumnData::Str(_) | ColumnData::StrIndexed { .. } => unreachable!("returned above"),
            ColumnData::F32List { dim, values } => {
                let field = Arc::new(Field::new("element", DataType::Float32, true));
                Arc::new(FixedSizeListArray::new(
                    field,
                    *dim as i32,
                    Arc::new(Float32Array::from(values.clone())),
                    None,
                ))
            }
        }
    }
}

/// A per-frame column to add (or replace, when the name exists).
#[derive(Clone, Debug)]
pub struct NewColumn {
    pub name: String,
    pub data: ColumnData,
    /// Extra keys for the info.json feature entry, e.g. `{"names": [...], "info": {...}}`.
    pub feature_extra: Map<String, Value>,
}

impl NewColumn {
    pub fn new(name: impl Into<String>, data: ColumnData) -> NewColumn {
        NewColumn {
            name: name.into(),
            data,
            feature_extra: Map::new(),
        }
    }
}

#[derive(Clone, Debug, Default)]
pub struct WriteOptions {
    pub overwrite: bool,
    /// The columns `add` reads (`None`: all). The episodes `add` sees hold only these and the
    /// index columns; every other column is copied to the output without being decoded.
    pub columns: Option<Vec<String>>,
    /// Extra files written into the output, relative to its root (e.g. `meta/events.jsonl`).
    pub extra_files: Vec<(PathBuf, Vec<u8>)>,
}

#[derive(Clone, Debug)]
pub struct WriteSummary {
    pub episodes: usize,
    pub frames: usize,
    pub data_files: usize,
    pub new_features: Vec<String>,
}

/// The new columns' (name, dtype, width).
type NewSig = Vec<(String, &'static str, usize)>;
/// One episode's rewritten batch, its new columns (name, dtype, width) and their stats.
type BuiltEpisode = (RecordBatch, NewSig, BTreeMap<String, FeatureStats>);
/// Writes `src` to `out` in the same version, adding the columns that `add` returns per episode.
/// `add` runs in parallel; the result does not depend on the thread count.
pub fn write_dataset<F>(
    src: &Dataset,
    out: &Path,
    opts: &WriteOptions,
    add: F,
    progress: &(dyn Fn() + Sync),
) -> Result<WriteSummary>
where
    F: Fn(&Episode) -> Result<Vec<NewColumn>> + Sync,
{
    atomic::check_output(out, opts.overwrite)?;
    if out
        .canonicalize()
        .ok()
        .is_some_and(|o| src.root().canonicalize().ok() == Some(o))
    {
        bail!(
            "{}: output and input are the same folder; write to a new folder",
            out.display()
        );
    }
    let stage = StagingDir::new(out)?;
    let root = stage.path.clone();
    let version = src.meta.info.version;

    // Group episodes by data file, in file order.
    let mut files: BTreeMap<PathBuf, Vec<usize>> = BTreeMap::new();
    for (i, e) in src.meta.episodes.iter().enumerate() {
        files.entry(e.data_path.clone()).or_default().push(i);
    }
    for eps in files.values_mut() {
        eps.sort_by_key(|&i| src.meta.episodes[i].file_row_offset);
    }

    let extras_seen: std::sync::Mutex<BTreeMap<String, Value>> = Default::default();
    // Each file is read, extended and written on its own; episodes within a file in parallel.
    type FileResult = (
        Vec<(String, &'static str, usize)>,
        Vec<BTreeMap<String, FeatureStats>>,
        Vec<usize>,
    );
    let results: Vec<FileResult> = files
        .par_iter()
        .map(|(rel, eps)| -> Result<FileResult> {
            let src_path = src.root().join(rel);
            // The episodes must tile the file for its row groups to be copied as they are.
            let mut at = 0;
            let tiles = eps.iter().all(|&i| {
                let e = &src.meta.episodes[i];
                let ok = e.file_row_offset == at;
                at += e.length;
                ok
            }) && parquet_io::row_count(&src_path)? == at;
            let done = |cols: &[NewColumn]| {
                let mut seen = extras_seen.lock().unwrap();
                for c in cols {
                    seen.entry(c.name.clone())
                        .or_insert_with(|| Value::Object(c.feature_extra.clone()));
                }
                drop(seen);
                progress();
            };
            let check_sig = |sigs: &mut dyn Iterator<Item = &NewSig>| -> Result<NewSig> {
                let first = sigs.next().cloned().unwrap_or_default();
                for sig in sigs {
                    if *sig != first {
                        bail!(
                            "new columns differ between episodes of {}: {:?} vs {:?}",
                            rel.display(),
                            sig,
                            first
                        );
                    }
                }
                Ok(first)
            };
            if tiles {
                let read: Option<Vec<&str>> = opts
                    .columns
                    .as_ref()
                    .map(|c| c.iter().map(String::as_str).collect());
                let built: Vec<NewArrays> = per_episode(
                    eps,
                    &|i| src.read_episode_columns(i, read.as_deref()),
                    &add,
                    &|ep, cols| new_arrays(ep, cols),
                    &done,
                )?;
                let schema_sig = check_sig(&mut built.iter().map(|b| &b.1))?;
                // One array per new column for the whole file, episodes in row order.
                let mut extra = Vec::with_capacity(schema_sig.len());
                for j in 0..schema_sig.len() {
                    let parts: Vec<&dyn Array> = built.iter().map(|b| b.0[j].1.as_ref()).collect();
                    extra.push((built[0].0[j].0.clone(), arrow::compute::concat(&parts)?));
                }
                let names: BTreeSet<&str> = schema_sig.iter().map(|s| s.0.as_str()).collect();
                parquet_io::splice_columns(
                    &src_path,
                    &root.join(rel),
                    &|name| names.contains(name),
                    &extra,
                    &|old, fields| {
                        output_metadata(
                            old,
                            fields,
                            !extra.is_empty(),
                            &src.meta.info.features,
                            version,
                        )
                    },
                )?;
                return Ok((
                    schema_sig,
                    built.into_iter().map(|b| b.2).collect(),
                    eps.clone(),
                ));
            }
            let built: Vec<BuiltEpisode> = per_episode(
                eps,
                &|i| src.read_episode(i),
                &add,
                &|ep, cols| extend_batch(ep, cols, &src.meta.info.features, version),
                &done,
            )?;
            let schema_sig = check_sig(&mut built.iter().map(|b| &b.1))?;
            let mut sink: Option<ParquetSink> = None;
            for (b, _, _) in &built {
                if sink.is_none() {
                    sink = Some(ParquetSink::create(&root.join(rel), b.schema())?);
                }
                sink.as_mut().unwrap().write_group(b)?;
            }
            if let Some(s) = sink {
                s.finish()?;
            }
            Ok((
                schema_sig,
                built.into_iter().map(|b| b.2).collect(),
                eps.clone(),
            ))
        })
        .collect::<Vec<_>>()
        .into_iter()
        .collect::<Result<_>>()?;

    let sig = results.first().map(|r| r.0.clone()).unwrap_or_default();
    if let Some(r) = results.iter().find(|r| r.0 != sig) {
        bail!(
            "new columns differ between data files: {:?} vs {:?}",
            r.0,
            sig
        );
    }
    let mut ep_stats: Vec<BTreeMap<String, FeatureStats>> =
        vec![BTreeMap::new(); src.num_episodes()];
    for (_, stats, eps) in &results {
        for (s, &i) in stats.iter().zip(eps) {
            ep_stats[i] = s.clone();
        }
    }

    // Features: drop replaced ones, append the new ones.
    let new_names: BTreeSet<&str> = sig.iter().map(|(n, _, _)| n.as_str()).collect();
    let mut info = src.meta.info.raw.clone();
    let feats = info
        .get_mut("features")
        .and_then(Value::as_object_mut)
        .ok_or_else(|| anyhow!("info.json has no features"))?;
    feats.retain(|k, _| !new_names.contains(k.as_str()));
    let first_extra = extras_seen.into_inner().unwrap();
    for (name, dtype, dim) in &sig {
        let mut f = Map::new();
        f.insert("dtype".into(), json!(dtype));
        f.insert("shape".into(), json!([dim]));
        f.insert("names".into(), Value::Null);
        if let Some(Value::Object(extra)) = first_extra.get(name) {
            f.extend(extra.clone());
        }
        feats.insert(name.clone(), Value::Object(f));
    }
    write_json_file(&root.join("meta/info.json"), &Value::Object(info))?;

    // Dataset-level stats of the new numeric columns (merging per-episode values exactly would need
    // the raw values; the columns are re-read from the staged output, parquet only).
    let numeric_new: Vec<String> = sig
        .iter()
        .filter(|(_, d, _)| *d != "string")
        .map(|(n, _, _)| n.clone())
        .collect();

    // Copy every other file unchanged.
    let rewritten: BTreeSet<PathBuf> = files
        .keys()
        .cloned()
        .chain(
            [
                "meta/info.json",
                "meta/episodes_stats.jsonl",
                "meta/stats.json",
            ]
            .iter()
            .map(PathBuf::from),
        )
        .collect();
    copy_tree(src.root(), &root, &rewritten, version)?;

    match version {
        Version::V21 => {
            let ints: BTreeSet<&str> = sig
                .iter()
                .filter(|(_, d, _)| d.starts_with("int"))
                .map(|(n, _, _)| n.as_str())
                .collect();
            write_episodes_stats_v21(src, &root, &ep_stats, &new_names, &ints)?
        }
        Version::V30 => {
            write_episodes_v30(src, &root, &ep_stats, &new_names)?;
        }
    }
    if !numeric_new.is_empty() || src.root().join("meta/stats.json").exists() {
        update_stats_json(src, &root, &numeric_new, &new_names)?;
    }
    for (rel, bytes) in &opts.extra_files {
        atomic::write_file(&root.join(rel), bytes)?;
    }

    // The staged folder must read back as a valid dataset before it replaces anything.
    let staged = Dataset::open(&root).context("the staged output does not read back")?;
    if staged.meta.total_frames() != src.meta.total_frames() {
        bail!(
            "staged output has {} frames, input {}",
            staged.meta.total_frames(),
            src.meta.total_frames()
        );
    }
    stage.commit(out, opts.overwrite)?;
    Ok(WriteSummary {
        episodes: src.num_episodes(),
        frames: src.meta.total_frames(),
        data_files: files.len(),
        new_features: sig.iter().map(|s| s.0.clone()).collect(),
    })
}

/// Reads each episode with `read`, asks `add` for its new columns and builds a `T` from them
/// with `make`, episodes in parallel; `done` sees each episode's columns once it is built. The
/// first failing episode in order is the error, whatever the thread timing.
fn per_episode<T: Send>(
    eps: &[usize],
    read: &(dyn Fn(usize) -> Result<Episode> + Sync),
    add: &(dyn Fn(&Episode) -> Result<Vec<NewColumn>> + Sync),
    make: &(dyn Fn(&Episode, &[NewColumn]) -> Result<T> + Sync),
    done: &(dyn Fn(&[NewColumn]) + Sync),
) -> Result<Vec<T>> {
    eps.par_iter()
        .map(|&i| {
            let ep = read(i)?;
            let cols = add(&ep).with_context(|| format!("episode {}", ep.meta.index))?;
            let r = make(&ep, &cols)?;
            done(&cols);
            Ok(r)
        })
        .collect::<Vec<_>>()
        .into_iter()
        .collect()
}

type ExtendResult = (
    RecordBatch,
    Vec<(String, &'static str, usize)>,
    BTreeMap<String, FeatureStats>,
);

/// One episode's new columns as arrow arrays with their fields, (name, dtype, width) and stats.
type NewArrays = (
    Vec<(Arc<Field>, ArrayRef)>,
    Vec<(String, &'static str, usize)>,
    BTreeMap<String, FeatureStats>,
);

fn new_arrays(ep: &Episode, cols: &[NewColumn]) -> Result<NewArrays> {
    let n = ep.len();
    let mut arrays = Vec::new();
    let mut sig = Vec::new();
    let mut st = BTreeMap::new();
    for c in cols {
        if c.data.rows() != n {
            bail!(
                "episode {}: new column {:?} has {} rows, the episode has {n}",
                ep.meta.index,
                c.name,
                c.data.rows()
            );
        }
        if c.name.contains('/') {
            bail!(
                "new column {:?}: LeRobot feature names must not contain '/'",
                c.name
            );
        }
        let a = c.data.to_arrow();
        let field = Arc::new(Field::new(&c.name, a.data_type().clone(), true));
        let (dtype, dim) = c.data.dtype_shape();
        if dtype != "string" {
            let (d, v) = numeric_values(&a)?;
            if let Some(p) = v.iter().position(|x| !x.is_finite()) {
                bail!(
                    "episode {}, new column {:?}, frame {}: value is not finite",
                    ep.meta.index,
                    c.name,
                    p / d
                );
            }
            let fake = Episode {
                meta: ep.meta.clone(),
                batch: RecordBatch::try_new(
                    Arc::new(Schema::new(vec![Field::new(
                        "x",
                        a.data_type().clone(),
                        true,
                    )])),
                    vec![a.clone()],
                )?,
            };
            let s = stats::episode_stats(&fake, &["x".to_string()])?
                .remove("x")
                .unwrap();
            st.insert(c.name.clone(), s);
        }
        arrays.push((field, a));
        sig.push((c.name.clone(), dtype, dim));
    }
    Ok((arrays, sig, st))
}

/// The key-value metadata of a rewritten file: `old`'s, with the `huggingface` features
/// recomputed for the final `fields` (and pandas' dropped, since it would describe old columns).
fn output_metadata(
    old: &HashMap<String, String>,
    fields: &[Arc<Field>],
    changed: bool,
    features: &[Feature],
    version: Version,
) -> HashMap<String, String> {
    let mut md = old.clone();
    if changed || !md.contains_key("huggingface") {
        md.remove("pandas");
        let bare = Schema::new(fields.to_vec());
        md.insert(
            "huggingface".into(),
            huggingface_metadata(&bare, features, version),
        );
    }
    md
}

fn extend_batch(
    ep: &Episode,
    cols: &[NewColumn],
    features: &[Feature],
    version: Version,
) -> Result<ExtendResult> {
    let replaced: BTreeSet<&str> = cols.iter().map(|c| c.name.as_str()).collect();
    let old = ep.batch.schema();
    let mut fields: Vec<Arc<Field>> = Vec::new();
    let mut arrays: Vec<ArrayRef> = Vec::new();
    for (i, f) in old.fields().iter().enumerate() {
        if !replaced.contains(f.name().as_str()) {
            fields.push(f.clone());
            arrays.push(ep.batch.column(i).clone());
        }
    }
    let (new, sig, st) = new_arrays(ep, cols)?;
    for (f, a) in new {
        fields.push(f);
        arrays.push(a);
    }
    let md = output_metadata(old.metadata(), &fields, !cols.is_empty(), features, version);
    let schema = Arc::new(Schema::new(fields).with_metadata(md));
    let batch = RecordBatch::try_new(schema, arrays)?;
    Ok((batch, sig, st))
}

/// Fills in the `huggingface` schema metadata for the final schema (version-specific spelling).
pub fn huggingface_metadata(schema: &Schema, features: &[Feature], version: Version) -> String {
    let list_type = match version {
        Version::V21 => "Sequence",
        Version::V30 => "List",
    };
    let mut m = Map::new();
    for f in schema.fields() {
        let feat = features.iter().find(|x| &x.name == f.name());
        let v = match (feat, f.data_type()) {
            (Some(x), _) if x.is_image() => json!({"_type": "Image"}),
            (_, DataType::FixedSizeList(inner, n)) => {
                json!({"feature": {"dtype": arrow_dtype_name(inner.data_type()), "_type": "Value"}, "length": n, "_type": list_type})
            }
            (_, DataType::List(inner)) => {
                json!({"feature": {"dtype": arrow_dtype_name(inner.data_type()), "_type": "Value"}, "_type": list_type})
            }
            (_, dt) => json!({"dtype": arrow_dtype_name(dt), "_type": "Value"}),
        };
        m.insert(f.name().clone(), v);
    }
    json!({"info": {"features": m}}).to_string()
}

fn arrow_dtype_name(dt: &DataType) -> &'static str {
    match dt {
        DataType::Float16 => "float16",
        DataType::Float32 => "float32",
        DataType::Float64 => "float64",
        DataType::Int8 => "int8",
        DataType::Int16 => "int16",
        DataType::Int32 => "int32",
        DataType::Int64 => "int64",
        DataType::UInt8 => "uint8",
        DataType::UInt16 => "uint16",
        DataType::UInt32 => "uint32",
        DataType::UInt64 => "uint64",
        DataType::Boolean => "bool",
        DataType::Utf8 | DataType::LargeUtf8 => "string",
        DataType::Binary | DataType::LargeBinary => "binary",
        _ => "null",
    }
}

fn copy_tree(src: &Path, dst: &Path, skip: &BTreeSet<PathBuf>, version: Version) -> Result<()> {
    fn walk(base: &Path, dir: &Path, out: &mut Vec<PathBuf>) -> Result<()> {
        for e in fs::read_dir(dir).with_context(|| format!("{}: cannot list", dir.display()))? {
            let p = e?.path();
            if p.is_dir() {
                walk(base, &p, out)?;
            } else {
                out.push(p.strip_prefix(base).unwrap().to_path_buf());
            }
        }
        Ok(())
    }
    let mut all = Vec::new();
    walk(src, src, &mut all)?;
    for rel in all {
        let name = rel.to_string_lossy();
        let is_data = name.starts_with("data/") && name.ends_with(".parquet");
        let is_ep_meta = version == Version::V30 && name.starts_with("meta/episodes/");
        if skip.contains(&rel) || is_data || is_ep_meta || name.starts_with('.') {
            continue;
        }
        atomic::link_or_copy(&src.join(&rel), &dst.join(&rel))?;
    }
    Ok(())
}

fn write_json_file(path: &Path, v: &Value) -> Result<()> {
    stats::write_json_pretty(path, v)
}

/// JSON with Python's default separators (", " and ": "), as the `jsonlines` library writes.
pub fn python_json_line(v: &Value) -> String {
    struct PyFmt;
    impl serde_json::ser::Formatter for PyFmt {
        fn begin_array_value<W: ?Sized + std::io::Write>(
            &mut self,
            w: &mut W,
            first: bool,
        ) -> std::io::Result<()> {
            if first {
                Ok(())
            } else {
                w.write_all(b", ")
            }
        }
        fn begin_object_key<W: ?Sized + std::io::Write>(
            &mut self,
            w: &mut W,
            first: bool,
        ) -> std::io::Result<()> {
            if first {
                Ok(())
            } else {
                w.write_all(b", ")
            }
        }
        fn begin_object_value<W: ?Sized + std::io::Write>(
            &mut self,
            w: &mut W,
        ) -> std::io::Result<()> {
            w.write_all(b": ")
        }
    }
    let mut buf = Vec::new();
    let mut ser = serde_json::Serializer::with_formatter(&mut buf, PyFmt);
    serde::Serialize::serialize(v, &mut ser).expect("serializing a Value cannot fail");
    String::from_utf8(buf).expect("JSON is UTF-8")
}

fn write_episodes_stats_v21(
    src: &Dataset,
    root: &Path,
    ep_stats: &[BTreeMap<String, FeatureStats>],
    replaced: &BTreeSet<&str>,
    int_columns: &BTreeSet<&str>,
) -> Result<()> {
    let path = src.root().join("meta/episodes_stats.jsonl");
    let text = match fs::read_to_string(&path) {
        Ok(t) => t,
        Err(_) if replaced.is_empty() => return Ok(()),
        Err(e) => return Err(anyhow!("{}: {e}", path.display())),
    };
    if replaced.is_empty() {
        return atomic::write_file(&root.join("meta/episodes_stats.jsonl"), text.as_bytes());
    }
    let mut out = String::with_capacity(text.len() * 2);
    for (ln, line) in text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
    {
        let mut v: Value =
            serde_json::from_str(line).with_context(|| format!("{}:{}", path.display(), ln + 1))?;
        let e = v
            .get("episode_index")
            .and_then(Value::as_u64)
            .ok_or_else(|| anyhow!("{}:{}: no episode_index", path.display(), ln + 1))?
            as usize;
        let st = v
            .get_mut("stats")
            .and_then(Value::as_object_mut)
            .ok_or_else(|| anyhow!("{}:{}: no stats", path.display(), ln + 1))?;
        st.retain(|k, _| !replaced.contains(k.as_str()));
        if let Some(s) = ep_stats.get(e) {
            for (name, fs) in s {
                // lerobot 0.3.3 keeps integer features' min/max as integers in this file.
                let integer = fs.min.iter().chain(&fs.max).all(|x| x.fract() == 0.0)
                    && int_columns.contains(name.as_str());
                st.insert(name.clone(), fs.to_lerobot(integer, false));
            }
        }
        out.push_str(&python_json_line(&v));
        out.push('\n');
    }
    atomic::write_file(&root.join("meta/episodes_stats.jsonl"), out.as_bytes())
}

fn write_episodes_v30(
    src: &Dataset,
    root: &Path,
    ep_stats: &[BTreeMap<String, FeatureStats>],
    replaced: &BTreeSet<&str>,
) -> Result<()> {
    for path in parquet_io::glob_sorted(&src.root().join("meta/episodes"))? {
        let rel = path.strip_prefix(src.root()).unwrap().to_path_buf();
        let batches = parquet_io::read_all(&path)?;
        let mut sink: Option<ParquetSink> = None;
        for b in batches {
            let idx = super::meta::as_i64_vec(
                b.column_by_name("episode_index")
                    .ok_or_else(|| anyhow!("{}: no episode_index", path.display()))?,
            )?;
            let schema = b.schema();
            let mut fields: Vec<Arc<Field>> = Vec::new();
            let mut arrays: Vec<ArrayRef> = Vec::new();
            for (i, f) in schema.fields().iter().enumerate() {
                let stale = f
                    .name()
                    .strip_prefix("stats/")
                    .and_then(|r| r.rsplit_once('/'))
                    .is_some_and(|(feat, _)| replaced.contains(feat));
                if !stale {
                    fields.push(f.clone());
                    arrays.push(b.column(i).clone());
                }
            }
            let names: Vec<String> = ep_stats
                .iter()
                .flat_map(|s| s.keys().cloned())
                .collect::<BTreeSet<_>>()
                .into_iter()
                .collect();
            let rows: Vec<Option<&BTreeMap<String, FeatureStats>>> =
                idx.iter().map(|&e| ep_stats.get(e as usize)).collect();
            let (f, a) = stats_columns(&names, &BTreeSet::new(), &rows);
            fields.extend(f);
            arrays.extend(a);
            let nb = RecordBatch::try_new(
                Arc::new(Schema::new(fields).with_metadata(schema.metadata().clone())),
                arrays,
            )?;
            if sink.is_none() {
                sink = Some(ParquetSink::create(&root.join(&rel), nb.schema())?);
            }
            sink.as_mut().unwrap().write_group(&nb)?;
        }
        if let Some(s) = sink {
            s.finish()?;
        }
    }
    Ok(())
}

/// A list column with `lens[i]` values in row `i`, lerobot's "element" item naming.
fn list_of(values: ArrayRef, lens: &[usize]) -> ArrayRef {
    let field = Arc::new(Field::new("element", values.data_type().clone(), true));
    let offsets = OffsetBuffer::<i32>::from_lengths(lens.iter().copied());
    Arc::new(ListArray::new(field, offsets, values, None))
}

/// The `stats/<feature>/<stat>` columns of a v3.0 episodes parquet, one row per entry of `rows`
/// (a missing feature gives an empty list and count 0). Cameras' per-channel values are shaped
/// (C, 1, 1) as lerobot stores them.
pub(crate) fn stats_columns(
    names: &[String],
    cameras: &BTreeSet<String>,
    rows: &[Option<&BTreeMap<String, FeatureStats>>],
) -> (Vec<Arc<Field>>, Vec<ArrayRef>) {
    let mut fields = Vec::new();
    let mut arrays = Vec::new();
    let keys: Vec<&str> = ["min", "max", "mean", "std", "count"]
        .into_iter()
        .chain(QUANTILES.iter().map(|q| q.0))
        .collect();
    for name in names {
        let camera = cameras.contains(name);
        for &key in &keys {
            let per_row: Vec<Option<&FeatureStats>> =
                rows.iter().map(|r| r.and_then(|m| m.get(name))).collect();
            let a = if key == "count" {
                let v: Vec<i64> = per_row
                    .iter()
                    .map(|s| s.map(|s| s.count as i64).unwrap_or(0))
                    .collect();
                list_of(Arc::new(Int64Array::from(v)), &vec![1; rows.len()])
            } else {
                let mut flat = Vec::new();
                let mut lens = Vec::with_capacity(rows.len());
                for s in &per_row {
                    let v: &[f64] = match (s, key) {
                        (Some(s), "min") => &s.min,
                        (Some(s), "max") => &s.max,
                        (Some(s), "mean") => &s.mean,
                        (Some(s), "std") => &s.std,
                        (Some(s), q) => {
                            &s.quantiles[QUANTILES.iter().position(|x| x.0 == q).unwrap()]
                        }
                        (None, _) => &[],
                    };
                    lens.push(v.len());
                    flat.extend_from_slice(v);
                }
                let mut values: ArrayRef = Arc::new(Float64Array::from(flat));
                if camera {
                    let ones = vec![1; values.len()];
                    values = list_of(list_of(values, &ones), &ones);
                }
                list_of(values, &lens)
            };
            fields.push(Arc::new(Field::new(
                format!("stats/{name}/{key}"),
                a.data_type().clone(),
                true,
            )));
            arrays.push(a);
        }
    }
    (fields, arrays)
}

fn update_stats_json(
    src: &Dataset,
    root: &Path,
    numeric_new: &[String],
    replaced: &BTreeSet<&str>,
) -> Result<()> {
    let path = src.root().join("meta/stats.json");
    let mut m: Map<String, Value> = match fs::read_to_string(&path) {
        Ok(t) => serde_json::from_str(&t)
            .with_context(|| format!("{}: not valid JSON", path.display()))?,
        Err(_) if src.meta.info.version == Version::V21 => return Ok(()), // lerobot 0.3.3 writes none
        Err(_) => Map::new(),
    };
    m.retain(|k, _| !replaced.contains(k.as_str()));
    if !numeric_new.is_empty() {
        let staged = Dataset::open(root)?;
        let st = stats::dataset_stats(&staged, numeric_new, &|| {})?;
        for (k, s) in st {
            // v3.0 stats.json holds floats for every feature, integer ones included.
            m.insert(k, s.to_lerobot(false, true));
        }
    }
    stats::write_json_pretty(&root.join("meta/stats.json"), &Value::Object(m))
}
