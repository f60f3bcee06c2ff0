//! Named parameter tables: every part lists its parameters (`ParamSpec`: checkpoint key and
//! PyTorch-layout shape), builds itself from a [`Weights`] map with the same keys, and exports
//! itself back to that map. Keys are the openpi PyTorch names (see `checkpoint.rs` for the
//! lerobot `model.` layout and aliases).

use std::collections::BTreeMap;

use anyhow::{bail, Context, Result};
use burn::module::Param;
use burn::tensor::{DType, Device, FloatDType, Tensor, TensorData};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::layers::{cast_to, GemmaRmsNorm, LayerNorm, Linear};
use crate::util::tensor_io::host_f32;

/// What a parameter is; decides the random init and the transposition on load/save.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ParamKind {
    /// Linear weight, stored `[out, in]` in the checkpoint.
    LinearWeight,
    Bias,
    /// Gemma `(1+w)` norm weight (zero-init in the real model).
    NormWeight,
    /// LayerNorm scale (one-init).
    LayerNormWeight,
    Embedding,
    /// Any other tensor kept as stored (conv kernel, position embedding).
    Raw,
}

#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ParamSpec {
    pub key: String,
    pub shape: Vec<usize>,
    pub kind: ParamKind,
}

impl ParamSpec {
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }
}

/// Spec-list builder with helpers for the common shapes.
#[derive(Default, Debug)]
pub struct Specs(pub Vec<ParamSpec>);

impl Specs {
    pub fn push(&mut self, key: String, shape: Vec<usize>, kind: ParamKind) {
        self.0.push(ParamSpec { key, shape, kind });
    }
    pub fn linear(&mut self, prefix: &str, d_in: usize, d_out: usize, bias: bool) {
        self.push(
            format!("{prefix}.weight"),
            vec![d_out, d_in],
            ParamKind::LinearWeight,
        );
        if bias {
            self.push(format!("{prefix}.bias"), vec![d_out], ParamKind::Bias);
        }
    }
    pub fn rms(&mut self, prefix: &str, d: usize) {
        self.push(format!("{prefix}.weight"), vec![d], ParamKind::NormWeight);
    }
    pub fn layer_norm(&mut self, prefix: &str, d: usize) {
        self.push(
            format!("{prefix}.weight"),
            vec![d],
            ParamKind::LayerNormWeight,
        );
        self.push(format!("{prefix}.bias"), vec![d], ParamKind::Bias);
    }
}

/// `prefix.key`, or `key` alone under an empty prefix (top-level keys).
pub fn join_key(prefix: &str, key: &str) -> String {
    if prefix.is_empty() {
        key.to_string()
    } else {
        format!("{prefix}.{key}")
    }
}

/// One row of a module's parameter table: the field holding the parameters, its checkpoint key
/// segment (under the module's prefix) and its shape.
///
/// Why a table: a module lists its rows once, in checkpoint order, and the spec table
/// ([`Specs::fields`]), export ([`Weights::put_fields`]) and the LoRA map walk the rows, so a
/// key segment is spelled in one place and those cannot disagree. Loading takes keys and
/// shapes from the same rows; a struct literal needs every field by name, so it destructures
/// the rows in table order (`tests/model_keys.rs` fails if that order and the accessors drift).
pub enum Field<M> {
    Linear {
        key: &'static str,
        d_in: usize,
        d_out: usize,
        bias: bool,
        get: fn(&M) -> &Linear,
    },
    LayerNorm {
        key: &'static str,
        d: usize,
        get: fn(&M) -> &LayerNorm,
    },
    Rms {
        key: &'static str,
        d: usize,
        get: fn(&M) -> &GemmaRmsNorm,
    },
    /// A `[rows, width]` table stored as `key.weight` (token or position embedding).
    Embedding {
        key: &'static str,
        shape: [usize; 2],
        get: fn(&M) -> &Param<Tensor<2>>,
    },
}

impl<M> Field<M> {
    pub fn linear(
        key: &'static str,
        d_in: usize,
        d_out: usize,
        bias: bool,
        get: fn(&M) -> &Linear,
    ) -> Self {
        Field::Linear {
            key,
            d_in,
            d_out,
            bias,
            get,
        }
    }

    pub fn layer_norm(key: &'static str, d: usize, get: fn(&M) -> &LayerNorm) -> Self {
        Field::LayerNorm { key, d, get }
    }

    pub fn rms(key: &'static str, d: usize, get: fn(&M) -> &GemmaRmsNorm) -> Self {
        Field::Rms { key, d, get }
    }

    pub fn embedding(
        key: &'static str,
        shape: [usize; 2],
        get: fn(&M) -> &Param<Tensor<2>>,
    ) -> Self {
        Field::Embedding { key, shape, get }
    }

    /// The key segment.
    pub fn key(&self) -> &'static str {
        match self {
            Field::Linear { key, .. }
            | Field::LayerNorm { key, .. }
            | Field::Rms { key, .. }
            | Field::Embedding { key, .. } => key,
        }
    }

    /// The row's layer in `m`, when the row is a linear one.
    pub fn linear_of<'m>(&self, m: &'m M) -> Option<&'m Linear> {
        match self {
            Field::Linear { get, .. } => Some(get(m)),
            _ => None,
        }
    }

    /// The key and shape of an embedding row under `prefix` (its loader picks the dtype rule).
    pub fn embedding_key(&self, prefix: &str) -> Result<(String, [usize; 2])> {
        match *self {
            Field::Embedding { key, shape, .. } => {
                Ok((format!("{}.weight", join_key(prefix, key)), shape))
            }
            _ => Err(self.not_a("embedding")),
        }
    }

    fn not_a(&self, what: &str) -> anyhow::Error {
        anyhow::anyhow!("parameter table: `{}` is not a {what} row", self.key())
    }
}

impl Specs {
    pub fn field<M>(&mut self, prefix: &str, f: &Field<M>) {
        let k = join_key(prefix, f.key());
        match *f {
            Field::Linear {
                d_in, d_out, bias, ..
            } => self.linear(&k, d_in, d_out, bias),
            Field::LayerNorm { d, .. } => self.layer_norm(&k, d),
            Field::Rms { d, .. } => self.rms(&k, d),
            Field::Embedding { shape, .. } => {
                self.push(format!("{k}.weight"), shape.to_vec(), ParamKind::Embedding)
            }
        }
    }

    pub fn fields<M>(&mut self, prefix: &str, fields: &[Field<M>]) {
        for f in fields {
            self.field(prefix, f);
        }
    }
}

/// Host tensors by checkpoint key, PyTorch layout: f32 in `map` (random init, exports,
/// tests), or in their stored dtype in `stored` (checkpoints).
#[derive(Clone, Debug, Default)]
pub struct Weights {
    pub map: BTreeMap<String, (Vec<usize>, Vec<f32>)>,
    /// Tensors as a checkpoint stores them (f32, bf16 or f16), often zero-copy views of a
    /// memory-mapped file (`checkpoint::read_weights`). Looked up after `map`.
    pub stored: BTreeMap<String, TensorData>,
    /// Compute dtype for linear layers and the token embedding (`None` = f32). Norms, the
    /// patch embedding and the position embedding stay f32, as in openpi. Linear weights and
    /// the embedding stored narrower than this (a bf16 checkpoint run in f32) stay in their
    /// stored dtype and are cast per call (`Linear::compute`).
    pub compute: Option<FloatDType>,
    /// Dtype linear weights and the embedding (not the biases, norms and patch/position
    /// embeddings) are kept in before the compute rule above (`None` = as stored): `Some(BF16)` rounds an f32 checkpoint to bf16 once on load (then,
    /// with f32 compute, it is upcast per call like a bf16 checkpoint); `Some(F32)` widens a
    /// bf16 checkpoint to f32 on load (training: trainable parameters and LoRA factors follow
    /// the weight dtype and must be f32).
    pub hold: Option<FloatDType>,
}

impl Weights {
    pub fn insert(&mut self, key: impl Into<String>, shape: Vec<usize>, data: Vec<f32>) {
        self.map.insert(key.into(), (shape, data));
    }

    /// Whether `key` is held (in either table).
    pub fn contains(&self, key: &str) -> bool {
        self.map.contains_key(key) || self.stored.contains_key(key)
    }

    /// Number of tensors held (both tables).
    pub fn len(&self) -> usize {
        self.map.len() + self.stored.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Removes and returns a tensor as host data in its held dtype, checking its shape.
    pub fn take_data(&mut self, key: &str, shape: &[usize]) -> Result<TensorData> {
        if let Some((s, d)) = self.map.remove(key) {
            if s != shape {
                bail!("weight `{key}` has shape {s:?}, expected {shape:?}");
            }
            return Ok(TensorData::new(d, s));
        }
        let d = self
            .stored
            .remove(key)
            .with_context(|| format!("missing weight `{key}`"))?;
        if d.shape().as_slice() != shape {
            bail!(
                "weight `{key}` has shape {:?}, expected {shape:?}",
                d.shape().as_slice()
            );
        }
        Ok(d)
    }

    /// Removes and returns a tensor as f32 host values, checking its shape.
    pub fn take(&mut self, key: &str, shape: &[usize]) -> Result<(Vec<usize>, Vec<f32>)> {
        let d = self.take_data(key, shape)?;
        let v = d
            .convert::<f32>()
            .try_into_vec::<f32>()
            .map_err(|e| anyhow::anyhow!("weight `{key}`: {e:?}"))?;
        Ok((shape.to_vec(), v))
    }

    /// The tensor in its held dtype (no conversion: bf16 stays bf16).
    fn tensor_held<const D: usize>(
        &mut self,
        key: &str,
        shape: [usize; D],
        device: &Device,
    ) -> Result<Tensor<D>> {
        let d = self.take_data(key, &shape)?;
        let dt = d.dtype();
        Ok(Tensor::from_data(d, (device, dt)))
    }

    /// The tensor in f32.
    pub fn tensor<const D: usize>(
        &mut self,
        key: &str,
        shape: [usize; D],
        device: &Device,
    ) -> Result<Tensor<D>> {
        Ok(cast_to(self.tensor_held(key, shape, device)?, DType::F32))
    }

    /// The tensor for a compute-dtype parameter and the `Linear::compute` override: a tensor
    /// stored narrower than the compute dtype stays as stored (`Some(compute)` is returned), a
    /// wider one is cast to the compute dtype (`None`).
    pub fn tensor_stored<const D: usize>(
        &mut self,
        key: &str,
        shape: [usize; D],
        device: &Device,
    ) -> Result<(Tensor<D>, Option<DType>)> {
        self.stored_as(key, shape, device, self.hold)
    }

    fn stored_as<const D: usize>(
        &mut self,
        key: &str,
        shape: [usize; D],
        device: &Device,
        hold: Option<FloatDType>,
    ) -> Result<(Tensor<D>, Option<DType>)> {
        let mut d = self.take_data(key, &shape)?;
        if let Some(h) = hold.map(DType::from) {
            if d.dtype().size() > h.size() {
                d = narrow(d, h, key)?;
            }
        }
        let dt = d.dtype();
        let mut t: Tensor<D> = Tensor::from_data(d, (device, dt));
        if let Some(h) = hold.map(DType::from) {
            if t.dtype().size() < h.size() {
                t = cast_to(t, h);
            }
        }
        let want: DType = self.compute.map_or(DType::F32, DType::from);
        let have = t.dtype();
        Ok(if have == want {
            (t, None)
        } else if have.size() < want.size() {
            (t, Some(want))
        } else {
            (t.cast(want), None)
        })
    }

    /// Like [`Weights::tensor`], in the compute dtype (`hold` does not apply: the tensor ends
    /// up in the compute dtype anyway).
    pub fn tensor_compute<const D: usize>(
        &mut self,
        key: &str,
        shape: [usize; D],
        device: &Device,
    ) -> Result<Tensor<D>> {
        let (t, up) = self.stored_as(key, shape, device, None)?;
        Ok(match up {
            Some(dt) => t.cast(dt),
            None => t,
        })
    }

    pub fn param1(&mut self, key: &str, d: usize, device: &Device) -> Result<Param<Tensor<1>>> {
        Ok(Param::from_tensor(self.tensor::<1>(key, [d], device)?))
    }

    pub fn linear(
        &mut self,
        prefix: &str,
        d_in: usize,
        d_out: usize,
        bias: bool,
        device: &Device,
    ) -> Result<Linear> {
        let (w, compute) =
            self.tensor_stored::<2>(&format!("{prefix}.weight"), [d_out, d_in], device)?;
        let bias = if bias {
            Some(Param::from_tensor(self.tensor_compute::<1>(
                &format!("{prefix}.bias"),
                [d_out],
                device,
            )?))
        } else {
            None
        };
        Ok(Linear {
            weight: Param::from_tensor(w.transpose()),
            bias,
            compute,
            frozen_narrow: false,
        })
    }

    pub fn rms(
        &mut self,
        prefix: &str,
        d: usize,
        eps: f64,
        device: &Device,
    ) -> Result<GemmaRmsNorm> {
        Ok(GemmaRmsNorm {
            weight: self.param1(&format!("{prefix}.weight"), d, device)?,
            eps,
        })
    }

    pub fn layer_norm(
        &mut self,
        prefix: &str,
        d: usize,
        eps: f64,
        device: &Device,
    ) -> Result<LayerNorm> {
        Ok(LayerNorm {
            weight: self.param1(&format!("{prefix}.weight"), d, device)?,
            bias: Param::from_tensor(self.tensor::<1>(&format!("{prefix}.bias"), [d], device)?),
            eps,
        })
    }

    /// The linear layer of row `f` under `prefix`.
    pub fn linear_field<M>(
        &mut self,
        prefix: &str,
        f: &Field<M>,
        device: &Device,
    ) -> Result<Linear> {
        match *f {
            Field::Linear {
                key,
                d_in,
                d_out,
                bias,
                ..
            } => self.linear(&join_key(prefix, key), d_in, d_out, bias, device),
            _ => Err(f.not_a("linear")),
        }
    }

    pub fn layer_norm_field<M>(
        &mut self,
        prefix: &str,
        f: &Field<M>,
        eps: f64,
        device: &Device,
    ) -> Result<LayerNorm> {
        match *f {
            Field::LayerNorm { key, d, .. } => {
                self.layer_norm(&join_key(prefix, key), d, eps, device)
            }
            _ => Err(f.not_a("LayerNorm")),
        }
    }

    pub fn rms_field<M>(
        &mut self,
        prefix: &str,
        f: &Field<M>,
        eps: f64,
        device: &Device,
    ) -> Result<GemmaRmsNorm> {
        match *f {
            Field::Rms { key, d, .. } => self.rms(&join_key(prefix, key), d, eps, device),
            _ => Err(f.not_a("RMSNorm")),
        }
    }

    // --- export side ---

    pub fn put_field<M>(&mut self, prefix: &str, f: &Field<M>, m: &M) -> Result<()> {
        let k = join_key(prefix, f.key());
        match *f {
            Field::Linear { get, .. } => self.put_linear(&k, get(m)),
            Field::LayerNorm { get, .. } => self.put_layer_norm(&k, get(m)),
            Field::Rms { get, .. } => self.put_rms(&k, get(m)),
            Field::Embedding { get, .. } => self.put(format!("{k}.weight"), get(m).val()),
        }
    }

    pub fn put_fields<M>(&mut self, prefix: &str, fields: &[Field<M>], m: &M) -> Result<()> {
        for f in fields {
            self.put_field(prefix, f, m)?;
        }
        Ok(())
    }

    /// Stores `t` under `key`; a tensor that cannot be read back as f32 is an error naming `key`.
    pub fn put<const D: usize>(&mut self, key: impl Into<String>, t: Tensor<D>) -> Result<()> {
        let key = key.into();
        let shape = t.dims().to_vec();
        let data = host_f32(t, &key)?;
        self.insert(key, shape, data);
        Ok(())
    }

    pub fn put_linear(&mut self, prefix: &str, l: &Linear) -> Result<()> {
        self.put(format!("{prefix}.weight"), l.weight.val().transpose())?;
        if let Some(b) = &l.bias {
            self.put(format!("{prefix}.bias"), b.val())?;
        }
        Ok(())
    }

    pub fn put_rms(&mut self, prefix: &str, n: &GemmaRmsNorm) -> Result<()> {
        self.put(format!("{prefix}.weight"), n.weight.val())
    }

    pub fn put_layer_norm(&mut self, prefix: &str, n: &LayerNorm) -> Result<()> {
        self.put(format!("{prefix}.weight"), n.weight.val())?;
        self.put(format!("{prefix}.bias"), n.bias.val())
    }

    /// Random weights for every spec, reproducible from `seed` (each key has its own stream,
    /// so the values do not depend on the order of the table). Norm and gate weights are not
    /// zero, unlike the real init, so that every path is exercised by tests.
    pub fn random(specs: &[ParamSpec], seed: u64) -> Self {
        let mut w = Weights::default();
        for s in specs {
            let mut data = vec![0f32; s.numel()];
            random_values(s, seed, 0, &mut data);
            w.insert(s.key.clone(), s.shape.clone(), data);
        }
        w
    }
}

/// `d` rounded to the narrower float dtype `to` on the host. When `d` is a view of a
/// memory-mapped file, the file pages wholly inside it are released from this process
/// afterwards (`MADV_DONTNEED`: clean file pages, re-read on a later access), so narrowing a
/// whole f32 checkpoint never holds more than one f32 tensor's pages.
fn narrow(d: TensorData, to: DType, key: &str) -> Result<TensorData> {
    let shape = d.shape().to_vec();
    let out: Vec<u8> = match (d.dtype(), to) {
        (DType::F32, DType::BF16) => d
            .as_bytes()
            .chunks_exact(4)
            .flat_map(|c| {
                half::bf16::from_f32(f32::from_le_bytes([c[0], c[1], c[2], c[3]])).to_le_bytes()
            })
            .collect(),
        (DType::F32, DType::F16) => d
            .as_bytes()
            .chunks_exact(4)
            .flat_map(|c| {
                half::f16::from_f32(f32::from_le_bytes([c[0], c[1], c[2], c[3]])).to_le_bytes()
            })
            .collect(),
        (from, _) => bail!("weight `{key}`: cannot hold {from:?} as {to:?}"),
    };
    if d.bytes().property() == burn::tensor::AllocationProperty::File {
        release_pages(d.as_bytes());
    }
    Ok(TensorData::from_bytes_vec(out, shape, to))
}

/// Drops the pages wholly inside `bytes` (part of a live read-only file mapping) from this
/// process's resident set. Best effort: an error only means they stay resident.
fn release_pages(bytes: &[u8]) {
    const PAGE: usize = 4096;
    let start = (bytes.as_ptr() as usize).div_ceil(PAGE) * PAGE;
    let end = (bytes.as_ptr() as usize + bytes.len()) / PAGE * PAGE;
    if end > start {
        // SAFETY: [start, end) lies inside `bytes`, which the caller keeps mapped; the mapping
        // is a read-only file mapping, so MADV_DONTNEED only drops clean pages that the kernel
        // reads back from the file if they are touched again.
        unsafe {
            libc::madvise(start as *mut libc::c_void, end - start, libc::MADV_DONTNEED);
        }
    }
}

/// Values `start..start + out.len()` of the random init of `spec` ([`Weights::random`]'s
/// stream), so that a tensor can be generated in pieces (and in parallel) without holding it.
pub fn random_values(spec: &ParamSpec, seed: u64, start: usize, out: &mut [f32]) {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325 ^ seed;
    for byte in spec.key.bytes() {
        h ^= byte as u64;
        h = h.wrapping_mul(0x100_0000_01b3);
    }
    let mut rng = ChaCha8Rng::seed_from_u64(h);
    // each value draws two u64 (four 32-bit words) in `normal`
    rng.set_word_pos(4 * start as u128);
    let (mean, std) = match spec.kind {
        ParamKind::LinearWeight => (0.0, 1.0 / (spec.shape[1] as f64).sqrt()),
        ParamKind::Raw => {
            let fan_in: usize = spec.shape.iter().skip(1).product::<usize>().max(1);
            (0.0, 1.0 / (fan_in as f64).sqrt())
        }
        ParamKind::Bias => (0.0, 0.05),
        ParamKind::NormWeight => (0.0, 0.1),
        ParamKind::LayerNormWeight => (1.0, 0.1),
        ParamKind::Embedding => (0.0, 0.5),
    };
    for v in out.iter_mut() {
        *v = (mean + std * normal(&mut rng)) as f32;
    }
}

/// Standard normal sample (Box-Muller; rand 0.9 alone has no normal distribution).
pub fn normal<R: Rng>(rng: &mut R) -> f64 {
    let u1: f64 = rng.random::<f64>().max(f64::MIN_POSITIVE);
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
}
