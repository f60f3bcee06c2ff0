//! AdamW with global-norm clipping and the warmup-cosine schedule, as optax runs them in the
//! reference (losterberg3/unimem-vla-openpi src/openpi/training/config.py). The state is keyed by module path, so a checkpoint is a
//! plain safetensors map and a resumed run does exactly the same float operations.

use std::collections::BTreeMap;

use anyhow::{bail, ensure, Result};
use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::tensor::{Gradients, Tensor, TensorData};

use super::config::OptimConfig;
use crate::util::tensor_io::{host_f32, host_tensor, HostTensor, TensorMap};

/// optax `warmup_cosine_decay_schedule(init = peak/(warmup+1), peak, warmup, decay_steps, end)`,
/// evaluated at the 0-based optimizer step.
pub fn learning_rate(o: &OptimConfig, step: u64) -> f64 {
    let init = o.peak_lr / (o.warmup_steps as f64 + 1.0);
    if o.warmup_steps > 0 && step < o.warmup_steps {
        return init + (o.peak_lr - init) * step as f64 / o.warmup_steps as f64;
    }
    let span = o.decay_steps.saturating_sub(o.warmup_steps);
    if span == 0 {
        return o.end_lr;
    }
    let t = ((step - o.warmup_steps) as f64 / span as f64).min(1.0);
    let cos = 0.5 * (1.0 + (std::f64::consts::PI * t).cos());
    o.end_lr + (o.peak_lr - o.end_lr) * cos
}

/// Path-tracking helper shared by the visitors and mappers here.
#[derive(Default)]
struct PathStack(Vec<String>);

impl PathStack {
    fn push(&mut self, name: &str) {
        self.0.push(name.to_string());
    }
    fn pop(&mut self) {
        self.0.pop();
    }
    fn path(&self) -> String {
        self.0.join(".")
    }
}

/// Gradients summed over micro-batches, flattened, by path.
#[derive(Default)]
pub struct GradAccum {
    pub grads: BTreeMap<String, Tensor<1>>,
    pub micro: usize,
}

struct Collect<'a> {
    path: PathStack,
    grads: &'a Gradients,
    out: &'a mut BTreeMap<String, Tensor<1>>,
}

impl ModuleVisitor for Collect<'_> {
    fn enter_module(&mut self, name: &str, _: &str) {
        self.path.push(name);
    }
    fn exit_module(&mut self, _: &str, _: &str) {
        self.path.pop();
    }
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let t = param.val();
        if !t.is_require_grad() {
            return;
        }
        if let Some(g) = t.grad(self.grads) {
            let n: usize = g.dims().iter().product();
            let g = g.reshape([n]);
            let key = self.path.path();
            let sum = match self.out.remove(&key) {
                Some(acc) => acc + g,
                None => g,
            };
            self.out.insert(key, sum);
        }
    }
}

impl GradAccum {
    /// Adds the gradients of `module`'s trainable parameters from one backward pass.
    pub fn add<M: Module>(&mut self, module: &M, grads: &Gradients) {
        let mut v = Collect {
            path: PathStack::default(),
            grads,
            out: &mut self.grads,
        };
        module.visit(&mut v);
        self.micro += 1;
    }

    /// Adds another accumulator's sums (moved to `device`), e.g. from a replica on another device.
    pub fn merge(&mut self, other: GradAccum, device: &burn::tensor::Device) {
        for (k, g) in other.grads {
            let g = g.to_device(&device.clone().inner());
            let sum = match self.grads.remove(&k) {
                Some(acc) => acc + g,
                None => g,
            };
            self.grads.insert(k, sum);
        }
        self.micro += other.micro;
    }

    /// `sqrt(Σ g²)` of the averaged gradient (one device-to-host read for all parameters).
    pub fn global_norm(&self) -> Result<f64> {
        let scale = 1.0 / self.micro.max(1) as f64;
        if self.grads.is_empty() {
            return Ok(0.0);
        }
        let sums: Vec<Tensor<1>> = self
            .grads
            .values()
            .map(|g| g.clone().powi_scalar(2).sum())
            .collect();
        let s: f64 = host_f32(Tensor::cat(sums, 0), "squared gradient sums")?
            .iter()
            .map(|&x| x as f64)
            .sum();
        Ok(s.sqrt() * scale)
    }
}

/// One Adam moment pair; `Pending` holds host values from a checkpoint until the first step.
#[allow(clippy::large_enum_variant)]
enum Moments {
    Live { m: Tensor<1>, v: Tensor<1> },
    Pending { m: Vec<f32>, v: Vec<f32> },
}

pub struct AdamW {
    pub cfg: OptimConfig,
    /// Optimizer steps taken (the bias corrections use `count`).
    pub count: u64,
    state: BTreeMap<String, Moments>,
}

/// What one update did.
#[derive(Debug, Clone, Copy)]
pub struct StepInfo {
    pub lr: f64,
    pub grad_norm: f64,
    pub clipped: bool,
    pub updated: usize,
}

struct Apply<'a> {
    path: PathStack,
    opt: &'a mut AdamW,
    grads: &'a BTreeMap<String, Tensor<1>>,
    /// averaging × clipping
    gscale: f64,
    lr: f64,
    head_prefix: &'a str,
    updated: usize,
    /// The mapper cannot return an error: the first one is kept here and `step` returns it.
    failed: Option<anyhow::Error>,
}

impl ModuleMapper for Apply<'_> {
    fn enter_module(&mut self, name: &str, _: &str) {
        self.path.push(name);
    }
    fn exit_module(&mut self, _: &str, _: &str) {
        self.path.pop();
    }
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let key = self.path.path();
        let Some(g) = self.grads.get(&key) else {
            return param;
        };
        if self.failed.is_some() {
            return param;
        }
        let n: usize = param.dims().iter().product();
        if let Some(Moments::Pending { m, v }) = self.opt.state.get(&key) {
            if m.len() != n || v.len() != n {
                self.failed = Some(anyhow::anyhow!(
                    "optimizer state {key}: the checkpoint has {} / {} moment values, the \
                     parameter has {n}",
                    m.len(),
                    v.len()
                ));
                return param;
            }
        }
        let (id, value, mapper) = param.consume();
        let dims = value.dims();
        // `from_inner` below gives the default strategy; the updated weight must keep the
        // device's (gradient checkpointing), or the next step's ops mix the two and panic
        let strategy = value.gradient_checkpointing_strategy();
        let p = value.inner().reshape([n]);
        let g = g.clone().mul_scalar(self.gscale);
        let c = &self.opt.cfg;
        let (b1, b2) = (c.b1, c.b2);
        let (m, v) = match self.opt.state.remove(&key) {
            Some(Moments::Live { m, v }) => (m, v),
            Some(Moments::Pending { m, v }) => {
                let d = g.device();
                (
                    Tensor::from_data(TensorData::new(m, [n]), &d),
                    Tensor::from_data(TensorData::new(v, [n]), &d),
                )
            }
            None => (g.zeros_like(), g.zeros_like()),
        };
        let m = m.mul_scalar(b1) + g.clone().mul_scalar(1.0 - b1);
        let v = v.mul_scalar(b2) + g.powi_scalar(2).mul_scalar(1.0 - b2);
        let t = self.opt.count as i32 + 1;
        let bc1 = 1.0 - b1.powi(t);
        let bc2 = 1.0 - b2.powi(t);
        let lr = if key.starts_with(self.head_prefix) {
            self.lr * c.head_lr_multiplier
        } else {
            self.lr
        };
        let upd = m.clone().div_scalar(bc1) / (v.clone().div_scalar(bc2).sqrt().add_scalar(c.eps))
            + p.clone().mul_scalar(c.weight_decay);
        let newp = p - upd.mul_scalar(lr);
        self.opt.state.insert(key, Moments::Live { m, v });
        self.updated += 1;
        let mut t = Tensor::from_inner(newp.reshape(dims));
        if let Some(st) = strategy {
            t = t.with_gradient_checkpointing_strategy(st);
        }
        let t = t.require_grad();
        Param::from_mapped_value(id, t, mapper)
    }
}

impl AdamW {
    pub fn new(cfg: OptimConfig) -> Self {
        Self {
            cfg,
            count: 0,
            state: BTreeMap::new(),
        }
    }

    /// Averages, clips and applies `acc` to `module`; `head_prefix` names the event head's
    /// parameters (they get `head_lr_multiplier`).
    pub fn step<M: Module>(
        &mut self,
        module: M,
        acc: &GradAccum,
        head_prefix: &str,
    ) -> Result<(M, StepInfo)> {
        let lr = learning_rate(&self.cfg, self.count);
        let norm = acc.global_norm()?;
        let clip = self.cfg.clip_norm;
        let clipped = clip > 0.0 && norm > clip;
        let mut gscale = 1.0 / acc.micro.max(1) as f64;
        if clipped {
            gscale *= clip / norm;
        }
        let mut ap = Apply {
            path: PathStack::default(),
            opt: self,
            grads: &acc.grads,
            gscale,
            lr,
            head_prefix,
            updated: 0,
            failed: None,
        };
        let module = module.map(&mut ap);
        if let Some(e) = ap.failed {
            return Err(e);
        }
        let updated = ap.updated;
        self.count += 1;
        Ok((
            module,
            StepInfo {
                lr,
                grad_norm: norm,
                clipped,
                updated,
            },
        ))
    }

    /// Moments as `m.{path}` / `v.{path}` f32 tensors.
    pub fn state_map(&self) -> Result<TensorMap> {
        let mut map = TensorMap::new();
        for (k, s) in &self.state {
            let (mk, vk) = (format!("m.{k}"), format!("v.{k}"));
            let (m, v) = match s {
                Moments::Live { m, v } => (host_f32(m.clone(), &mk)?, host_f32(v.clone(), &vk)?),
                Moments::Pending { m, v } => (m.clone(), v.clone()),
            };
            map.insert(mk, HostTensor::f32(vec![m.len()], m));
            map.insert(vk, HostTensor::f32(vec![v.len()], v));
        }
        Ok(map)
    }

    pub fn load_state(&mut self, map: &TensorMap, count: u64) -> Result<()> {
        self.state.clear();
        for (k, t) in map {
            let Some(path) = k.strip_prefix("m.") else {
                continue;
            };
            let Some(v) = map.get(&format!("v.{path}")) else {
                bail!("optimizer state has m.{path} but no v.{path}")
            };
            let (m, v) = (t.to_f32(), v.to_f32());
            ensure!(
                m.len() == v.len(),
                "optimizer state {path}: m has {} values, v {}",
                m.len(),
                v.len()
            );
            self.state
                .insert(path.to_string(), Moments::Pending { m, v });
        }
        ensure!(
            map.keys().filter(|k| k.starts_with("v.")).count() == self.state.len(),
            "optimizer state has v.* entries without m.*"
        );
        self.count = count;
        Ok(())
    }
}

// ---- trainable parameters by path (checkpoints) ----

struct Values<'a> {
    path: PathStack,
    out: &'a mut TensorMap,
    /// The visitor cannot return an error: the first one is kept here.
    failed: Option<anyhow::Error>,
}

impl ModuleVisitor for Values<'_> {
    fn enter_module(&mut self, name: &str, _: &str) {
        self.path.push(name);
    }
    fn exit_module(&mut self, _: &str, _: &str) {
        self.path.pop();
    }
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let t = param.val();
        if t.is_require_grad() && self.failed.is_none() {
            let key = self.path.path();
            match host_tensor(t, &key) {
                Ok(h) => {
                    self.out.insert(key, h);
                }
                Err(e) => self.failed = Some(e),
            }
        }
    }
}

/// The values of every trainable parameter (adapters included), f32, by module path.
pub fn trainable_values<M: Module>(module: &M) -> Result<TensorMap> {
    let mut out = TensorMap::new();
    let mut v = Values {
        path: PathStack::default(),
        out: &mut out,
        failed: None,
    };
    module.visit(&mut v);
    if let Some(e) = v.failed {
        return Err(e);
    }
    Ok(out)
}

struct Load<'a> {
    path: PathStack,
    map: &'a TensorMap,
    used: usize,
    errors: Vec<String>,
}

impl ModuleMapper for Load<'_> {
    fn enter_module(&mut self, name: &str, _: &str) {
        self.path.push(name);
    }
    fn exit_module(&mut self, _: &str, _: &str) {
        self.path.pop();
    }
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let key = self.path.path();
        let (id, value, mapper) = param.consume();
        if !value.is_require_grad() {
            return Param::from_mapped_value(id, value, mapper);
        }
        let Some(h) = self.map.get(&key) else {
            self.errors.push(format!("{key}: missing"));
            return Param::from_mapped_value(id, value, mapper);
        };
        let dims = value.dims();
        if h.shape != dims.to_vec() {
            self.errors.push(format!(
                "{key}: shape {:?}, the model has {:?}",
                h.shape, dims
            ));
            return Param::from_mapped_value(id, value, mapper);
        }
        self.used += 1;
        let dev = value.device();
        let dtype = value.dtype();
        let t = Tensor::<D>::from_data(TensorData::new(h.to_f32(), dims), &dev)
            .cast(dtype)
            .require_grad();
        Param::from_mapped_value(id, t, mapper)
    }
}

/// Sets every trainable parameter from `map` (as written by [`trainable_values`]); a missing,
/// extra or misshapen entry is an error that names it.
pub fn load_trainable<M: Module>(module: M, map: &TensorMap, what: &str) -> Result<M> {
    let mut l = Load {
        path: PathStack::default(),
        map,
        used: 0,
        errors: Vec::new(),
    };
    let module = module.map(&mut l);
    if !l.errors.is_empty() {
        bail!(
            "{what}: {} trainable parameter(s) do not match the model, e.g. {}",
            l.errors.len(),
            l.errors[0]
        );
    }
    if l.used != map.len() {
        bail!("{what}: holds {} tensors but the model has {} trainable parameters (a different LoRA or model config?)", map.len(), l.used);
    }
    Ok(module)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedule_matches_optax_shape() {
        let o = OptimConfig {
            peak_lr: 1.0,
            warmup_steps: 10,
            decay_steps: 110,
            end_lr: 0.1,
            ..OptimConfig::default()
        };
        assert!((learning_rate(&o, 0) - 1.0 / 11.0).abs() < 1e-12);
        assert!((learning_rate(&o, 10) - 1.0).abs() < 1e-12);
        assert!((learning_rate(&o, 60) - 0.55).abs() < 1e-12);
        assert!((learning_rate(&o, 110) - 0.1).abs() < 1e-12);
        assert!((learning_rate(&o, 1000) - 0.1).abs() < 1e-12);
        assert!(learning_rate(&o, 5) < learning_rate(&o, 6));
    }
}
