//! Building blocks shared by the pi0.5 parts: linear layers, norms, rotate-half RoPE and
//! masked (multi-/grouped-query) attention.
//!
//! Parameters are stored in burn's `[in, out]` layout; checkpoints hold PyTorch's `[out, in]`,
//! so the loader and the exporter transpose (see `weights.rs`).

use burn::module::{Module, Param};
use burn::tensor::activation::softmax;
use burn::tensor::{Bool, DType, Device, Tensor, TensorData};

/// Value written into masked attention logits (openpi / big_vision).
pub const MASK_VALUE: f32 = -2.381_976_3e38;

/// Linear layer, `y = x W + b`, with `W` stored `[in, out]`.
#[derive(Module, Debug)]
pub struct Linear {
    pub weight: Param<Tensor<2>>,
    /// In the compute dtype.
    pub bias: Option<Param<Tensor<1>>>,
    /// Compute dtype when it differs from the stored weight's (a bf16 checkpoint kept bf16 in
    /// memory and run in f32): the weight is cast per call, so only this layer's wider copy
    /// exists at a time. `None` = compute in the weight's dtype.
    #[module(skip)]
    pub compute: Option<DType>,
    /// Multiply a frozen weight stored narrower than `compute` (a bf16 base under LoRA) in its
    /// stored dtype, and only the adapter's low-rank path in `compute`. The backward pass then
    /// keeps the stored weight (a view of the mapped checkpoint) instead of a cast copy, which
    /// for the full pi0.5 is ~9 GB of f32; the frozen part's output is rounded to bf16, as in
    /// openpi's bf16 training. Set by `lora::apply_lora` for `frozen_matmul: stored`.
    #[module(skip)]
    pub frozen_narrow: bool,
}

impl Linear {
    /// The dtype `forward` computes and returns in.
    pub fn compute_dtype(&self) -> DType {
        self.compute.unwrap_or_else(|| self.weight.val().dtype())
    }

    /// The weight `[in, out]` in the compute dtype (a cast copy when stored narrower).
    ///
    /// The copy is made in the checkpoint's `[out, in]` order and viewed transposed, the layout
    /// a weight loaded in the compute dtype has, so both give the same matmul bit for bit.
    pub fn weight_compute(&self) -> Tensor<2> {
        let w = self.weight.val();
        match self.compute {
            Some(dt) if w.dtype() != dt => w.transpose().cast(dt).transpose(),
            _ => w,
        }
    }

    /// The input (and a narrower stored weight) are cast to the compute dtype; the output has
    /// that dtype.
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        let dims = x.dims();
        let d_in = dims[D - 1];
        let n: usize = dims[..D - 1].iter().product();
        if let Some(y) = self.forward_frozen_narrow(&x, n, d_in) {
            let mut out = dims;
            out[D - 1] = y.dims()[1];
            return y.reshape(out);
        }
        let w = self.weight_compute();
        let x = cast_to(x, w.dtype());
        let d_out = w.dims()[1];
        let mut y = x.reshape([n, d_in]).matmul(w);
        if let Some(b) = &self.bias {
            y = y + b.val().unsqueeze::<2>();
        }
        let mut out = dims;
        out[D - 1] = d_out;
        y.reshape(out)
    }

    /// The adapter kept apart from the frozen base, `x·W + s·(x·A)·B`, `[n, d_out]`: for
    /// [`Linear::frozen_narrow`], and for any adapter on a base already in the compute dtype.
    /// Against the merged `x·(W + s·A·B)`, the backward computes no gradient of the full
    /// weight and no merged copy is built per call: ~30 % of a mid LoRA training step (peft
    /// computes it this way too). `None` when it does not apply (no adapter, or a narrower base
    /// cast per call, `frozen_matmul: compute`).
    fn forward_frozen_narrow<const D: usize>(
        &self,
        x: &Tensor<D>,
        n: usize,
        d_in: usize,
    ) -> Option<Tensor<2>> {
        let base = self.weight.base();
        let compute = self.compute.unwrap_or(base.dtype());
        let narrow = self.frozen_narrow && base.dtype().size() < compute.size();
        let same = base.dtype() == compute && self.weight.adapter().is_some();
        if !narrow && !same {
            return None;
        }
        let x = x.clone().reshape([n, d_in]);
        let mut y = cast_to(cast_to(x.clone(), base.dtype()).matmul(base), compute);
        if let Some(ad) = self.weight.adapter() {
            let x = cast_to(x, ad.a.val().dtype());
            let low = x.matmul(ad.a.val()).matmul(ad.b.val()).mul_scalar(ad.scale);
            y = y + cast_to(low, compute);
        }
        if let Some(b) = &self.bias {
            y = y + cast_to(b.val(), compute).unsqueeze::<2>();
        }
        Some(y)
    }

    pub fn d_in(&self) -> usize {
        self.weight.dims()[0]
    }

    pub fn d_out(&self) -> usize {
        self.weight.dims()[1]
    }
}

/// Casts a float tensor to `dtype` (no-op when equal).
pub fn cast_to<const D: usize>(x: Tensor<D>, dtype: DType) -> Tensor<D> {
    if x.dtype() == dtype {
        x
    } else {
        x.cast(dtype)
    }
}

/// f32 view of a tensor, for norm/softmax/RoPE math.
pub fn f32<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    cast_to(x, DType::F32)
}

/// `x * rsqrt(mean(x^2) + eps)` over the last axis, no weight; computed in f32, returned f32.
pub fn rms_normalize<const D: usize>(x: Tensor<D>, eps: f64) -> Tensor<D> {
    let x = f32(x);
    let var = x.clone().powi_scalar(2).mean_dim(D - 1);
    x * (var + eps).sqrt().recip()
}

/// Gemma RMSNorm with the `(1 + w)` convention (`w` stored as in the checkpoint).
#[derive(Module, Debug)]
pub struct GemmaRmsNorm {
    pub weight: Param<Tensor<1>>,
    pub eps: f64,
}

impl GemmaRmsNorm {
    /// Computed in f32; returned in the input's dtype.
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        let dt = x.dtype();
        let scale = f32(self.weight.val()).add_scalar(1.0);
        cast_to(rms_normalize(x, self.eps) * unsqueeze_to::<D>(scale), dt)
    }
}

/// LayerNorm with bias (SigLIP).
#[derive(Module, Debug)]
pub struct LayerNorm {
    pub weight: Param<Tensor<1>>,
    pub bias: Param<Tensor<1>>,
    pub eps: f64,
}

impl LayerNorm {
    /// Computed in f32; returned in the input's dtype.
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        let dt = x.dtype();
        let x = f32(x);
        let mean = x.clone().mean_dim(D - 1);
        let xc = x - mean;
        let var = xc.clone().powi_scalar(2).mean_dim(D - 1);
        let y = xc * (var + self.eps).sqrt().recip();
        cast_to(
            y * unsqueeze_to::<D>(f32(self.weight.val())) + unsqueeze_to::<D>(f32(self.bias.val())),
            dt,
        )
    }
}

/// Broadcastable view of a 1-D tensor as rank `D` (leading axes of size 1).
pub fn unsqueeze_to<const D: usize>(v: Tensor<1>) -> Tensor<D> {
    v.unsqueeze::<D>()
}

/// Tanh-approximated GELU, as used by SigLIP and Gemma.
///
/// Written as `x·σ(2z)`, which equals `0.5·x·(1 + tanh(z))` with `z = √(2/π)(x + 0.044715x³)`:
/// burn's `gelu_approximate` takes `x³` through `powf` and `tanh` through libm, both scalar on the
/// flex backend, and the autodiff `tanh` recomputes it in the backward; this form is ~3.5× faster
/// forward and ~2.5× backward there (GELU was ~30 % of a mid LoRA training step) and
/// agrees to float rounding (≤ 5e-7 absolute for |x| ≲ 8).
///
/// Inference on the flex backend (no autodiff, f32) takes a host loop instead: even `σ` there is
/// a scalar libm `exp` per element plus five allocating tensor passes, ~15 % of a mid pi0.5 call;
/// the loop is one pass with an inline `exp` ([`gelu_tanh_f32`]).
///
/// Training on flex (autodiff, f32) takes the same loop, which also writes the derivative `g'(x)`
/// and returns `x·g'(x) + (g(x) − x·g'(x))` with both factors constants: two recorded ops whose
/// backward is one multiply by the saved `g'(x)`, and the value `g(x)` to a rounding of the larger
/// term. The tensor form instead records six ops, whose backward recomputes `σ` with a scalar
/// `exp` (GELU's graph was ~15 % of a mid LoRA training step).
pub fn gelu_tanh<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    let device = x.device();
    if x.dtype() == DType::F32 && device == Device::flex() {
        let shape = x.shape();
        if let Ok(mut v) = x.clone().into_data().try_into_vec::<f32>() {
            // `is_tracked`, not `is_require_grad`: the latter is only true on leaves, and taking
            // it cut the gradient at every GELU of a model (whose inputs are never leaves).
            if !device.is_autodiff() || !x.is_tracked() {
                gelu_in_place(&mut v);
                return Tensor::from_data(TensorData::new(v, shape), &device);
            }
            let mut dy = vec![0f32; v.len()];
            gelu_rest_and_grad(&mut v, &mut dy);
            let rest = Tensor::from_data(TensorData::new(v, shape.clone()), &device);
            let dy = Tensor::from_data(TensorData::new(dy, shape), &device);
            return x * dy + rest;
        }
    }
    gelu_tanh_ops(x)
}

/// [`gelu_tanh`] in tensor ops, for every backend.
fn gelu_tanh_ops<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    let c = 2.0 * (2.0 / std::f64::consts::PI).sqrt();
    let cube = x.clone() * x.clone() * x.clone();
    let z = (x.clone() + cube.mul_scalar(0.044715)).mul_scalar(c);
    x * burn::tensor::activation::sigmoid(z)
}

/// `2·√(2/π)`: GELU-tanh's `2z = GELU_C·(x + 0.044715·x³)`.
const GELU_C: f32 = 1.595_769;

/// `x·σ(2z)` for one f32, the same function as the tensor path of [`gelu_tanh`], with `exp` written
/// out (range reduction to `2^n·e^r`, `|r| ≤ ln2/2`, degree-6 Taylor: ≤ 2 ulp) so the loop has no
/// libm call and the compiler can vectorize it.
#[inline]
pub fn gelu_tanh_f32(x: f32) -> f32 {
    let t = -(GELU_C * (x + 0.044715 * x * x * x));
    x / (1.0 + exp_f32(t))
}

/// [`gelu_tanh_f32`] and its derivative: with `s = σ(2z)`,
/// `d/dx x·s = s + x·s·(1 − s)·2·√(2/π)·(1 + 3·0.044715·x²)`.
#[inline]
pub fn gelu_tanh_f32_grad(x: f32) -> (f32, f32) {
    let s = 1.0 / (1.0 + exp_f32(-(GELU_C * (x + 0.044715 * x * x * x))));
    let ds = s * (1.0 - s) * GELU_C * (1.0 + 3.0 * 0.044715 * x * x);
    (x * s, s + x * ds)
}

#[inline]
fn exp_f32(x: f32) -> f32 {
    // Past ±88 e^x is 0 or inf in f32; clamping keeps 2^n a normal number and σ exact there.
    // (`max`/`min`, not `clamp`, whose NaN check keeps the loop scalar.)
    #[allow(clippy::manual_clamp)]
    let x = x.max(-87.0).min(88.0);
    // Round to nearest by adding 1.5·2^23: the sum's low mantissa bits are then n itself, so
    // 2^n comes from integer ops alone (an `as i32` cast saturates, and its checks also keep
    // the loop scalar).
    const SHIFTER: f32 = 12_582_912.0;
    let t = x * std::f32::consts::LOG2_E + SHIFTER;
    let n = t - SHIFTER;
    // ln 2 split in two so that n·ln2 subtracts exactly for |n| ≤ 128
    let r = x - n * 0.693_145_75 - n * 1.428_606_8e-6;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    let two_n = (t
        .to_bits()
        .wrapping_sub(SHIFTER.to_bits())
        .wrapping_add(127))
        << 23;
    p * f32::from_bits(two_n)
}

/// [`gelu_tanh_f32`] over a slice, in place; a function of its own so that the loop is
/// vectorised rather than inlined into its caller's tensor code.
#[inline(never)]
fn gelu_in_place(v: &mut [f32]) {
    for e in v.iter_mut() {
        *e = gelu_tanh_f32(*e);
    }
}

/// The training path's loop: `v` ← `g(x) − x·g'(x)`, `d` ← `g'(x)`.
#[inline(never)]
fn gelu_rest_and_grad(v: &mut [f32], d: &mut [f32]) {
    for (e, d) in v.iter_mut().zip(d.iter_mut()) {
        let (g, gd) = gelu_tanh_f32_grad(*e);
        *d = gd;
        *e = g - *e * gd;
    }
}

/// cos/sin tables for rotate-half RoPE, shaped `[B, 1, S, head_dim]`.
#[derive(Clone, Debug)]
pub struct Rope {
    pub cos: Tensor<4>,
    pub sin: Tensor<4>,
}

impl Rope {
    /// `positions[b][s]`; frequencies `theta^(-2i/head_dim)`, angles in f32 (HF layout: the
    /// first half of the head pairs with the second half).
    pub fn new(positions: &[Vec<i64>], head_dim: usize, theta: f64, device: &Device) -> Self {
        let b = positions.len();
        let s = positions.first().map_or(0, |p| p.len());
        let half = head_dim / 2;
        let inv: Vec<f32> = (0..half)
            .map(|i| (1.0 / theta.powf(2.0 * i as f64 / head_dim as f64)) as f32)
            .collect();
        let mut cos = Vec::with_capacity(b * s * head_dim);
        let mut sin = Vec::with_capacity(b * s * head_dim);
        for row in positions {
            for &p in row {
                let p = p as f32;
                // both halves of the head use the same angles
                for f in inv.iter().chain(inv.iter()) {
                    let a = p * f;
                    cos.push(a.cos());
                    sin.push(a.sin());
                }
            }
        }
        let shape = [b, 1, s, head_dim];
        Rope {
            cos: Tensor::from_data(TensorData::new(cos, shape), device),
            sin: Tensor::from_data(TensorData::new(sin, shape), device),
        }
    }

    /// Applies RoPE to `x: [B, H, S, head_dim]` (in f32; returned in the input's dtype).
    pub fn apply(&self, x: Tensor<4>) -> Tensor<4> {
        let dt = x.dtype();
        let x = f32(x);
        let d = x.dims()[3];
        let half = d / 2;
        let x1 = x.clone().narrow(3, 0, half);
        let x2 = x.clone().narrow(3, half, half);
        let rot = Tensor::cat(vec![x2.neg(), x1], 3);
        cast_to(x * self.cos.clone() + rot * self.sin.clone(), dt)
    }
}

/// `[B, S, H*Dh] -> [B, H, S, Dh]`.
pub fn split_heads(x: Tensor<3>, heads: usize) -> Tensor<4> {
    let [b, s, hd] = x.dims();
    x.reshape([b, s, heads, hd / heads]).swap_dims(1, 2)
}

/// `[B, H, S, Dh] -> [B, S, H*Dh]`.
pub fn merge_heads(x: Tensor<4>) -> Tensor<3> {
    let [b, h, s, d] = x.dims();
    x.swap_dims(1, 2).reshape([b, s, h * d])
}

/// Grouped-query attention (MQA when `kv_heads == 1`).
///
/// `q: [B, Hq, Sq, Dh]` (already scaled), `k, v: [B, Hkv, Sk, Dh]`, `allowed: [B, Sq, Sk]`
/// (`true` = may attend). Query head `h` uses KV head `h / (Hq / Hkv)` (HF `repeat_kv`).
/// Masked logits get [`MASK_VALUE`]; a fully masked row yields a uniform average, like openpi.
pub fn attention(
    q: Tensor<4>,
    k: Tensor<4>,
    v: Tensor<4>,
    allowed: Option<Tensor<3, Bool>>,
) -> Tensor<4> {
    let [b, hq, sq, dh] = q.dims();
    let [_, hkv, sk, _] = k.dims();
    let g = hq / hkv;
    // [B, Hkv, G*Sq, Dh]: heads of one group are contiguous.
    let q = q.reshape([b, hkv, g * sq, dh]);
    let dt = v.dtype();
    // logits and softmax in f32, probabilities back in the value dtype
    let scores = f32(q.matmul(k.swap_dims(2, 3))); // [B, Hkv, G*Sq, Sk]
    let scores = match allowed {
        Some(m) => {
            let m = m
                .bool_not()
                .reshape([b, 1, 1, sq, sk])
                .expand([b, hkv, g, sq, sk])
                .reshape([b, hkv, g * sq, sk]);
            scores.mask_fill(m, MASK_VALUE)
        }
        None => scores,
    };
    let probs = cast_to(softmax(scores, 3), dt);
    probs.matmul(v).reshape([b, hq, sq, dh])
}

/// Bool tensor `[B, Sq, Sk]` from host rows.
pub fn bool_tensor3(m: &[Vec<Vec<bool>>], device: &Device) -> Tensor<3, Bool> {
    let b = m.len();
    let sq = m.first().map_or(0, |r| r.len());
    let sk = m.first().and_then(|r| r.first()).map_or(0, |r| r.len());
    let flat: Vec<bool> = m
        .iter()
        .flat_map(|r| r.iter().flat_map(|c| c.iter().copied()))
        .collect();
    Tensor::from_data(TensorData::new(flat, [b, sq, sk]), device)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn v<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        t.into_data()
            .convert::<f32>()
            .try_into_vec::<f32>()
            .unwrap()
    }

    /// GELU-tanh as its definition writes it, in f64.
    fn gelu_f64(x: f64) -> f64 {
        0.5 * x * (1.0 + ((2.0 / std::f64::consts::PI).sqrt() * (x + 0.044715 * x.powi(3))).tanh())
    }

    #[test]
    fn gelu_host_loop_matches_the_formula_and_the_tensor_path() {
        let xs: Vec<f32> = (-4000..=4000)
            .map(|i| i as f32 * 0.003)
            .chain([-90.0, -20.0, 20.0, 90.0])
            .collect();
        for &x in &xs {
            let want = gelu_f64(x as f64);
            let got = gelu_tanh_f32(x) as f64;
            assert!(
                (got - want).abs() <= 1e-6 * want.abs().max(1.0),
                "x {x}: {got} vs {want}"
            );
        }
        // flex without autodiff takes the loop, the tensor ops give the same values
        let d = Device::flex();
        let fast = v(gelu_tanh(Tensor::<1>::from_floats(xs.as_slice(), &d)));
        let slow = v(gelu_tanh_ops(Tensor::<1>::from_floats(xs.as_slice(), &d)));
        for ((x, a), b) in xs.iter().zip(&fast).zip(&slow) {
            assert!(
                (a - b).abs() <= 1e-6 * b.abs().max(1.0),
                "x {x}: {a} vs {b}"
            );
        }
    }

    #[test]
    fn gelu_training_path_has_the_tensor_form_values_and_gradients() {
        let xs: Vec<f32> = (-3000..3000)
            .map(|i| i as f32 * 0.004)
            .chain([-90.0, -20.0, 20.0, 90.0])
            .collect();
        // a weight per element, so that the gradient is not the same at every x
        let w: Vec<f32> = (0..xs.len())
            .map(|i| 0.5 + (i as f32 * 0.37).sin())
            .collect();
        let ad = Device::flex().autodiff();
        // GELU's input in a model is never a leaf: here it is x·2 − x (= x), after two tracked
        // ops, and a second GELU follows it, so the gradient must pass through both
        let run = |f: fn(Tensor<2>) -> Tensor<2>| {
            let x = Tensor::<1>::from_floats(xs.as_slice(), &ad)
                .reshape([2, xs.len() / 2])
                .require_grad();
            let wt = Tensor::<1>::from_floats(w.as_slice(), &ad).reshape([2, xs.len() / 2]);
            let y = f(x.clone().mul_scalar(2.0) - x.clone());
            let y2 = f(y.clone().mul_scalar(0.5));
            let grads = (y.clone() * wt.clone() + y2.clone() * wt).sum().backward();
            let g = x.grad(&grads).expect("x has a gradient");
            (v(y), v(y2), v(g))
        };
        let (y_fast, y2_fast, g_fast) = run(gelu_tanh);
        let (y_ops, y2_ops, g_ops) = run(gelu_tanh_ops);
        let close = |what: &str, a: &[f32], b: &[f32], tol: f32| {
            for i in 0..xs.len() {
                assert!(
                    (a[i] - b[i]).abs() <= tol * b[i].abs().max(1.0),
                    "x {}: {what} {} vs {}",
                    xs[i],
                    a[i],
                    b[i]
                );
            }
        };
        close("value", &y_fast, &y_ops, 1e-6);
        close("second value", &y2_fast, &y2_ops, 1e-6);
        close("gradient", &g_fast, &g_ops, 2e-6);
        // the analytic derivative is the finite difference of the function
        for &x in &[-3.0f32, -1.0, -0.3, 0.0, 0.2, 0.9, 2.5] {
            let (xd, h) = (x as f64, 1e-4f64);
            let fd = (gelu_f64(xd + h) - gelu_f64(xd - h)) / (2.0 * h);
            let (_, d) = gelu_tanh_f32_grad(x);
            assert!((d as f64 - fd).abs() < 1e-5, "x {x}: {d} vs {fd}");
        }
    }

    #[test]
    fn rope_pairs_first_half_with_second_half() {
        let d = Device::flex();
        // head_dim 4: pairs (x0, x2) and (x1, x3); frequencies 1 and theta^-0.5.
        let x = Tensor::<4>::from_data(
            TensorData::new(vec![1.0f32, 2.0, 3.0, 4.0], [1, 1, 1, 4]),
            &d,
        );
        let rope = Rope::new(&[vec![3]], 4, 100.0, &d);
        let got = v(rope.apply(x));
        let (a0, a1) = (3.0f32, 3.0f32 * 0.1);
        let want = [
            1.0 * a0.cos() - 3.0 * a0.sin(),
            2.0 * a1.cos() - 4.0 * a1.sin(),
            3.0 * a0.cos() + 1.0 * a0.sin(),
            4.0 * a1.cos() + 2.0 * a1.sin(),
        ];
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1e-5, "{got:?} vs {want:?}");
        }
    }

    #[test]
    fn mqa_attention_matches_per_head_loop_and_masks() {
        let d = Device::flex();
        let (hq, s, dh) = (2usize, 3usize, 2usize);
        let q: Vec<f32> = (0..hq * s * dh).map(|i| (i as f32 * 0.37).sin()).collect();
        let k: Vec<f32> = (0..s * dh).map(|i| (i as f32 * 0.71).cos()).collect();
        let vv: Vec<f32> = (0..s * dh).map(|i| i as f32 - 2.0).collect();
        let allowed = vec![vec![
            vec![true, false, true],
            vec![true, true, true],
            vec![false, false, false],
        ]];
        let out = v(attention(
            Tensor::from_data(TensorData::new(q.clone(), [1, hq, s, dh]), &d),
            Tensor::from_data(TensorData::new(k.clone(), [1, 1, s, dh]), &d),
            Tensor::from_data(TensorData::new(vv.clone(), [1, 1, s, dh]), &d),
            Some(bool_tensor3(&allowed, &d)),
        ));
        for h in 0..hq {
            for i in 0..s {
                let logits: Vec<f32> = (0..s)
                    .map(|j| {
                        let dot: f32 = (0..dh)
                            .map(|c| q[(h * s + i) * dh + c] * k[j * dh + c])
                            .sum();
                        if allowed[0][i][j] {
                            dot
                        } else {
                            MASK_VALUE
                        }
                    })
                    .collect();
                let m = logits.iter().cloned().fold(f32::MIN, f32::max);
                let e: Vec<f32> = logits.iter().map(|l| (l - m).exp()).collect();
                let z: f32 = e.iter().sum();
                for c in 0..dh {
                    let want: f32 = (0..s).map(|j| e[j] / z * vv[j * dh + c]).sum();
                    let got = out[(h * s + i) * dh + c];
                    assert!((got - want).abs() < 1e-5, "h{h} i{i} c{c}: {got} vs {want}");
                }
            }
        }
    }
}
