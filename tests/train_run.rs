//! `unimem train` / `unimem export` end to end on the labeled data-samples: the loss falls, the
//! event head beats a constant answer, resume is bit-identical, export -> load -> inference gives
//! the checkpoint's actions, and corrupted checkpoints and bundles are refused.

mod common;
mod samples_support;

use std::path::{Path, PathBuf};

use burn::tensor::{Device, Tensor, TensorData};
use rand::SeedableRng;
use unimem::policy::Bundle;
use unimem::train::checkpoint;
use unimem::train::run::{self, from_checkpoint};
use unimem::train::{export, Resolved, TrainConfig, TrainOptions};

/// configs/tiny-cpu.yaml on a labeled copy of the xArm sample, into `run_dir`, with edits.
fn tiny(run_dir: &Path, edit: impl FnOnce(&mut serde_norway::Value)) -> Resolved {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let text = std::fs::read_to_string(root.join("configs/tiny-cpu.yaml")).unwrap();
    let mut v: serde_norway::Value = serde_norway::from_str(&text).unwrap();
    v["run_dir"] = run_dir.display().to_string().into();
    v["datasets"][0]["path"] = samples_support::xarm().display().to_string().into();
    v["model"]["tokenizer"] = common::fixtures()
        .join("tokenizers/sentencepiece-bpe-32k.tokenizer.json")
        .display()
        .to_string()
        .into();
    edit(&mut v);
    let text = serde_norway::to_string(&v).unwrap();
    let path = run_dir.with_extension("yaml");
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::write(&path, &text).unwrap();
    TrainConfig::parse(&text, &path).unwrap()
}

fn set(v: &mut serde_norway::Value, keys: &[&str], x: impl Into<serde_norway::Value>) {
    let mut cur = v;
    for k in &keys[..keys.len() - 1] {
        cur = &mut cur[*k];
    }
    cur[keys[keys.len() - 1]] = x.into();
}

fn quiet() -> TrainOptions {
    TrainOptions {
        quiet: true,
        ..Default::default()
    }
}

fn train_lines(run: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|v| v["kind"] == "train")
        .collect()
}

#[test]
fn tiny_cpu_learns_and_the_event_head_beats_a_constant_answer() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let res = tiny(&run_dir, |v| {
        set(v, &["steps"], 300);
        set(v, &["optim", "decay_steps"], 300);
        set(v, &["eval", "interval"], 0);
    });
    let s = unimem::train::train(res, &quiet()).unwrap();
    assert_eq!(s.step, 300);
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let (first, last) = (mean(&s.first_losses), mean(&s.last_losses));
    // measured: ~2.3 -> ~0.4 (5-7x) at 300-600 steps; require 3x
    assert!(first / last > 3.0, "loss fell only {first:.4} -> {last:.4}");
    let train = s
        .evals
        .iter()
        .find(|e| e.split == "train")
        .expect("train-episode eval");
    assert!(
        train.balanced_accuracy > 2.0 * train.majority_balanced_accuracy,
        "balanced accuracy {:.3} vs constant answer {:.3}",
        train.balanced_accuracy,
        train.majority_balanced_accuracy
    );
    let held = s
        .evals
        .iter()
        .find(|e| e.split == "held_out")
        .expect("held-out eval");
    assert!(held.frames > 0 && held.confusion.len() == 6);
    // observability: metrics lines, eval file, curves
    let lines = train_lines(&run_dir);
    assert_eq!(lines.len(), 300);
    assert!(lines
        .iter()
        .all(|l| l["loss"].as_f64().unwrap().is_finite() && l["lr"].as_f64().unwrap() > 0.0));
    assert!(run_dir.join("eval/step_00000300.json").is_file());
    let png = std::fs::read(run_dir.join("curves.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    // pruning keeps the newest 2 (intervals 200 in the config: 200 and 300)
    let kept: Vec<u64> = checkpoint::list(&run_dir)
        .unwrap()
        .into_iter()
        .map(|(s, _)| s)
        .collect();
    assert_eq!(kept, vec![200, 300]);
}

#[test]
fn resume_is_bit_identical() {
    let dir = tempfile::tempdir().unwrap();
    let edit = |v: &mut serde_norway::Value| {
        set(v, &["steps"], 12);
        set(v, &["checkpoint", "interval"], 5);
        set(v, &["checkpoint", "keep"], 0);
        set(v, &["eval", "interval"], 0);
        set(v, &["eval", "train_episodes"], 0);
        set(v, &["grad_accum"], 2);
        set(v, &["batch_size"], 4);
    };
    let a = dir.path().join("a");
    unimem::train::train(tiny(&a, edit), &quiet()).unwrap();
    let b = dir.path().join("b");
    let res_b = tiny(&b, edit);
    let stopped = unimem::train::train(
        res_b.clone(),
        &TrainOptions {
            stop_after: Some(7),
            quiet: true,
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(stopped.step, 7);
    // a torn line from the interruption is dropped on resume
    std::fs::OpenOptions::new()
        .append(true)
        .open(b.join("metrics.jsonl"))
        .and_then(|mut f| std::io::Write::write_all(&mut f, b"{\"kind\": \"tr"))
        .unwrap();
    let resumed = unimem::train::train(
        res_b,
        &TrainOptions {
            resume: Some(b.clone()),
            quiet: true,
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(resumed.step, 12);
    let (la, lb) = (train_lines(&a), train_lines(&b));
    assert_eq!(la.len(), 12);
    assert_eq!(lb.len(), 12);
    for (x, y) in la.iter().zip(&lb) {
        for k in [
            "step",
            "loss",
            "flow",
            "event",
            "event_acc",
            "grad_norm",
            "lr",
        ] {
            assert_eq!(x[k], y[k], "metric {k} differs at step {}", x["step"]);
        }
    }
    let wa = std::fs::read(a.join("checkpoints/step_00000012/trainable.safetensors")).unwrap();
    let wb = std::fs::read(b.join("checkpoints/step_00000012/trainable.safetensors")).unwrap();
    assert!(wa == wb, "final trainable weights differ");
    let oa = std::fs::read(a.join("checkpoints/step_00000012/optimizer.safetensors")).unwrap();
    let ob = std::fs::read(b.join("checkpoints/step_00000012/optimizer.safetensors")).unwrap();
    assert!(oa == ob, "final optimizer states differ");
    // a run folder with checkpoints is not silently restarted
    let again = unimem::train::train(tiny(&a, edit), &quiet())
        .unwrap_err()
        .to_string();
    assert!(again.contains("--resume"), "{again}");
    // resuming with an edited config is refused
    let edited = tiny(&b, |v| {
        edit(v);
        set(v, &["seed"], 5);
    });
    let e = unimem::train::train(
        edited,
        &TrainOptions {
            resume: Some(b.clone()),
            steps: Some(20),
            quiet: true,
            ..Default::default()
        },
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("differs"), "{e}");
}

#[test]
fn export_load_infer_matches_the_checkpoint_and_corruption_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let res = tiny(&run_dir, |v| {
        set(v, &["steps"], 4);
        set(v, &["eval", "interval"], 0);
        set(v, &["eval", "train_episodes"], 0);
        set(
            v,
            &["eval", "holdout_episodes"],
            serde_norway::Value::Sequence(vec![]),
        );
    });
    unimem::train::train(res, &quiet()).unwrap();
    let ck = checkpoint::resolve(&run_dir).unwrap();
    let bundle_dir = dir.path().join("bundle");
    export(&run_dir, &bundle_dir, false).unwrap();
    let cpu = Device::flex();
    let bundle = Bundle::load(&bundle_dir, &cpu).unwrap();
    assert_eq!(bundle.policy.events.len(), 5);
    assert_eq!(bundle.policy.num_frames, 4);
    assert_eq!(bundle.policy.event_threshold, 0.8);
    assert_eq!(bundle.manifest.step, 4);

    // the same batch through the checkpoint (adapters unmerged) and the bundle (merged)
    use burn::module::Module;
    let s = from_checkpoint(&ck, &run::train_device(false)).unwrap();
    let batch = s.mix.batch(0).unwrap();
    let prep_ck = unimem::train::data::prepare(&s.pre, &batch).unwrap();
    let prep_b = unimem::train::data::prepare(&bundle.pre, &batch).unwrap();
    assert_eq!(prep_ck.inputs.tokens, prep_b.inputs.tokens);
    assert_eq!(prep_ck.inputs.frames, prep_b.inputs.frames);
    let b = batch.len();
    let shape = [
        b,
        bundle.model.pi05.action_horizon,
        bundle.model.pi05.expert.action_dim,
    ];
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let noise: Vec<f32> = (0..shape.iter().product::<usize>())
        .map(|_| rand::Rng::random_range(&mut rng, -1.0f32..1.0))
        .collect();
    let run_one = |net: &unimem::policy::Net| {
        let n = Tensor::<3>::from_data(TensorData::new(noise.clone(), shape), &cpu);
        let (a, p) = net.infer(&prep_b.inputs, n, &cpu).unwrap();
        (
            a.into_data()
                .convert::<f32>()
                .try_into_vec::<f32>()
                .unwrap(),
            p.into_data()
                .convert::<f32>()
                .try_into_vec::<f32>()
                .unwrap(),
        )
    };
    let (a_ck, p_ck) = run_one(&s.net.valid());
    let (a_b, p_b) = run_one(&bundle.net);
    let diff = |x: &[f32], y: &[f32]| {
        x.iter()
            .zip(y)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max)
    };
    // merging W + (α/r)AB changes the float summation order only
    assert!(
        diff(&a_ck, &a_b) < 1e-4,
        "actions differ by {}",
        diff(&a_ck, &a_b)
    );
    assert!(
        diff(&p_ck, &p_b) < 1e-5,
        "event probabilities differ by {}",
        diff(&p_ck, &p_b)
    );

    // a truncated checkpoint file
    let bad_ck = dir.path().join("bad_ck");
    common::copy_tree(&ck, &bad_ck);
    let f = bad_ck.join("trainable.safetensors");
    let bytes = std::fs::read(&f).unwrap();
    std::fs::write(&f, &bytes[..bytes.len() / 2]).unwrap();
    let e = format!("{:#}", checkpoint::load(&bad_ck).err().unwrap());
    assert!(
        e.contains("trainable.safetensors") && e.contains("truncated"),
        "{e}"
    );
    // a flipped byte (same size): the hash catches it
    let mut flipped = bytes.clone();
    let k = flipped.len() - 3;
    flipped[k] ^= 0x40;
    std::fs::write(&f, &flipped).unwrap();
    let e = format!("{:#}", checkpoint::load(&bad_ck).err().unwrap());
    assert!(e.contains("SHA-256"), "{e}");

    // an edited bundle file and a truncated bundle
    let bad_b = dir.path().join("bad_bundle");
    common::copy_tree(&bundle_dir, &bad_b);
    let pol = bad_b.join("policy.json");
    let text = std::fs::read_to_string(&pol)
        .unwrap()
        .replace("\"event_threshold\": 0.8", "\"event_threshold\": 0.5");
    std::fs::write(&pol, text).unwrap();
    let e = format!("{:#}", Bundle::load(&bad_b, &cpu).err().unwrap());
    assert!(e.contains("policy.json") && e.contains("SHA-256"), "{e}");
    let bad_w = dir.path().join("bad_weights");
    common::copy_tree(&bundle_dir, &bad_w);
    let w = bad_w.join("model.safetensors");
    let wb = std::fs::read(&w).unwrap();
    std::fs::write(&w, &wb[..wb.len() - 100]).unwrap();
    let e = format!("{:#}", Bundle::load(&bad_w, &cpu).err().unwrap());
    assert!(
        e.contains("model.safetensors") && e.contains("truncated"),
        "{e}"
    );
    // export refuses to overwrite without --overwrite
    assert!(export(&run_dir, &bundle_dir, false).is_err());
}

#[test]
fn config_errors_name_the_file_and_key() {
    let dir = tempfile::tempdir().unwrap();
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let text = std::fs::read_to_string(root.join("configs/tiny-cpu.yaml")).unwrap();
    let p = dir.path().join("bad.yaml");
    let e = TrainConfig::parse(&text.replace("grad_accum: 1", "grad_acum: 1"), &p)
        .unwrap_err()
        .to_string();
    assert!(e.contains("bad.yaml") && e.contains("grad_acum"), "{e}");
    let e = TrainConfig::parse(
        &text.replace("image_size: [28, 28]", "image_size: [32, 32]"),
        &p,
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("image_size") && e.contains("28x28"), "{e}");
    let e = TrainConfig::parse(&text.replace("decay_steps: 600", "decay_steps: 5"), &p)
        .unwrap_err()
        .to_string();
    assert!(e.contains("decay_steps"), "{e}");
    let e = TrainConfig::parse(
        &text.replace("task: TapScoopPour\n", "task: NoSuchTask\n"),
        &p,
    )
    .unwrap_err();
    assert!(format!("{e:#}").contains("NoSuchTask"), "{e:#}");
}

#[test]
fn every_shipped_training_config_parses() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let tok = common::fixtures().join("tokenizers/sentencepiece-bpe-32k.tokenizer.json");
    let mut files: Vec<PathBuf> = std::fs::read_dir(root.join("configs"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    files.extend(
        std::fs::read_dir(root.join("configs/ablations"))
            .unwrap()
            .map(|e| e.unwrap().path()),
    );
    let mut n = 0;
    for f in files
        .iter()
        .filter(|p| p.extension().is_some_and(|e| e == "yaml"))
        // the sim table's own configs (`unimem sim table`) are parsed by its tests
        .filter(|p| {
            !p.file_name()
                .is_some_and(|n| n.to_string_lossy().starts_with("sim-table"))
        })
    {
        // PaliGemma's tokenizer.json is not shipped: parse with the fixture in its place
        let text = std::fs::read_to_string(f).unwrap().replace(
            "assets/paligemma/tokenizer.json",
            &tok.display().to_string(),
        );
        let r = TrainConfig::parse(&text, f).unwrap_or_else(|e| panic!("{}: {e:#}", f.display()));
        assert!(r.cfg.steps > 0);
        n += 1;
    }
    assert_eq!(
        n,
        6 + 9 + 5,
        "tiny-cpu, tiny-cpu-updown, mid-cpu, gpu-bench, full-lora-cpu, sim-small, nine pi05-lora configs, five ablation arms"
    );
}

#[test]
fn data_parallel_workers_give_the_single_device_steps() {
    // two CPU workers, each taking one of the two micro-batches of every step, must reproduce one
    // device accumulating both, bit for bit (gradients merge in micro-batch order)
    let dir = tempfile::tempdir().unwrap();
    let edit = |v: &mut serde_norway::Value| {
        set(v, &["steps"], 6);
        set(v, &["grad_accum"], 2);
        set(v, &["batch_size"], 4);
        set(v, &["checkpoint", "interval"], 0);
        set(v, &["eval", "interval"], 0);
        set(v, &["eval", "train_episodes"], 0);
    };
    let one = dir.path().join("one");
    unimem::train::train(tiny(&one, edit), &quiet()).unwrap();
    let two = dir.path().join("two");
    let opts = TrainOptions {
        device: Some("cpu,cpu".into()),
        quiet: true,
        ..Default::default()
    };
    let s2 = unimem::train::train(tiny(&two, edit), &opts).unwrap();
    assert_eq!(s2.workers, 2);
    let (a, b) = (train_lines(&one), train_lines(&two));
    assert_eq!(a.len(), 6);
    for (x, y) in a.iter().zip(&b) {
        for k in ["loss", "flow", "event", "grad_norm"] {
            assert_eq!(x[k], y[k], "{k} at step {}", x["step"]);
        }
    }
    let wa = std::fs::read(one.join("checkpoints/step_00000006/trainable.safetensors")).unwrap();
    let wb = std::fs::read(two.join("checkpoints/step_00000006/trainable.safetensors")).unwrap();
    assert!(
        wa == wb,
        "data-parallel weights differ from the single-device run"
    );
    let e = unimem::train::train(
        tiny(&dir.path().join("bad"), edit),
        &TrainOptions {
            device: Some("cpu,tpu".into()),
            quiet: true,
            ..Default::default()
        },
    )
    .unwrap_err();
    assert!(e.to_string().contains("tpu"), "{e}");
}

/// Gradient checkpointing over several steps: the optimizer's updated weights keep the device's
/// checkpointing strategy (they once came back with the default one, and the second step's
/// forward panicked on the mix), and the losses are those of the run without it.
#[test]
fn gradient_checkpointing_trains_past_the_first_step() {
    let dir = tempfile::tempdir().unwrap();
    let run = |name: &str, ck: bool| {
        let res = tiny(&dir.path().join(name), |v| {
            set(v, &["steps"], 3);
            set(v, &["gradient_checkpointing"], ck);
            set(v, &["checkpoint", "interval"], 0);
            set(v, &["eval", "interval"], 0);
            set(v, &["eval", "train_episodes"], 0);
        });
        unimem::train::train(res, &quiet()).unwrap();
        train_lines(&dir.path().join(name))
    };
    let (plain, ck) = (run("plain", false), run("ck", true));
    assert_eq!(ck.len(), 3);
    for (a, b) in plain.iter().zip(&ck) {
        let (x, y) = (a["loss"].as_f64().unwrap(), b["loss"].as_f64().unwrap());
        assert!(
            (x - y).abs() <= 1e-5 * x.abs().max(1.0),
            "step {}: {x} vs {y}",
            a["step"]
        );
    }
}
