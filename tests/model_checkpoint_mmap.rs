//! Memory-mapped checkpoints in their stored dtype: a bf16 file stays bf16 in memory (zero-copy
//! views of the map) and runs in f32, giving the outputs of the same values loaded as f32; the
//! streamed random checkpoint writer gives `Pi05::random`'s weights.

use std::path::PathBuf;

use burn::tensor::{AllocationProperty, DType, Device, Tensor};
use rand::SeedableRng;
use unimem::model::checkpoint::{
    load_pi05, read_weights, save_pi05, write_random_checkpoint_in, KeyLayout, LoadOptions,
    StoreDtype,
};
use unimem::model::flow::{sample_actions, sample_noise};
use unimem::model::pi05::{synthetic_inputs, Pi05, Pi05Config};

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("unimem_model_mmap_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn host(t: Tensor<3>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_to_vec::<f32>().unwrap()
}

/// Sampled actions (KV-cached, 3 steps) and the uncached velocity at t = 0.7.
fn outputs(m: &Pi05, cfg: &Pi05Config) -> (Vec<f32>, Vec<f32>) {
    let d = Device::flex();
    let inp = synthetic_inputs(cfg, 2, 77, &d).unwrap();
    let noise = sample_noise(
        &mut rand_chacha::ChaCha8Rng::seed_from_u64(1),
        [2, cfg.action_horizon, cfg.expert.action_dim],
        &d,
    );
    let a = sample_actions(m, &inp, noise.clone(), 3).unwrap();
    let prefix = m.embed_prefix(&inp).unwrap();
    let (v, _) = m.forward_full(&prefix, noise, &[0.7, 0.7], false).unwrap();
    (host(a), host(v))
}

fn max_rel_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    let scale = a.iter().fold(1f32, |m, x| m.max(x.abs()));
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max)
        / scale
}

fn check_bf16_kept_and_equal_to_f32(cfg: &Pi05Config, seed: u64, name: &str) {
    let d = Device::flex();
    let m = Pi05::random(cfg, seed, &d).unwrap();
    let p16 = tmp(&format!("{name}_bf16.safetensors"));
    save_pi05(&m, &p16, KeyLayout::Lerobot, StoreDtype::BF16).unwrap();
    let (mb, rep) = load_pi05(&p16, cfg, &d, &LoadOptions::default()).unwrap();
    assert_eq!(rep.loaded, cfg.specs().len());
    // the big tensors stay bf16 in memory; the model computes in f32
    assert_eq!(mb.gemma.embed.val().dtype(), DType::BF16, "embedding");
    for l in &mb.gemma.layers {
        assert_eq!(l.block.q.weight.val().dtype(), DType::BF16);
        assert_eq!(l.block.down.weight.val().dtype(), DType::BF16);
        assert_eq!(l.block.q.compute, Some(DType::F32));
    }
    for l in &mb.expert.layers {
        assert_eq!(l.block.gate.weight.val().dtype(), DType::BF16);
        assert_eq!(l.pre_attn.dense.weight.val().dtype(), DType::BF16);
    }
    for l in &mb.siglip.layers {
        assert_eq!(l.fc1.weight.val().dtype(), DType::BF16);
    }
    assert_eq!(mb.siglip.proj.weight.val().dtype(), DType::BF16);
    assert_eq!(mb.expert.action_out.weight.val().dtype(), DType::BF16);
    assert_eq!(mb.compute_dtype(), DType::F32);
    // small parameters become f32 (norms, biases, patch and position embedding)
    assert_eq!(mb.gemma.norm.weight.val().dtype(), DType::F32);
    assert_eq!(
        mb.expert.action_out.bias.as_ref().unwrap().val().dtype(),
        DType::F32
    );
    assert_eq!(mb.siglip.pos.val().dtype(), DType::F32);

    // the same bf16 values, loaded as an f32 checkpoint (the pre-mmap path: all f32)
    let p32 = tmp(&format!("{name}_bf16_values_f32.safetensors"));
    save_pi05(&mb, &p32, KeyLayout::Openpi, StoreDtype::F32).unwrap();
    let (mf, _) = load_pi05(&p32, cfg, &d, &LoadOptions::default()).unwrap();
    assert_eq!(mf.gemma.embed.val().dtype(), DType::F32);
    assert_eq!(mf.gemma.layers[0].block.q.compute, None);
    // both models hold the same values
    let (wb, wf) = (mb.export().unwrap(), mf.export().unwrap());
    assert_eq!(wb.map, wf.map, "{name}: exported weights differ");

    let (ab, vb) = outputs(&mb, cfg);
    let (af, vf) = outputs(&mf, cfg);
    let (da, dv) = (max_rel_diff(&af, &ab), max_rel_diff(&vf, &vb));
    eprintln!("{name}: bf16-stored vs f32-stored, same values: actions {da:.2e}, v_t {dv:.2e}");
    // Only the compute path differs (the weight is upcast per call); on flex the upcast copy
    // has the f32 load's layout, so the outputs are bit-identical (0 here); a bf16 rounding of
    // the activations would be ~4e-3.
    assert!(da < 1e-4, "{name}: actions differ by {da} (relative)");
    assert!(dv < 1e-4, "{name}: v_t differs by {dv} (relative)");
    // and the bf16 model really differs from the f32 original (the check can tell them apart)
    assert_ne!(
        outputs(&m, cfg).0,
        ab,
        "{name}: bf16 rounding had no effect?"
    );
}

#[test]
fn bf16_checkpoint_stays_bf16_and_matches_its_f32_load_tiny() {
    check_bf16_kept_and_equal_to_f32(&Pi05Config::tiny(), 11, "tiny");
}

#[test]
fn bf16_checkpoint_stays_bf16_and_matches_its_f32_load_mid() {
    check_bf16_kept_and_equal_to_f32(&Pi05Config::mid(), 12, "mid");
}

#[test]
fn checkpoint_tensors_are_views_of_the_mapped_file() {
    let cfg = Pi05Config::tiny();
    let d = Device::flex();
    let m = Pi05::random(&cfg, 3, &d).unwrap();
    for (dtype, name) in [(StoreDtype::F32, "f32"), (StoreDtype::BF16, "bf16")] {
        let p = tmp(&format!("views_{name}.safetensors"));
        save_pi05(&m, &p, KeyLayout::Openpi, dtype).unwrap();
        let (w, _) = read_weights(&p, &cfg.specs(), &LoadOptions::default()).unwrap();
        assert!(w.map.is_empty(), "nothing converted to f32 host vectors");
        assert_eq!(w.stored.len(), cfg.specs().len());
        let want = match dtype {
            StoreDtype::F32 => DType::F32,
            StoreDtype::BF16 => DType::BF16,
        };
        for (k, t) in &w.stored {
            assert_eq!(t.dtype(), want, "{k}");
            assert_eq!(
                t.bytes().property(),
                AllocationProperty::File,
                "{k}: copied"
            );
        }
        // the map outlives the file handle and the weights outlive the map's other users
        let (m2, _) = load_pi05(&p, &cfg, &d, &LoadOptions::default()).unwrap();
        assert_eq!(outputs(&m2, &cfg).1.len(), 2 * cfg.action_horizon * 8);
    }
}

#[test]
fn streamed_random_checkpoint_is_the_random_init() {
    let cfg = Pi05Config::tiny();
    let d = Device::flex();
    let seed = 21;
    let m = Pi05::random(&cfg, seed, &d).unwrap();
    let want = m.export().unwrap();
    // f32, small pieces (tensors cut across several pieces and groups)
    let p = tmp("random_f32.safetensors");
    let n = write_random_checkpoint_in(
        &p,
        &cfg.specs(),
        seed,
        KeyLayout::Openpi,
        StoreDtype::F32,
        7,
    )
    .unwrap();
    assert_eq!(n, std::fs::metadata(&p).unwrap().len());
    let (m2, rep) = load_pi05(&p, &cfg, &d, &LoadOptions::default()).unwrap();
    assert_eq!(rep.layout, Some(KeyLayout::Openpi));
    assert_eq!(m2.export().unwrap().map, want.map, "f32 values differ");
    // bf16 in lerobot's layout: the random init rounded to bf16, byte-identical to save_pi05's
    // tensors
    let p = tmp("random_bf16.safetensors");
    write_random_checkpoint_in(
        &p,
        &cfg.specs(),
        seed,
        KeyLayout::Lerobot,
        StoreDtype::BF16,
        5,
    )
    .unwrap();
    let ref_path = tmp("random_bf16_ref.safetensors");
    save_pi05(&m, &ref_path, KeyLayout::Lerobot, StoreDtype::BF16).unwrap();
    let (a, b) = (
        std::fs::read(&p).unwrap(),
        std::fs::read(&ref_path).unwrap(),
    );
    let (sa, sb) = (
        safetensors::SafeTensors::deserialize(&a).unwrap(),
        safetensors::SafeTensors::deserialize(&b).unwrap(),
    );
    assert_eq!(sa.len(), sb.len());
    for (k, v) in sb.tensors() {
        let got = sa.tensor(&k).unwrap();
        assert!(k.starts_with("model."), "{k}");
        assert_eq!(got.dtype(), safetensors::Dtype::BF16);
        assert_eq!(got.shape(), v.shape(), "{k}");
        assert_eq!(got.data(), v.data(), "{k}: values differ");
    }
    let (m3, rep) = load_pi05(&p, &cfg, &d, &LoadOptions::default()).unwrap();
    assert_eq!(rep.layout, Some(KeyLayout::Lerobot));
    assert_eq!(m3.gemma.embed.val().dtype(), DType::BF16);
}

#[test]
fn infer_on_a_streamed_bf16_checkpoint_reports_stages_and_held_weights() {
    use unimem::model::checkpoint::write_random_checkpoint;
    use unimem::model::infer::{run_infer_with, synthetic_input_map};
    use unimem::util::tensor_io::{read_tensors, write_tensors};
    let cfg = Pi05Config::tiny();
    let ck = tmp("infer_bf16.safetensors");
    write_random_checkpoint(&ck, &cfg.specs(), 5, KeyLayout::Lerobot, StoreDtype::BF16).unwrap();
    let inputs = tmp("infer_inputs.safetensors");
    let map = synthetic_input_map(&cfg, 1, 5).unwrap();
    assert_eq!(map["images"].shape, vec![1, 3, 3, 28, 28]);
    assert_eq!(map["image_masks"].to_i64(), vec![1, 1, 1]);
    write_tensors(&inputs, &map).unwrap();
    let out = tmp("infer_out.safetensors");
    let r = run_infer_with(
        &ck,
        "tiny",
        &inputs,
        &out,
        false,
        &Device::flex(),
        &LoadOptions::default(),
    )
    .unwrap();
    let names: Vec<&str> = r.stages.iter().map(|s| s.name).collect();
    assert_eq!(names, ["load", "actions", "v_t"]);
    assert_eq!(r.held.len(), 1, "{:?}", r.held);
    let (dtype, n, bytes, mapped) = &r.held[0];
    assert_eq!((dtype.as_str(), *n), ("BF16", cfg.specs().len()));
    assert_eq!(*bytes, 2 * cfg.num_params() as u64);
    assert_eq!(mapped, bytes, "every tensor is a view of the map");
    let got = read_tensors(&out).unwrap();
    assert_eq!(got["actions"].shape, vec![1, 4, 8]);
    assert!(got["actions"].to_f32().iter().all(|x| x.is_finite()));
}

/// A safetensors file of `w`'s tensors (openpi keys) in `dtype`. With `odd`, written by hand
/// with a 1-byte U8 tensor first, so that every later tensor sits at an odd offset (safetensors'
/// own writer orders tensors by alignment and never does that).
fn write_as(w: &unimem::model::weights::Weights, dtype: safetensors::Dtype, odd: bool) -> Vec<u8> {
    let (name, conv): (&str, fn(f32) -> Vec<u8>) = match dtype {
        safetensors::Dtype::F64 => ("F64", |x| (x as f64).to_le_bytes().to_vec()),
        safetensors::Dtype::F16 => ("F16", |x| half::f16::from_f32(x).to_le_bytes().to_vec()),
        safetensors::Dtype::BF16 => ("BF16", |x| half::bf16::from_f32(x).to_le_bytes().to_vec()),
        _ => unreachable!(),
    };
    let mut header = serde_json::Map::new();
    let mut data = Vec::new();
    if odd {
        header.insert(
            "!pad".into(),
            serde_json::json!({"dtype": "U8", "shape": [1], "data_offsets": [0, 1]}),
        );
        data.push(7u8);
    }
    for (k, (shape, v)) in &w.map {
        let at = data.len();
        data.extend(v.iter().flat_map(|x| conv(*x)));
        header.insert(
            k.clone(),
            serde_json::json!({"dtype": name, "shape": shape, "data_offsets": [at, data.len()]}),
        );
    }
    let mut text = serde_json::to_string(&header).unwrap();
    while !text.len().is_multiple_of(8) {
        text.push(' ');
    }
    let mut out = (text.len() as u64).to_le_bytes().to_vec();
    out.extend(text.as_bytes());
    out.extend(data);
    out
}

#[test]
fn f16_f64_and_unaligned_tensors_load() {
    use unimem::model::checkpoint::read_weights_from_bytes;
    use unimem::model::weights::Weights;
    let cfg = Pi05Config::tiny();
    let d = Device::flex();
    let w = Weights::random(&cfg.specs(), 8);
    let reference = |round: fn(f32) -> f32| {
        let mut r = w.clone();
        for (_, v) in r.map.values_mut() {
            v.iter_mut().for_each(|x| *x = round(*x));
        }
        Pi05::from_weights(&cfg, &mut r, &d).unwrap()
    };
    // F64 becomes f32 (the f32 values exactly)
    let bytes = write_as(&w, safetensors::Dtype::F64, false);
    let (mut got, _) =
        read_weights_from_bytes(&bytes, "f64", &cfg.specs(), &LoadOptions::default()).unwrap();
    assert!(got.stored.values().all(|t| t.dtype() == DType::F32));
    let m = Pi05::from_weights(&cfg, &mut got, &d).unwrap();
    assert_eq!(outputs(&m, &cfg), outputs(&reference(|x| x), &cfg));
    // F16 stays f16 and computes in f32: the f16-rounded values' outputs
    let bytes = write_as(&w, safetensors::Dtype::F16, false);
    let (mut got, _) =
        read_weights_from_bytes(&bytes, "f16", &cfg.specs(), &LoadOptions::default()).unwrap();
    let m = Pi05::from_weights(&cfg, &mut got, &d).unwrap();
    assert_eq!(m.gemma.layers[0].block.up.weight.val().dtype(), DType::F16);
    let want = outputs(&reference(|x| half::f16::from_f32(x).to_f32()), &cfg);
    assert_eq!(outputs(&m, &cfg), want);
    // bf16 tensors at odd offsets of a mapped file are copied, not viewed, and still load
    let bytes = write_as(&w, safetensors::Dtype::BF16, true);
    let p = tmp("odd_offsets.safetensors");
    std::fs::write(&p, &bytes).unwrap();
    let opts = LoadOptions {
        allow_unexpected: vec!["!pad".into()],
        ..Default::default()
    };
    let (got, rep) = read_weights(&p, &cfg.specs(), &opts).unwrap();
    assert_eq!(rep.allowed_unexpected, vec!["!pad".to_string()]);
    let copied = got
        .stored
        .values()
        .filter(|t| t.bytes().property() != AllocationProperty::File)
        .count();
    assert!(
        copied > 0,
        "no tensor sat at an odd offset: the test checks nothing"
    );
    let (m, _) = load_pi05(&p, &cfg, &d, &opts).unwrap();
    let want = outputs(&reference(|x| half::bf16::from_f32(x).to_f32()), &cfg);
    assert_eq!(outputs(&m, &cfg), want);
}

#[test]
fn hold_rounds_an_f32_file_to_bf16_or_widens_a_bf16_one() {
    use burn::tensor::FloatDType;
    let cfg = Pi05Config::tiny();
    let d = Device::flex();
    let m = Pi05::random(&cfg, 14, &d).unwrap();
    let (p32, p16) = (tmp("hold_f32.safetensors"), tmp("hold_bf16.safetensors"));
    save_pi05(&m, &p32, KeyLayout::Openpi, StoreDtype::F32).unwrap();
    save_pi05(&m, &p16, KeyLayout::Openpi, StoreDtype::BF16).unwrap();
    let (from16, _) = load_pi05(&p16, &cfg, &d, &LoadOptions::default()).unwrap();
    let want = outputs(&from16, &cfg);
    // f32 file held as bf16: the bf16 file's model, bit for bit
    let hold16 = LoadOptions {
        hold: Some(FloatDType::BF16),
        ..Default::default()
    };
    let (mh, _) = load_pi05(&p32, &cfg, &d, &hold16).unwrap();
    assert_eq!(mh.gemma.embed.val().dtype(), DType::BF16);
    assert_eq!(
        mh.gemma.layers[1].block.gate.weight.val().dtype(),
        DType::BF16
    );
    assert_eq!(mh.gemma.layers[1].block.gate.compute, Some(DType::F32));
    assert_eq!(mh.gemma.norm.weight.val().dtype(), DType::F32);
    // only linear weights and the token embedding are rounded (the small rest stays f32)
    use unimem::model::weights::ParamKind;
    let mut r = m.export().unwrap();
    for s in cfg.specs() {
        if s.kind == ParamKind::LinearWeight || s.key.ends_with("embed_tokens.weight") {
            let v = &mut r.map.get_mut(&s.key).unwrap().1;
            v.iter_mut()
                .for_each(|x| *x = half::bf16::from_f32(*x).to_f32());
        }
    }
    let got = mh.export().unwrap().map;
    let differ: Vec<&String> = r.map.keys().filter(|k| got[*k] != r.map[*k]).collect();
    assert!(differ.is_empty(), "held values differ: {differ:?}");
    let rounded = Pi05::from_weights(&cfg, &mut r, &d).unwrap();
    assert_eq!(outputs(&mh, &cfg), outputs(&rounded, &cfg));
    assert_ne!(outputs(&mh, &cfg), outputs(&m, &cfg));
    // bf16 file widened to f32 (what training loads): f32 weights, same outputs
    let hold32 = LoadOptions {
        hold: Some(FloatDType::F32),
        ..Default::default()
    };
    let (mw, _) = load_pi05(&p16, &cfg, &d, &hold32).unwrap();
    assert_eq!(mw.gemma.embed.val().dtype(), DType::F32);
    assert_eq!(mw.gemma.layers[0].block.q.weight.val().dtype(), DType::F32);
    assert_eq!(mw.gemma.layers[0].block.q.compute, None);
    assert_eq!(outputs(&mw, &cfg), want);
    // the training net on a bf16 base: f32 weights, so the LoRA factors are f32 too
    let head = unimem::model::event_head::EventHeadConfig::reference(cfg.gemma.width, 3);
    let lora = unimem::model::lora::LoraConfig::default();
    let net =
        unimem::policy::Net::build(&cfg, Some(&p16), 0, Some(&lora), &head, 0, None, &d).unwrap();
    let q = &net.pi05.gemma.layers[0].block.q.weight;
    assert_eq!(q.val().dtype(), DType::F32);
    let a = q.adapter().expect("q has an adapter");
    assert_eq!(a.a.val().dtype(), DType::F32);
}
