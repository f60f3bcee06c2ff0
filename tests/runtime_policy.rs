//! The policy runtime on a trained tiny bundle: the cached keyframe encoder gives the same
//! actions and event probabilities as re-encoding the window, events are gated and deduplicated,
//! the History grows, the keyframe window slides, and reset starts over.

mod runtime_support;

use unimem::runtime::{EncoderPath, Observation, PolicyModel, Session};

fn obs(src: &unimem::runtime::source::ReplaySource, t: usize) -> Observation {
    Observation {
        frames: src.frames[t].clone(),
        state: src.states[t].clone(),
        prompt: src.task.clone(),
    }
}

/// The phrase the bundle gives event `id` (the training task's, e.g. "grabbed spoon").
fn phrase(model: &PolicyModel, id: i64) -> String {
    let e = model.bundle.policy.events.iter().find(|e| e.id == id);
    e.unwrap_or_else(|| panic!("accepted event {id} is not in the bundle"))
        .phrase
        .clone()
}

/// The reference's History text, spelled out here rather than through `HistoryFormat::render`.
fn expected_history(phrases: &[String]) -> String {
    if phrases.is_empty() {
        "History: none".to_string()
    } else {
        format!("History: {}", phrases.join(", "))
    }
}

fn maxdiff(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

#[test]
fn cached_equals_uncached_and_the_window_slides() {
    let model = PolicyModel::load(runtime_support::bundle(), false).unwrap();
    let src = runtime_support::replay(0);
    let mut cached = Session::new(model.clone(), EncoderPath::Cached, 7).unwrap();
    let mut full = Session::new(model.clone(), EncoderPath::Uncached, 7).unwrap();
    // accept any new argmax event; also capture every 3rd frame (`new_keyframe`), so the
    // 3-slot window fills and slides
    cached.memory.threshold = 0.0;
    full.memory.threshold = 0.0;
    let mut accepted = 0;
    let mut phrases = Vec::new();
    for (i, t) in (0..src.len()).step_by(6).take(24).enumerate() {
        if i % 3 == 2 {
            cached.add_keyframe(&src.frames[t]).unwrap();
            full.add_keyframe(&src.frames[t]).unwrap();
            accepted += 1;
        }
        let a = cached.step(&obs(&src, t), None).unwrap();
        let b = full.step(&obs(&src, t), None).unwrap();
        // the History sent with this call holds the events accepted before it
        assert_eq!(a.history, expected_history(&phrases), "frame {t}");
        assert_eq!(a.history, b.history, "frame {t}");
        assert!(
            maxdiff(&a.probs, &b.probs) < 1e-4,
            "frame {t}: probs differ by {}",
            maxdiff(&a.probs, &b.probs)
        );
        assert!(
            maxdiff(&a.actions_model, &b.actions_model) < 1e-3,
            "frame {t}: actions differ by {}",
            maxdiff(&a.actions_model, &b.actions_model)
        );
        assert_eq!(a.decision.accepted, b.decision.accepted);
        if let Some(id) = a.decision.accepted {
            phrases.push(phrase(&model, id));
        }
        accepted += a.decision.accepted.is_some() as usize;
        assert_eq!(a.keyframes, accepted.min(3));
        assert_eq!(
            a.actions.len(),
            model.bundle.policy.action_horizon * model.bundle.policy.action_dim
        );
    }
    assert!(
        accepted > 4,
        "only {accepted} keyframes: the window never slid twice"
    );
    assert!(!phrases.is_empty(), "no event was accepted at threshold 0");
    assert_eq!(cached.memory.history_string(), expected_history(&phrases));
    cached.reset().unwrap();
    assert_eq!(cached.keyframes(), 0);
    assert_eq!(cached.memory.history_string(), "History: none");
}

#[test]
fn events_are_gated_deduplicated_and_grow_the_history() {
    let model = PolicyModel::load(runtime_support::bundle(), false).unwrap();
    let src = runtime_support::replay(1);
    let mut s = Session::new(model.clone(), EncoderPath::Cached, 0).unwrap();
    let thr = model.bundle.policy.event_threshold;
    assert_eq!(thr, 0.8);
    let mut last: Option<i64> = None;
    let mut phrases = Vec::new();
    for t in (0..src.len()).step_by(4) {
        let out = s.step(&obs(&src, t), None).unwrap();
        // the History sent with call k holds the events up to call k-1
        assert_eq!(out.history, expected_history(&phrases), "frame {t}");
        if let Some(id) = out.decision.accepted {
            let (best, p) = out.decision.best.unwrap();
            assert_eq!(best, id);
            assert!(p > thr, "accepted at p = {p}");
            assert_ne!(Some(id), last, "the same event twice in a row at frame {t}");
            last = Some(id);
            phrases.push(phrase(&model, id));
        } else if let Some((b, p)) = out.decision.best {
            assert!(
                p <= thr || Some(b) == last,
                "frame {t}: event {b} at p = {p} neither gated nor a repeat"
            );
        }
    }
    assert!(
        !phrases.is_empty(),
        "no event was accepted on a training episode"
    );
    assert_eq!(s.memory.history_string(), expected_history(&phrases));
}

#[test]
fn bad_observations_are_refused() {
    let model = PolicyModel::load(runtime_support::bundle(), false).unwrap();
    let src = runtime_support::replay(0);
    let cams = model.bundle.policy.cameras.clone();
    let dim = model.bundle.policy.state_dim;
    let mut s = Session::new(model, EncoderPath::Cached, 0).unwrap();
    let mut o = obs(&src, 0);
    o.frames.pop();
    assert_eq!(
        s.step(&o, None).unwrap_err().to_string(),
        format!(
            "observation has {} camera frames, the policy takes {} ({})",
            cams.len() - 1,
            cams.len(),
            cams.join(", ")
        )
    );
    let mut o = obs(&src, 0);
    o.state.push(1.0);
    assert_eq!(
        s.step(&o, None).unwrap_err().to_string(),
        format!(
            "observation state has {} values, the policy takes {dim}",
            dim + 1
        )
    );
    // a NaN or an infinity anywhere in the state (here not at index 0) is named as such
    for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
        let mut o = obs(&src, 0);
        o.state[dim - 1] = bad;
        assert_eq!(
            s.step(&o, None).unwrap_err().to_string(),
            "observation state has NaN/inf values",
            "state[{}] = {bad}",
            dim - 1
        );
    }
    // the refused calls left the session as it was: a good observation still steps
    let out = s.step(&obs(&src, 0), None).unwrap();
    assert_eq!(out.history, "History: none");
}

#[test]
fn a_bundle_held_in_bf16_serves_close_to_the_stored_f32() {
    use burn::tensor::{DType, FloatDType};
    let dir = runtime_support::bundle();
    let f32m = PolicyModel::load(dir, false).unwrap();
    let held = PolicyModel::load_held(dir, false, "cpu", Some(FloatDType::BF16)).unwrap();
    let q = |m: &PolicyModel| {
        m.bundle.net.pi05.gemma.layers[0]
            .block
            .q
            .weight
            .val()
            .dtype()
    };
    assert_eq!(q(&f32m), DType::F32);
    assert_eq!(q(&held), DType::BF16);
    let src = runtime_support::replay(0);
    let mut a = Session::new(f32m, EncoderPath::Cached, 3).unwrap();
    let mut b = Session::new(held, EncoderPath::Cached, 3).unwrap();
    let (x, y) = (
        a.step(&obs(&src, 0), None).unwrap(),
        b.step(&obs(&src, 0), None).unwrap(),
    );
    let d = maxdiff(&x.actions_model, &y.actions_model);
    // bf16 keeps 8 bits of mantissa: close, but not the same numbers
    assert!(d > 0.0 && d < 0.1, "bf16-held actions differ by {d}");
    assert!(maxdiff(&x.probs, &y.probs) < 0.05);
}
