//! UniMem event head, joint loss and memory prompt on the tiny config (CPU, flex).

use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::{Device, Tensor, TensorData};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use unimem::label::history::HistoryFormat;
use unimem::model::event_head::{
    event_loss, gather_z, EventHead, EventHeadConfig, EventLossConfig, EventReduction,
};
use unimem::model::flow::{sample_actions, sample_noise};
use unimem::model::memory_prompt::{build_memory_prompt, memory_text};
use unimem::model::pi05::{synthetic_inputs, Pi05, Pi05Config};
use unimem::model::prompt::{PromptBuilder, PromptConfig};
use unimem::model::unimem::{joint_loss, joint_loss_cached, joint_loss_inputs, sample_with_events};

fn v<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .unwrap()
}

fn head_cfg(cfg: &Pi05Config) -> EventHeadConfig {
    EventHeadConfig {
        hidden: 24,
        ..EventHeadConfig::reference(cfg.gemma.width, 5)
    }
}

#[test]
fn class_weighting_matches_the_reference_formula() {
    let d = Device::flex();
    let c = 4; // 3 events + null
    let logits: Vec<f32> = (0..3 * c)
        .map(|i| ((i * 7 % 5) as f32 - 2.0) * 0.7)
        .collect();
    let lt = || Tensor::<2>::from_data(TensorData::new(logits.clone(), [3, c]), &d);
    let labels = [1i64, -1, 2];
    // host CE per example
    let ce: Vec<f64> = (0..3)
        .map(|b| {
            let row = &logits[b * c..(b + 1) * c];
            let m = row.iter().cloned().fold(f32::MIN, f32::max) as f64;
            let z: f64 = row.iter().map(|&x| (x as f64 - m).exp()).sum();
            let k = if labels[b] < 0 { 3 } else { labels[b] as usize };
            -(row[k] as f64 - m - z.ln())
        })
        .collect();
    let cfg = EventLossConfig::default();
    assert_eq!(
        (cfg.lambda, cfg.event_weight, cfg.null_weight),
        (0.1, 1.0, 0.02)
    );
    let got = v(event_loss(lt(), &labels, 3, &cfg).unwrap())[0] as f64;
    let want = 0.1 * (ce[0] + 0.02 * ce[1] + ce[2]) / 3.0;
    assert!((got - want).abs() < 1e-6, "{got} vs {want}");
    // the null weight scales only the null example's term
    let heavy = EventLossConfig {
        null_weight: 1.0,
        ..cfg.clone()
    };
    let got_h = v(event_loss(lt(), &labels, 3, &heavy).unwrap())[0] as f64;
    assert!((got_h - got - 0.1 * 0.98 * ce[1] / 3.0).abs() < 1e-6);
    // all-null batch: 0.02 of the unweighted loss with BatchMean, the unweighted loss when normalised
    let nulls = [-1i64, -1, -1];
    let plain = EventLossConfig {
        null_weight: 1.0,
        ..cfg.clone()
    };
    let u = v(event_loss(lt(), &nulls, 3, &plain).unwrap())[0];
    let w = v(event_loss(lt(), &nulls, 3, &cfg).unwrap())[0];
    assert!((w - 0.02 * u).abs() < 1e-7);
    let norm = EventLossConfig {
        reduction: EventReduction::WeightNormalized,
        ..cfg.clone()
    };
    let n = v(event_loss(lt(), &nulls, 3, &norm).unwrap())[0];
    assert!((n - u).abs() < 1e-6);
    let got_n = v(event_loss(lt(), &labels, 3, &norm).unwrap())[0] as f64;
    assert!((got_n - 0.1 * (ce[0] + 0.02 * ce[1] + ce[2]) / 2.02).abs() < 1e-6);
    // bad labels and class counts are errors
    assert!(event_loss(lt(), &[3, 0, 0], 3, &cfg).is_err());
    assert!(event_loss(lt(), &[0, 0], 3, &cfg).is_err());
    assert!(event_loss(lt(), &labels, 4, &cfg).is_err());
}

#[test]
fn events_come_from_the_same_pass_as_the_actions() {
    let d = Device::flex();
    let cfg = Pi05Config::tiny();
    let m = Pi05::random(&cfg, 3, &d).unwrap();
    let head = EventHead::random(&head_cfg(&cfg), 4, &d).unwrap();
    let inp = synthetic_inputs(&cfg, 2, 5, &d).unwrap();
    let noise = sample_noise(
        &mut ChaCha8Rng::seed_from_u64(1),
        [2, cfg.action_horizon, cfg.expert.action_dim],
        &d,
    );
    let prefix = m.embed_prefix(&inp).unwrap();
    let (a, p) = sample_with_events(&m, &head, &prefix, noise.clone(), 4).unwrap();
    let want = v(sample_actions(&m, &inp, noise, 4).unwrap());
    let got = v(a);
    assert!(got.iter().zip(&want).all(|(x, y)| (x - y).abs() < 1e-5));
    let probs = v(p.clone());
    assert_eq!(p.dims(), [2, 6]);
    for b in 0..2 {
        let s: f32 = probs[b * 6..(b + 1) * 6].iter().sum();
        assert!((s - 1.0).abs() < 1e-5);
    }
    // z_t is the row of the last real token (sample 1 has one fewer text token than sample 0)
    let out = m.prefix_pass(&prefix, true);
    let po = out.prefix.unwrap();
    let z = v(gather_z(po.clone(), &prefix.valid).unwrap());
    let last1 = prefix.valid[1].iter().rposition(|&x| x).unwrap();
    assert!(last1 < cfg.prefix_len() - 1);
    let row = v(po
        .narrow(0, 1, 1)
        .narrow(1, last1, 1)
        .reshape([cfg.gemma.width]));
    assert_eq!(&z[cfg.gemma.width..], &row[..]);
    let direct = v(head.probs(Tensor::from_data(
        TensorData::new(z, [2, cfg.gemma.width]),
        &d,
    )));
    assert!(direct.iter().zip(&probs).all(|(x, y)| (x - y).abs() < 1e-6));
}

#[test]
fn event_loss_gradient_reaches_the_backbone() {
    let d = Device::flex().autodiff();
    let cfg = Pi05Config::tiny();
    let mut m = Pi05::random(&cfg, 8, &d).unwrap();
    let mut head = EventHead::init(&head_cfg(&cfg), 9, &d).unwrap();
    let inp = synthetic_inputs(&cfg, 2, 6, &d).unwrap();
    let shape = [2, cfg.action_horizon, cfg.expert.action_dim];
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let actions = sample_noise(&mut rng, shape, &d);
    let noise = sample_noise(&mut rng, shape, &d);
    // event-only objective: λ = 1, and flow removed below by using the event term alone
    let lc = EventLossConfig {
        lambda: 1.0,
        ..EventLossConfig::default()
    };
    let out = joint_loss_inputs(
        &m,
        &head,
        &inp,
        actions.clone(),
        noise.clone(),
        &[0.3, 0.6],
        &[2, -1],
        &lc,
        Some(&mut rng),
    )
    .unwrap();
    let total = v(out.total.clone())[0];
    assert!((total - v(out.flow.clone())[0] - v(out.event.clone())[0]).abs() < 1e-6);
    let raw = out.event.backward();
    let nz = |g: Option<Tensor<2>>| {
        g.map(|g| g.abs().sum().into_scalar::<f32>() > 0.0)
            .unwrap_or(false)
    };
    assert!(
        nz(m.gemma.layers[0].block.q.weight.grad(&raw)),
        "event loss does not reach gemma layer 0"
    );
    assert!(
        nz(m.gemma.embed.grad(&raw)),
        "event loss does not reach the embedding"
    );
    assert!(
        nz(m.siglip.patch.weight.grad(&raw)),
        "event loss does not reach SigLIP"
    );
    assert!(nz(head.fc1.weight.grad(&raw)));
    // the expert does not feed z_t: no gradient there from the event term
    assert!(!nz(m.expert.layers[0].block.q.weight.grad(&raw)));
    // a few joint steps lower the event loss
    let mut opt_m = AdamConfig::new().init();
    let mut opt_h = AdamConfig::new().init();
    let mut ev = Vec::new();
    for _ in 0..5 {
        let o = joint_loss_inputs::<ChaCha8Rng>(
            &m,
            &head,
            &inp,
            actions.clone(),
            noise.clone(),
            &[0.3, 0.6],
            &[2, 0],
            &lc,
            None,
        )
        .unwrap();
        ev.push(v(o.event.clone())[0]);
        let mut raw = o.total.backward();
        let gm = GradientsParams::from_module(&mut raw, &m);
        let gh = GradientsParams::from_module(&mut raw, &head);
        m = opt_m.step(3e-3, m, gm);
        head = opt_h.step(3e-3, head, gh);
    }
    assert!(ev[4] < ev[0], "event losses {ev:?}");
    // dropout is reproducible from its seed and active only with an RNG
    let z = Tensor::<2>::from_data(
        TensorData::new(
            (0..2 * cfg.gemma.width)
                .map(|i| (i as f32 * 0.1).sin())
                .collect::<Vec<f32>>(),
            [2, cfg.gemma.width],
        ),
        &d,
    );
    let l1 = v(head.logits(z.clone(), Some(&mut ChaCha8Rng::seed_from_u64(7))));
    let l2 = v(head.logits(z.clone(), Some(&mut ChaCha8Rng::seed_from_u64(7))));
    let l0 = v(head.logits::<ChaCha8Rng>(z, None));
    assert_eq!(l1, l2);
    assert_ne!(l1, l0);
}

#[test]
fn memory_prompt_format() {
    let fmt = HistoryFormat::default();
    assert_eq!(fmt.render::<&str>(&[]), "History: none");
    assert_eq!(
        fmt.render(&["scooped beans", "poured beans"]),
        "History: scooped beans, poured beans"
    );
    assert_eq!(
        memory_text(" pick_up\ncup", Some("History: grabbed box"), &[0.0, -1.0]),
        "Task: pick up cup, History: grabbed box, State: 128 0;\nAction: "
    );
    assert_eq!(
        memory_text("a", Some(&fmt.none), &[1.0]),
        "Task: a, History: none, State: 255;\nAction: "
    );
    assert_eq!(
        memory_text("a", None, &[1.0]),
        "Task: a, State: 255;\nAction: "
    );
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/tokenizers/sentencepiece-bpe-32k.tokenizer.json");
    let pb = PromptBuilder::from_file(
        &path,
        PromptConfig {
            max_len: 64,
            ..Default::default()
        },
    )
    .unwrap();
    let with = build_memory_prompt(&pb, "pick cup", Some("History: grabbed box"), &[0.1]).unwrap();
    let without = build_memory_prompt(&pb, "pick cup", None, &[0.1]).unwrap();
    assert_eq!(with.ids.len(), 64);
    assert_eq!(with.ids[0], pb.bos_id());
    // no history key = exactly the plain pi0.5 prompt
    assert_eq!(without.ids, pb.build("pick cup", Some(&[0.1])).unwrap().ids);
    assert!(with.mask.iter().filter(|&&m| m).count() > without.mask.iter().filter(|&&m| m).count());
    let short = PromptBuilder::from_file(
        &path,
        PromptConfig {
            max_len: 6,
            ..Default::default()
        },
    )
    .unwrap();
    assert!(
        build_memory_prompt(&short, "pick cup", Some("History: grabbed box"), &[0.1])
            .unwrap()
            .truncated
    );
}

#[test]
fn cached_flow_draws_are_the_joint_loss_and_average_over_draws() {
    let d = Device::flex().autodiff();
    let cfg = Pi05Config::tiny();
    let m = Pi05::random(&cfg, 8, &d).unwrap();
    let head = EventHead::init(&head_cfg(&cfg), 9, &d).unwrap();
    let inp = synthetic_inputs(&cfg, 2, 6, &d).unwrap();
    // a fresh prefix graph per loss: a backward consumes the tape it ran on
    let prefix = || m.embed_prefix(&inp).unwrap();
    let shape = [2, cfg.action_horizon, cfg.expert.action_dim];
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let actions = sample_noise(&mut rng, shape, &d);
    let n1 = sample_noise(&mut rng, shape, &d);
    let n2 = sample_noise(&mut rng, shape, &d);
    let (t1, t2) = (vec![0.3f32, 0.8], vec![0.9f32, 0.1]);
    let lc = EventLossConfig::default();
    let joint = |n: &Tensor<3>, t: &[f32]| {
        joint_loss::<ChaCha8Rng>(
            &m,
            &head,
            &prefix(),
            actions.clone(),
            n.clone(),
            t,
            &[2, -1],
            &lc,
            None,
        )
        .unwrap()
    };
    let cached = |ns: &[Tensor<3>], ts: &[Vec<f32>]| {
        joint_loss_cached::<ChaCha8Rng>(
            &m,
            &head,
            &prefix(),
            actions.clone(),
            ns,
            ts,
            &[2, -1],
            &lc,
            None,
        )
        .unwrap()
    };
    let (j1, j2) = (joint(&n1, &t1), joint(&n2, &t2));
    let c1 = cached(std::slice::from_ref(&n1), std::slice::from_ref(&t1));
    let close = |a: f32, b: f32| (a - b).abs() <= 1e-5 * (1.0 + a.abs());
    assert!(close(v(c1.flow.clone())[0], v(j1.flow.clone())[0]));
    assert!(close(v(c1.event.clone())[0], v(j1.event.clone())[0]));
    // the gradients agree too: the cache path is the same function
    let (gj, gc) = (j1.total.backward(), c1.total.clone().backward());
    let a = v(m.siglip.patch.weight.grad(&gj).unwrap().reshape([-1]));
    let b = v(m.siglip.patch.weight.grad(&gc).unwrap().reshape([-1]));
    let scale = a.iter().fold(0f32, |s, x| s.max(x.abs()));
    assert!(scale > 0.0);
    assert!(a.iter().zip(&b).all(|(x, y)| (x - y).abs() <= 1e-4 * scale));
    // two draws: the mean of the two single-draw flow losses
    let c2 = cached(&[n1.clone(), n2.clone()], &[t1.clone(), t2.clone()]);
    let want = (v(j1.flow)[0] + v(j2.flow)[0]) / 2.0;
    assert!(close(v(c2.flow)[0], want));
    // mismatched draws are an error, not a panic
    assert!(joint_loss_cached::<ChaCha8Rng>(
        &m,
        &head,
        &prefix(),
        actions.clone(),
        &[n1],
        &[],
        &[2, -1],
        &lc,
        None
    )
    .is_err());
}
