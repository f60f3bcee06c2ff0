//! The one parquet path of the crate: every parquet read and write goes through here.

use std::collections::HashMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::SystemTime;

use anyhow::{bail, Context, Result};
use arrow::array::RecordBatch;
use arrow::array::{Array, ArrayRef};
use arrow::datatypes::{Field, Schema, SchemaRef};
use bytes::Bytes;
use parquet::arrow::arrow_reader::{
    ArrowReaderMetadata, ArrowReaderOptions, ParquetRecordBatchReaderBuilder, RowSelection,
    RowSelector,
};
use parquet::arrow::arrow_writer::{compute_leaves, ArrowWriterOptions};
use parquet::arrow::{ArrowSchemaConverter, ArrowWriter, ProjectionMask};
use parquet::basic::Compression;
use parquet::column::writer::ColumnCloseResult;
use parquet::file::properties::{EnabledStatistics, WriterProperties, WriterPropertiesBuilder};
use parquet::schema::types::{SchemaDescriptor, Type as ParquetType};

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

/// How unimem writes parquet, as lerobot does: snappy, dictionaries on, unbounded row groups.
fn writer_properties() -> WriterPropertiesBuilder {
    WriterProperties::builder()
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
        let props = writer_properties().build();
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

/// A schema's key-value metadata.
pub type KeyValues = HashMap<String, String>;

/// Writes `out` as `src` with the top-level columns that `dropped` names left out and the `extra`
/// columns (one array each, `src`'s row count long) appended, row group by row group as `src` has
/// them. The kept columns' encoded chunks are copied byte for byte, never decoded: adding two
/// label columns to a dataset is then a file copy plus the encoding of those two (the full decode
/// and re-encode was ~75 % of `unimem label`). `metadata` maps the source's key-value metadata
/// and the output fields to the output's.
pub fn splice_columns(
    src: &Path,
    out: &Path,
    dropped: &dyn Fn(&str) -> bool,
    extra: &[(Arc<Field>, ArrayRef)],
    metadata: &dyn Fn(&KeyValues, &[Arc<Field>]) -> KeyValues,
) -> Result<()> {
    let footer = builder(src)?;
    let md = footer.metadata().clone();
    let arrow_src = footer.schema().clone();
    drop(footer);
    let bytes =
        Bytes::from(std::fs::read(src).with_context(|| format!("{}: cannot read", src.display()))?);
    let desc = md.file_metadata().schema_descr();
    let roots = desc.root_schema().get_fields();
    if roots.len() != arrow_src.fields().len() {
        bail!(
            "{}: {} top-level parquet columns but {} arrow fields",
            src.display(),
            roots.len(),
            arrow_src.fields().len()
        );
    }
    let rows = md.file_metadata().num_rows() as usize;
    if let Some((f, a)) = extra.iter().find(|(_, a)| a.len() != rows) {
        bail!(
            "{}: new column {:?} has {} rows, the file {rows}",
            src.display(),
            f.name(),
            a.len()
        );
    }
    let keep: Vec<bool> = roots.iter().map(|t| !dropped(t.name())).collect();

    // The output schema: the kept parquet types as they are (so the copied chunks match their
    // column descriptors exactly), then the new columns as arrow-rs converts them.
    let extra_schema = Schema::new(extra.iter().map(|(f, _)| f.clone()).collect::<Vec<_>>());
    let extra_desc = ArrowSchemaConverter::new().convert(&extra_schema)?;
    let mut types: Vec<Arc<ParquetType>> = roots
        .iter()
        .zip(&keep)
        .filter(|(_, k)| **k)
        .map(|(t, _)| t.clone())
        .collect();
    types.extend(extra_desc.root_schema().get_fields().iter().cloned());
    let root = ParquetType::group_type_builder(desc.root_schema().name())
        .with_fields(types)
        .build()?;
    let mut fields: Vec<Arc<Field>> = arrow_src
        .fields()
        .iter()
        .zip(&keep)
        .filter(|(_, k)| **k)
        .map(|(f, _)| f.clone())
        .collect();
    fields.extend(extra.iter().map(|(f, _)| f.clone()));
    let md_out = metadata(arrow_src.metadata(), &fields);
    let schema = Arc::new(Schema::new(fields).with_metadata(md_out));
    let kept_leaves = (0..desc.num_columns())
        .filter(|&i| keep[desc.get_column_root_idx(i)])
        .count();

    if let Some(dir) = out.parent() {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("{}: cannot create folder", dir.display()))?;
    }
    let file = File::create(out).with_context(|| format!("{}: cannot create", out.display()))?;
    let options = ArrowWriterOptions::new()
        .with_properties(
            // The copied chunks bring no page index, and the footer needs one for every column
            // or for none: none, as pyarrow writes by default.
            writer_properties()
                .set_statistics_enabled(EnabledStatistics::Chunk)
                .set_offset_index_disabled(true)
                .build(),
        )
        .with_parquet_schema(SchemaDescriptor::new(Arc::new(root)));
    let (mut writer, factory) = ArrowWriter::try_new_with_options(file, schema, options)
        .and_then(|w| w.into_serialized_writer())
        .with_context(|| format!("{}: cannot start parquet writer", out.display()))?;
    let failed = || format!("{}: write failed", out.display());
    let mut first_row = 0;
    for (g, group) in md.row_groups().iter().enumerate() {
        let n = group.num_rows() as usize;
        let mut rg = writer.next_row_group().with_context(failed)?;
        for (i, chunk) in group.columns().iter().enumerate() {
            if !keep[desc.get_column_root_idx(i)] {
                continue;
            }
            let close = ColumnCloseResult {
                bytes_written: chunk.compressed_size() as u64,
                rows_written: n as u64,
                metadata: chunk.clone(),
                bloom_filter: None,
                column_index: None,
                offset_index: None,
            };
            rg.append_column(&bytes, close).with_context(failed)?;
        }
        let mut writers = factory
            .create_column_writers(g)
            .with_context(failed)?
            .into_iter()
            .skip(kept_leaves);
        for (f, a) in extra {
            for leaf in compute_leaves(f, &a.slice(first_row, n)).with_context(failed)? {
                let mut w = writers.next().ok_or_else(|| {
                    anyhow::anyhow!("{}: fewer column writers than leaves", out.display())
                })?;
                w.write(&leaf).with_context(failed)?;
                w.close()
                    .and_then(|c| c.append_to_row_group(&mut rg))
                    .with_context(failed)?;
            }
        }
        rg.close().with_context(failed)?;
        first_row += n;
    }
    writer
        .close()
        .with_context(|| format!("{}: cannot finish parquet file", out.display()))?;
    Ok(())
}

/// Rows in a file, from its footer.
pub fn row_count(path: &Path) -> Result<usize> {
    Ok(builder(path)?.metadata().file_metadata().num_rows() as usize)
}
