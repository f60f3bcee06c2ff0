//! pi0.5 safetensors checkpoints: the openpi PyTorch key layout and lerobot's `model.`-prefixed
//! one, F32/BF16/F16/F64 on disk. Files are memory-mapped; F32, BF16 and F16 tensors stay in
//! their stored dtype (zero-copy views of the map), F64 becomes f32.
//!
//! The key table: every parameter is named by its openpi key (`Pi05Config::specs`), built from
//! the prefixes below; a layout maps an openpi key to the stored one; `ALIASES` lists other
//! names a key may be stored under; `IGNORED` lists stored keys pi0.5 does not use.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::Path;

use anyhow::{bail, ensure, Context, Result};
use burn::tensor::{AllocationProperty, Bytes, DType, Device, TensorData};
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

impl StoreDtype {
    /// `v` as this dtype's little-endian bytes (bf16: round to nearest even).
    pub fn encode(self, v: &[f32]) -> Vec<u8> {
        match self {
            StoreDtype::F32 => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            StoreDtype::BF16 => v
                .iter()
                .flat_map(|x| half::bf16::from_f32(*x).to_le_bytes())
                .collect(),
        }
    }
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
    /// Dtype linear weights and the embedding are kept in memory (`None` = as stored;
    /// `Some(BF16)` holds an f32 checkpoint as bf16, rounded once on load; `Some(F32)` widens a
    /// bf16 one; see `Weights::hold`).
    pub hold: Option<burn::tensor::FloatDType>,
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

/// The dtype a stored float tensor keeps in memory; F64 is narrowed to f32 on load.
fn held_dtype(dtype: Dtype) -> Option<DType> {
    match dtype {
        Dtype::F32 => Some(DType::F32),
        Dtype::BF16 => Some(DType::BF16),
        Dtype::F16 => Some(DType::F16),
        Dtype::F64 => Some(DType::F32),
        _ => None,
    }
}

/// Host data of one stored tensor in the dtype it keeps in memory (F32, BF16 and F16 as
/// stored, F64 as f32). With `mapped` (the whole file, memory-mapped) the data is a zero-copy
/// view of the file when its offset suits the element type; otherwise the bytes are copied.
fn tensor_data(
    view: &safetensors::tensor::TensorView<'_>,
    mapped: Option<&bytes::Bytes>,
) -> Option<TensorData> {
    let held = held_dtype(view.dtype())?;
    let shape = view.shape().to_vec();
    let raw = view.data();
    if view.dtype() == Dtype::F64 {
        let v: Vec<f32> = raw
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]) as f32)
            .collect();
        return Some(TensorData::new(v, shape));
    }
    let elem = held.size();
    if let Some(file) = mapped {
        let at = raw.as_ptr() as usize - file.as_ptr() as usize;
        // the map starts on a page boundary, so the address alignment is the offset's
        if (raw.as_ptr() as usize).is_multiple_of(elem) {
            let view = file.slice(at..at + raw.len());
            let bytes = Bytes::from_shared(view, AllocationProperty::File);
            return Some(TensorData::from_bytes(bytes, shape, held));
        }
    }
    Some(TensorData::from_bytes_vec(raw.to_vec(), shape, held))
}

/// Reads the tensors named by `specs` from safetensors bytes; all key problems in one error.
/// The tensors keep their stored dtype (bf16 stays bf16; see [`Weights::stored`]); the bytes
/// are copied. [`read_weights`] memory-maps a file instead.
pub fn read_weights_from_bytes(
    bytes: &[u8],
    name: &str,
    specs: &[ParamSpec],
    opts: &LoadOptions,
) -> Result<(Weights, LoadReport)> {
    read_weights_impl(bytes, None, name, specs, opts)
}

/// Like [`read_weights_from_bytes`] on a memory-mapped file ([`map_file`]): the tensors are
/// zero-copy views of the map (which they keep alive), so the file's pages are the weights.
pub fn read_weights_mapped(
    file: &bytes::Bytes,
    name: &str,
    specs: &[ParamSpec],
    opts: &LoadOptions,
) -> Result<(Weights, LoadReport)> {
    read_weights_impl(file, Some(file), name, specs, opts)
}

fn read_weights_impl(
    bytes: &[u8],
    mapped: Option<&bytes::Bytes>,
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
        match tensor_data(&view, mapped) {
            Some(data) => {
                w.stored.insert(spec.key.clone(), data);
            }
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

/// The file memory-mapped read-only, as shared bytes that tensors can borrow from.
///
/// The file must not be changed while it is mapped (a truncated or rewritten checkpoint under a
/// running model is undefined behaviour, as with every memory-mapped loader): write new
/// checkpoints to a new file and rename it into place.
pub fn map_file(path: &Path) -> Result<bytes::Bytes> {
    struct Map(memmap2::Mmap);
    impl AsRef<[u8]> for Map {
        fn as_ref(&self) -> &[u8] {
            &self.0
        }
    }
    let f = std::fs::File::open(path)
        .with_context(|| format!("reading checkpoint {}", path.display()))?;
    // SAFETY: read-only map of a file we do not write; see the contract above.
    let map = unsafe { memmap2::Mmap::map(&f) }
        .with_context(|| format!("memory-mapping checkpoint {}", path.display()))?;
    Ok(bytes::Bytes::from_owner(Map(map)))
}

/// Reads a checkpoint through a memory map ([`read_weights_mapped`]).
pub fn read_weights(
    path: &Path,
    specs: &[ParamSpec],
    opts: &LoadOptions,
) -> Result<(Weights, LoadReport)> {
    let file = map_file(path)?;
    read_weights_mapped(&file, &path.display().to_string(), specs, opts)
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
    w.hold = opts.hold;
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
    for (k, data) in &w.stored {
        let shape = data.shape().to_vec();
        let bytes: Vec<u8> = match (dtype, data.dtype()) {
            (StoreDtype::F32, DType::F32) | (StoreDtype::BF16, DType::BF16) => {
                data.as_bytes().to_vec()
            }
            _ => {
                let v = data
                    .clone()
                    .convert::<f32>()
                    .try_into_vec::<f32>()
                    .map_err(|e| anyhow::anyhow!("tensor {k}: {e:?}"))?;
                dtype.encode(&v)
            }
        };
        bufs.insert(layout.stored_key(k), (shape, bytes));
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
    if w.len() != expected {
        bail!(
            "export produced {} tensors, the key table has {expected}",
            w.len()
        );
    }
    save_weights(path, &w, layout, dtype)
}

/// Values generated per piece by [`write_random_checkpoint`] (and the pieces in flight at once).
const RANDOM_PIECE: usize = 1 << 20;
const RANDOM_PIECES_IN_FLIGHT: usize = 16;

/// Writes the seeded random init of `specs` ([`Weights::random`], the values of
/// `Pi05::random(cfg, seed)`) as a safetensors checkpoint in `layout` and `dtype`, tensor by
/// tensor, without holding the weights: memory stays at a few pieces of 1 Mi values, so a
/// full-size pi0.5 (3.4 B parameters) can be written on a small machine. Pieces are generated
/// in parallel; the file is the same for any thread count. Returns the bytes written.
pub fn write_random_checkpoint(
    path: &Path,
    specs: &[ParamSpec],
    seed: u64,
    layout: KeyLayout,
    dtype: StoreDtype,
) -> Result<u64> {
    write_random_checkpoint_in(path, specs, seed, layout, dtype, RANDOM_PIECE)
}

/// [`write_random_checkpoint`] with the piece size as a parameter (tests use small pieces).
pub fn write_random_checkpoint_in(
    path: &Path,
    specs: &[ParamSpec],
    seed: u64,
    layout: KeyLayout,
    dtype: StoreDtype,
    piece: usize,
) -> Result<u64> {
    use rayon::prelude::*;
    use std::io::Write;
    ensure!(piece > 0, "piece size must be > 0");
    let (name, width) = match dtype {
        StoreDtype::F32 => ("F32", 4usize),
        StoreDtype::BF16 => ("BF16", 2usize),
    };
    // the tensors in key order, as safetensors' own writer lays out one-dtype files
    let mut order: Vec<(String, &ParamSpec)> = specs
        .iter()
        .map(|s| (layout.stored_key(&s.key), s))
        .collect();
    order.sort_by(|a, b| a.0.cmp(&b.0));
    for w in order.windows(2) {
        ensure!(w[0].0 != w[1].0, "duplicate key {}", w[0].0);
    }
    let mut header = serde_json::Map::new();
    let mut at = 0usize;
    for (key, spec) in &order {
        let end = at + spec.numel() * width;
        header.insert(
            key.clone(),
            serde_json::json!({"dtype": name, "shape": spec.shape, "data_offsets": [at, end]}),
        );
        at = end;
    }
    let mut text = serde_json::to_string(&header)?;
    // the data starts 8-byte aligned (safetensors pads the header with spaces)
    while (8 + text.len()) % 8 != 0 {
        text.push(' ');
    }
    let tmp = path.with_extension("safetensors.partial");
    let write = || -> Result<u64> {
        let f = std::fs::File::create(&tmp)?;
        let mut out = std::io::BufWriter::with_capacity(1 << 22, f);
        out.write_all(&(text.len() as u64).to_le_bytes())?;
        out.write_all(text.as_bytes())?;
        for (_, spec) in &order {
            let n = spec.numel();
            let starts: Vec<usize> = (0..n).step_by(piece).collect();
            for group in starts.chunks(RANDOM_PIECES_IN_FLIGHT) {
                let bufs: Vec<Vec<u8>> = group
                    .par_iter()
                    .map(|&start| {
                        let mut v = vec![0f32; piece.min(n - start)];
                        super::weights::random_values(spec, seed, start, &mut v);
                        dtype.encode(&v)
                    })
                    .collect();
                for b in bufs {
                    out.write_all(&b)?;
                }
            }
        }
        out.flush()?;
        Ok(8 + text.len() as u64 + at as u64)
    };
    let n = write().with_context(|| format!("writing checkpoint {}", tmp.display()))?;
    std::fs::rename(&tmp, path)
        .with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))?;
    Ok(n)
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
