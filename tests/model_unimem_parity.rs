//! UniMem parity against the numpy reference (tools/unimem_reference.py) at the tiny config:
//! keyframe video encoder (both PE/attention variants), event head, joint loss. Fixture in
//! tests/fixtures/unimem_tiny (checkpoint shared with pi05_tiny); regenerate with
//!   cargo test --test model_unimem_parity -- --ignored make_unimem_fixture
//!   python tools/unimem_reference.py --config configs/pi05_tiny.json \
//!     --ckpt tests/fixtures/pi05_tiny/ckpt_f32.safetensors --dir tests/fixtures/unimem_tiny

use std::path::{Path, PathBuf};

use burn::tensor::{Device, Tensor, TensorData};
use rand::{Rng, SeedableRng};
use unimem::model::checkpoint::{load_pi05, read_weights, LoadOptions};
use unimem::model::event_head::{EventHead, EventHeadConfig, EventLossConfig};
use unimem::model::flow::sample_noise;
use unimem::model::infer::inputs_from_map;
use unimem::model::pi05::{synthetic_inputs, Pi05Config};
use unimem::model::unimem::joint_loss;
use unimem::model::video::{video_prefix, VideoConfig};
use unimem::model::weights::Weights;
use unimem::util::tensor_io::{read_tensors, write_tensors, HostTensor, TensorMap};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).to_path_buf()
}
fn dir() -> PathBuf {
    root().join("tests/fixtures/unimem_tiny")
}

fn video_cfgs() -> (VideoConfig, VideoConfig) {
    // tiny SigLIP has 2 layers: both get a temporal block
    (
        VideoConfig {
            temporal_layers: vec![0, 1],
            ..VideoConfig::unimem(2)
        },
        VideoConfig {
            temporal_layers: vec![0, 1],
            ..VideoConfig::reference(2)
        },
    )
}

fn head_cfg() -> EventHeadConfig {
    EventHeadConfig {
        hidden: 24,
        ..EventHeadConfig::reference(64, 5)
    }
}

#[test]
#[ignore = "writes the fixture; then run tools/unimem_reference.py"]
fn make_unimem_fixture() {
    let d = Device::flex();
    let cfg = Pi05Config::tiny();
    std::fs::create_dir_all(dir()).unwrap();
    let (u, r) = video_cfgs();
    let lc = EventLossConfig::default();
    let json = serde_json::json!({"unimem": u, "reference": r, "head": head_cfg(), "loss": lc});
    std::fs::write(
        dir().join("video.json"),
        serde_json::to_string_pretty(&json).unwrap(),
    )
    .unwrap();
    let head = EventHead::random(&head_cfg(), 41, &d).unwrap();
    let mut w = Weights::default();
    head.export(&mut w).unwrap();
    let mut map = TensorMap::new();
    for (k, (s, v)) in w.map {
        map.insert(k, HostTensor::f32(s, v));
    }
    write_tensors(&dir().join("head.safetensors"), &map).unwrap();
    let inp = synthetic_inputs(&cfg, 2, 31, &d).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let fshape = [2usize, cfg.num_cameras, 3, 3, 28, 28];
    let frames: Vec<f32> = (0..fshape.iter().product::<usize>())
        .map(|_| rng.random_range(-1.0f32..1.0))
        .collect();
    let shape = [2, cfg.action_horizon, cfg.expert.action_dim];
    let noise = sample_noise(&mut rng, shape, &d);
    let actions = sample_noise(&mut rng, shape, &d).mul_scalar(0.5);
    let f = |t: Tensor<3>| t.into_data().try_to_vec::<f32>().unwrap();
    let b2u = |v: &Vec<Vec<bool>>| {
        v.iter()
            .flat_map(|r| r.iter().map(|&x| x as u8))
            .collect::<Vec<u8>>()
    };
    let mut m = TensorMap::new();
    m.insert(
        "frames".into(),
        HostTensor::f32(fshape.to_vec(), frames.clone()),
    );
    // current frames double as `images` so the single-frame input reader accepts the file
    let cur: Vec<f32> = (0..2 * cfg.num_cameras)
        .flat_map(|bc| frames[(bc * 3 + 2) * 3 * 784..(bc * 3 + 3) * 3 * 784].to_vec())
        .collect();
    m.insert(
        "images".into(),
        HostTensor::f32(vec![2, cfg.num_cameras, 3, 28, 28], cur),
    );
    m.insert(
        "image_masks".into(),
        HostTensor::u8(vec![2, cfg.num_cameras], b2u(&inp.image_masks)),
    );
    m.insert(
        "tokens".into(),
        HostTensor::i64(
            inp.tokens.dims().to_vec(),
            inp.tokens
                .to_data()
                .convert::<i64>()
                .try_to_vec::<i64>()
                .unwrap(),
        ),
    );
    m.insert(
        "token_masks".into(),
        HostTensor::u8(vec![2, cfg.max_token_len], b2u(&inp.token_masks)),
    );
    m.insert("noise".into(), HostTensor::f32(shape.to_vec(), f(noise)));
    m.insert(
        "actions".into(),
        HostTensor::f32(shape.to_vec(), f(actions)),
    );
    m.insert("t".into(), HostTensor::f32(vec![2], vec![0.35, 0.9]));
    m.insert("labels".into(), HostTensor::i64(vec![2], vec![3, -1]));
    write_tensors(&dir().join("inputs.safetensors"), &m).unwrap();
}

fn check(name: &str, got: Vec<f32>, want: &HostTensor) {
    let w = want.to_f32();
    assert_eq!(got.len(), w.len(), "{name} size");
    let scale = w.iter().fold(0f32, |a, x| a.max(x.abs())).max(1.0);
    let err = got
        .iter()
        .zip(&w)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    eprintln!("{name}: max|diff| {err:.2e} (max|ref| {scale:.2})");
    assert!(err <= 1e-4 * scale, "{name}: {err} > 1e-4 x {scale}");
}

fn host<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .unwrap()
}

#[test]
fn tiny_unimem_matches_numpy_reference() {
    let d = Device::flex();
    let cfg = Pi05Config::tiny();
    let (m, _) = load_pi05(
        &root().join("tests/fixtures/pi05_tiny/ckpt_f32.safetensors"),
        &cfg,
        &d,
        &LoadOptions::default(),
    )
    .unwrap();
    let (mut hw, _) = read_weights(
        &dir().join("head.safetensors"),
        &head_cfg().spec_list(),
        &LoadOptions::default(),
    )
    .unwrap();
    let head = EventHead::from_weights(&head_cfg(), &mut hw, &d).unwrap();
    let inputs = read_tensors(&dir().join("inputs.safetensors")).unwrap();
    let want = read_tensors(&dir().join("reference.safetensors")).unwrap();
    let inp = inputs_from_map(&inputs, "inputs.safetensors", &d).unwrap();
    let fr = &inputs["frames"];
    let s = fr.shape.clone();
    let frames = Tensor::<6>::from_data(
        TensorData::new(fr.to_f32(), [s[0], s[1], s[2], s[3], s[4], s[5]]),
        &d,
    );
    let (u, r) = video_cfgs();
    let pr = video_prefix(&m, &r, frames.clone(), &inp).unwrap();
    check(
        "vision_reference",
        host(pr.vision),
        &want["vision_reference"],
    );
    let pu = video_prefix(&m, &u, frames, &inp).unwrap();
    check(
        "vision_unimem",
        host(pu.vision.clone()),
        &want["vision_unimem"],
    );
    let t3 = |k: &str| {
        let h = &inputs[k];
        Tensor::<3>::from_data(
            TensorData::new(h.to_f32(), [h.shape[0], h.shape[1], h.shape[2]]),
            &d,
        )
    };
    let t = inputs["t"].to_f32();
    let labels = inputs["labels"].to_i64();
    let out = joint_loss::<rand_chacha::ChaCha8Rng>(
        &m,
        &head,
        &pu,
        t3("actions"),
        t3("noise"),
        &t,
        &labels,
        &EventLossConfig::default(),
        None,
    )
    .unwrap();
    check("v_t", host(out.v_t), &want["v_t"]);
    check("logits", host(out.logits.clone()), &want["logits"]);
    check(
        "probs",
        host(burn::tensor::activation::softmax(out.logits, 1)),
        &want["probs"],
    );
    check("flow_loss", host(out.flow), &want["flow_loss"]);
    check("event_loss", host(out.event), &want["event_loss"]);
    check("total_loss", host(out.total), &want["total_loss"]);
}
