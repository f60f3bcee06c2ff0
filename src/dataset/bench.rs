//! Baselines for `unimem bench`: the cheapest possible parquet pass, to compare real reads against.

use std::path::Path;

use anyhow::Result;

use super::parquet_io;

/// Decodes every column of every data file once, with no checks and no conversion. Returns rows.
pub fn bare_scan(root: &Path, columns: Option<&[&str]>) -> Result<usize> {
    let mut rows = 0;
    for f in data_files(root)? {
        let n = parquet_io::row_count(&f)?;
        let b = parquet_io::read_rows(&f, 0, n, columns)?;
        rows += b.num_rows();
    }
    Ok(rows)
}

fn data_files(root: &Path) -> Result<Vec<std::path::PathBuf>> {
    parquet_io::glob_sorted(&root.join("data"))
}
