//! Policy bundles: what `train::export` writes and the runtime loads. A folder with the merged
//! weights, the model config, the tokenizer, the policy settings (task vocabulary, History format,
//! norm stats, cameras, image size, K, event threshold) and a manifest with SHA-256 of every file.
//! Loading checks it all. The weights file is hashed in pieces, then memory-mapped and loaded as
//! views of the map, in its stored dtype.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, ensure, Context, Result};
use burn::tensor::Device;
use serde::{Deserialize, Serialize};

use super::net::Net;
use super::preprocess::{Norm, Preprocess};
use crate::model::checkpoint::{
    map_file, read_weights_mapped, write_random_checkpoint, KeyLayout, LoadOptions, StoreDtype,
};
use crate::model::event_head::{EventHead, EventHeadConfig};
use crate::model::prompt::PromptBuilder;
use crate::model::video::VideoConfig;
use crate::model::{Pi05, Pi05Config};
use crate::samples::Mode;
use crate::util::hash::{hash_file, sha256_hex, FileHash};

pub const BUNDLE_FORMAT: &str = "unimem-bundle/1";
pub const WEIGHTS: &str = "model.safetensors";
pub const MODEL_CONFIG: &str = "config.json";
pub const TOKENIZER: &str = "tokenizer.json";
pub const POLICY: &str = "policy.json";
pub const MANIFEST: &str = "manifest.json";

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct ModelFile {
    pub pi05: Pi05Config,
    pub video: Option<VideoConfig>,
    pub event_head: EventHeadConfig,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct EventEntry {
    pub id: i64,
    pub name: String,
    pub phrase: String,
}

pub use crate::label::history::HistoryFormat;

/// Runtime settings of a policy.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct PolicyFile {
    pub task: String,
    pub events: Vec<EventEntry>,
    pub history: HistoryFormat,
    pub norm: Norm,
    /// Dataset camera features, in model slot order.
    pub cameras: Vec<String>,
    pub image_size: usize,
    /// K: frames per camera (keyframes + current).
    pub num_frames: usize,
    pub mode: Mode,
    pub event_threshold: f32,
    /// Real (unpadded) state and action widths.
    pub state_dim: usize,
    pub action_dim: usize,
    pub action_horizon: usize,
    pub fps: f64,
}

impl PolicyFile {
    /// The name of event `id` (empty for an id outside the vocabulary).
    pub fn event_name(&self, id: i64) -> &str {
        self.events
            .iter()
            .find(|e| e.id == id)
            .map_or("", |e| e.name.as_str())
    }
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Manifest {
    pub format: String,
    pub unimem_version: String,
    pub source_checkpoint: String,
    pub step: u64,
    pub files: BTreeMap<String, FileHash>,
}

/// The contents of a bundle, before it is written.
pub struct BundleParts<'a> {
    /// `model.safetensors` bytes (merged weights and the event head).
    pub weights: Vec<u8>,
    pub model: ModelFile,
    pub tokenizer: &'a Path,
    pub policy: PolicyFile,
    pub source_checkpoint: String,
    pub step: u64,
}

/// Writes a bundle to `out` with its manifest, through a staging folder so that a failed write
/// leaves no half bundle the runtime could load.
pub fn write(out: &Path, overwrite: bool, parts: &BundleParts) -> Result<()> {
    let staging = crate::util::atomic::StagingDir::new(out)?;
    let dir = staging.path.clone();
    std::fs::write(dir.join(WEIGHTS), &parts.weights)?;
    std::fs::write(
        dir.join(MODEL_CONFIG),
        serde_json::to_string_pretty(&parts.model)?,
    )?;
    std::fs::copy(parts.tokenizer, dir.join(TOKENIZER))
        .with_context(|| format!("copying {}", parts.tokenizer.display()))?;
    std::fs::write(
        dir.join(POLICY),
        serde_json::to_string_pretty(&parts.policy)?,
    )?;
    let mut files = BTreeMap::new();
    // the weights are hashed from memory, not read back (a full-size file is many GB)
    files.insert(
        WEIGHTS.to_string(),
        FileHash {
            sha256: sha256_hex(&parts.weights),
            bytes: parts.weights.len() as u64,
        },
    );
    for f in [MODEL_CONFIG, TOKENIZER, POLICY] {
        files.insert(f.to_string(), hash_file(&dir.join(f))?);
    }
    let manifest = Manifest {
        format: BUNDLE_FORMAT.into(),
        unimem_version: env!("CARGO_PKG_VERSION").into(),
        source_checkpoint: parts.source_checkpoint.clone(),
        step: parts.step,
        files,
    };
    std::fs::write(dir.join(MANIFEST), serde_json::to_string_pretty(&manifest)?)?;
    staging.commit(out, overwrite)
}

/// SHA-256 and size of a file read in 8 MiB pieces (a full-size weights file is many GB; the
/// pieces go through the page cache, not this process's memory).
fn hash_streaming(path: &Path) -> Result<FileHash> {
    use sha2::{Digest, Sha256};
    use std::io::Read;
    let mut f =
        std::fs::File::open(path).with_context(|| format!("{}: cannot read", path.display()))?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 8 << 20];
    let mut bytes = 0u64;
    loop {
        let n = f
            .read(&mut buf)
            .with_context(|| format!("{}: cannot read", path.display()))?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
        bytes += n as u64;
    }
    Ok(FileHash {
        sha256: h.finalize().iter().map(|b| format!("{b:02x}")).collect(),
        bytes,
    })
}

/// A bundle shaped like `like` (its task, events, History format, norm stats, cameras, K,
/// tokenizer, video and event-head settings) at the model size `cfg`, with the seeded random
/// weights of `Pi05::random` and a random event head, streamed to disk tensor by tensor in
/// `dtype` (`checkpoint::write_random_checkpoint`): for measuring full-size serving (memory,
/// latency) without a trained checkpoint. Returns the weights file's size.
pub fn write_random_bundle(
    like: &Path,
    cfg: &Pi05Config,
    seed: u64,
    dtype: StoreDtype,
    out: &Path,
    overwrite: bool,
) -> Result<u64> {
    let mut model: ModelFile = read_json(&like.join(MODEL_CONFIG))?;
    let mut policy: PolicyFile = read_json(&like.join(POLICY))?;
    cfg.validate()?;
    model.pi05 = cfg.clone();
    model.event_head.d_in = cfg.gemma.width;
    if let Some(v) = &model.video {
        v.validate(cfg.siglip.depth)
            .with_context(|| format!("{}: video settings", like.display()))?;
    }
    policy.image_size = cfg.siglip.image_size;
    policy.action_horizon = cfg.action_horizon;
    ensure!(
        policy.action_dim <= cfg.expert.action_dim && policy.cameras.len() <= cfg.num_cameras,
        "{}: {} action dims and {} cameras do not fit the model ({}, {})",
        like.display(),
        policy.action_dim,
        policy.cameras.len(),
        cfg.expert.action_dim,
        cfg.num_cameras
    );
    let staging = crate::util::atomic::StagingDir::new(out)?;
    let dir = staging.path.clone();
    let mut specs = cfg.specs();
    specs.extend(model.event_head.spec_list());
    let n = write_random_checkpoint(&dir.join(WEIGHTS), &specs, seed, KeyLayout::Openpi, dtype)?;
    std::fs::write(
        dir.join(MODEL_CONFIG),
        serde_json::to_string_pretty(&model)?,
    )?;
    std::fs::copy(like.join(TOKENIZER), dir.join(TOKENIZER))
        .with_context(|| format!("copying {}", like.join(TOKENIZER).display()))?;
    std::fs::write(dir.join(POLICY), serde_json::to_string_pretty(&policy)?)?;
    let mut files = BTreeMap::new();
    files.insert(WEIGHTS.to_string(), hash_streaming(&dir.join(WEIGHTS))?);
    for f in [MODEL_CONFIG, TOKENIZER, POLICY] {
        files.insert(f.to_string(), hash_file(&dir.join(f))?);
    }
    let manifest = Manifest {
        format: BUNDLE_FORMAT.into(),
        unimem_version: env!("CARGO_PKG_VERSION").into(),
        source_checkpoint: format!("random init, seed {seed}, shaped like {}", like.display()),
        step: 0,
        files,
    };
    std::fs::write(dir.join(MANIFEST), serde_json::to_string_pretty(&manifest)?)?;
    staging.commit(out, overwrite)?;
    Ok(n)
}

/// A loaded, verified bundle.
pub struct Bundle {
    pub dir: PathBuf,
    pub manifest: Manifest,
    pub model: ModelFile,
    pub policy: PolicyFile,
    pub net: Net,
    pub pre: Preprocess,
}

fn read_json<T: for<'de> Deserialize<'de>>(p: &Path) -> Result<T> {
    let t = std::fs::read_to_string(p).with_context(|| format!("{}: cannot read", p.display()))?;
    serde_json::from_str(&t).with_context(|| format!("{}: invalid", p.display()))
}

impl Bundle {
    pub fn load(dir: &Path, device: &Device) -> Result<Bundle> {
        Self::load_held(dir, device, None)
    }

    /// [`Self::load`] keeping the linear weights and the token embedding in `hold` in memory
    /// (`None`: as stored), as `unimem infer --hold` does.
    pub fn load_held(
        dir: &Path,
        device: &Device,
        hold: Option<burn::tensor::FloatDType>,
    ) -> Result<Bundle> {
        let mp = dir.join(MANIFEST);
        ensure!(mp.is_file(), "{}: not an export bundle (no {MANIFEST}); make one with `unimem export --checkpoint RUN --out {}`", dir.display(), dir.display());
        let manifest: Manifest = read_json(&mp)?;
        ensure!(
            manifest.format == BUNDLE_FORMAT,
            "{}: bundle format {:?}, this unimem reads {BUNDLE_FORMAT:?}",
            mp.display(),
            manifest.format
        );
        let wp = dir.join(WEIGHTS);
        for f in [WEIGHTS, MODEL_CONFIG, TOKENIZER, POLICY] {
            let want = manifest
                .files
                .get(f)
                .with_context(|| format!("{}: lists no {f}", mp.display()))?;
            let p = dir.join(f);
            ensure!(p.is_file(), "{}: missing", p.display());
            let have = if f == WEIGHTS {
                hash_streaming(&p)?
            } else {
                hash_file(&p)?
            };
            if have.bytes != want.bytes {
                bail!(
                    "{}: {} bytes, the manifest says {} (truncated or replaced)",
                    p.display(),
                    have.bytes,
                    want.bytes
                );
            }
            if have.sha256 != want.sha256 {
                bail!(
                    "{}: SHA-256 {} does not match the manifest's {} (corrupted or edited)",
                    p.display(),
                    have.sha256,
                    want.sha256
                );
            }
        }
        let model: ModelFile = read_json(&dir.join(MODEL_CONFIG))?;
        let policy: PolicyFile = read_json(&dir.join(POLICY))?;
        let c = &model.pi05;
        c.validate()
            .with_context(|| format!("{}", dir.join(MODEL_CONFIG).display()))?;
        let bad = |m: String| anyhow!("{}: {m}", dir.display());
        ensure!(
            model.event_head.d_in == c.gemma.width,
            bad(format!(
                "event head d_in {} != Gemma width {}",
                model.event_head.d_in, c.gemma.width
            ))
        );
        ensure!(
            !policy.events.is_empty(),
            bad("the policy has no events".into())
        );
        for e in &policy.events {
            ensure!(
                e.id >= 0 && (e.id as usize) < model.event_head.num_events,
                bad(format!(
                    "event {:?} has id {}, the head has {} event outputs",
                    e.name, e.id, model.event_head.num_events
                ))
            );
        }
        ensure!(
            policy.image_size == c.siglip.image_size,
            bad(format!(
                "policy image size {} != model {}",
                policy.image_size, c.siglip.image_size
            ))
        );
        ensure!(
            policy.action_horizon == c.action_horizon,
            bad(format!(
                "policy action horizon {} != model {}",
                policy.action_horizon, c.action_horizon
            ))
        );
        ensure!(
            policy.num_frames >= 1 && (policy.num_frames == 1 || model.video.is_some()),
            bad(format!(
                "K = {} needs a video encoder config",
                policy.num_frames
            ))
        );
        ensure!(
            policy.cameras.len() <= c.num_cameras && !policy.cameras.is_empty(),
            bad(format!(
                "{} cameras for {} model slots",
                policy.cameras.len(),
                c.num_cameras
            ))
        );
        ensure!(
            policy.norm.state.q01.len() == policy.state_dim
                && policy.norm.state.q99.len() == policy.state_dim,
            bad("state norm stats do not match state_dim".into())
        );
        ensure!(
            policy.norm.actions.q01.len() == policy.action_dim
                && policy.action_dim <= c.expert.action_dim,
            bad("action norm stats do not match action_dim".into())
        );
        ensure!(
            policy.event_threshold > 0.0 && policy.event_threshold < 1.0,
            bad(format!(
                "event threshold {} outside (0, 1)",
                policy.event_threshold
            ))
        );
        if let Some(v) = &model.video {
            v.validate(c.siglip.depth)?;
        }
        // mapped after the hash check, so that only the weights a pass touches become resident
        let weights_map =
            map_file(&wp).with_context(|| format!("{}: cannot read", wp.display()))?;
        let mut specs = c.specs();
        specs.extend(model.event_head.spec_list());
        let (mut w, _) = read_weights_mapped(
            &weights_map,
            &wp.display().to_string(),
            &specs,
            &LoadOptions::default(),
        )?;
        // as `load_pi05` does: the held dtype is applied where the weights become tensors
        w.hold = hold;
        let pi05 = Pi05::from_weights(c, &mut w, device)?;
        let head = EventHead::from_weights(&model.event_head, &mut w, device)?;
        let net = Net {
            pi05,
            head,
            video: model.video.clone(),
        };
        let prompt = PromptBuilder::from_file(&dir.join(TOKENIZER), c.prompt_config())?;
        ensure!(
            prompt.tokenizer().get_vocab_size(true) <= c.gemma.vocab,
            bad(format!(
                "tokenizer has {} ids, the model vocabulary {}",
                prompt.tokenizer().get_vocab_size(true),
                c.gemma.vocab
            ))
        );
        let pre = Preprocess {
            prompt,
            norm: policy.norm.clone(),
            num_cameras: c.num_cameras,
            image_size: c.siglip.image_size,
            action_dim: c.expert.action_dim,
            action_horizon: c.action_horizon,
        };
        Ok(Bundle {
            dir: dir.to_path_buf(),
            manifest,
            model,
            policy,
            net,
            pre,
        })
    }
}
