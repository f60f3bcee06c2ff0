//! SHA-256 of files, which checkpoints and bundle manifests record and loading checks.

use std::path::Path;

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct FileHash {
    pub sha256: String,
    pub bytes: u64,
}

pub fn sha256_hex(bytes: &[u8]) -> String {
    let d = Sha256::digest(bytes);
    d.iter().map(|b| format!("{b:02x}")).collect()
}

pub fn hash_file(path: &Path) -> Result<FileHash> {
    let b = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    Ok(FileHash {
        sha256: sha256_hex(&b),
        bytes: b.len() as u64,
    })
}
