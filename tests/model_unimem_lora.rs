//! LoRA on both Gemmas: frozen base, trainable adapters / SigLIP / projectors, merge, save apart.

use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::{Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use unimem::model::event_head::{EventHead, EventHeadConfig, EventLossConfig};
use unimem::model::flow::sample_noise;
use unimem::model::lora::{
    apply_lora, count_adapters, load_adapters, merge, save_adapters, LoraConfig, LoraInit, LoraPart,
};
use unimem::model::pi05::{synthetic_inputs, Pi05, Pi05Config, Pi05Inputs};
use unimem::model::unimem::joint_loss_inputs;

fn host<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .unwrap()
}

fn v_t(m: &Pi05, inp: &Pi05Inputs, x: Tensor<3>) -> Vec<f32> {
    let p = m.embed_prefix(inp).unwrap();
    host(m.forward_full(&p, x, &[0.4, 0.7], false).unwrap().0)
}

fn maxdiff(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

fn setup(d: &Device) -> (Pi05Config, Pi05, Pi05Inputs, Tensor<3>) {
    let cfg = Pi05Config::tiny();
    let m = Pi05::random(&cfg, 23, d).unwrap();
    let inp = synthetic_inputs(&cfg, 2, 3, d).unwrap();
    let x = sample_noise(
        &mut ChaCha8Rng::seed_from_u64(4),
        [2, cfg.action_horizon, cfg.expert.action_dim],
        d,
    );
    (cfg, m, inp, x)
}

fn small_ranks() -> LoraConfig {
    let t: Vec<String> = ["q", "kv", "o", "gate", "up", "down"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    LoraConfig {
        gemma: Some(LoraPart {
            rank: 4,
            alpha: 4.0,
            targets: t.clone(),
        }),
        expert: Some(LoraPart {
            rank: 8,
            alpha: 8.0,
            targets: t,
        }),
        init_std: 0.05,
        ..LoraConfig::default()
    }
}

#[test]
fn defaults_match_the_reference() {
    let c = LoraConfig::default();
    let (g, e) = (c.gemma.unwrap(), c.expert.unwrap());
    assert_eq!((g.rank, g.alpha, e.rank, e.alpha), (16, 16.0, 32, 32.0));
    assert_eq!(
        (
            c.init,
            c.init_std,
            c.train_vision,
            c.train_action_projections
        ),
        (LoraInit::Openpi, 0.01, true, true)
    );
    let bad = LoraConfig {
        gemma: Some(LoraPart {
            rank: 2,
            alpha: 2.0,
            targets: vec!["qkv".into()],
        }),
        ..LoraConfig::default()
    };
    let d = Device::flex();
    assert!(apply_lora(Pi05::random(&Pi05Config::tiny(), 1, &d).unwrap(), &bad).is_err());
}

#[test]
fn frozen_base_is_bitwise_unchanged_and_adapters_train() {
    let d = Device::flex().autodiff();
    let (cfg, base, inp, _) = setup(&d);
    let m = apply_lora(base, &small_ranks()).unwrap();
    // 7 matrices (q, k, v, o, gate, up, down) per layer, both experts
    assert_eq!(count_adapters(&m), 7 * 2 * cfg.gemma.depth);
    let mut head = EventHead::init(
        &EventHeadConfig {
            hidden: 16,
            ..EventHeadConfig::reference(cfg.gemma.width, 3)
        },
        1,
        &d,
    )
    .unwrap();
    let q_base = host(m.gemma.layers[0].block.q.weight.base());
    let down_base = host(m.expert.layers[1].block.down.weight.base());
    let norm = host(m.gemma.layers[0].pre_attn.weight.val());
    let embed = host(m.gemma.embed.val());
    let ada = host(m.expert.layers[0].pre_attn.dense.weight.val());
    let a0 = host(m.gemma.layers[0].block.q.weight.adapter().unwrap().a.val());
    let b0 = host(
        m.expert.layers[1]
            .block
            .down
            .weight
            .adapter()
            .unwrap()
            .b
            .val(),
    );
    let patch = host(m.siglip.patch.weight.val());
    let proj = host(m.siglip.proj.weight.val());
    let act_in = host(m.expert.action_in.weight.val());
    let fc1 = host(head.fc1.weight.val());
    let mut opt = AdamConfig::new().init();
    let mut opt_h = AdamConfig::new().init();
    let out = seeded_loss(&m, &head, &inp, &cfg, &d);
    let mut raw = out.total.backward();
    let g = GradientsParams::from_module(&mut raw, &m);
    let gh = GradientsParams::from_module(&mut raw, &head);
    let m = opt.step(1e-2, m, g);
    head = opt_h.step(1e-2, head, gh);
    assert_eq!(
        host(m.gemma.layers[0].block.q.weight.base()),
        q_base,
        "frozen Gemma q changed"
    );
    assert_eq!(
        host(m.expert.layers[1].block.down.weight.base()),
        down_base,
        "frozen expert down changed"
    );
    assert_eq!(
        host(m.gemma.layers[0].pre_attn.weight.val()),
        norm,
        "frozen norm changed"
    );
    assert_eq!(host(m.gemma.embed.val()), embed, "frozen embedding changed");
    assert_eq!(
        host(m.expert.layers[0].pre_attn.dense.weight.val()),
        ada,
        "frozen adaRMS changed"
    );
    assert_ne!(
        host(m.gemma.layers[0].block.q.weight.adapter().unwrap().a.val()),
        a0,
        "Gemma adapter A did not train"
    );
    assert_ne!(
        host(
            m.expert.layers[1]
                .block
                .down
                .weight
                .adapter()
                .unwrap()
                .b
                .val()
        ),
        b0,
        "expert adapter B did not train"
    );
    assert_ne!(
        host(m.siglip.patch.weight.val()),
        patch,
        "SigLIP must train fully"
    );
    assert_ne!(
        host(m.siglip.proj.weight.val()),
        proj,
        "the vision projector must train"
    );
    assert_ne!(
        host(m.expert.action_in.weight.val()),
        act_in,
        "action_in must train"
    );
    assert_ne!(host(head.fc1.weight.val()), fc1, "event head must train");
}

#[test]
fn vision_can_be_frozen_by_config() {
    let d = Device::flex().autodiff();
    let (cfg, base, inp, _) = setup(&d);
    let lc = LoraConfig {
        train_vision: false,
        ..small_ranks()
    };
    let m = apply_lora(base, &lc).unwrap();
    let shape = [2, cfg.action_horizon, cfg.expert.action_dim];
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let a = sample_noise(&mut rng, shape, &d);
    let n = sample_noise(&mut rng, shape, &d);
    let patch = host(m.siglip.patch.weight.val());
    let loss = unimem::model::flow::flow_loss(&m, &inp, a, n, &[0.5, 0.5])
        .unwrap()
        .loss;
    let g = GradientsParams::from_grads(loss.backward(), &m);
    let m = AdamConfig::new().init().step(1e-2, m, g);
    assert_eq!(host(m.siglip.patch.weight.val()), patch);
}

#[test]
fn merged_equals_unmerged_and_adapters_round_trip() {
    let d = Device::flex();
    let (cfg, base, inp, x) = setup(&d);
    let plain = v_t(&base, &inp, x.clone());
    // zero-B starts exactly at the base; the openpi init does not
    let zb = apply_lora(
        Pi05::random(&cfg, 23, &d).unwrap(),
        &LoraConfig {
            init: LoraInit::ZeroB,
            ..small_ranks()
        },
    )
    .unwrap();
    // (float-level: base + 0·… goes through another matmul layout)
    assert!(maxdiff(&v_t(&zb, &inp, x.clone()), &plain) < 1e-6);
    let m = apply_lora(base, &small_ranks()).unwrap();
    let adapted = v_t(&m, &inp, x.clone());
    assert!(
        maxdiff(&adapted, &plain) > 1e-4,
        "openpi init should move the outputs"
    );
    // save the adapters apart, reload onto a fresh base: same outputs
    let path = std::env::temp_dir().join(format!("unimem_lora_{}.safetensors", std::process::id()));
    let n = save_adapters(&m, &path).unwrap();
    assert_eq!(n, 7 * 2 * cfg.gemma.depth);
    let re = load_adapters(Pi05::random(&cfg, 23, &d).unwrap(), &small_ranks(), &path).unwrap();
    assert!(maxdiff(&v_t(&re, &inp, x.clone()), &adapted) < 1e-6);
    // a config with other ranks does not fit the file
    assert!(load_adapters(
        Pi05::random(&cfg, 23, &d).unwrap(),
        &LoraConfig::default(),
        &path
    )
    .is_err());
    let _ = std::fs::remove_file(&path);
    // merge for export: no adapters left, same outputs, and the exported weights rebuild it
    let merged = merge(m);
    assert_eq!(count_adapters(&merged), 0);
    let mv = v_t(&merged, &inp, x.clone());
    assert!(
        maxdiff(&mv, &adapted) < 1e-5,
        "merged vs unmerged: {}",
        maxdiff(&mv, &adapted)
    );
    let mut w = merged.export().unwrap();
    let rebuilt = Pi05::from_weights(&cfg, &mut w, &d).unwrap();
    assert!(maxdiff(&v_t(&rebuilt, &inp, x), &mv) < 1e-6);
}

/// The joint loss of a batch-2 step on seeded actions, noise and times.
fn seeded_loss(
    m: &Pi05,
    head: &EventHead,
    inp: &Pi05Inputs,
    cfg: &Pi05Config,
    d: &Device,
) -> unimem::model::unimem::JointLoss {
    let shape = [2, cfg.action_horizon, cfg.expert.action_dim];
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    let actions = sample_noise(&mut rng, shape, d);
    let noise = sample_noise(&mut rng, shape, d);
    joint_loss_inputs(
        m,
        head,
        inp,
        actions,
        noise,
        &[0.3, 0.6],
        &[1, -1],
        &EventLossConfig::default(),
        Some(&mut rng),
    )
    .unwrap()
}

/// LoRA on a bf16 checkpoint (what the hub's pi0.5 files store): the frozen Gemma and expert
/// weights and the embedding stay bf16 in memory, what trains is f32 (adapters, SigLIP, the
/// projectors), one step changes only what trains, and the frozen base is bitwise the file's.
#[test]
fn lora_on_a_bf16_base_keeps_it_bf16_and_trains_in_f32() {
    use burn::tensor::DType;
    use unimem::model::checkpoint::{save_pi05, KeyLayout, StoreDtype};
    use unimem::policy::Net;

    let d = Device::flex().autodiff();
    let (cfg, base, inp, _) = setup(&d);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("base_bf16.safetensors");
    save_pi05(&base, &path, KeyLayout::Lerobot, StoreDtype::BF16).unwrap();
    let head_cfg = EventHeadConfig {
        hidden: 16,
        ..EventHeadConfig::reference(cfg.gemma.width, 3)
    };
    let lora = small_ranks();
    let net = Net::build(&cfg, Some(&path), 0, Some(&lora), &head_cfg, 1, None, &d).unwrap();
    let m = net.pi05;
    let q = &m.gemma.layers[0].block.q.weight;
    assert_eq!(q.base().dtype(), DType::BF16, "frozen Gemma q");
    assert_eq!(m.gemma.embed.val().dtype(), DType::BF16, "frozen embedding");
    assert_eq!(
        m.expert.layers[0].block.down.weight.base().dtype(),
        DType::BF16,
        "frozen expert down"
    );
    let ad = q.adapter().unwrap();
    assert_eq!(
        (ad.a.val().dtype(), ad.b.val().dtype()),
        (DType::F32, DType::F32)
    );
    assert_eq!(
        q.val().dtype(),
        DType::F32,
        "the adapted weight composes in f32"
    );
    assert_eq!(
        m.siglip.layers[0].q.weight.val().dtype(),
        DType::F32,
        "SigLIP trains"
    );
    assert_eq!(
        m.siglip.proj.weight.val().dtype(),
        DType::F32,
        "projector trains"
    );
    assert_eq!(m.expert.action_in.weight.val().dtype(), DType::F32);

    let q_base = host(q.base());
    let down_base = host(m.expert.layers[1].block.down.weight.base());
    let sig_q = host(m.siglip.layers[0].q.weight.val());
    let a0 = host(ad.a.val());
    let out = seeded_loss(&m, &net.head, &inp, &cfg, &d);
    let loss = host(out.total.clone())[0];
    assert!(loss.is_finite(), "loss {loss}");
    let mut raw = out.total.backward();
    let g = GradientsParams::from_module(&mut raw, &m);
    let m = AdamConfig::new().init().step(1e-2, m, g);
    assert_eq!(host(m.gemma.layers[0].block.q.weight.base()), q_base);
    assert_eq!(host(m.expert.layers[1].block.down.weight.base()), down_base);
    assert_eq!(m.gemma.layers[0].block.q.weight.base().dtype(), DType::BF16);
    assert_ne!(
        host(m.siglip.layers[0].q.weight.val()),
        sig_q,
        "SigLIP did not train"
    );
    assert_ne!(
        host(m.gemma.layers[0].block.q.weight.adapter().unwrap().a.val()),
        a0,
        "the adapter did not train"
    );
    // the file's values exactly: bf16 -> f32 is exact
    let (file, _) =
        unimem::model::checkpoint::load_pi05(&path, &cfg, &Device::flex(), &Default::default())
            .unwrap();
    assert_eq!(host(file.gemma.layers[0].block.q.weight.val()), q_base);

    // frozen_matmul: stored multiplies the frozen bf16 weights in bf16 (the backward keeps the
    // mapped bf16 weights, not f32 copies) and the adapters in f32: the same loss to bf16
    // rounding, and what trains still trains
    let stored = LoraConfig {
        frozen_matmul: unimem::model::lora::FrozenMatmul::Stored,
        ..small_ranks()
    };
    let losses: Vec<f32> = [&lora, &stored]
        .iter()
        .map(|l| {
            let net = Net::build(&cfg, Some(&path), 0, Some(l), &head_cfg, 1, None, &d).unwrap();
            let out = seeded_loss(&net.pi05, &net.head, &inp, &cfg, &d);
            let loss = host(out.total.clone())[0];
            if l.frozen_matmul == unimem::model::lora::FrozenMatmul::Stored {
                assert!(net.pi05.gemma.layers[0].block.q.frozen_narrow);
                assert!(net.pi05.expert.layers[1].block.down.frozen_narrow);
                let a0 = host(
                    net.pi05.gemma.layers[0]
                        .block
                        .q
                        .weight
                        .adapter()
                        .unwrap()
                        .a
                        .val(),
                );
                let sig = host(net.pi05.siglip.layers[0].q.weight.val());
                let base0 = host(net.pi05.gemma.layers[0].block.q.weight.base());
                let mut raw = out.total.backward();
                let g = GradientsParams::from_module(&mut raw, &net.pi05);
                let m = AdamConfig::new().init().step(1e-2, net.pi05, g);
                let q = &m.gemma.layers[0].block.q.weight;
                assert_ne!(
                    host(q.adapter().unwrap().a.val()),
                    a0,
                    "adapter did not train"
                );
                assert_ne!(host(m.siglip.layers[0].q.weight.val()), sig);
                assert_eq!(host(q.base()), base0, "the frozen base changed");
            }
            loss
        })
        .collect();
    let rel = (losses[0] - losses[1]).abs() / losses[0].abs().max(1e-6);
    assert!(
        rel < 1e-2,
        "losses {losses:?}: bf16 frozen matmuls moved it by {rel}"
    );
    assert_ne!(
        losses[0], losses[1],
        "the stored path must be a different computation"
    );
}
