//! SigLIP So400m/14 vision tower (no pooling) and PaliGemma's linear projector.
//!
//! Checkpoint key segments are spelled once, in the parameter tables ([`Field`] rows) that
//! specs, loading and export walk; the patch embedding, stored as a conv kernel but held as a
//! linear layer, has its segment in `PATCH` instead.

use anyhow::{ensure, Result};
use burn::module::{Module, Param};
use burn::tensor::activation::softmax;
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

use super::layers::{cast_to, f32, gelu_tanh, merge_heads, split_heads, LayerNorm, Linear};
use super::weights::{Field, ParamKind, Specs, Weights};

/// Key segment of the patch embedding (`.weight` `[width, 3, p, p]`, `.bias`).
const PATCH: &str = "embeddings.patch_embedding";

/// Key prefix of encoder layer `i` under the tower's prefix.
fn layer_prefix(prefix: &str, i: usize) -> String {
    format!("{prefix}.encoder.layers.{i}")
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SiglipConfig {
    pub image_size: usize,
    pub patch_size: usize,
    pub width: usize,
    pub depth: usize,
    pub heads: usize,
    pub mlp_dim: usize,
    pub eps: f64,
    /// Output width of the projector (the Gemma width).
    pub proj_dim: usize,
}

impl SiglipConfig {
    /// So400m/14 at 224 px, projected to Gemma-2B's 2048.
    pub fn so400m() -> Self {
        Self {
            image_size: 224,
            patch_size: 14,
            width: 1152,
            depth: 27,
            heads: 16,
            mlp_dim: 4304,
            eps: 1e-6,
            proj_dim: 2048,
        }
    }

    pub fn tiny() -> Self {
        Self {
            image_size: 28,
            patch_size: 14,
            width: 32,
            depth: 2,
            heads: 2,
            mlp_dim: 48,
            eps: 1e-6,
            proj_dim: 64,
        }
    }

    pub fn grid(&self) -> usize {
        self.image_size / self.patch_size
    }

    pub fn tokens(&self) -> usize {
        self.grid() * self.grid()
    }

    pub fn validate(&self) -> Result<()> {
        ensure!(
            self.patch_size > 0 && self.image_size.is_multiple_of(self.patch_size),
            "siglip: image_size must be a multiple of patch_size"
        );
        ensure!(
            self.heads > 0 && self.width.is_multiple_of(self.heads),
            "siglip: width must be a multiple of heads"
        );
        Ok(())
    }

    /// An encoder layer's rows, in checkpoint order (the field order
    /// [`Siglip::from_weights`] destructures).
    fn layer_fields(&self) -> [Field<SiglipLayer>; 8] {
        let (w, m) = (self.width, self.mlp_dim);
        [
            Field::layer_norm("layer_norm1", w, |l| &l.ln1),
            Field::linear("self_attn.q_proj", w, w, true, |l| &l.q),
            Field::linear("self_attn.k_proj", w, w, true, |l| &l.k),
            Field::linear("self_attn.v_proj", w, w, true, |l| &l.v),
            Field::linear("self_attn.out_proj", w, w, true, |l| &l.o),
            Field::layer_norm("layer_norm2", w, |l| &l.ln2),
            Field::linear("mlp.fc1", w, m, true, |l| &l.fc1),
            Field::linear("mlp.fc2", m, w, true, |l| &l.fc2),
        ]
    }

    /// The rows around the layers: position embedding (before) and final LayerNorm (after).
    fn outer_fields(&self) -> [Field<Siglip>; 2] {
        [
            Field::embedding(
                "embeddings.position_embedding",
                [self.tokens(), self.width],
                |t| &t.pos,
            ),
            Field::layer_norm("post_layernorm", self.width, |t| &t.post_ln),
        ]
    }

    /// Parameters under `prefix` (the vision tower) and `proj_prefix` (the projector).
    pub fn specs(&self, prefix: &str, proj_prefix: &str, s: &mut Specs) {
        let (w, p) = (self.width, self.patch_size);
        s.push(
            format!("{prefix}.{PATCH}.weight"),
            vec![w, 3, p, p],
            ParamKind::Raw,
        );
        s.push(format!("{prefix}.{PATCH}.bias"), vec![w], ParamKind::Bias);
        let [pos, post_ln] = self.outer_fields();
        s.field(prefix, &pos);
        let layer = self.layer_fields();
        for i in 0..self.depth {
            s.fields(&layer_prefix(prefix, i), &layer);
        }
        s.field(prefix, &post_ln);
        s.linear(proj_prefix, w, self.proj_dim, true);
    }
}

#[derive(Module, Debug)]
pub struct SiglipLayer {
    pub ln1: LayerNorm,
    pub q: Linear,
    pub k: Linear,
    pub v: Linear,
    pub o: Linear,
    pub ln2: LayerNorm,
    pub fc1: Linear,
    pub fc2: Linear,
    pub heads: usize,
}

impl SiglipLayer {
    fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let h = self.ln1.forward(x.clone());
        let q = split_heads(self.q.forward(h.clone()), self.heads);
        let k = split_heads(self.k.forward(h.clone()), self.heads);
        let v = split_heads(self.v.forward(h), self.heads);
        let dh = q.dims()[3];
        let dt = v.dtype();
        let scores = f32(q
            .mul_scalar((dh as f64).powf(-0.5))
            .matmul(k.swap_dims(2, 3)));
        let a = merge_heads(cast_to(softmax(scores, 3), dt).matmul(v));
        let x = x + self.o.forward(a);
        let h = self.ln2.forward(x.clone());
        x + self.fc2.forward(gelu_tanh(self.fc1.forward(h)))
    }
}

#[derive(Module, Debug)]
pub struct Siglip {
    /// Patch kernel flattened to `[3*p*p, width]` (input order c, kh, kw).
    pub patch: Linear,
    pub pos: Param<Tensor<2>>,
    pub layers: Vec<SiglipLayer>,
    pub post_ln: LayerNorm,
    pub proj: Linear,
    #[module(skip)]
    pub cfg: SiglipConfig,
}

impl Siglip {
    pub fn from_weights(
        cfg: &SiglipConfig,
        prefix: &str,
        proj_prefix: &str,
        w: &mut Weights,
        device: &Device,
    ) -> Result<Self> {
        cfg.validate()?;
        let (d, p) = (cfg.width, cfg.patch_size);
        let kernel = w.tensor::<4>(&format!("{prefix}.{PATCH}.weight"), [d, 3, p, p], device)?;
        let bias = w.param1(&format!("{prefix}.{PATCH}.bias"), d, device)?;
        let patch = Linear {
            weight: Param::from_tensor(kernel.reshape([d, 3 * p * p]).transpose()),
            bias: Some(bias),
            compute: None,
            frozen_narrow: false,
        };
        let [pos, post_ln] = cfg.outer_fields();
        let (key, shape) = pos.embedding_key(prefix)?;
        let pos = Param::from_tensor(w.tensor::<2>(&key, shape, device)?);
        let mut layers = Vec::with_capacity(cfg.depth);
        for i in 0..cfg.depth {
            let l = layer_prefix(prefix, i);
            let [ln1, q, k, v, o, ln2, fc1, fc2] = cfg.layer_fields();
            layers.push(SiglipLayer {
                ln1: w.layer_norm_field(&l, &ln1, cfg.eps, device)?,
                q: w.linear_field(&l, &q, device)?,
                k: w.linear_field(&l, &k, device)?,
                v: w.linear_field(&l, &v, device)?,
                o: w.linear_field(&l, &o, device)?,
                ln2: w.layer_norm_field(&l, &ln2, cfg.eps, device)?,
                fc1: w.linear_field(&l, &fc1, device)?,
                fc2: w.linear_field(&l, &fc2, device)?,
                heads: cfg.heads,
            });
        }
        Ok(Self {
            patch,
            pos,
            layers,
            post_ln: w.layer_norm_field(prefix, &post_ln, cfg.eps, device)?,
            proj: w.linear(proj_prefix, d, cfg.proj_dim, true, device)?,
            cfg: cfg.clone(),
        })
    }

    pub fn export(&self, prefix: &str, proj_prefix: &str, w: &mut Weights) -> Result<()> {
        let (d, p) = (self.cfg.width, self.cfg.patch_size);
        w.put(
            format!("{prefix}.{PATCH}.weight"),
            self.patch.weight.val().transpose().reshape([d, 3, p, p]),
        )?;
        if let Some(b) = &self.patch.bias {
            w.put(format!("{prefix}.{PATCH}.bias"), b.val())?;
        }
        let [pos, post_ln] = self.cfg.outer_fields();
        w.put_field(prefix, &pos, self)?;
        let layer = self.cfg.layer_fields();
        for (i, l) in self.layers.iter().enumerate() {
            w.put_fields(&layer_prefix(prefix, i), &layer, l)?;
        }
        w.put_field(prefix, &post_ln, self)?;
        w.put_linear(proj_prefix, &self.proj)?;
        Ok(())
    }

    /// `images: [N, 3, H, W]` in [-1, 1] -> tower output `[N, tokens, width]` (before projection).
    pub fn encode(&self, images: Tensor<4>) -> Tensor<3> {
        let [n, c, h, wd] = images.dims();
        let p = self.cfg.patch_size;
        let (gh, gw) = (h / p, wd / p);
        let patches = images
            .reshape([n, c, gh, p, gw, p])
            .permute([0, 2, 4, 1, 3, 5])
            .reshape([n, gh * gw, c * p * p]);
        let x = self.patch.forward(patches) + self.pos.val().unsqueeze::<3>();
        // the blocks run in the dtype of their weights (patch and position embedding stay f32)
        let mut x = match self.layers.first() {
            Some(l) => cast_to(x, l.q.compute_dtype()),
            None => x,
        };
        for l in &self.layers {
            x = l.forward(x);
        }
        self.post_ln.forward(x)
    }

    /// Vision tower plus projector: `[N, 3, H, W]` -> `[N, tokens, proj_dim]`.
    pub fn forward(&self, images: Tensor<4>) -> Tensor<3> {
        self.proj.forward(self.encode(images))
    }
}

/// uint8 HWC images (`[N][H*W*3]`) -> float `[N, 3, H, W]` in [-1, 1] (`x/255*2-1`).
pub fn images_from_u8(
    pixels: &[Vec<u8>],
    h: usize,
    w: usize,
    device: &Device,
) -> Result<Tensor<4>> {
    let n = pixels.len();
    let mut out = vec![0f32; n * 3 * h * w];
    for (i, img) in pixels.iter().enumerate() {
        ensure!(
            img.len() == h * w * 3,
            "image {i}: {} bytes, expected {h}x{w}x3 = {}",
            img.len(),
            h * w * 3
        );
        for y in 0..h {
            for x in 0..w {
                for c in 0..3 {
                    let v = img[(y * w + x) * 3 + c] as f32 / 255.0 * 2.0 - 1.0;
                    out[((i * 3 + c) * h + y) * w + x] = v;
                }
            }
        }
    }
    Ok(Tensor::from_data(
        burn::tensor::TensorData::new(out, [n, 3, h, w]),
        device,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn u8_hwc_to_chw_in_minus_one_one() {
        let d = Device::flex();
        // 1x2 image: pixel0 = (0, 255, 51), pixel1 = (255, 0, 102)
        let t = images_from_u8(&[vec![0, 255, 51, 255, 0, 102]], 1, 2, &d).unwrap();
        assert_eq!(t.dims(), [1, 3, 1, 2]);
        let v = t
            .into_data()
            .convert::<f32>()
            .try_into_vec::<f32>()
            .unwrap();
        let want = [
            -1.0,
            1.0,
            1.0,
            -1.0,
            51.0 / 255.0 * 2.0 - 1.0,
            102.0 / 255.0 * 2.0 - 1.0,
        ];
        for (a, b) in v.iter().zip(want) {
            assert!((a - b).abs() < 1e-6, "{v:?}");
        }
        assert!(images_from_u8(&[vec![0; 5]], 1, 2, &d).is_err());
    }
}
