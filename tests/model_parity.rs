//! Numerical parity of the tiny config against two independent references: the float64 numpy
//! model (tools/pi05_reference.py -> reference.safetensors) and lerobot 0.6.1's PyTorch pi0.5
//! (tools/pi05_torch_parity.py -> reference_torch.safetensors). The checkpoint, inputs and
//! reference outputs are committed under tests/fixtures/pi05_tiny; regenerate with
//!   cargo test --test model_parity -- --ignored make_parity_fixture
//!   python tools/pi05_reference.py --config configs/pi05_tiny.json \
//!     --ckpt tests/fixtures/pi05_tiny/ckpt_f32.safetensors \
//!     --inputs tests/fixtures/pi05_tiny/inputs.safetensors \
//!     --out tests/fixtures/pi05_tiny/reference.safetensors
//! and the same arguments to tools/pi05_torch_parity.py with --out .../reference_torch.safetensors
//! (Python 3.12 with tools/parity-requirements.txt).
//! Other sizes (not committed): PI05_PARITY_PRESET=mid PI05_PARITY_DIR=/tmp/pi05_mid with
//! `make_parity_fixture`, a script with the config written there, then `compare_parity_dir`
//! (PI05_PARITY_REF picks the reference file, default reference.safetensors).

use std::path::{Path, PathBuf};

use burn::tensor::Device;
use rand::SeedableRng;
use unimem::model::checkpoint::{load_pi05, save_pi05, KeyLayout, LoadOptions, StoreDtype};
use unimem::model::flow::sample_noise;
use unimem::model::infer::infer_map;
use unimem::model::pi05::{synthetic_inputs, Pi05, Pi05Config};
use unimem::util::tensor_io::{read_tensors, write_tensors, HostTensor, TensorMap};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).to_path_buf()
}

fn tiny_dir() -> PathBuf {
    root().join("tests/fixtures/pi05_tiny")
}

fn env_target() -> (String, PathBuf) {
    let preset = std::env::var("PI05_PARITY_PRESET").unwrap_or_else(|_| "tiny".into());
    let dir = std::env::var("PI05_PARITY_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|_| tiny_dir());
    (preset, dir)
}

#[test]
#[ignore = "writes the parity fixture; run by hand, then run tools/pi05_reference.py"]
fn make_parity_fixture() {
    let d = Device::flex();
    let (preset, dir) = env_target();
    let cfg = Pi05Config::load(&preset).unwrap();
    std::fs::create_dir_all(&dir).unwrap();
    let cfg_path = if dir == tiny_dir() {
        root().join("configs/pi05_tiny.json")
    } else {
        dir.join("config.json")
    };
    std::fs::write(cfg_path, serde_json::to_string_pretty(&cfg).unwrap()).unwrap();
    if dir == tiny_dir() {
        for p in ["pi05_base", "pi05_libero", "mid"] {
            let c = Pi05Config::preset(p).unwrap();
            let name = if p == "mid" {
                "pi05_mid".to_string()
            } else {
                p.to_string()
            };
            std::fs::write(
                root().join(format!("configs/{name}.json")),
                serde_json::to_string_pretty(&c).unwrap(),
            )
            .unwrap();
        }
    }
    let m = Pi05::random(&cfg, 2026, &d).unwrap();
    save_pi05(
        &m,
        &dir.join("ckpt_f32.safetensors"),
        KeyLayout::Openpi,
        StoreDtype::F32,
    )
    .unwrap();
    let inp = synthetic_inputs(&cfg, 2, 31, &d).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(99);
    let shape = [2, cfg.action_horizon, cfg.expert.action_dim];
    let noise = sample_noise(&mut rng, shape, &d);
    let actions = sample_noise(&mut rng, shape, &d).mul_scalar(0.5);
    let f = |t: burn::tensor::Tensor<3>| t.into_data().try_to_vec::<f32>().unwrap();
    let mut map = TensorMap::new();
    map.insert(
        "images".into(),
        HostTensor::f32(
            inp.images.dims().to_vec(),
            inp.images.to_data().try_to_vec::<f32>().unwrap(),
        ),
    );
    let b2u = |v: &Vec<Vec<bool>>| {
        v.iter()
            .flat_map(|r| r.iter().map(|&x| x as u8))
            .collect::<Vec<u8>>()
    };
    map.insert(
        "image_masks".into(),
        HostTensor::u8(vec![2, cfg.num_cameras], b2u(&inp.image_masks)),
    );
    map.insert(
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
    map.insert(
        "token_masks".into(),
        HostTensor::u8(vec![2, cfg.max_token_len], b2u(&inp.token_masks)),
    );
    map.insert("noise".into(), HostTensor::f32(shape.to_vec(), f(noise)));
    map.insert(
        "actions".into(),
        HostTensor::f32(shape.to_vec(), f(actions)),
    );
    map.insert("t".into(), HostTensor::f32(vec![2], vec![0.35, 0.9]));
    write_tensors(&dir.join("inputs.safetensors"), &map).unwrap();
}

/// `(name, max |rust - ref|, max(1, max |ref|))` for every tensor of `dir/reference`.
/// `UNIMEM_TEST_DEVICE` (default `cpu`): e.g. `tch` in a `--features tch` build.
fn test_device() -> Device {
    unimem::model::device::parse(
        &std::env::var("UNIMEM_TEST_DEVICE").unwrap_or_else(|_| "cpu".into()),
    )
    .unwrap()
}

fn compare(cfg: &Pi05Config, dir: &Path, reference: &str) -> Vec<(String, f32, f32)> {
    let d = test_device();
    let (m, _) = load_pi05(
        &dir.join("ckpt_f32.safetensors"),
        cfg,
        &d,
        &LoadOptions::default(),
    )
    .unwrap();
    let inputs = read_tensors(&dir.join("inputs.safetensors")).unwrap();
    let got = infer_map(&m, &inputs, "inputs.safetensors", true, &d).unwrap();
    let want = read_tensors(&dir.join(reference)).unwrap();
    let mut out = Vec::new();
    for (name, w) in &want {
        let g = got
            .get(name)
            .unwrap_or_else(|| panic!("rust output lacks `{name}`"));
        assert_eq!(g.shape, w.shape, "{name} shape");
        let (gv, wv) = (g.to_f32(), w.to_f32());
        let scale = wv.iter().fold(0f32, |a, x| a.max(x.abs())).max(1.0);
        let err = gv
            .iter()
            .zip(&wv)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        eprintln!("{reference} {name}: max|diff| {err:.2e} (max|ref| {scale:.2})");
        out.push((name.clone(), err, scale));
    }
    for k in ["actions", "v_t", "loss", "vision", "prefix_out"] {
        assert!(want.contains_key(k), "reference lacks {k}");
    }
    assert!(want.contains_key(&format!("prefix_hidden_{}", cfg.gemma.depth - 1)));
    out
}

#[test]
fn config_files_equal_presets() {
    for (file, preset) in [
        ("pi05_tiny", "tiny"),
        ("pi05_base", "pi05_base"),
        ("pi05_libero", "pi05_libero"),
        ("pi05_mid", "mid"),
    ] {
        let path = root().join(format!("configs/{file}.json"));
        let cfg = Pi05Config::load(path.to_str().unwrap()).unwrap();
        assert_eq!(
            cfg,
            Pi05Config::preset(preset).unwrap(),
            "{file}.json drifted from the `{preset}` preset"
        );
    }
    assert!(Pi05Config::load("no_such_preset_or_file").is_err());
}

/// Every tensor of `dir/reference` within 1e-4 x max(1, max |ref|).
fn assert_matches(cfg: &Pi05Config, dir: &Path, reference: &str) {
    for (name, err, scale) in compare(cfg, dir, reference) {
        assert!(
            err <= 1e-4 * scale,
            "{reference} {name}: max abs diff {err} > 1e-4 x {scale}"
        );
    }
}

fn tiny_cfg() -> Pi05Config {
    let cfg = Pi05Config::load(root().join("configs/pi05_tiny.json").to_str().unwrap()).unwrap();
    assert_eq!(
        cfg,
        Pi05Config::tiny(),
        "configs/pi05_tiny.json drifted from Pi05Config::tiny()"
    );
    cfg
}

#[test]
fn tiny_matches_numpy_reference() {
    assert_matches(&tiny_cfg(), &tiny_dir(), "reference.safetensors");
}

/// lerobot 0.6.1's PyTorch pi0.5 (tools/pi05_torch_parity.py) on the same checkpoint and inputs.
#[test]
fn tiny_matches_torch_reference() {
    assert_matches(&tiny_cfg(), &tiny_dir(), "reference_torch.safetensors");
}

#[test]
#[ignore = "needs a fixture made with PI05_PARITY_PRESET/PI05_PARITY_DIR and a reference script"]
fn compare_parity_dir() {
    let (preset, dir) = env_target();
    let reference =
        std::env::var("PI05_PARITY_REF").unwrap_or_else(|_| "reference.safetensors".into());
    assert_matches(&Pi05Config::load(&preset).unwrap(), &dir, &reference);
}

#[test]
fn run_infer_writes_named_outputs() {
    let out = std::env::temp_dir().join(format!("unimem_infer_{}.safetensors", std::process::id()));
    unimem::model::infer::run_infer(
        &tiny_dir().join("ckpt_f32.safetensors"),
        root().join("configs/pi05_tiny.json").to_str().unwrap(),
        &tiny_dir().join("inputs.safetensors"),
        &out,
        true,
        &Device::flex(),
    )
    .unwrap();
    let got = read_tensors(&out).unwrap();
    let want = read_tensors(&tiny_dir().join("reference.safetensors")).unwrap();
    for k in want.keys() {
        assert!(got.contains_key(k), "run_infer output lacks {k}");
    }
    assert_eq!(got["actions"].shape, want["actions"].shape);
    // a missing input tensor is an error naming it
    let mut inputs = read_tensors(&tiny_dir().join("inputs.safetensors")).unwrap();
    inputs.remove("token_masks");
    let bad = std::env::temp_dir().join(format!(
        "unimem_infer_bad_{}.safetensors",
        std::process::id()
    ));
    write_tensors(&bad, &inputs).unwrap();
    let e = unimem::model::infer::run_infer(
        &tiny_dir().join("ckpt_f32.safetensors"),
        "tiny",
        &bad,
        &out,
        false,
        &Device::flex(),
    )
    .unwrap_err();
    assert!(format!("{e:#}").contains("token_masks"), "{e:#}");
}
