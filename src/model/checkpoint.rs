//! pi0.5 safetensors checkpoints: the openpi PyTorch key layout and lerobot's `model.`-prefixed
//! one, F32/BF16/F16/F64 on disk, f32 in memory.
//!
//! The key table: every parameter is named by its openpi key (`Pi05Config::specs`), built from
//! the prefixes below; a layout maps an openpi key to the stored one; `ALIASES` lists other
//! names a key may be stored under; `IGNORED` lists stored keys pi0.5 does not use.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::Path;

use anyhow::{bail, Context, Result};
use burn::tensor::Device;
use safetensors::{Dtype, SafeTensors};

use super::pi05::{Pi05, Pi05Config};
use super::weights::{ParamSpec, Weights};

/// `(openpi key, alternative stored key)`: the tied embedding is often stored only as lm_head.
pub const ALIASES: &[(&str, &str)] = &[(
    "paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight",
    "paligemma_with_expert.paligemma.lm_head.weight",
)];

/// Stored keys that pi0.5 does not use (`*` matches any run of characters).
pub const IGNORED: &[&str] = &[
    "paligemma_with_expert.paligemma.lm_head.weight",
    "paligemma_with_expert.gemma_expert.lm_head.weight",
    // pi0-style plain norm weights of the expert, unused with adaRMS (lerobot drops them too).
    "paligemma_with_expert.gemma_expert.model.layers.*.input_layernorm.weight",
    "paligemma_with_expert.gemma_expert.model.layers.*.post_attention_layernorm.weight",
    "paligemma_with_expert.gemma_expert.model.norm.weight",
];

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum KeyLayout {
    /// openpi `convert_jax_model_to_pytorch.py` names.
    Openpi,
    /// lerobot: the openpi names prefixed with `model.`.
    Lerobot,
}

impl KeyLayout {
    pub fn stored_key(self, key: &str) -> String {
        match self {
            KeyLayout::Openpi => key.to_string(),
            KeyLayout::Lerobot => format!("model.{key}"),
        }
    }

    /// openpi key for a stored key of this layout.
    pub fn openpi_key(self, stored: &str) -> String {
        match self {
            KeyLayout::Openpi => stored.to_string(),
            KeyLayout::Lerobot => stored.strip_prefix("model.").unwrap_or(stored).to_string(),
        }
    }

    pub fn detect<'a>(keys: impl IntoIterator<Item = &'a str>) -> Self {
        if keys
            .into_iter()
            .any(|k| k.starts_with("model.paligemma_with_expert."))
        {
            KeyLayout::Lerobot
        } else {
            KeyLayout::Openpi
        }
    }
}

/// On-disk float type when saving.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StoreDtype {
    F32,
    BF16,
}

#[derive(Clone, Debug, Default)]
pub struct LoadOptions {
    /// `None` = detect from the keys.
    pub layout: Option<KeyLayout>,
    /// openpi-key patterns that may be absent; they get random init from `init_seed`.
    pub allow_missing: Vec<String>,
    /// Stored-key patterns (openpi form) that may be present and unused.
    pub allow_unexpected: Vec<String>,
    pub init_seed: u64,
    /// Compute dtype of the built model (`None` = f32; e.g. `FloatDType::BF16` as in openpi).
    pub compute: Option<burn::tensor::FloatDType>,
}

/// Every key problem found in one load.
#[derive(Debug, Default, Clone, PartialEq, thiserror::Error)]
#[error("{}", self.describe())]
pub struct KeyMapError {
    pub file: String,
    pub missing: Vec<String>,
    pub unexpected: Vec<String>,
    /// `(stored key, shape in file, expected shape)`.
    pub mismatched: Vec<(String, Vec<usize>, Vec<usize>)>,
    /// `(stored key, dtype)` for non-float tensors.
    pub bad_dtype: Vec<(String, String)>,
}

impl KeyMapError {
    fn is_empty(&self) -> bool {
        self.missing.is_empty()
            && self.unexpected.is_empty()
            && self.mismatched.is_empty()
            && self.bad_dtype.is_empty()
    }

    fn describe(&self) -> String {
        let mut s = format!("checkpoint {} does not match the model:", self.file);
        for k in &self.missing {
            s.push_str(&format!("\n  missing key: {k}"));
        }
        for (k, got, want) in &self.mismatched {
            s.push_str(&format!(
                "\n  shape mismatch: {k}: file {got:?}, model {want:?}"
            ));
        }
        for (k, d) in &self.bad_dtype {
            s.push_str(&format!("\n  unsupported dtype {d}: {k}"));
        }
        for k in &self.unexpected {
            s.push_str(&format!("\n  unexpected key: {k}"));
        }
        s
    }
}

/// What a successful load did.
#[derive(Clone, Debug, Default)]
pub struct LoadReport {
    pub layout: Option<KeyLayout>,
    pub loaded: usize,
    /// Keys read from an alias (e.g. embed_tokens from lm_head).
    pub aliased: Vec<String>,
    pub ignored: Vec<String>,
    pub allowed_missing: Vec<String>,
    pub allowed_unexpected: Vec<String>,
}

/// `*` matches any run of characters.
pub fn glob_match(pat: &str, s: &str) -> bool {
    let parts: Vec<&str> = pat.split('*').collect();
    if parts.len() == 1 {
        return pat == s;
    }
    let mut rest = s;
    for (i, p) in parts.iter().enumerate() {
        if i == 0 {
            match rest.strip_prefix(p) {
                Some(r) => rest = r,
                None => return false,
            }
        } else if i == parts.len() - 1 {
            return rest.ends_with(p);
        } else {
            match rest.find(p) {
                Some(at) => rest = &rest[at + p.len()..],
                None => return false,
            }
        }
    }
    true
}

fn to_f32(dtype: Dtype, bytes: &[u8]) -> Option<Vec<f32>> {
    Some(match dtype {
        Dtype::F32 => bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
        Dtype::BF16 => bytes
            .chunks_exact(2)
            .map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32())
            .collect(),
        Dtype::F16 => bytes
            .chunks_exact(2)
            .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
            .collect(),
        Dtype::F64 => bytes
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]) as f32)
            .collect(),
        _ => return None,
    })
}

/// Reads the tensors named by `specs` from safetensors bytes; all key problems in one error.
pub fn read_weights_from_bytes(
    bytes: &[u8],
    name: &str,
    specs: &[ParamSpec],
    opts: &LoadOptions,
) -> Result<(Weights, LoadReport)> {
    let st = SafeTensors::deserialize(bytes)
        .with_context(|| format!("parsing safetensors header of {name}"))?;
    let stored: BTreeSet<String> = st.names().into_iter().map(str::to_string).collect();
    let layout = opts
        .layout
        .unwrap_or_else(|| KeyLayout::detect(stored.iter().map(String::as_str)));
    let aliases: HashMap<&str, &str> = ALIASES.iter().copied().collect();
    let mut err = KeyMapError {
        file: name.to_string(),
        ..Default::default()
    };
    let mut report = LoadReport {
        layout: Some(layout),
        ..Default::default()
    };
    let mut used = BTreeSet::new();
    let mut w = Weights::default();
    let mut fill = Vec::new();
    for spec in specs {
        let mut candidates = vec![layout.stored_key(&spec.key)];
        if let Some(a) = aliases.get(spec.key.as_str()) {
            candidates.push(layout.stored_key(a));
        }
        if layout == KeyLayout::Lerobot {
            // lerobot also accepts un-prefixed openpi keys.
            candidates.push(spec.key.clone());
        }
        let Some((idx, key)) = candidates
            .iter()
            .enumerate()
            .find(|(_, k)| stored.contains(k.as_str()))
        else {
            if opts.allow_missing.iter().any(|p| glob_match(p, &spec.key)) {
                report.allowed_missing.push(spec.key.clone());
                fill.push(spec.clone());
            } else {
                err.missing.push(layout.stored_key(&spec.key));
            }
            continue;
        };
        used.insert(key.clone());
        if idx == 1 && aliases.contains_key(spec.key.as_str()) {
            report.aliased.push(format!("{} <- {key}", spec.key));
        }
        let view = st
            .tensor(key)
            .with_context(|| format!("reading tensor {key} of {name}"))?;
        if view.shape() != spec.shape.as_slice() {
            err.mismatched
                .push((key.clone(), view.shape().to_vec(), spec.shape.clone()));
            continue;
        }
        match to_f32(view.dtype(), view.data()) {
            Some(data) => w.insert(spec.key.clone(), spec.shape.clone(), data),
            None => err
                .bad_dtype
                .push((key.clone(), format!("{:?}", view.dtype()))),
        }
        report.loaded += 1;
    }
    for key in stored.difference(&used) {
        let ok = layout.openpi_key(key);
        if IGNORED.iter().any(|p| glob_match(p, &ok)) {
            report.ignored.push(key.clone());
        } else if opts.allow_unexpected.iter().any(|p| glob_match(p, &ok)) {
            report.allowed_unexpected.push(key.clone());
        } else {
            err.unexpected.push(key.clone());
        }
    }
    if !err.is_empty() {
        return Err(err.into());
    }
    if !fill.is_empty() {
        let r = Weights::random(&fill, opts.init_seed);
        w.map.extend(r.map);
    }
    Ok((w, report))
}

pub fn read_weights(
    path: &Path,
    specs: &[ParamSpec],
    opts: &LoadOptions,
) -> Result<(Weights, LoadReport)> {
    let bytes =
        std::fs::read(path).with_context(|| format!("reading checkpoint {}", path.display()))?;
    read_weights_from_bytes(&bytes, &path.display().to_string(), specs, opts)
}

/// Loads a pi0.5 model; key problems are one [`KeyMapError`] listing every key.
pub fn load_pi05(
    path: &Path,
    cfg: &Pi05Config,
    device: &Device,
    opts: &LoadOptions,
) -> Result<(Pi05, LoadReport)> {
    let (mut w, report) = read_weights(path, &cfg.specs(), opts)?;
    w.compute = opts.compute;
    let model = Pi05::from_weights(cfg, &mut w, device)
        .with_context(|| format!("building pi0.5 from {}", path.display()))?;
    Ok((model, report))
}

/// Serialises weights (openpi keys) in `layout` and `dtype`.
pub fn weights_to_bytes(
    w: &Weights,
    layout: KeyLayout,
    dtype: StoreDtype,
    metadata: Option<HashMap<String, String>>,
) -> Result<Vec<u8>> {
    let mut bufs: BTreeMap<String, (Vec<usize>, Vec<u8>)> = BTreeMap::new();
    for (k, (shape, data)) in &w.map {
        let bytes: Vec<u8> = match dtype {
            StoreDtype::F32 => data.iter().flat_map(|v| v.to_le_bytes()).collect(),
            StoreDtype::BF16 => data
                .iter()
                .flat_map(|v| half::bf16::from_f32(*v).to_le_bytes())
                .collect(),
        };
        bufs.insert(layout.stored_key(k), (shape.clone(), bytes));
    }
    let st_dtype = match dtype {
        StoreDtype::F32 => Dtype::F32,
        StoreDtype::BF16 => Dtype::BF16,
    };
    let mut views = Vec::with_capacity(bufs.len());
    for (k, (shape, bytes)) in &bufs {
        let v = safetensors::tensor::TensorView::new(st_dtype, shape.clone(), bytes)
            .with_context(|| format!("tensor {k}"))?;
        views.push((k.clone(), v));
    }
    safetensors::serialize(views, metadata).context("serialising safetensors")
}

pub fn save_weights(path: &Path, w: &Weights, layout: KeyLayout, dtype: StoreDtype) -> Result<()> {
    let bytes = weights_to_bytes(w, layout, dtype, None)?;
    std::fs::write(path, bytes).with_context(|| format!("writing checkpoint {}", path.display()))
}

pub fn save_pi05(model: &Pi05, path: &Path, layout: KeyLayout, dtype: StoreDtype) -> Result<()> {
    let w = model.export()?;
    let expected = model.cfg.specs().len();
    if w.map.len() != expected {
        bail!(
            "export produced {} tensors, the key table has {expected}",
            w.map.len()
        );
    }
    save_weights(path, &w, layout, dtype)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn glob_and_layouts() {
        assert!(glob_match("a.*.c", "a.b.c") && glob_match("a.*", "a.") && glob_match("x", "x"));
        assert!(!glob_match("a.*.c", "a.b.d") && !glob_match("x", "xy"));
        assert!(glob_match(
            IGNORED[2],
            "paligemma_with_expert.gemma_expert.model.layers.17.input_layernorm.weight"
        ));
        assert_eq!(KeyLayout::Lerobot.stored_key("k"), "model.k");
        assert_eq!(KeyLayout::Lerobot.openpi_key("model.k"), "k");
        assert_eq!(
            KeyLayout::detect(["model.paligemma_with_expert.x"]),
            KeyLayout::Lerobot
        );
        assert_eq!(
            KeyLayout::detect(["paligemma_with_expert.x"]),
            KeyLayout::Openpi
        );
    }
}
