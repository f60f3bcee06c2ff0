//! UniMem event classifier (paper §III-B, Eq. 1 and `eq:event_loss`; reference
//! `models/event_head.py`): an MLP on z_t, the final-normed prefix stream at the last real
//! prompt token, with |E| event classes plus null (last). No stop-gradient: the event loss
//! trains the shared backbone.
//!
//! The checkpoint key segments are spelled once, in `EventHeadConfig::fields`, which specs,
//! loading and export walk.

use anyhow::{bail, ensure, Result};
use burn::module::Module;
use burn::tensor::activation::log_softmax;
use burn::tensor::{Device, Int, Tensor, TensorData};
use rand::Rng;
use serde::{Deserialize, Serialize};

use super::layers::{f32, gelu_tanh, LayerNorm, Linear};
use super::weights::{normal, Field, ParamKind, ParamSpec, Specs, Weights};

/// Parameter-tree prefix (the reference's `phase_head`).
pub const HEAD_PREFIX: &str = "phase_head";

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EventHeadConfig {
    /// Width of z_t (the Gemma width, 2048 at full size).
    pub d_in: usize,
    pub hidden: usize,
    /// |E|, without null; the head has `num_events + 1` outputs, null last.
    pub num_events: usize,
    pub dropout: f64,
    pub ln_eps: f64,
}

impl EventHeadConfig {
    /// Reference shape: 2048 -> 512 -> 512 -> 12 (11 events + null), dropout 0.1, LN eps 1e-6.
    pub fn reference(d_in: usize, num_events: usize) -> Self {
        Self {
            d_in,
            hidden: 512,
            num_events,
            dropout: 0.1,
            ln_eps: 1e-6,
        }
    }

    pub fn num_classes(&self) -> usize {
        self.num_events + 1
    }

    pub fn null_class(&self) -> usize {
        self.num_events
    }

    /// The head's rows under [`HEAD_PREFIX`], in checkpoint order (the field order
    /// [`EventHead::from_weights`] destructures).
    fn fields(&self) -> [Field<EventHead>; 4] {
        let h = self.hidden;
        [
            Field::linear("fc1", self.d_in, h, true, |m| &m.fc1),
            Field::layer_norm("norm", h, |m| &m.norm),
            Field::linear("fc2", h, h, true, |m| &m.fc2),
            Field::linear("out", h, self.num_classes(), true, |m| &m.out),
        ]
    }

    pub fn specs(&self, s: &mut Specs) {
        s.fields(HEAD_PREFIX, &self.fields());
    }

    pub fn spec_list(&self) -> Vec<ParamSpec> {
        let mut s = Specs::default();
        self.specs(&mut s);
        s.0
    }

    pub fn validate(&self) -> Result<()> {
        ensure!(
            self.d_in > 0 && self.hidden > 0,
            "event head: d_in and hidden must be > 0"
        );
        ensure!(
            (0.0..1.0).contains(&self.dropout),
            "event head: dropout must be in [0, 1), got {}",
            self.dropout
        );
        Ok(())
    }
}

/// How the per-example weighted CE is reduced over the batch.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EventReduction {
    /// Reference (`models/pi0.py`): `mean_b(w_b · CE_b)`, not normalised by the weights.
    BatchMean,
    /// `Σ w_b·CE_b / Σ w_b` (torch-style weighted CE); offered as an alternative.
    WeightNormalized,
}

/// Joint-loss settings (paper Eq. 3 `L = L_a + λ L_e`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EventLossConfig {
    pub lambda: f64,
    pub event_weight: f64,
    pub null_weight: f64,
    pub reduction: EventReduction,
}

impl Default for EventLossConfig {
    fn default() -> Self {
        Self {
            lambda: 0.1,
            event_weight: 1.0,
            null_weight: 0.02,
            reduction: EventReduction::BatchMean,
        }
    }
}

#[derive(Module, Debug)]
pub struct EventHead {
    pub fc1: Linear,
    pub norm: LayerNorm,
    pub fc2: Linear,
    pub out: Linear,
    #[module(skip)]
    pub cfg: EventHeadConfig,
}

impl EventHead {
    pub fn from_weights(cfg: &EventHeadConfig, w: &mut Weights, device: &Device) -> Result<Self> {
        cfg.validate()?;
        let [fc1, norm, fc2, out] = cfg.fields();
        Ok(Self {
            fc1: w.linear_field(HEAD_PREFIX, &fc1, device)?,
            norm: w.layer_norm_field(HEAD_PREFIX, &norm, cfg.ln_eps, device)?,
            fc2: w.linear_field(HEAD_PREFIX, &fc2, device)?,
            out: w.linear_field(HEAD_PREFIX, &out, device)?,
            cfg: cfg.clone(),
        })
    }

    /// Fresh head as nnx initialises it: lecun-normal kernels (std 1/√fan_in), zero biases,
    /// LayerNorm scale 1 / bias 0. Reproducible from `seed`.
    pub fn init(cfg: &EventHeadConfig, seed: u64, device: &Device) -> Result<Self> {
        use rand::SeedableRng;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut w = Weights::default();
        for s in cfg.spec_list() {
            let n = s.numel();
            let data: Vec<f32> = match s.kind {
                ParamKind::LinearWeight => {
                    let std = 1.0 / (s.shape[1] as f64).sqrt();
                    (0..n).map(|_| (std * normal(&mut rng)) as f32).collect()
                }
                ParamKind::LayerNormWeight => vec![1.0; n],
                _ => vec![0.0; n],
            };
            w.insert(s.key.clone(), s.shape.clone(), data);
        }
        Self::from_weights(cfg, &mut w, device)
    }

    /// Random non-trivial weights for tests (norm scale and biases not at their init).
    pub fn random(cfg: &EventHeadConfig, seed: u64, device: &Device) -> Result<Self> {
        let mut w = Weights::random(&cfg.spec_list(), seed);
        Self::from_weights(cfg, &mut w, device)
    }

    pub fn export(&self, w: &mut Weights) -> Result<()> {
        w.put_fields(HEAD_PREFIX, &self.cfg.fields(), self)
    }

    /// `z: [B, d_in]` -> logits `[B, |E|+1]` (f32). Dropout runs only when `dropout_rng` is given
    /// (training); the mask is drawn on the host so results are reproducible from the seed.
    pub fn logits<R: Rng>(&self, z: Tensor<2>, dropout_rng: Option<&mut R>) -> Tensor<2> {
        let h = gelu_tanh(self.norm.forward(self.fc1.forward(z)));
        let mut h = gelu_tanh(self.fc2.forward(h));
        if let Some(rng) = dropout_rng {
            let p = self.cfg.dropout;
            if p > 0.0 {
                let [b, d] = h.dims();
                let keep = 1.0 / (1.0 - p);
                let mask: Vec<f32> = (0..b * d)
                    .map(|_| {
                        if rng.random::<f64>() < p {
                            0.0
                        } else {
                            keep as f32
                        }
                    })
                    .collect();
                let m = Tensor::<2>::from_data(TensorData::new(mask, [b, d]), &h.device());
                h = f32(h) * m;
            }
        }
        f32(self.out.forward(h))
    }

    /// Per-class probabilities `[B, |E|+1]` (inference: no dropout).
    pub fn probs(&self, z: Tensor<2>) -> Tensor<2> {
        burn::tensor::activation::softmax(self.logits::<rand_chacha::ChaCha8Rng>(z, None), 1)
    }
}

/// `argmax(cumsum(mask) - 1)`: index of the last real prefix token per row.
pub fn last_valid_index(valid: &[Vec<bool>]) -> Result<Vec<usize>> {
    valid
        .iter()
        .enumerate()
        .map(|(b, v)| match v.iter().rposition(|&x| x) {
            Some(i) => Ok(i),
            None => bail!("sample {b}: the prefix has no real token, so z_t is undefined"),
        })
        .collect()
}

/// z_t: rows of `prefix_out: [B, P, W]` at `last_valid_index(valid)`, `[B, W]` (differentiable).
pub fn gather_z(prefix_out: Tensor<3>, valid: &[Vec<bool>]) -> Result<Tensor<2>> {
    let [b, p, w] = prefix_out.dims();
    ensure!(
        valid.len() == b && valid.iter().all(|v| v.len() == p),
        "prefix validity must be [B={b}][P={p}]"
    );
    let idx: Vec<i64> = last_valid_index(valid)?
        .iter()
        .enumerate()
        .map(|(i, &j)| (i * p + j) as i64)
        .collect();
    let device = prefix_out.device();
    let idx = Tensor::<1, Int>::from_data(TensorData::new(idx, [b]), &device);
    Ok(prefix_out.reshape([b * p, w]).select(0, idx))
}

/// Event labels (`-1` = null, else `0..num_events`) -> class ids (null -> `num_events`).
pub fn label_classes(labels: &[i64], num_events: usize) -> Result<Vec<usize>> {
    labels
        .iter()
        .enumerate()
        .map(|(i, &l)| match l {
            -1 => Ok(num_events),
            l if l >= 0 && (l as usize) < num_events => Ok(l as usize),
            l => bail!("label {l} at batch index {i} is outside -1..{num_events}"),
        })
        .collect()
}

/// Class-weighted cross-entropy (already × λ), a scalar `[1]`.
/// `logits: [B, C]`, `labels` as in [`label_classes`].
pub fn event_loss(
    logits: Tensor<2>,
    labels: &[i64],
    num_events: usize,
    cfg: &EventLossConfig,
) -> Result<Tensor<1>> {
    let [b, c] = logits.dims();
    ensure!(
        c == num_events + 1,
        "logits have {c} classes, expected {} (|E| + null)",
        num_events + 1
    );
    ensure!(
        labels.len() == b,
        "{} labels for a batch of {b}",
        labels.len()
    );
    ensure!(b > 0, "empty batch");
    let classes = label_classes(labels, num_events)?;
    let device = logits.device();
    // one-hot × per-example weight, so the sum picks w_b · log p_b[target]
    let mut sel = vec![0f32; b * c];
    let mut wsum = 0.0f64;
    for (i, &k) in classes.iter().enumerate() {
        let w = if k == num_events {
            cfg.null_weight
        } else {
            cfg.event_weight
        };
        sel[i * c + k] = w as f32;
        wsum += w;
    }
    let sel = Tensor::<2>::from_data(TensorData::new(sel, [b, c]), &device);
    let weighted = (log_softmax(f32(logits), 1) * sel).sum().neg();
    let denom = match cfg.reduction {
        EventReduction::BatchMean => b as f64,
        EventReduction::WeightNormalized => {
            ensure!(
                wsum > 0.0,
                "all class weights in the batch are zero; the normalised loss is undefined"
            );
            wsum
        }
    };
    Ok(weighted.mul_scalar(cfg.lambda / denom))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn last_valid_and_labels() {
        assert_eq!(
            last_valid_index(&[vec![true, true, false], vec![true, false, true]]).unwrap(),
            vec![1, 2]
        );
        assert!(last_valid_index(&[vec![false, false]]).is_err());
        assert_eq!(label_classes(&[-1, 0, 2], 3).unwrap(), vec![3, 0, 2]);
        assert!(label_classes(&[3], 3).is_err());
        assert!(label_classes(&[-2], 3).is_err());
    }
}
