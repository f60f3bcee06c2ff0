//! Sample definitions on the labeled data-samples: memory, keyframes, History, modes, dropout,
//! action chunks and the weighted sampler. No video is decoded here.

mod samples_support;

use std::collections::BTreeMap;

use samples_support::*;
use unimem::samples::{
    memory_at, plan_at, plan_draw, windows_from_labels, ActionPad, Mode, Padding, Slot, Window,
};

fn phrases(h: &str) -> Vec<String> {
    let body = h.strip_prefix("History: ").expect("History prefix");
    if body == "none" {
        return vec![];
    }
    body.split(", ").map(str::to_string).collect()
}

#[test]
fn window_scan_follows_the_reference() {
    // ids continue across null gaps; a new id starts a window; only the first `w` frames count.
    let labels = [-1, 0, 0, -1, 0, 1, 1, 1, -1, 0, 0];
    let w = windows_from_labels(&labels, 2);
    assert_eq!(
        w,
        vec![
            Window {
                id: 0,
                frames: vec![1, 2]
            },
            Window {
                id: 1,
                frames: vec![5, 6]
            },
            Window {
                id: 0,
                frames: vec![9, 10]
            },
        ]
    );
    let w1 = windows_from_labels(&[-1, 3, 3, -1, 3, 4], 5);
    assert_eq!(
        w1,
        vec![
            Window {
                id: 3,
                frames: vec![1, 2, 4]
            },
            Window {
                id: 4,
                frames: vec![5]
            }
        ]
    );
    // Memory at t: windows started before t, newest `cap`.
    assert!(memory_at(&w, 1, 3).is_empty());
    assert_eq!(memory_at(&w, 2, 3).len(), 1);
    assert_eq!(
        memory_at(&w, 11, 2)
            .iter()
            .map(|x| x.frames[0])
            .collect::<Vec<_>>(),
        vec![5, 9]
    );
    assert_eq!(w[0].candidates(2), &[1]);
}

#[test]
fn no_future_leakage() {
    let cfg = config("TapScoopPour");
    let idx = index(xarm(), &cfg);
    let mut keyframes = 0;
    let mut phrases_seen = 0;
    for (e, ep) in idx.episodes.iter().enumerate() {
        assert!(!ep.events.is_empty(), "episode {e} has events");
        for t in 0..ep.len {
            let p = plan_at(&idx, &cfg, e, t, (e * 10_000 + t) as u64);
            for s in &p.slots {
                for slot in &s[..s.len() - 1] {
                    if let Slot::Keyframe { frame, event } = *slot {
                        keyframes += 1;
                        assert!(
                            frame < t,
                            "episode {e} t {t}: keyframe {frame} is not in the past"
                        );
                        assert_eq!(
                            ep.labels[frame], event,
                            "keyframe {frame} carries its event's label"
                        );
                        let w = ep
                            .windows
                            .iter()
                            .find(|w| w.frames.contains(&frame))
                            .expect("keyframe inside a window");
                        assert!(w.frames.len() <= cfg.keyframe_window);
                    }
                }
                assert_eq!(*s.last().unwrap(), Slot::Current { frame: t });
            }
            // Each phrase occurrence needs an event with that phrase whose window ended before t.
            let mut have: BTreeMap<String, usize> = BTreeMap::new();
            for ev in &ep.events {
                if ev.window_end.is_some_and(|we| we < t) {
                    *have.entry(ev.phrase.clone()).or_default() += 1;
                }
            }
            let mut shown: BTreeMap<String, usize> = BTreeMap::new();
            for ph in phrases(p.history.as_deref().unwrap()) {
                *shown.entry(ph).or_default() += 1;
                phrases_seen += 1;
            }
            for (ph, n) in shown {
                assert!(
                    have.get(&ph).copied().unwrap_or(0) >= n,
                    "episode {e} t {t}: History shows {ph:?} before its window ended"
                );
            }
        }
    }
    assert!(
        keyframes > 10_000 && phrases_seen > 5_000,
        "the check saw real keyframes ({keyframes}) and phrases ({phrases_seen})"
    );
}

#[test]
fn the_leak_tally_catches_a_history_inside_its_window() {
    // UpDown's reference labeler shows the phrase 8 frames into a 15-frame window.
    let cfg = config("UpDown");
    let idx = index(panda(), &cfg);
    let r = unimem::cli::samples::tally(&idx, &cfg, 100);
    assert!(r.history_before_window_end > 0);
    let x = config("TapScoopPour");
    assert_eq!(
        unimem::cli::samples::tally(&index(xarm(), &x), &x, 100).history_before_window_end,
        0
    );
}

#[test]
fn cap_and_drop_oldest() {
    for k in [1usize, 2, 3, 4, 6] {
        let mut cfg = config("TapScoopPour");
        cfg.num_frames = k;
        let idx = index(xarm(), &cfg);
        let mut full_memories = 0;
        for (e, ep) in idx.episodes.iter().enumerate() {
            for t in (0..ep.len).step_by(7) {
                let p = plan_at(&idx, &cfg, e, t, t as u64);
                let started: Vec<&Window> = ep.windows.iter().filter(|w| w.frames[0] < t).collect();
                let keep = &started[started.len().saturating_sub(k - 1)..];
                assert_eq!(
                    p.memory,
                    keep.iter().map(|w| w.id).collect::<Vec<_>>(),
                    "K={k} episode {e} t {t}"
                );
                full_memories += (started.len() > k - 1) as usize;
                for s in &p.slots {
                    assert_eq!(s.len(), k);
                    let pads = k - 1 - keep.len();
                    assert!(s[..pads].iter().all(|x| *x == Slot::Pad), "left padding");
                    for (j, w) in keep.iter().enumerate() {
                        match s[pads + j] {
                            Slot::Keyframe { frame, event } => {
                                assert_eq!(event, w.id);
                                assert!(
                                    w.candidates(t).contains(&frame),
                                    "keyframe from its own window, oldest first"
                                );
                            }
                            other => panic!("expected a keyframe, got {other:?}"),
                        }
                    }
                }
            }
        }
        if (2..=4).contains(&k) {
            assert!(
                full_memories > 0,
                "K={k}: some samples had to drop old events"
            );
        }
    }
}

#[test]
fn keyframes_are_drawn_independently_per_camera() {
    let cfg = config("TapScoopPour");
    let idx = index(xarm(), &cfg);
    // The frame whose newest memory window offers the most candidates.
    let (c, e, t) = idx
        .episodes
        .iter()
        .enumerate()
        .flat_map(|(e, ep)| {
            (0..ep.len).map(move |t| {
                (
                    memory_at(&ep.windows, t, 3)
                        .last()
                        .map_or(0, |w| w.candidates(t).len()),
                    e,
                    t,
                )
            })
        })
        .max()
        .unwrap();
    assert!(c >= 20, "a window with {c} candidates");
    let n = 4000u64;
    let (mut same, mut hist0, mut hist1) = (0u64, BTreeMap::new(), BTreeMap::new());
    for d in 0..n {
        let p = plan_at(&idx, &cfg, e, t, d);
        let (Slot::Keyframe { frame: a, .. }, Slot::Keyframe { frame: b, .. }) =
            (p.slots[0][2], p.slots[1][2])
        else {
            panic!("keyframes expected")
        };
        same += (a == b) as u64;
        *hist0.entry(a).or_insert(0u64) += 1;
        *hist1.entry(b).or_insert(0u64) += 1;
    }
    // Independent uniform draws agree with p = 1/c (binomial); a shared draw would agree always.
    let p = 1.0 / c as f64;
    let (mean, sd) = (n as f64 * p, (n as f64 * p * (1.0 - p)).sqrt());
    assert!(
        (same as f64 - mean).abs() < 5.0 * sd,
        "cameras agree {same} times out of {n}, expected {mean:.0} ± 5·{sd:.1}"
    );
    // Each camera's marginal covers all c candidates uniformly, each count within 5 sd.
    for h in [&hist0, &hist1] {
        assert_eq!(h.len(), c);
        assert!(
            h.values().all(|&k| (k as f64 - mean).abs() < 5.0 * sd),
            "{h:?}"
        );
    }
}

#[test]
fn decisive_ranges_and_upweighting_in_empirical_frequencies() {
    let cfg = config("TapScoopPour");
    let idx = index(xarm(), &cfg);
    // The mask is [e-35, e+40] after the end e of each scoop run (id 2).
    for ep in &idx.episodes {
        let mut want = vec![false; ep.len];
        for e in 0..ep.len {
            if ep.labels[e] == 2 && (e + 1 == ep.len || ep.labels[e + 1] != 2) {
                want[e.saturating_sub(35)..=(e + 40).min(ep.len - 1)].fill(true);
            }
        }
        assert_eq!(ep.decisive, want);
    }
    let nd = idx.decisive_frames() as f64;
    let nn = idx.total_frames() as f64 - nd;
    assert!(nd > 0.0);
    let n = 200_000u64;
    let mut x = 0u64;
    for d in 0..n {
        let g = idx.draw(cfg.seed, d);
        let (e, f) = idx.locate(g);
        x += idx.episodes[e].decisive[f] as u64;
    }
    let s = idx.decisive_share();
    assert!((s - 4.0 * nd / (4.0 * nd + nn)).abs() < 1e-12);
    let share = x as f64 / n as f64;
    let sd = (s * (1.0 - s) / n as f64).sqrt();
    assert!(
        (share - s).abs() < 5.0 * sd,
        "drawn share {share} vs expected {s} (5 sd = {})",
        5.0 * sd
    );
    // Per-frame frequency ratio decisive : other estimates the factor; sd(log ratio) ≈ 1/sqrt(N s (1-s)).
    let ratio = (x as f64 / nd) / ((n - x) as f64 / nn);
    let tol = 5.0 / (n as f64 * s * (1.0 - s)).sqrt();
    assert!(
        (ratio / 4.0).ln().abs() < tol,
        "empirical factor {ratio} vs 4 (tolerance ±{:.1}%)",
        100.0 * tol
    );
}

#[test]
fn sampler_is_deterministic_and_seeded() {
    let cfg = config("TapScoopPour");
    let idx = index(xarm(), &cfg);
    let a: Vec<_> = (0..500).map(|d| plan_draw(&idx, &cfg, d)).collect();
    let b: Vec<_> = (0..500)
        .rev()
        .map(|d| plan_draw(&idx, &cfg, d))
        .rev()
        .collect();
    assert_eq!(
        a, b,
        "a draw does not depend on the order draws are made in"
    );
    let mut other = cfg.clone();
    other.seed = 1;
    let c: Vec<_> = (0..500).map(|d| plan_draw(&idx, &other, d).t).collect();
    assert_ne!(a.iter().map(|p| p.t).collect::<Vec<_>>(), c);
}

#[test]
fn each_mode_produces_exactly_its_inputs() {
    let base = config("TapScoopPour");
    let idx = index(xarm(), &base);
    let ep = &idx.episodes[2];
    let fps = idx.fps;
    for mode in Mode::ALL {
        let mut cfg = base.clone();
        cfg.mode = mode;
        for t in [0usize, 5, 150, 300, 450, ep.len - 1] {
            let p = plan_at(&idx, &cfg, 2, t, t as u64);
            assert_eq!(p.effective, mode);
            assert_eq!(p.label, ep.labels[t]);
            for s in &p.slots {
                assert_eq!(s.len(), cfg.frames_per_camera());
                assert_eq!(*s.last().unwrap(), Slot::Current { frame: t });
                let past = &s[..s.len() - 1];
                match mode {
                    Mode::Full | Mode::KeyframeOnly => {
                        assert_eq!(s.len(), 4);
                        assert!(past
                            .iter()
                            .all(|x| matches!(x, Slot::Pad | Slot::Keyframe { .. })));
                    }
                    Mode::TextOnly | Mode::NoMemory => assert!(past.is_empty()),
                    Mode::Video => {
                        assert_eq!(s.len(), 4);
                        for (i, x) in past.iter().enumerate() {
                            let back = ((3 - i) as f64 * 6.0 * fps).round() as usize;
                            assert_eq!(
                                *x,
                                Slot::Stride {
                                    frame: t.saturating_sub(back)
                                }
                            );
                        }
                    }
                }
            }
            match mode {
                Mode::Full | Mode::TextOnly => {
                    assert_eq!(p.history.as_deref(), Some(ep.history[t].as_str()))
                }
                Mode::KeyframeOnly | Mode::NoMemory => {
                    assert_eq!(p.history.as_deref(), Some("History: none"))
                }
                Mode::Video => assert_eq!(p.history, None),
            }
        }
    }
}

#[test]
fn dropout_blanks_what_it_should_at_its_rate() {
    let mut cfg = config("TapScoopPour");
    cfg.text_dropout = 0.3;
    cfg.keyframe_dropout = 0.6;
    let idx = index(xarm(), &cfg);
    let n = 20_000u64;
    let (mut td, mut kd, mut both) = (0u64, 0u64, 0u64);
    for d in 0..n {
        let p = plan_draw(&idx, &cfg, d);
        let ep = &idx.episodes[p.episode];
        td += p.text_dropped as u64;
        kd += p.keyframes_dropped as u64;
        both += (p.text_dropped && p.keyframes_dropped) as u64;
        if p.text_dropped {
            assert_eq!(p.history.as_deref(), Some("History: none"));
        } else {
            assert_eq!(p.history.as_deref(), Some(ep.history[p.t].as_str()));
        }
        for s in &p.slots {
            let pads = 3 - p.memory.len();
            assert!(
                s[..pads].iter().all(|x| *x == Slot::Pad),
                "pad count kept under dropout"
            );
            for (j, x) in s[pads..3].iter().enumerate() {
                match (p.keyframes_dropped, *x) {
                    (true, Slot::Dropped { event }) | (false, Slot::Keyframe { event, .. }) => {
                        assert_eq!(event, p.memory[j])
                    }
                    other => panic!("unexpected slot {other:?}"),
                }
            }
            assert_eq!(
                s[3],
                Slot::Current { frame: p.t },
                "the current frame survives dropout"
            );
        }
        let want = match (p.text_dropped, p.keyframes_dropped) {
            (false, false) => Mode::Full,
            (false, true) => Mode::TextOnly,
            (true, false) => Mode::KeyframeOnly,
            (true, true) => Mode::NoMemory,
        };
        assert_eq!(p.effective, want);
    }
    // Binomial rates within 5 sd; the two dropouts are independent.
    let close = |k: u64, p: f64| {
        ((k as f64 / n as f64) - p).abs() < 5.0 * (p * (1.0 - p) / n as f64).sqrt()
    };
    assert!(close(td, 0.3), "text dropout {td}/{n}");
    assert!(close(kd, 0.6), "keyframe dropout {kd}/{n}");
    assert!(close(both, 0.18), "joint dropout {both}/{n}");
}

#[test]
fn short_episode_gets_padded_actions_and_a_mask() {
    for pad in [ActionPad::RepeatLast, ActionPad::Zero] {
        let mut cfg = config("TapScoopPour");
        cfg.action_pad = pad;
        let ep_len = index(xarm(), &cfg).episodes[0].len;
        // Longer than the whole episode: every sample runs past its end.
        cfg.action_horizon = ep_len + 25;
        let idx = index(xarm(), &cfg);
        let ep = &idx.episodes[0];
        let ad = idx.action_dim;
        for t in [0, 1, ep.len / 2, ep.len - 1] {
            let p = plan_at(&idx, &cfg, 0, t, 0);
            assert_eq!(p.action_mask.len(), cfg.action_horizon);
            assert_eq!(p.actions.len(), cfg.action_horizon * ad);
            let valid = ep.len - t;
            assert!(
                p.action_mask[..valid].iter().all(|&m| m)
                    && p.action_mask[valid..].iter().all(|&m| !m)
            );
            assert_eq!(&p.actions[..valid * ad], &ep.actions[t * ad..]);
            let last = &ep.actions[(ep.len - 1) * ad..];
            for s in valid..cfg.action_horizon {
                let a = &p.actions[s * ad..(s + 1) * ad];
                match pad {
                    ActionPad::RepeatLast => assert_eq!(a, last),
                    ActionPad::Zero => assert!(a.iter().all(|&x| x == 0.0)),
                }
            }
            assert_eq!(
                p.state,
                ep.state[t * idx.state_dim..(t + 1) * idx.state_dim]
            );
        }
    }
    // Before any event the memory is all padding, black or the initial frame.
    let mut cfg = config("TapScoopPour");
    cfg.padding = Padding::Initial;
    let idx = index(xarm(), &cfg);
    let p = plan_at(&idx, &cfg, 0, 0, 0);
    assert_eq!(
        p.slots[0],
        vec![
            Slot::Initial,
            Slot::Initial,
            Slot::Initial,
            Slot::Current { frame: 0 }
        ]
    );
}

#[test]
fn panda_v30_samples() {
    let cfg = config("UpDown");
    let idx = index(panda(), &cfg);
    assert_eq!(idx.cameras.len(), 2);
    let p = plan_draw(&idx, &cfg, 7);
    assert_eq!(p.slots[0].len(), 3);
    assert!(!p.task.is_empty());
    assert!(idx.episodes.iter().all(|e| !e.windows.is_empty()));
    // keyframe_window 1: a keyframe is always the first labeled frame of its window.
    for d in 0..500 {
        let p = plan_draw(&idx, &cfg, d);
        let ep = &idx.episodes[p.episode];
        for s in &p.slots {
            for x in s {
                if let Slot::Keyframe { frame, .. } = x {
                    assert!(ep.windows.iter().any(|w| w.frames == vec![*frame]));
                }
            }
        }
    }
    let _ = unimem::samples::index::read_events(panda()).unwrap();
}
