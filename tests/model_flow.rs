//! Flow matching: time sampling, loss definition, and a few Adam steps on the tiny config;
//! LoRA on the expert's q/v trains the adapters only.

use std::collections::{BTreeMap, BTreeSet};

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::{Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use unimem::model::flow::{flow_loss, flow_loss_sampled, sample_noise};
use unimem::model::flow_time::{sample_beta, FlowConfig};
use unimem::model::lora::{apply_lora, count_adapters, LoraConfig, LoraPart};
use unimem::model::pi05::{synthetic_inputs, Pi05, Pi05Config};
use unimem::train::config::OptimConfig;
use unimem::train::optim::{AdamW, GradAccum};

fn scalar(t: Tensor<1>) -> f32 {
    t.into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .unwrap()[0]
}

#[test]
fn time_distribution_is_scaled_beta_1_5_1() {
    let cfg = FlowConfig::default();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let t = cfg.sample_time(&mut rng, 40_000);
    assert!(t.iter().all(|&x| (0.001..=1.0).contains(&x)));
    let mean = t.iter().map(|&x| x as f64).sum::<f64>() / t.len() as f64;
    // E[Beta(1.5, 1)] = 0.6 -> 0.6 * 0.999 + 0.001
    assert!((mean - (0.6 * 0.999 + 0.001)).abs() < 0.005, "mean {mean}");
    // P(X <= 0.5) = 0.5^1.5 for Beta(a, 1)
    let below = t
        .iter()
        .filter(|&&x| ((x as f64) - 0.001) / 0.999 <= 0.5)
        .count() as f64
        / t.len() as f64;
    assert!((below - 0.5f64.powf(1.5)).abs() < 0.01, "cdf(0.5) {below}");
    // a second shape: Beta(2, 3) has mean 0.4
    let m: f64 = (0..20_000)
        .map(|_| sample_beta(&mut rng, 2.0, 3.0))
        .sum::<f64>()
        / 20_000.0;
    assert!((m - 0.4).abs() < 0.01, "{m}");
    // determinism
    let a = cfg.sample_time(&mut ChaCha8Rng::seed_from_u64(5), 8);
    let b = cfg.sample_time(&mut ChaCha8Rng::seed_from_u64(5), 8);
    assert_eq!(a, b);
}

#[test]
fn loss_is_mse_against_noise_minus_actions() {
    let d = Device::flex();
    let cfg = Pi05Config::tiny();
    let m = Pi05::random(&cfg, 1, &d).unwrap();
    let inp = synthetic_inputs(&cfg, 2, 2, &d).unwrap();
    let shape = [2, cfg.action_horizon, cfg.expert.action_dim];
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let a = sample_noise(&mut rng, shape, &d);
    let n = sample_noise(&mut rng, shape, &d);
    let t = [0.25f32, 0.75];
    let out = flow_loss(&m, &inp, a.clone(), n.clone(), &t).unwrap();
    // x_t = t·noise + (1−t)·a, checked on host
    let (av, nv, xv) = (
        a.to_data().try_to_vec::<f32>().unwrap(),
        n.to_data().try_to_vec::<f32>().unwrap(),
        out.x_t.to_data().try_to_vec::<f32>().unwrap(),
    );
    let per = cfg.action_horizon * cfg.expert.action_dim;
    for i in 0..av.len() {
        let tt = t[i / per];
        assert!((xv[i] - (tt * nv[i] + (1.0 - tt) * av[i])).abs() < 1e-6);
    }
    let vv = out.v_t.to_data().try_to_vec::<f32>().unwrap();
    let mse: f64 = (0..av.len())
        .map(|i| ((vv[i] - (nv[i] - av[i])) as f64).powi(2))
        .sum::<f64>()
        / av.len() as f64;
    assert!((scalar(out.loss) as f64 - mse).abs() < 1e-5 * mse.max(1.0));
}

#[test]
fn loss_decreases_with_adam() {
    let d = Device::flex().autodiff();
    let cfg = Pi05Config::tiny();
    let mut model = Pi05::random(&cfg, 11, &d).unwrap();
    let inp = synthetic_inputs(&cfg, 2, 4, &d).unwrap();
    let shape = [2, cfg.action_horizon, cfg.expert.action_dim];
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let actions = sample_noise(&mut rng, shape, &d).mul_scalar(0.5);
    let noise = sample_noise(&mut rng, shape, &d);
    let t = [0.3f32, 0.8];
    let mut opt = AdamConfig::new().init();
    let mut losses = Vec::new();
    for step in 0..6 {
        let loss = flow_loss(&model, &inp, actions.clone(), noise.clone(), &t)
            .unwrap()
            .loss;
        losses.push(scalar(loss.clone()));
        let raw = loss.backward();
        if step == 0 {
            // gradients reach every part: vision patch kernel, text embedding, expert adaRMS, time MLP
            let nonzero = |g: Option<Tensor<2>>| {
                g.map(|g| g.abs().sum().into_scalar::<f32>() > 0.0)
                    .unwrap_or(false)
            };
            assert!(
                nonzero(model.siglip.patch.weight.grad(&raw)),
                "no grad for the patch kernel"
            );
            assert!(
                nonzero(model.gemma.embed.grad(&raw)),
                "no grad for the embedding"
            );
            assert!(
                nonzero(model.expert.layers[0].pre_attn.dense.weight.grad(&raw)),
                "no grad for adaRMS"
            );
            assert!(
                nonzero(model.expert.time_in.weight.grad(&raw)),
                "no grad for time_mlp_in"
            );
            assert!(
                nonzero(model.gemma.layers[0].block.q.weight.grad(&raw)),
                "no grad for gemma q_proj"
            );
        }
        let grads = GradientsParams::from_grads(raw, &model);
        model = opt.step(2e-3, model, grads);
    }
    let last = losses[losses.len() - 1];
    assert!(last < losses[0] * 0.8, "losses {losses:?}");
    // the sampled-noise variant runs and is finite
    let l = scalar(
        flow_loss_sampled(&model, &inp, actions, &mut rng)
            .unwrap()
            .loss,
    );
    assert!(l.is_finite());
}

/// Every float parameter by module path (as the trainer keys them): trainable flag and the
/// f32 bit patterns of its stored value (a LoRA-adapted weight's frozen base, its factors apart).
#[derive(Default)]
struct Snapshot {
    path: Vec<String>,
    params: BTreeMap<String, (bool, Vec<u32>)>,
}

impl ModuleVisitor for Snapshot {
    fn enter_module(&mut self, name: &str, _: &str) {
        self.path.push(name.to_string());
    }
    fn exit_module(&mut self, _: &str, _: &str) {
        self.path.pop();
    }
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let t = param.val();
        let trainable = t.is_require_grad();
        let bits = t
            .into_data()
            .convert::<f32>()
            .try_into_vec::<f32>()
            .unwrap()
            .iter()
            .map(|x| x.to_bits())
            .collect();
        self.params.insert(self.path.join("."), (trainable, bits));
    }
}

fn snapshot(m: &Pi05) -> BTreeMap<String, (bool, Vec<u32>)> {
    let mut s = Snapshot::default();
    m.visit(&mut s);
    s.params
}

#[test]
fn lora_on_expert_q_v_trains_adapters_only() {
    // the project's LoRA (model::lora, as `unimem train` applies it) on lerobot's default pi05
    // PEFT targets, the expert's q/v projections, with vision and action projections frozen too;
    // one optimizer step as the trainer takes it (GradAccum + AdamW, keyed by module path)
    let d = Device::flex().autodiff();
    let cfg = Pi05Config::tiny();
    let lc = LoraConfig {
        gemma: None,
        expert: Some(LoraPart {
            rank: 4,
            alpha: 4.0,
            targets: vec!["q".into(), "v".into()],
        }),
        train_vision: false,
        train_action_projections: false,
        ..LoraConfig::default()
    };
    let mut model = apply_lora(Pi05::random(&cfg, 13, &d).unwrap(), &lc).unwrap();
    assert_eq!(count_adapters(&model), 2 * cfg.expert.depth);
    let adapters: BTreeSet<String> = (0..cfg.expert.depth)
        .flat_map(|i| {
            [
                "q.weight.lora.a",
                "q.weight.lora.b",
                "v.weight.lora.a",
                "v.weight.lora.b",
            ]
            .map(|p| format!("expert.layers.{i}.block.{p}"))
        })
        .collect();
    let before = snapshot(&model);
    // the frozen tensors are in the snapshot, the adapted q/v bases under their own paths
    for k in [
        "expert.layers.0.block.q.weight",
        "expert.layers.0.block.k.weight",
        "gemma.layers.0.block.q.weight",
        "gemma.embed",
        "siglip.patch.weight",
        "expert.action_in.weight",
    ] {
        assert_eq!(before.get(k).map(|p| p.0), Some(false), "{k}");
    }
    let trainable: BTreeSet<String> = before
        .iter()
        .filter(|(_, (t, _))| *t)
        .map(|(k, _)| k.clone())
        .collect();
    assert_eq!(trainable, adapters, "trainable parameters");
    let inp = synthetic_inputs(&cfg, 2, 6, &d).unwrap();
    let shape = [2, cfg.action_horizon, cfg.expert.action_dim];
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let actions = sample_noise(&mut rng, shape, &d).mul_scalar(0.5);
    let noise = sample_noise(&mut rng, shape, &d);
    let mut opt = AdamW::new(OptimConfig {
        peak_lr: 5e-3,
        warmup_steps: 0,
        decay_steps: 0,
        end_lr: 5e-3,
        ..OptimConfig::default()
    });
    let mut losses = Vec::new();
    for step in 0..6 {
        let loss = flow_loss(&model, &inp, actions.clone(), noise.clone(), &[0.4, 0.7])
            .unwrap()
            .loss;
        losses.push(scalar(loss.clone()));
        let raw = loss.backward();
        let mut acc = GradAccum::default();
        acc.add(&model, &raw);
        if step == 0 {
            // gradients reach exactly the adapter factors, each of them nonzero ...
            let got: BTreeSet<String> = acc.grads.keys().cloned().collect();
            assert_eq!(got, adapters, "parameters with gradients");
            for (k, g) in &acc.grads {
                let s = g.clone().abs().sum().into_scalar::<f32>();
                assert!(s > 0.0 && s.is_finite(), "{k}: |grad| sums to {s}");
            }
            // ... and none reaches a frozen tensor, the adapted q/v bases included
            let q = &model.expert.layers[0].block.q.weight;
            assert!(q.base().grad(&raw).is_none(), "grad for the q base");
            assert!(q.adapter().unwrap().a.val().grad(&raw).is_some());
            let frozen = [
                model.expert.layers[0].block.k.weight.val(),
                model.gemma.layers[0].block.q.weight.val(),
                model.siglip.patch.weight.val(),
                model.expert.action_in.weight.val(),
            ];
            for (i, t) in frozen.iter().enumerate() {
                assert!(t.grad(&raw).is_none(), "frozen tensor {i} has a gradient");
            }
        }
        let (m, info) = opt.step(model, &acc, "head.").unwrap();
        assert_eq!(info.updated, adapters.len(), "step {step}");
        model = m;
    }
    assert!(losses[5] < losses[0], "losses {losses:?}");
    // after the steps: the same parameters with the same flags; every adapter factor moved,
    // everything else (the bases of the adapted weights included) is bitwise unchanged
    let after = snapshot(&model);
    assert_eq!(
        after.keys().collect::<Vec<_>>(),
        before.keys().collect::<Vec<_>>()
    );
    for (k, (trainable, bits)) in &after {
        let (trainable0, bits0) = &before[k];
        assert_eq!(trainable, trainable0, "{k}: trainable flag");
        if adapters.contains(k) {
            assert_ne!(bits, bits0, "{k} did not train");
        } else {
            assert!(bits == bits0, "{k} changed");
        }
    }
}

#[test]
fn gradient_checkpointing_gives_the_same_steps() {
    let run = |d: Device| -> Vec<f32> {
        let cfg = Pi05Config::tiny();
        let mut model = Pi05::random(&cfg, 2, &d).unwrap();
        let inp = synthetic_inputs(&cfg, 1, 3, &d).unwrap();
        let shape = [1, cfg.action_horizon, cfg.expert.action_dim];
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let actions = sample_noise(&mut rng, shape, &d);
        let noise = sample_noise(&mut rng, shape, &d);
        let mut opt = AdamConfig::new().init();
        let mut out = Vec::new();
        for _ in 0..3 {
            let loss = flow_loss(&model, &inp, actions.clone(), noise.clone(), &[0.5])
                .unwrap()
                .loss;
            out.push(scalar(loss.clone()));
            let grads = GradientsParams::from_grads(loss.backward(), &model);
            model = opt.step(1e-3, model, grads);
        }
        out
    };
    let plain = run(Device::flex().autodiff());
    let ckpt = run(Device::flex().autodiff().gradient_checkpointing());
    for (a, b) in plain.iter().zip(&ckpt) {
        assert!((a - b).abs() < 1e-5, "{plain:?} vs {ckpt:?}");
    }
    assert!(plain[2] < plain[0]);
}
