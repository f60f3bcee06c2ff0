//! Checkpoint round trips in the openpi and lerobot key layouts (F32 and BF16) and readable
//! key-mapping errors. Files are real safetensors written to a temp dir.

use std::path::PathBuf;

use burn::tensor::Device;
use unimem::model::checkpoint::{
    load_pi05, read_weights_from_bytes, save_pi05, save_weights, weights_to_bytes, KeyLayout,
    LoadOptions, StoreDtype,
};
use unimem::model::flow::{sample_actions, sample_noise};
use unimem::model::pi05::{synthetic_inputs, Pi05, Pi05Config};
use unimem::model::weights::Weights;

const EMBED: &str = "paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight";
const LM_HEAD: &str = "paligemma_with_expert.paligemma.lm_head.weight";

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("unimem_model_ckpt_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn actions(m: &Pi05, cfg: &Pi05Config) -> Vec<f32> {
    use rand::SeedableRng;
    let d = Device::flex();
    let inp = synthetic_inputs(cfg, 2, 77, &d).unwrap();
    let noise = sample_noise(
        &mut rand_chacha::ChaCha8Rng::seed_from_u64(1),
        [2, cfg.action_horizon, cfg.expert.action_dim],
        &d,
    );
    sample_actions(m, &inp, noise, 3)
        .unwrap()
        .into_data()
        .try_to_vec::<f32>()
        .unwrap()
}

#[test]
fn f32_round_trip_both_layouts_is_identical() {
    let cfg = Pi05Config::tiny();
    let d = Device::flex();
    let m = Pi05::random(&cfg, 4, &d).unwrap();
    let want = actions(&m, &cfg);
    for (layout, name) in [
        (KeyLayout::Openpi, "openpi.safetensors"),
        (KeyLayout::Lerobot, "lerobot.safetensors"),
    ] {
        let p = tmp(name);
        save_pi05(&m, &p, layout, StoreDtype::F32).unwrap();
        let (m2, rep) = load_pi05(&p, &cfg, &d, &LoadOptions::default()).unwrap();
        assert_eq!(rep.layout, Some(layout), "layout detection");
        assert_eq!(rep.loaded, cfg.specs().len());
        assert_eq!(actions(&m2, &cfg), want, "{layout:?} outputs differ");
        // load -> save -> load: identical weights
        let p2 = tmp(&format!("again_{name}"));
        save_pi05(&m2, &p2, layout, StoreDtype::F32).unwrap();
        assert_eq!(
            std::fs::read(&p).unwrap(),
            std::fs::read(&p2).unwrap(),
            "re-saved file differs"
        );
    }
    // lerobot keys really carry the prefix
    let bytes = std::fs::read(tmp("lerobot.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    assert!(st.names().iter().all(|k| k.starts_with("model.")));
}

#[test]
fn bf16_round_trip_equals_bf16_rounded_weights() {
    let cfg = Pi05Config::tiny();
    let d = Device::flex();
    let m = Pi05::random(&cfg, 5, &d).unwrap();
    let p = tmp("bf16.safetensors");
    save_pi05(&m, &p, KeyLayout::Openpi, StoreDtype::BF16).unwrap();
    let bytes = std::fs::read(&p).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    assert!(st
        .tensors()
        .iter()
        .all(|(_, v)| v.dtype() == safetensors::Dtype::BF16));
    let (m2, _) = load_pi05(&p, &cfg, &d, &LoadOptions::default()).unwrap();
    // reference: the same weights rounded to bf16 on the host
    let mut w = m.export().unwrap();
    for (_, data) in w.map.values_mut() {
        for x in data.iter_mut() {
            *x = half::bf16::from_f32(*x).to_f32();
        }
    }
    let m3 = Pi05::from_weights(&cfg, &mut w, &d).unwrap();
    assert_eq!(actions(&m2, &cfg), actions(&m3, &cfg));
    // bf16 -> f32 -> reload is lossless
    let p2 = tmp("bf16_then_f32.safetensors");
    save_pi05(&m2, &p2, KeyLayout::Openpi, StoreDtype::F32).unwrap();
    let (m4, _) = load_pi05(&p2, &cfg, &d, &LoadOptions::default()).unwrap();
    assert_eq!(actions(&m4, &cfg), actions(&m2, &cfg));
    // and it really is lossy vs the f32 original (the test can tell the two apart)
    assert_ne!(actions(&m, &cfg), actions(&m2, &cfg));
}

fn tiny_weights() -> (Pi05Config, Weights) {
    let cfg = Pi05Config::tiny();
    let w = Weights::random(&cfg.specs(), 9);
    (cfg, w)
}

fn load_err(w: &Weights, layout: KeyLayout, opts: &LoadOptions) -> String {
    let cfg = Pi05Config::tiny();
    let bytes = weights_to_bytes(w, layout, StoreDtype::F32, None).unwrap();
    match read_weights_from_bytes(&bytes, "test.safetensors", &cfg.specs(), opts) {
        Ok(_) => panic!("load should fail"),
        Err(e) => format!("{e:#}"),
    }
}

#[test]
fn missing_mis_shaped_and_unexpected_keys_are_named() {
    let (_, mut w) = tiny_weights();
    let k_missing = "paligemma_with_expert.gemma_expert.model.layers.1.mlp.up_proj.weight";
    let k_shape = "paligemma_with_expert.paligemma.model.vision_tower.vision_model.encoder.layers.0.mlp.fc1.weight";
    w.map.remove(k_missing);
    let (s, d) = w.map.get(k_shape).unwrap().clone();
    w.insert(k_shape, vec![s[1], s[0]], d); // transposed
    w.insert(
        "paligemma_with_expert.event_head.fc.weight",
        vec![2, 2],
        vec![0.0; 4],
    );
    let e = load_err(&w, KeyLayout::Openpi, &LoadOptions::default());
    assert!(e.contains(&format!("missing key: {k_missing}")), "{e}");
    assert!(e.contains(k_shape) && e.contains("shape mismatch"), "{e}");
    assert!(
        e.contains("unexpected key: paligemma_with_expert.event_head.fc.weight"),
        "{e}"
    );
    // lerobot layout names the stored (prefixed) key
    let e = load_err(&w, KeyLayout::Lerobot, &LoadOptions::default());
    assert!(
        e.contains(&format!("missing key: model.{k_missing}")),
        "{e}"
    );
}

#[test]
fn allow_lists_cover_new_parts() {
    let (cfg, mut w) = tiny_weights();
    let k_missing = "action_out_proj.bias";
    w.map.remove(k_missing);
    w.insert(
        "paligemma_with_expert.event_head.fc.weight",
        vec![2, 2],
        vec![0.0; 4],
    );
    let bytes = weights_to_bytes(&w, KeyLayout::Openpi, StoreDtype::F32, None).unwrap();
    let opts = LoadOptions {
        allow_missing: vec!["action_out_proj.*".into()],
        allow_unexpected: vec!["paligemma_with_expert.event_head.*".into()],
        ..Default::default()
    };
    let (mut got, rep) = read_weights_from_bytes(&bytes, "t", &cfg.specs(), &opts).unwrap();
    assert_eq!(rep.allowed_missing, vec![k_missing.to_string()]);
    assert_eq!(
        rep.allowed_unexpected,
        vec!["paligemma_with_expert.event_head.fc.weight".to_string()]
    );
    assert!(Pi05::from_weights(&cfg, &mut got, &Device::flex()).is_ok());
}

#[test]
fn tied_embedding_under_lm_head_and_unused_expert_head() {
    let (cfg, mut w) = tiny_weights();
    let (s, d) = w.map.remove(EMBED).unwrap();
    w.insert(LM_HEAD, s.clone(), d.clone());
    w.insert(
        "paligemma_with_expert.gemma_expert.lm_head.weight",
        vec![cfg.gemma.vocab, cfg.expert.width],
        vec![0.5; cfg.gemma.vocab * cfg.expert.width],
    );
    let p = tmp("tied.safetensors");
    save_weights(&p, &w, KeyLayout::Lerobot, StoreDtype::BF16).unwrap();
    let (m, rep) = load_pi05(&p, &cfg, &Device::flex(), &LoadOptions::default()).unwrap();
    assert_eq!(rep.aliased.len(), 1, "{:?}", rep.aliased);
    assert_eq!(
        rep.ignored,
        vec!["model.paligemma_with_expert.gemma_expert.lm_head.weight".to_string()]
    );
    let got = m.export().unwrap().map.remove(EMBED).unwrap().1;
    let want: Vec<f32> = d
        .iter()
        .map(|x| half::bf16::from_f32(*x).to_f32())
        .collect();
    assert_eq!(got, want);
}

#[test]
fn garbage_file_is_an_error() {
    let cfg = Pi05Config::tiny();
    let p = tmp("garbage.safetensors");
    std::fs::write(&p, b"not a safetensors file").unwrap();
    let e = load_pi05(&p, &cfg, &Device::flex(), &LoadOptions::default())
        .err()
        .unwrap();
    assert!(format!("{e:#}").contains("garbage.safetensors"));
    let e = load_pi05(
        &tmp("absent.safetensors"),
        &cfg,
        &Device::flex(),
        &LoadOptions::default(),
    )
    .err()
    .unwrap();
    assert!(format!("{e:#}").contains("absent.safetensors"));
}

#[test]
fn bf16_compute_is_close_to_f32_and_really_bf16() {
    use burn::tensor::{DType, FloatDType};
    let cfg = Pi05Config::tiny();
    let d = Device::flex();
    let m = Pi05::random(&cfg, 6, &d).unwrap();
    let p = tmp("for_bf16_compute.safetensors");
    save_pi05(&m, &p, KeyLayout::Openpi, StoreDtype::F32).unwrap();
    let opts = LoadOptions {
        compute: Some(FloatDType::BF16),
        ..Default::default()
    };
    let (mb, _) = load_pi05(&p, &cfg, &d, &opts).unwrap();
    assert_eq!(mb.compute_dtype(), DType::BF16);
    assert_eq!(mb.gemma.embed.val().dtype(), DType::BF16);
    assert_eq!(
        mb.gemma.norm.weight.val().dtype(),
        DType::F32,
        "norms stay f32"
    );
    let (a32, a16) = (actions(&m, &cfg), actions(&mb, &cfg));
    let diff = a32
        .iter()
        .zip(&a16)
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max);
    let scale = a32.iter().fold(0f32, |a, x| a.max(x.abs()));
    assert!(
        diff > 0.0,
        "bf16 compute gave bit-identical outputs: not active?"
    );
    assert!(
        diff < 0.05 * scale.max(1.0),
        "bf16 vs f32 actions differ by {diff} (scale {scale})"
    );
    eprintln!("bf16 vs f32 actions: max |diff| {diff:.3e}, max |a| {scale:.2}");
    // the exported weights of a bf16 model are its bf16 values, readable as f32
    let w = mb.export().unwrap();
    assert_eq!(w.map.len(), cfg.specs().len());
}
