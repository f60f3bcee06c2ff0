//! Shapes, prefix-LM masks, positions and the KV-cached sampler on the tiny config (CPU, flex).

use burn::tensor::{Device, Int, Tensor, TensorData};
use unimem::model::flow::{euler_times, sample_actions, sample_actions_uncached, sample_noise};
use unimem::model::pi05::{
    make_attn_mask, positions, synthetic_inputs, Pi05, Pi05Config, Pi05Inputs,
};
use unimem::model::weights::Weights;

fn rng(seed: u64) -> rand_chacha::ChaCha8Rng {
    use rand::SeedableRng;
    rand_chacha::ChaCha8Rng::seed_from_u64(seed)
}

fn dev() -> Device {
    Device::flex()
}

fn vec3(t: Tensor<3>) -> Vec<f32> {
    t.into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .unwrap()
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

fn tiny_model() -> (Pi05Config, Pi05) {
    let cfg = Pi05Config::tiny();
    let m = Pi05::random(&cfg, 7, &dev()).unwrap();
    (cfg, m)
}

#[test]
fn spec_table_matches_exported_parameters() {
    let (cfg, m) = tiny_model();
    let specs = cfg.specs();
    let w = m.export().unwrap();
    assert_eq!(w.map.len(), specs.len());
    // every tensor is a registered burn parameter (trainable, saved, moved with the module)
    use burn::module::Module;
    assert_eq!(m.num_params(), cfg.num_params());
    for s in &specs {
        let (shape, data) = w
            .map
            .get(&s.key)
            .unwrap_or_else(|| panic!("export lacks {}", s.key));
        assert_eq!(shape, &s.shape, "{}", s.key);
        assert_eq!(data.len(), s.numel());
    }
}

#[test]
fn part_shapes() {
    let (cfg, m) = tiny_model();
    let d = dev();
    let inp = synthetic_inputs(&cfg, 2, 1, &d).unwrap();
    let [b, nc, c, h, w] = inp.images.dims();
    let tower = m
        .siglip
        .encode(inp.images.clone().reshape([b * nc, c, h, w]));
    assert_eq!(
        tower.dims(),
        [b * nc, cfg.siglip.tokens(), cfg.siglip.width]
    );
    let prefix = m.embed_prefix(&inp).unwrap();
    assert_eq!(
        prefix.vision.dims(),
        [2, nc * cfg.siglip.tokens(), cfg.gemma.width]
    );
    assert_eq!(prefix.emb.dims(), [2, cfg.prefix_len(), cfg.gemma.width]);
    let x = sample_noise(
        &mut rng(1),
        [2, cfg.action_horizon, cfg.expert.action_dim],
        &d,
    );
    let (v, out) = m.forward_full(&prefix, x, &[0.3, 0.8], true).unwrap();
    assert_eq!(v.dims(), [2, cfg.action_horizon, cfg.expert.action_dim]);
    assert_eq!(out.prefix_hidden.len(), cfg.gemma.depth);
    assert_eq!(
        out.suffix.unwrap().dims(),
        [2, cfg.action_horizon, cfg.expert.width]
    );
    let cache = m.fill_cache(&prefix);
    assert_eq!(cache.kv.len(), cfg.gemma.depth);
    assert_eq!(
        cache.kv[0].0.dims(),
        [2, cfg.gemma.kv_heads, cfg.prefix_len(), cfg.gemma.head_dim]
    );
}

#[test]
fn embedding_is_scaled_by_sqrt_width_once() {
    let (cfg, m) = tiny_model();
    let d = dev();
    let ids = Tensor::<2, Int>::from_data(TensorData::new(vec![5i64, 9], [1, 2]), &d);
    let e = vec3(m.gemma.embed_tokens(ids));
    let table = m.export().unwrap();
    let (_, tab) =
        &table.map["paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight"];
    let w = cfg.gemma.width;
    let s = (w as f32).sqrt();
    for j in 0..w {
        assert!((e[j] - tab[5 * w + j] * s).abs() < 1e-5);
        assert!((e[w + j] - tab[9 * w + j] * s).abs() < 1e-5);
    }
}

#[test]
fn mask_semantics_prefix_lm() {
    // 3 prefix tokens (last one padding) + 2 suffix tokens, ar = [0,0,0,1,0].
    let valid = vec![vec![true, true, false, true, true]];
    let ar = [false, false, false, true, false];
    let m = &make_attn_mask(&valid, &ar)[0];
    // prefix tokens see each other (bidirectional), never the suffix
    assert!(m[0][1] && m[1][0] && m[0][0]);
    assert!(!m[0][3] && !m[0][4] && !m[1][3]);
    // suffix sees the valid prefix and every suffix token (bidirectional in the chunk)
    assert!(m[3][0] && m[3][1] && m[3][4] && m[4][3] && m[4][4]);
    // padding is neither seen nor sees
    assert!(!m[3][2] && !m[0][2] && !m[2][0] && !m[2][2]);
    assert_eq!(positions(&valid)[0], vec![0, 1, 1, 2, 3]);
}

fn with_tokens(inp: &Pi05Inputs, f: impl Fn(&mut Vec<i64>)) -> Pi05Inputs {
    let [b, l] = inp.tokens.dims();
    let mut ids = inp
        .tokens
        .to_data()
        .convert::<i64>()
        .try_into_vec::<i64>()
        .unwrap();
    f(&mut ids);
    Pi05Inputs {
        tokens: Tensor::from_data(TensorData::new(ids, [b, l]), &dev()),
        ..inp.clone()
    }
}

#[test]
fn suffix_never_changes_prefix_outputs() {
    let (cfg, m) = tiny_model();
    let d = dev();
    let inp = synthetic_inputs(&cfg, 2, 3, &d).unwrap();
    let prefix = m.embed_prefix(&inp).unwrap();
    let shape = [2, cfg.action_horizon, cfg.expert.action_dim];
    let mut rng = rng(3);
    let xa = sample_noise(&mut rng, shape, &d);
    let xb = xa.clone() + 1.5;
    let (va, oa) = m.forward_full(&prefix, xa, &[0.5, 0.5], true).unwrap();
    let (vb, ob) = m.forward_full(&prefix, xb, &[0.9, 0.1], true).unwrap();
    // Padding rows attend to nothing valid (uniform garbage, as in openpi): compare valid rows.
    let w = cfg.gemma.width;
    let valid = prefix.valid.clone();
    let valid_rows = |v: Vec<f32>| -> Vec<f32> {
        let p = valid[0].len();
        let mut out = Vec::new();
        for (b, row) in valid.iter().enumerate() {
            for (i, &ok) in row.iter().enumerate() {
                if ok {
                    out.extend_from_slice(&v[(b * p + i) * w..(b * p + i + 1) * w]);
                }
            }
        }
        out
    };
    for (ha, hb) in oa.prefix_hidden.into_iter().zip(ob.prefix_hidden) {
        let diff = max_abs_diff(&valid_rows(vec3(ha)), &valid_rows(vec3(hb)));
        assert!(
            diff < 1e-5,
            "prefix hidden state changed with the suffix: {diff}"
        );
    }
    let diff = max_abs_diff(
        &valid_rows(vec3(oa.prefix.unwrap())),
        &valid_rows(vec3(ob.prefix.unwrap())),
    );
    assert!(diff < 1e-5, "prefix output changed with the suffix: {diff}");
    // ... while the suffix output does change (the test can fail).
    assert!(max_abs_diff(&vec3(va), &vec3(vb)) > 1e-3);
    // the prefix-only pass gives the same prefix hidden states as the joint pass
    let po = m.prefix_pass(&prefix, true);
    let (_, oc) = m
        .forward_full(
            &prefix,
            sample_noise(&mut rng, shape, &d),
            &[0.2, 0.4],
            true,
        )
        .unwrap();
    for (hp, hj) in po.prefix_hidden.into_iter().zip(oc.prefix_hidden) {
        assert!(max_abs_diff(&valid_rows(vec3(hp)), &valid_rows(vec3(hj))) < 1e-5);
    }
}

#[test]
fn masked_tokens_and_cameras_do_not_matter_but_valid_ones_do() {
    let (cfg, m) = tiny_model();
    let d = dev();
    let inp = synthetic_inputs(&cfg, 2, 5, &d).unwrap();
    let noise = sample_noise(
        &mut rng(11),
        [2, cfg.action_horizon, cfg.expert.action_dim],
        &d,
    );
    let v = |inp: &Pi05Inputs| {
        let p = m.embed_prefix(inp).unwrap();
        vec3(
            m.forward_full(&p, noise.clone(), &[0.7, 0.7], false)
                .unwrap()
                .0,
        )
    };
    let base = v(&inp);
    let l = cfg.max_token_len;
    // sample 1 has padding at the end: change a padded id
    assert!(!inp.token_masks[1][l - 1]);
    let padded = with_tokens(&inp, |ids| ids[l + l - 1] = 42);
    assert!(
        max_abs_diff(&base, &v(&padded)) < 1e-6,
        "a padded token changed the output"
    );
    // a valid token changes the output
    let real = with_tokens(&inp, |ids| ids[l] = if ids[l] == 42 { 43 } else { 42 });
    assert!(max_abs_diff(&base, &v(&real)) > 1e-4);
    // sample 0 masks camera 2: changing its pixels changes nothing; camera 0 does
    assert!(!inp.image_masks[0][2]);
    let s = cfg.siglip.image_size;
    let mut img = inp
        .images
        .to_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .unwrap();
    let per_cam = 3 * s * s;
    for x in &mut img[2 * per_cam..3 * per_cam] {
        *x = -*x;
    }
    let masked = Pi05Inputs {
        images: Tensor::from_data(TensorData::new(img.clone(), inp.images.dims()), &d),
        ..inp.clone()
    };
    assert!(
        max_abs_diff(&base, &v(&masked)) < 1e-6,
        "a masked camera changed the output"
    );
    for x in &mut img[0..per_cam] {
        *x = -*x;
    }
    let changed = Pi05Inputs {
        images: Tensor::from_data(TensorData::new(img, inp.images.dims()), &d),
        ..inp.clone()
    };
    assert!(max_abs_diff(&base, &v(&changed)) > 1e-4);
}

#[test]
fn prefix_text_is_bidirectional() {
    // The last valid text token influences the first image token's hidden state.
    let (cfg, m) = tiny_model();
    let d = dev();
    let inp = synthetic_inputs(&cfg, 1, 9, &d).unwrap();
    let last = inp.token_masks[0].iter().rposition(|&x| x).unwrap();
    let other = with_tokens(&inp, |ids| {
        ids[last] = if ids[last] == 42 { 43 } else { 42 }
    });
    let h = |inp: &Pi05Inputs| {
        vec3(
            m.prefix_pass(&m.embed_prefix(inp).unwrap(), true)
                .prefix_hidden
                .remove(0),
        )
    };
    let (a, b) = (h(&inp), h(&other));
    let w = cfg.gemma.width;
    assert!(max_abs_diff(&a[..w], &b[..w]) > 1e-5);
}

#[test]
fn cached_sampler_equals_uncached() {
    let (cfg, m) = tiny_model();
    let d = dev();
    let inp = synthetic_inputs(&cfg, 2, 21, &d).unwrap();
    let noise = sample_noise(
        &mut rng(5),
        [2, cfg.action_horizon, cfg.expert.action_dim],
        &d,
    );
    let a = vec3(sample_actions(&m, &inp, noise.clone(), 10).unwrap());
    let b = vec3(sample_actions_uncached(&m, &inp, noise.clone(), 10).unwrap());
    let diff = max_abs_diff(&a, &b);
    assert!(diff < 1e-5, "cached vs uncached: {diff}");
    assert!(
        max_abs_diff(&a, &vec3(noise)) > 1e-2,
        "sampling did not move the actions"
    );
    // one step: denoise_step == forward_full velocity
    let prefix = m.embed_prefix(&inp).unwrap();
    let cache = m.fill_cache(&prefix);
    let x = sample_noise(
        &mut rng(9),
        [2, cfg.action_horizon, cfg.expert.action_dim],
        &d,
    );
    let v1 = vec3(m.denoise_step(&cache, x.clone(), &[0.4, 0.6]).unwrap());
    let v2 = vec3(m.forward_full(&prefix, x, &[0.4, 0.6], false).unwrap().0);
    assert!(max_abs_diff(&v1, &v2) < 1e-5);
}

#[test]
fn euler_schedule_is_ten_steps_from_one() {
    let t = euler_times(10);
    assert_eq!(t.len(), 10);
    assert_eq!(t[0], 1.0);
    assert!((t[9] - 0.1).abs() < 1e-5);
}

#[test]
fn bad_inputs_are_errors_not_panics() {
    let (cfg, m) = tiny_model();
    let d = dev();
    let mut inp = synthetic_inputs(&cfg, 1, 1, &d).unwrap();
    inp.image_masks = vec![vec![true]];
    assert!(m.embed_prefix(&inp).is_err());
    let inp = synthetic_inputs(&cfg, 1, 1, &d).unwrap();
    let p = m.embed_prefix(&inp).unwrap();
    let wrong = Tensor::<3>::zeros([1, cfg.action_horizon + 1, cfg.expert.action_dim], &d);
    assert!(m.forward_full(&p, wrong, &[0.5], false).is_err());
    let bad = with_tokens(&inp, |ids| ids[0] = cfg.gemma.vocab as i64 + 5);
    let err = m.embed_prefix(&bad).unwrap_err().to_string();
    assert!(err.contains("vocab"), "{err}");
    let mut w = Weights::random(&cfg.specs(), 0);
    w.map.remove("action_in_proj.weight");
    let e = Pi05::from_weights(&cfg, &mut w, &d)
        .unwrap_err()
        .to_string();
    assert!(e.contains("action_in_proj.weight"), "{e}");
}

#[test]
fn full_size_parameter_table() {
    let cfg = Pi05Config::pi05_base();
    let specs = cfg.specs();
    let shape = |k: &str| {
        specs
            .iter()
            .find(|s| s.key == k)
            .unwrap_or_else(|| panic!("no {k}"))
            .shape
            .clone()
    };
    let v = "paligemma_with_expert.paligemma.model.vision_tower.vision_model";
    let g = "paligemma_with_expert.paligemma.model.language_model";
    let e = "paligemma_with_expert.gemma_expert.model";
    assert_eq!(
        shape(&format!("{v}.embeddings.patch_embedding.weight")),
        [1152, 3, 14, 14]
    );
    assert_eq!(
        shape(&format!("{v}.embeddings.position_embedding.weight")),
        [256, 1152]
    );
    assert_eq!(
        shape(&format!("{v}.encoder.layers.26.mlp.fc1.weight")),
        [4304, 1152]
    );
    assert_eq!(
        shape("paligemma_with_expert.paligemma.model.multi_modal_projector.linear.weight"),
        [2048, 1152]
    );
    assert_eq!(shape(&format!("{g}.embed_tokens.weight")), [257152, 2048]);
    assert_eq!(
        shape(&format!("{g}.layers.17.self_attn.q_proj.weight")),
        [2048, 2048]
    );
    assert_eq!(
        shape(&format!("{g}.layers.0.self_attn.k_proj.weight")),
        [256, 2048]
    );
    assert_eq!(
        shape(&format!("{g}.layers.0.mlp.gate_proj.weight")),
        [16384, 2048]
    );
    assert_eq!(
        shape(&format!("{e}.layers.0.self_attn.q_proj.weight")),
        [2048, 1024]
    );
    assert_eq!(
        shape(&format!("{e}.layers.0.self_attn.o_proj.weight")),
        [1024, 2048]
    );
    assert_eq!(
        shape(&format!("{e}.layers.17.input_layernorm.dense.weight")),
        [3072, 1024]
    );
    assert_eq!(shape(&format!("{e}.norm.dense.bias")), [3072]);
    assert_eq!(shape("action_in_proj.weight"), [1024, 32]);
    assert_eq!(shape("action_out_proj.weight"), [32, 1024]);
    assert_eq!(shape("time_mlp_out.weight"), [1024, 1024]);
    // Parameter count by hand from the spec's numbers (§2-§4).
    let lin = |i: usize, o: usize, b: bool| i * o + if b { o } else { 0 };
    let sig = 1152 * 3 * 14 * 14
        + 1152
        + 256 * 1152
        + 27 * (4 * 1152
            + 4 * lin(1152, 1152, true)
            + lin(1152, 4304, true)
            + lin(4304, 1152, true))
        + 2 * 1152
        + lin(1152, 2048, true);
    let gem = 257152 * 2048
        + 18 * (2048 * 2048 * 2 + 2 * 256 * 2048 + 3 * 2048 * 16384 + 2 * 2048)
        + 2048;
    let exp = 18 * (1024 * 2048 * 2 + 2 * 256 * 1024 + 3 * 1024 * 4096 + 2 * lin(1024, 3072, true))
        + lin(1024, 3072, true)
        + lin(32, 1024, true)
        + lin(1024, 32, true)
        + 2 * lin(1024, 1024, true);
    assert_eq!(cfg.num_params(), sig + gem + exp);
    // SigLIP ~0.41 B, Gemma 2B ~2.51 B, expert ~0.43 B (spec §12 notes)
    assert!((sig as f64 / 1e9 - 0.41).abs() < 0.01, "{sig}");
    assert!((gem as f64 / 1e9 - 2.51).abs() < 0.01, "{gem}");
    assert!((exp as f64 / 1e9 - 0.43).abs() < 0.015, "{exp}");
}

#[test]
fn skipping_fully_masked_cameras_is_exact() {
    let (cfg, m) = tiny_model();
    let d = dev();
    let mut inp = synthetic_inputs(&cfg, 2, 41, &d).unwrap();
    for row in &mut inp.image_masks {
        row[1] = false; // camera 1 missing in every sample
    }
    let full = m.embed_prefix_with(&inp, false).unwrap();
    let skip = m.embed_prefix_with(&inp, true).unwrap();
    // the skipped camera's tokens are zero, the others are identical
    let t = cfg.siglip.tokens();
    let w = cfg.gemma.width;
    let (vf, vs) = (vec3(full.vision.clone()), vec3(skip.vision.clone()));
    for b in 0..2 {
        for cam in 0..cfg.num_cameras {
            let r = (b * cfg.num_cameras + cam) * t * w..(b * cfg.num_cameras + cam + 1) * t * w;
            if cam == 1 {
                assert!(vs[r.clone()].iter().all(|&x| x == 0.0));
                assert!(vf[r].iter().any(|&x| x != 0.0));
            } else {
                assert!(max_abs_diff(&vf[r.clone()], &vs[r]) < 1e-6);
            }
        }
    }
    let x = sample_noise(
        &mut rng(17),
        [2, cfg.action_horizon, cfg.expert.action_dim],
        &d,
    );
    let v_full = vec3(
        m.forward_full(&full, x.clone(), &[0.3, 0.6], false)
            .unwrap()
            .0,
    );
    let v_skip = vec3(
        m.denoise_step(&m.fill_cache(&skip), x, &[0.3, 0.6])
            .unwrap(),
    );
    assert!(max_abs_diff(&v_full, &v_skip) < 1e-5);
}
