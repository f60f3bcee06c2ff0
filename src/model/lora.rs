//! LoRA for UniMem training (reference: openpi `gemma_2b_lora` rank 16 / α 16 and
//! `gemma_300m_lora` rank 32 / α 32 on attention and FFN; spec §3.4/§6).
//!
//! Built on burn 0.22's reparameterisation (`Module::apply_reparameterization`, the mechanism
//! behind `apply_lora`): the base `Param` keeps its value and id, frozen, and `Param::val()`
//! returns `base + (α/r)·A·B`, so no layer code changes. burn's own `Lora` is not used directly
//! because it has one rank for the whole model, only zero-B init, random A from the device RNG,
//! and freezes every parameter; here ranks differ per expert, both inits are offered, A/B are
//! reproducible from a seed, and SigLIP / the projectors stay trainable as in the reference.
//!
//! Gemma's fused kv projection is two matrices here (k and v); `kv` in the targets adapts both.
//!
//! Adapter keys come from the Gemma block rows (`GemmaConfig::block_fields`), the table that
//! also names the checkpoint keys, so the adapters of a projection are always saved next to its
//! weight's key; saved factors are matched back to their weights by parameter id.

use std::cell::RefCell;
use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{bail, ensure, Context, Result};
use burn::module::{LoraAdapter, Module, Param, ParamId, Reparameterizer};
use burn::tensor::{DType, Tensor, TensorData};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::gemma::{layer_prefix, GemmaConfig, HasBlock};
use super::layers::Linear;
use super::pi05::{Pi05, EXPERT_PREFIX, LLM_PREFIX};
use super::weights::{join_key, normal};
use crate::util::tensor_io::{host_tensor, read_tensors, write_tensors, HostTensor, TensorMap};

/// Targets in a Gemma block: `q`, `kv` (= k and v), `k`, `v`, `o`, `gate`, `up`, `down`.
pub const ALL_TARGETS: [&str; 6] = ["q", "kv", "o", "gate", "up", "down"];

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LoraInit {
    /// openpi: A and B both `N(0, init_std)` (the adapted model starts away from the base).
    Openpi,
    /// Classic LoRA: A `N(0, init_std)`, B = 0 (starts exactly at the base).
    ZeroB,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LoraPart {
    pub rank: usize,
    pub alpha: f64,
    pub targets: Vec<String>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LoraConfig {
    /// Gemma 2B (prefix expert); `None` = frozen without adapters.
    pub gemma: Option<LoraPart>,
    /// Action expert (Gemma 300M).
    pub expert: Option<LoraPart>,
    pub init: LoraInit,
    pub init_std: f64,
    pub seed: u64,
    /// SigLIP tower and its projector to Gemma train fully (reference: yes).
    pub train_vision: bool,
    /// action_in/out and the time MLP train fully (reference: yes).
    pub train_action_projections: bool,
    /// How the frozen Gemma/expert weights multiply when the base is stored narrower than the
    /// compute dtype (a bf16 checkpoint).
    #[serde(default)]
    pub frozen_matmul: FrozenMatmul,
}

/// See [`crate::model::layers::Linear::frozen_narrow`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FrozenMatmul {
    /// Cast to the compute dtype per call (exact; the backward keeps the f32 copies).
    #[default]
    Compute,
    /// In the stored dtype (bf16 output for the frozen part, the adapters in f32): the
    /// backward keeps the stored weights, not f32 copies (~9 GB less at full size).
    Stored,
}

impl Default for LoraConfig {
    /// The reference: Gemma r16 α16, expert r32 α32, attention + FFN, openpi init N(0, 0.01).
    fn default() -> Self {
        let t: Vec<String> = ALL_TARGETS.iter().map(|s| s.to_string()).collect();
        Self {
            gemma: Some(LoraPart {
                rank: 16,
                alpha: 16.0,
                targets: t.clone(),
            }),
            expert: Some(LoraPart {
                rank: 32,
                alpha: 32.0,
                targets: t,
            }),
            init: LoraInit::Openpi,
            init_std: 0.01,
            seed: 0,
            train_vision: true,
            train_action_projections: true,
            frozen_matmul: FrozenMatmul::Compute,
        }
    }
}

impl LoraConfig {
    pub fn validate(&self) -> Result<()> {
        for (name, p) in [("gemma", &self.gemma), ("expert", &self.expert)] {
            if let Some(p) = p {
                ensure!(p.rank > 0, "lora.{name}.rank must be > 0");
                for t in &p.targets {
                    ensure!(
                        ["q", "kv", "k", "v", "o", "gate", "up", "down"].contains(&t.as_str()),
                        "lora.{name}: unknown target `{t}` (known: q, kv, k, v, o, gate, up, down)"
                    );
                }
            }
        }
        ensure!(self.init_std >= 0.0, "lora.init_std must be >= 0");
        Ok(())
    }
}

fn part_targets(p: &LoraPart, proj: &str) -> bool {
    p.targets
        .iter()
        .any(|t| t == proj || (t == "kv" && (proj == "k" || proj == "v")))
}

/// Which parameter a module path names: `(part, layer, projection)` for Gemma block weights.
fn block_weight(path: &str) -> Option<(&str, usize, &str)> {
    let parts: Vec<&str> = path.split('.').collect();
    // gemma.layers.{i}.block.{proj}.weight / expert.layers.{i}.block.{proj}.weight
    if parts.len() == 6
        && parts[1] == "layers"
        && parts[3] == "block"
        && parts[5] == "weight"
        && (parts[0] == "gemma" || parts[0] == "expert")
    {
        let i = parts[2].parse().ok()?;
        return Some((parts[0], i, parts[4]));
    }
    None
}

fn is_action_projection(path: &str) -> bool {
    [
        "expert.action_in.",
        "expert.action_out.",
        "expert.time_in.",
        "expert.time_out.",
    ]
    .iter()
    .any(|p| path.starts_with(p))
}

/// Adapter factors given from outside (loading saved adapters), by the base weight's id.
pub type AdapterMap = BTreeMap<ParamId, (Tensor<2>, Tensor<2>)>;

struct Attach<'a> {
    cfg: &'a LoraConfig,
    given: Option<&'a AdapterMap>,
    missing: &'a RefCell<Vec<String>>,
}

impl Attach<'_> {
    fn factors(
        &mut self,
        path: &str,
        id: ParamId,
        d_in: usize,
        d_out: usize,
        rank: usize,
        like: &Tensor<2>,
    ) -> Option<(Tensor<2>, Tensor<2>)> {
        let device = like.device();
        // f32 whatever the base holds: the factors train (AdamW on bf16 factors would lose the
        // small updates), and burn's LoraAdapter casts a narrower frozen base up to the factors'
        // dtype per call, so a bf16 base stays bf16 in memory.
        let dt = DType::F32;
        if let Some(given) = self.given {
            return match given.get(&id) {
                Some((a, b)) if a.dims() == [d_in, rank] && b.dims() == [rank, d_out] => {
                    Some((a.clone().cast(dt), b.clone().cast(dt)))
                }
                _ => {
                    self.missing.borrow_mut().push(path.to_string());
                    None
                }
            };
        }
        let mut h: u64 = 0xcbf2_9ce4_8422_2325 ^ self.cfg.seed;
        for byte in path.bytes() {
            h ^= byte as u64;
            h = h.wrapping_mul(0x100_0000_01b3);
        }
        let mut rng = ChaCha8Rng::seed_from_u64(h);
        let std = self.cfg.init_std;
        let a: Vec<f32> = (0..d_in * rank)
            .map(|_| (std * normal(&mut rng)) as f32)
            .collect();
        let b: Vec<f32> = match self.cfg.init {
            LoraInit::Openpi => (0..rank * d_out)
                .map(|_| (std * normal(&mut rng)) as f32)
                .collect(),
            LoraInit::ZeroB => vec![0.0; rank * d_out],
        };
        let a = Tensor::<2>::from_data(TensorData::new(a, [d_in, rank]), &device).cast(dt);
        let b = Tensor::<2>::from_data(TensorData::new(b, [rank, d_out]), &device).cast(dt);
        Some((a, b))
    }
}

impl Reparameterizer for Attach<'_> {
    type Reparam = LoraAdapter;

    fn reparameterize<const D: usize>(
        &mut self,
        path: &str,
        param: Param<Tensor<D>>,
    ) -> (Param<Tensor<D>>, Option<LoraAdapter>) {
        let llm = (path.starts_with("gemma.") || path.starts_with("expert."))
            && !is_action_projection(path);
        if !llm {
            let train = if path.starts_with("siglip.") {
                self.cfg.train_vision
            } else if is_action_projection(path) {
                self.cfg.train_action_projections
            } else {
                true
            };
            // A trainable parameter needs f32 master weights; a frozen one keeps what it holds.
            let param = if train {
                param.map(widen_to_f32)
            } else {
                param
            };
            return (param.set_require_grad(train), None);
        }
        let id = param.id;
        let base = param.set_require_grad(false);
        let Some((part, _, proj)) = block_weight(path) else {
            return (base, None);
        };
        let cfgp = if part == "gemma" {
            &self.cfg.gemma
        } else {
            &self.cfg.expert
        };
        let Some(p) = cfgp.as_ref().filter(|p| part_targets(p, proj)) else {
            return (base, None);
        };
        if D != 2 {
            return (base, None);
        }
        let t = base.base();
        let dims = t.dims();
        let t2: Tensor<2> = t.reshape([dims[0], dims[D - 1]]);
        let Some((a, b)) = self.factors(path, id, dims[0], dims[D - 1], p.rank, &t2) else {
            return (base, None);
        };
        (
            base,
            Some(LoraAdapter {
                a: Param::from_tensor(a),
                b: Param::from_tensor(b),
                scale: p.alpha / p.rank as f64,
            }),
        )
    }
}

/// A float tensor narrower than f32 (a bf16 checkpoint's), as a fresh f32 leaf. Through the
/// host: on an autodiff device a cast is an op, and its result cannot become a trainable leaf.
fn widen_to_f32<const D: usize>(t: Tensor<D>) -> Tensor<D> {
    if t.dtype().is_float() && t.dtype().size() < DType::F32.size() {
        let device = t.device();
        Tensor::from_data(t.into_data().convert::<f32>(), &device)
    } else {
        t
    }
}

/// Freezes the Gemma and expert bases and attaches fresh adapters (reproducible from the seed).
pub fn apply_lora(model: Pi05, cfg: &LoraConfig) -> Result<Pi05> {
    cfg.validate()?;
    let missing = RefCell::new(Vec::new());
    let mut m = model.apply_reparameterization(Attach {
        cfg,
        given: None,
        missing: &missing,
    });
    set_frozen_matmul(&mut m, cfg.frozen_matmul);
    Ok(m)
}

/// Marks every Gemma/expert block projection for `frozen_matmul`.
fn set_frozen_matmul(model: &mut Pi05, how: FrozenMatmul) {
    let on = how == FrozenMatmul::Stored;
    let blocks = model
        .gemma
        .layers
        .iter_mut()
        .map(|l| &mut l.block)
        .chain(model.expert.layers.iter_mut().map(|l| &mut l.block));
    for b in blocks {
        for l in [
            &mut b.q,
            &mut b.k,
            &mut b.v,
            &mut b.o,
            &mut b.gate,
            &mut b.up,
            &mut b.down,
        ] {
            l.frozen_narrow = on;
        }
    }
}

/// Visits `(config part, openpi key prefix, linear)` for every Gemma/expert block projection.
fn for_each_block_linear(model: &Pi05, mut f: impl FnMut(&str, String, &Linear)) {
    fn walk<M: HasBlock>(
        part: &str,
        prefix: &str,
        cfg: &GemmaConfig,
        layers: &[M],
        f: &mut impl FnMut(&str, String, &Linear),
    ) {
        let rows = cfg.block_fields::<M>();
        for (i, l) in layers.iter().enumerate() {
            let lp = layer_prefix(prefix, i);
            for r in &rows {
                if let Some(lin) = r.linear_of(l) {
                    f(part, join_key(&lp, r.key()), lin);
                }
            }
        }
    }
    let g = &model.gemma;
    walk("gemma", LLM_PREFIX, &g.cfg, &g.layers, &mut f);
    let e = &model.expert;
    walk(
        "expert",
        EXPERT_PREFIX,
        &e.cfg.as_gemma(0.0),
        &e.layers,
        &mut f,
    );
}

/// Number of adapted weight matrices.
pub fn count_adapters(model: &Pi05) -> usize {
    let mut n = 0;
    for_each_block_linear(model, |_, _, l| n += l.weight.adapter().is_some() as usize);
    n
}

/// Writes only the adapters: `{openpi key}.lora_a` `[in, r]`, `.lora_b` `[r, out]`, and
/// `.lora_scale` `[1]` (α/r), f32.
pub fn save_adapters(model: &Pi05, path: &Path) -> Result<usize> {
    let mut map = TensorMap::new();
    // The block walk takes an infallible callback; the first failed read is kept and returned.
    let mut failed = None;
    for_each_block_linear(model, |_, key, l| {
        let Some(a) = l.weight.adapter() else {
            return;
        };
        if failed.is_some() {
            return;
        }
        let (ka, kb) = (format!("{key}.lora_a"), format!("{key}.lora_b"));
        let read =
            host_tensor(a.a.val(), &ka).and_then(|ta| Ok((ta, host_tensor(a.b.val(), &kb)?)));
        match read {
            Ok((ta, tb)) => {
                map.insert(ka, ta);
                map.insert(kb, tb);
                map.insert(
                    format!("{key}.lora_scale"),
                    HostTensor::f32(vec![1], vec![a.scale as f32]),
                );
            }
            Err(e) => failed = Some(e),
        }
    });
    if let Some(e) = failed {
        return Err(e.context(format!("saving adapters to {}", path.display())));
    }
    ensure!(!map.is_empty(), "the model has no LoRA adapters to save");
    let n = map.len() / 3;
    write_tensors(path, &map).with_context(|| format!("writing adapters {}", path.display()))?;
    Ok(n)
}

/// Freezes the base like [`apply_lora`] and attaches the adapters saved in `path` (ranks, α
/// and targets from `cfg` must match the file; a target without a saved adapter is an error).
pub fn load_adapters(model: Pi05, cfg: &LoraConfig, path: &Path) -> Result<Pi05> {
    cfg.validate()?;
    let file =
        read_tensors(path).with_context(|| format!("reading adapters {}", path.display()))?;
    let device = model.expert.action_in.weight.val().device();
    let mut given = AdapterMap::new();
    let mut keys = Vec::new();
    for_each_block_linear(&model, |part, key, l| {
        keys.push((part == "gemma", key, l.weight.id))
    });
    for (in_gemma, key, id) in keys {
        let (Some(a), Some(b)) = (
            file.get(&format!("{key}.lora_a")),
            file.get(&format!("{key}.lora_b")),
        ) else {
            continue;
        };
        ensure!(
            a.shape.len() == 2 && b.shape.len() == 2,
            "{}: {key}: lora_a/lora_b must be rank 2",
            path.display()
        );
        let at = Tensor::<2>::from_data(
            TensorData::new(a.to_f32(), [a.shape[0], a.shape[1]]),
            &device,
        );
        let bt = Tensor::<2>::from_data(
            TensorData::new(b.to_f32(), [b.shape[0], b.shape[1]]),
            &device,
        );
        if let Some(s) = file.get(&format!("{key}.lora_scale")) {
            let want = s.to_f32().first().copied().unwrap_or(f32::NAN);
            let part = if in_gemma { &cfg.gemma } else { &cfg.expert };
            if let Some(p) = part {
                let have = (p.alpha / p.rank as f64) as f32;
                ensure!(
                    (want - have).abs() <= 1e-6 * have.abs().max(1.0),
                    "{}: {key}: saved scale {want} but the config gives α/r = {have}",
                    path.display()
                );
            }
        }
        given.insert(id, (at, bt));
    }
    let missing = RefCell::new(Vec::new());
    let mut m = model.apply_reparameterization(Attach {
        cfg,
        given: Some(&given),
        missing: &missing,
    });
    set_frozen_matmul(&mut m, cfg.frozen_matmul);
    let missing = missing.into_inner();
    if !missing.is_empty() {
        bail!(
            "{}: no adapter (or wrong shape) for {} targets, e.g. {}",
            path.display(),
            missing.len(),
            missing[0]
        );
    }
    Ok(m)
}

/// Folds every adapter into its base weight (`W + (α/r)·A·B`), for export; the result has no
/// adapters and all parameters trainable flags as before.
pub fn merge(model: Pi05) -> Pi05 {
    model.materialize()
}
