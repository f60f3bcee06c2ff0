//! Training checkpoints: `RUN/checkpoints/step_NNNNNNNN/` with the trainable weights (adapters,
//! vision tower, projections, event head), the AdamW moments, and `state.json` (step, sampler
//! position, seed, the config text, the norm stats and SHA-256 of every file). Written to a
//! staging folder and renamed, so a crash never leaves a half checkpoint.

use std::path::{Path, PathBuf};

use anyhow::{bail, ensure, Context, Result};
use serde::{Deserialize, Serialize};

use crate::policy::preprocess::Norm;
use crate::util::hash::{hash_file, FileHash};
use crate::util::tensor_io::{read_tensors, write_tensors, TensorMap};

pub const FORMAT: &str = "unimem-train-checkpoint/1";
pub const TRAINABLE: &str = "trainable.safetensors";
pub const OPTIMIZER: &str = "optimizer.safetensors";
pub const STATE: &str = "state.json";

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct State {
    pub format: String,
    pub unimem_version: String,
    /// Optimizer steps done.
    pub step: u64,
    /// The next loader batch number (the sampler position).
    pub next_batch: u64,
    /// All randomness is counter-based from (seed, batch number): this is the whole RNG state.
    pub seed: u64,
    pub config_path: String,
    pub config_text: String,
    pub config_sha256: String,
    pub norm: Norm,
    /// Task vocabulary (id, name, phrase).
    pub vocabulary: Vec<(i64, String, String)>,
    /// Camera features of the first dataset, in model slot order.
    pub cameras: Vec<String>,
    /// The History format of the training data (every dataset's), which the bundle serves with.
    /// Checkpoints written before it was stored used the default.
    #[serde(default)]
    pub history: crate::label::history::HistoryFormat,
    pub state_dim: usize,
    pub action_dim: usize,
    pub fps: f64,
    pub files: std::collections::BTreeMap<String, FileHash>,
}

pub fn step_dir(run: &Path, step: u64) -> PathBuf {
    run.join("checkpoints").join(format!("step_{step:08}"))
}

/// Writes a checkpoint atomically and returns its folder.
pub fn save(
    run: &Path,
    mut state: State,
    trainable: &TensorMap,
    optimizer: &TensorMap,
) -> Result<PathBuf> {
    let dest = step_dir(run, state.step);
    let parent = dest.parent().expect("step dir has a parent");
    std::fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
    let staging = crate::util::atomic::StagingDir::new(&dest)?;
    let tp = staging.path.join(TRAINABLE);
    let op = staging.path.join(OPTIMIZER);
    write_tensors(&tp, trainable)?;
    write_tensors(&op, optimizer)?;
    state.files.clear();
    state.files.insert(TRAINABLE.into(), hash_file(&tp)?);
    state.files.insert(OPTIMIZER.into(), hash_file(&op)?);
    std::fs::write(
        staging.path.join(STATE),
        serde_json::to_string_pretty(&state)?,
    )?;
    staging.commit(&dest, true)?;
    Ok(dest)
}

/// A checkpoint read back and verified.
pub struct Loaded {
    pub dir: PathBuf,
    pub state: State,
    pub trainable: TensorMap,
    pub optimizer: TensorMap,
}

/// Reads `state.json`, checks each file's size and SHA-256, then parses the tensors.
pub fn load(dir: &Path) -> Result<Loaded> {
    let sp = dir.join(STATE);
    let text = std::fs::read_to_string(&sp)
        .with_context(|| format!("{}: not a checkpoint (no {STATE})", dir.display()))?;
    let state: State = serde_json::from_str(&text)
        .with_context(|| format!("{}: corrupt {STATE}", sp.display()))?;
    ensure!(
        state.format == FORMAT,
        "{}: format {:?}, this unimem reads {FORMAT:?}",
        sp.display(),
        state.format
    );
    for name in [TRAINABLE, OPTIMIZER] {
        let want = state
            .files
            .get(name)
            .with_context(|| format!("{}: lists no hash for {name}", sp.display()))?;
        let p = dir.join(name);
        let have = hash_file(&p)?;
        if have.bytes != want.bytes {
            bail!(
                "{}: {} bytes, the checkpoint says {} (truncated or replaced)",
                p.display(),
                have.bytes,
                want.bytes
            );
        }
        if have.sha256 != want.sha256 {
            bail!(
                "{}: SHA-256 {} does not match the checkpoint's {} (corrupted)",
                p.display(),
                have.sha256,
                want.sha256
            );
        }
    }
    let trainable = read_tensors(&dir.join(TRAINABLE))?;
    let optimizer = read_tensors(&dir.join(OPTIMIZER))?;
    Ok(Loaded {
        dir: dir.to_path_buf(),
        state,
        trainable,
        optimizer,
    })
}

/// `step_*` folders of a run, oldest first.
pub fn list(run: &Path) -> Result<Vec<(u64, PathBuf)>> {
    let d = run.join("checkpoints");
    let mut out = Vec::new();
    let Ok(rd) = std::fs::read_dir(&d) else {
        return Ok(out);
    };
    for e in rd {
        let e = e?;
        let name = e.file_name().to_string_lossy().to_string();
        if let Some(n) = name
            .strip_prefix("step_")
            .and_then(|s| s.parse::<u64>().ok())
        {
            if e.path().join(STATE).is_file() {
                out.push((n, e.path()));
            }
        }
    }
    out.sort();
    Ok(out)
}

/// A checkpoint folder, or the newest checkpoint of a run folder.
pub fn resolve(path: &Path) -> Result<PathBuf> {
    if path.join(STATE).is_file() {
        return Ok(path.to_path_buf());
    }
    match list(path)?.pop() {
        Some((_, p)) => Ok(p),
        None => bail!(
            "{}: neither a checkpoint (no {STATE}) nor a run folder with checkpoints/step_*",
            path.display()
        ),
    }
}

/// Removes old checkpoints: keeps the newest `keep` (0 = all) and multiples of `keep_every`.
pub fn prune(run: &Path, keep: usize, keep_every: u64) -> Result<Vec<PathBuf>> {
    if keep == 0 {
        return Ok(Vec::new());
    }
    let all = list(run)?;
    let n = all.len();
    let mut removed = Vec::new();
    for (i, (step, p)) in all.into_iter().enumerate() {
        let newest = i + keep >= n;
        let milestone = keep_every > 0 && step % keep_every == 0;
        if !newest && !milestone {
            std::fs::remove_dir_all(&p)
                .with_context(|| format!("removing old checkpoint {}", p.display()))?;
            removed.push(p);
        }
    }
    Ok(removed)
}
