//! The one parquet path of the crate: every parquet read and write goes through here.

use std::collections::HashMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::SystemTime;

use anyhow::{bail, Context, Result};
use arrow::array::RecordBatch;
use arrow::datatypes::SchemaRef;
use parquet::arrow::arrow_reader::{
    ArrowReaderMetadata, ArrowReaderOptions, ParquetRecordBatchReaderBuilder, RowSelection,
    RowSelector,
};
use parquet::arrow::{ArrowWriter, ProjectionMask};
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;

const BATCH: usize = 8192;

/// Parsed footers by file (keyed with size and mtime so a rewritten file is re-read). v3.0 keeps
/// many episodes in one file: without this, every episode read would parse the whole footer again.
type FooterCache = Mutex<HashMap<PathBuf, (u64, SystemTime, ArrowReaderMetadata)>>;

fn footer_cache() -> &'static FooterCache {
    static CACHE: OnceLock<FooterCache> = OnceLock::new();
    CACHE.get_or_init(Default::default)
}

fn builder(path: &Path) -> Result<ParquetRecordBatchReaderBuilder<File>> {
    let f = File::open(path)
        .with_context(|| format!("{}: cannot open parquet file", path.display()))?;
    let stat = f
        .metadata()
        .with_context(|| format!("{}: cannot stat", path.display()))?;
    let (len, mtime) = (
        stat.len(),
        stat.modified().unwrap_or(SystemTime::UNIX_EPOCH),
    );
    let cached = footer_cache()
        .lock()
        .unwrap()
        .get(path)
        .filter(|c| c.0 == len && c.1 == mtime)
        .map(|c| c.2.clone());
    let md = match cached {
        Some(md) => md,
        None => {
            let md = ArrowReaderMetadata::load(&f, ArrowReaderOptions::default()).with_context(
                || {
                    format!(
                        "{}: not a readable parquet file (truncated or corrupt?)",
                        path.display()
                    )
                },
            )?;
            let mut cache = footer_cache().lock().unwrap();
            if cache.len() > 4096 {
                cache.clear();
            }
            cache.insert(path.to_path_buf(), (len, mtime, md.clone()));
            md
        }
    };
    Ok(ParquetRecordBatchReaderBuilder::new_with_metadata(f, md))
}

/// Arrow schema of a file, including its key-value metadata (`huggingface`, `pandas`).
pub fn schema(path: &Path) -> Result<SchemaRef> {
    Ok(builder(path)?.schema().clone())
}

/// Reads a whole (small) file, e.g. metadata tables.
pub fn read_all(path: &Path) -> Result<Vec<RecordBatch>> {
    let reader = builder(path)?.with_batch_size(BATCH).build()?;
    reader
        .collect::<std::result::Result<Vec<_>, _>>()
        .with_context(|| {
            format!(
                "{}: failed to decode parquet data (truncated or corrupt?)",
                path.display()
            )
        })
}

/// Reads rows `[offset, offset + len)` touching only the row groups that hold them, optionally
/// only the named columns. Returns one batch (empty columns when `len == 0`).
pub fn read_rows(
    path: &Path,
    offset: usize,
    len: usize,
    columns: Option<&[&str]>,
) -> Result<RecordBatch> {
    let b = builder(path)?;
    let md = b.metadata().clone();
    let mut groups = Vec::new();
    let mut selectors = Vec::new();
    let mut start = 0usize;
    let end = offset + len;
    for g in 0..md.num_row_groups() {
        let n = md.row_group(g).num_rows() as usize;
        let (g0, g1) = (start, start + n);
        start = g1;
        if g1 <= offset || g0 >= end {
            continue;
        }
        groups.push(g);
        let lo = offset.max(g0) - g0;
        let hi = end.min(g1) - g0;
        if lo > 0 {
            selectors.push(RowSelector::skip(lo));
        }
        selectors.push(RowSelector::select(hi - lo));
        if hi < n {
            selectors.push(RowSelector::skip(n - hi));
        }
    }
    if end > start {
        bail!(
            "{}: rows {offset}..{end} requested but the file holds only {start} rows",
            path.display()
        );
    }
    let mut b = b
        .with_row_groups(groups)
        .with_row_selection(RowSelection::from(selectors))
        .with_batch_size(BATCH);
    if let Some(cols) = columns {
        let schema = b.schema().clone();
        let mut idx = Vec::with_capacity(cols.len());
        for c in cols {
            match schema.index_of(c) {
                Ok(i) => idx.push(i),
                Err(_) => bail!("{}: missing column {c:?}", path.display()),
            }
        }
        let mask = ProjectionMask::roots(b.parquet_schema(), idx);
        b = b.with_projection(mask);
    }
    let schema = b.schema().clone();
    let projected: SchemaRef = match columns {
        Some(cols) => Arc::new(
            schema.project(
                &cols
                    .iter()
                    .map(|c| schema.index_of(c).unwrap())
                    .collect::<Vec<_>>(),
            )?,
        ),
        None => schema,
    };
    let reader = b.build()?;
    let batches = reader
        .collect::<std::result::Result<Vec<_>, _>>()
        .with_context(|| {
            format!(
                "{}: failed to decode rows {offset}..{end} (truncated or corrupt?)",
                path.display()
            )
        })?;
    let out = arrow::compute::concat_batches(
        &batches.first().map(|b| b.schema()).unwrap_or(projected),
        &batches,
    )?;
    Ok(out)
}

/// `dir/*/*.parquet`, sorted lexicographically as lerobot's readers do.
pub fn glob_sorted(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    if !dir.is_dir() {
        return Ok(out);
    }
    for chunk in
        std::fs::read_dir(dir).with_context(|| format!("{}: cannot list", dir.display()))?
    {
        let chunk = chunk?.path();
        if !chunk.is_dir() {
            continue;
        }
        for f in std::fs::read_dir(&chunk)? {
            let f = f?.path();
            if f.extension().is_some_and(|e| e == "parquet") {
                out.push(f);
            }
        }
    }
    out.sort();
    Ok(out)
}

/// A parquet file being written the way lerobot writes it: snappy, dictionaries on, and one row
/// group per `write_group` call.
pub struct ParquetSink {
    writer: ArrowWriter<File>,
    path: PathBuf,
}

impl ParquetSink {
    pub fn create(path: &Path, schema: SchemaRef) -> Result<ParquetSink> {
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir)
                .with_context(|| format!("{}: cannot create folder", dir.display()))?;
        }
        let f = File::create(path).with_context(|| format!("{}: cannot create", path.display()))?;
        let props = WriterProperties::builder()
            .set_compression(Compression::SNAPPY)
            .set_dictionary_enabled(true)
            .set_max_row_group_row_count(Some(usize::MAX))
            .set_created_by(
                concat!(
                    "unimem ",
                    env!("CARGO_PKG_VERSION"),
                    " (arrow-rs parquet 58)"
                )
                .to_string(),
            )
            .build();
        let writer = ArrowWriter::try_new(f, schema, Some(props))
            .with_context(|| format!("{}: cannot start parquet writer", path.display()))?;
        Ok(ParquetSink {
            writer,
            path: path.to_path_buf(),
        })
    }

    /// Writes `batch` as exactly one row group.
    pub fn write_group(&mut self, batch: &RecordBatch) -> Result<()> {
        self.writer
            .write(batch)
            .with_context(|| format!("{}: write failed", self.path.display()))?;
        self.writer
            .flush()
            .with_context(|| format!("{}: write failed", self.path.display()))?;
        Ok(())
    }

    /// Bytes of the file so far (header and finished row groups), as lerobot's rotation measures it.
    pub fn bytes_written(&self) -> usize {
        self.writer.bytes_written()
    }

    pub fn finish(self) -> Result<()> {
        self.writer
            .close()
            .with_context(|| format!("{}: cannot finish parquet file", self.path.display()))?;
        Ok(())
    }
}

/// Rows in a file, from its footer.
pub fn row_count(path: &Path) -> Result<usize> {
    Ok(builder(path)?.metadata().file_metadata().num_rows() as usize)
}
