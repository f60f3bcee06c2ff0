//! Small inline rule files exercising every primitive through the engine, plus labeler maps
//! (rotation, unwrap, conversions) and determinism.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use unimem::label::{
    label_signals, EpisodeLabels, LabelOptions, Labeler, RawColumn, RawEpisode, Signals, Task,
};

fn signals(n: usize, pairs: &[(&str, Vec<f64>)]) -> Signals {
    let mut map = BTreeMap::new();
    let mut units = BTreeMap::new();
    for (k, v) in pairs {
        assert_eq!(v.len(), n);
        map.insert(k.to_string(), v.clone());
        units.insert(k.to_string(), "raw".to_string());
    }
    Signals {
        episode_index: 0,
        fps: 10.0,
        len: n,
        map,
        units,
        absent: BTreeSet::new(),
    }
}

fn task(body: &str) -> Task {
    let text = format!("task: T\nsignals: {{a: raw, b: raw}}\nevents:\n  - {{id: 0, name: e0, phrase: p0}}\n  - {{id: 1, name: e1, phrase: p1}}\n{body}");
    Task::parse(&text, Path::new("tasks/T.yaml")).unwrap_or_else(|e| panic!("{e}\n{text}"))
}

/// The engine's diagnostics for `steps` (YAML lines under `steps:`) emitted at `emit`, with
/// `params` (a YAML mapping) and zero-width windows.
fn run(params: &str, steps: &str, emit: &str, s: &Signals) -> EpisodeLabels {
    let t = task(&format!(
        "params: {params}\nsteps:\n{steps}emit: [{emit}]\nwindows: {{default: {{back: 1, forward: 1}}}}\n"
    ));
    label_signals(&t, s, &LabelOptions { diagnostics: true }).unwrap()
}

// ---- frame primitives on one rising-then-falling signal and a gripper-like step ----

/// a: 0, 3, …, 27 (frames 0–9) then 27, 24, …, 0 (frames 10–19); b: +1 on [5, 15), else -1.
fn ramp_and_step() -> Signals {
    let n = 20;
    let a: Vec<f64> = (0..n)
        .map(|i| {
            if i < 10 {
                i as f64 * 3.0
            } else {
                (19 - i) as f64 * 3.0
            }
        })
        .collect();
    let b: Vec<f64> = (0..n)
        .map(|i| if (5..15).contains(&i) { 1.0 } else { -1.0 })
        .collect();
    signals(n, &[("a", a), ("b", b)])
}

/// [`run`] on [`ramp_and_step`]: the frames found, by step.
fn ramp_frames(steps: &str, emit_at: &str) -> BTreeMap<String, Option<usize>> {
    let emit = format!("{{event: e0, at: {emit_at}}}");
    run("{k0: 0}", steps, &emit, &ramp_and_step())
        .diagnostics
        .unwrap()
        .frames
}

const FLIPS: &str = "  flips: {sign_flips: {signal: b, edge: neg_to_pos}}
  unflips: {sign_flips: {signal: b, edge: pos_to_neg}}
";
const PEAK: &str = "  peak: {argmax: {signal: a}}\n";
const BAND: &str = "  band: {extremum_band: {signal: a, extremum: max, band: 6}}\n";

#[test]
fn sign_flips() {
    let d = run("{k0: 0}", FLIPS, "{event: e0, at: flips}", &ramp_and_step())
        .diagnostics
        .unwrap();
    assert_eq!(d.lists["flips"], vec![5]);
    assert_eq!(d.lists["unflips"], vec![15]);
}

#[test]
fn frame_indexes_a_list() {
    let f = ramp_frames(
        &format!(
            "{FLIPS}  first_flip: {{frame: \"flips[k0]\"}}\n  none: {{frame: \"flips[1]\"}}\n"
        ),
        "first_flip",
    );
    assert_eq!(f["first_flip"], Some(5));
    assert_eq!(f["none"], None); // one flip only: index 1 is not found
}

#[test]
fn first_of_is_half_open() {
    let f = ramp_frames(
        &format!(
            "{FLIPS}  first_flip: {{frame: \"flips[k0]\"}}
  next_unflip: {{first_of: {{list: unflips, from: first_flip + 1}}}}
  at_from: {{first_of: {{list: unflips, from: 15}}}}
  before_to: {{first_of: {{list: unflips, from: 0, to: 15}}}}
"
        ),
        "next_unflip",
    );
    assert_eq!(f["next_unflip"], Some(15));
    assert_eq!(f["at_from"], Some(15)); // from is inclusive
    assert_eq!(f["before_to"], None); // to is exclusive
}

#[test]
fn argmax() {
    let f = ramp_frames(
        &format!("{PEAK}  masked: {{argmax: {{signal: a, where: [{{signal: b, lt: 0}}]}}}}\n"),
        "peak",
    );
    assert_eq!(f["peak"], Some(9)); // tie 9/10 (27 each): the first
    assert_eq!(f["masked"], Some(4)); // b < 0 outside [5, 15)
}

#[test]
fn argmin() {
    let f = ramp_frames(
        &format!("{PEAK}  low_late: {{argmin: {{signal: a, from: peak}}}}\n"),
        "low_late",
    );
    assert_eq!(f["low_late"], Some(19));
}

#[test]
fn extremum_band() {
    let d = run(
        "{k0: 0}",
        &format!("{PEAK}{BAND}"),
        "{event: e0, at: peak}",
        &ramp_and_step(),
    )
    .diagnostics
    .unwrap();
    assert_eq!(d.values["band"], Some(21.0)); // max 27 - 6
}

#[test]
fn first_where() {
    let f = ramp_frames(
        &format!(
            "{PEAK}{BAND}  leave: {{first_where: {{from: peak, where: [{{signal: a, lt: band}}]}}}}
  never: {{first_where: {{where: [{{signal: a, gt: 1000}}], default: n - 1}}}}
  near0: {{first_where: {{from: 1, where: [{{signal: a, relative_to: 0, abs: true, le: 3}}]}}}}
"
        ),
        "leave",
    );
    assert_eq!(f["leave"], Some(13)); // a < 27 - 6 = 21 after the peak (a[12] = 21 is not < 21)
    assert_eq!(f["never"], Some(19));
    assert_eq!(f["near0"], Some(1)); // |3 - 0| <= 3
}

#[test]
fn first_where_relative_to_the_first_frame() {
    // what `return_to_start` did: back within 3 of a[0] after the peak
    let f = ramp_frames(
        &format!("{PEAK}  back: {{first_where: {{from: peak + 1, where: [{{signal: a, relative_to: 0, abs: true, le: 3}}]}}}}\n"),
        "back",
    );
    assert_eq!(f["back"], Some(18)); // a[18] = 3
}

#[test]
fn frame_expressions_replace_from_end_and_offset() {
    let f = ramp_frames(
        &format!(
            "{PEAK}  tail: {{frame: \"max(n - 5, 0)\"}}
  shifted: {{frame: \"clamp(peak + 30, 0, n - 1)\"}}
  shifted_lo: {{frame: \"clamp(peak - 30, 0, n - 1)\"}}
"
        ),
        "tail",
    );
    assert_eq!(f["tail"], Some(15));
    assert_eq!(f["shifted"], Some(19)); // clamped to n-1
    assert_eq!(f["shifted_lo"], Some(0));
}

#[test]
fn rise_peak() {
    let f = ramp_frames(
        "  rp: {rise_peak: {signal: a, from: 0, min_rise: 10, drop_tol: 4}}\n  late: {rise_peak: {signal: a, from: 0, to: 5, min_rise: 10, drop_tol: 4}}\n",
        "rp",
    );
    assert_eq!(f["rp"], Some(9));
    assert_eq!(f["late"], Some(4)); // to is exclusive: the running max of [0, 5)
}

#[test]
fn rise_onset() {
    let f = ramp_frames(
        "  onset: {rise_onset: {signal: a, from: 0, min_rise: 10, base_band: 3, drop_tol: 4}}\n",
        "onset",
    );
    assert_eq!(f["onset"], Some(1)); // valley 0, band 3: last frame <= 3 before the apex
}

#[test]
fn frame_expressions_read_scalars() {
    let d = run(
        "{k0: 0}",
        &format!(
            "{PEAK}{BAND}  halfway: {{frame: \"round(band / 2 / 3)\"}}
"
        ),
        "{event: e0, at: halfway}",
        &ramp_and_step(),
    )
    .diagnostics
    .unwrap();
    assert_eq!(d.frames["halfway"], Some(4)); // band 21 → 10.5 → /3 → 3.5 → round 4
}

// ---- activity stop, lift apex, plateau, crossings, run start on their own signals ----

fn short_signals() -> Signals {
    let a = vec![0.0, 0.0, 0.6, 0.9, 1.0, 1.0, 0.2, 0.2, 0.9, 0.1];
    let b = vec![0.0, 1.0, 1.0, -1.0, -1.0, 0.0, 0.0, 0.0, 0.0, 0.0];
    signals(10, &[("a", a), ("b", b)])
}

fn short_run(steps: &str, emit_at: &str) -> EpisodeLabels {
    let t = task(&format!(
        "steps:\n{steps}emit: [{{event: e0, at: {emit_at}}}]\nwindows: {{default: {{back: 0, forward: 0}}}}\n"
    ));
    label_signals(&t, &short_signals(), &LabelOptions { diagnostics: true }).unwrap()
}

const CLOSES: &str = "  closes: {threshold_crossings: {signal: a, threshold: 0.5, edge: close}}\n";
const APEX: &str = "  apex: {lift_apex: {signal: b, from: 1}}\n";
const STILL: &str =
    "  still: {first_where: {from: apex + 1, where: [{signal: b, abs: true, le: 0.0}]}}\n";

#[test]
fn threshold_crossings() {
    let t = task(&format!(
        "steps:
{CLOSES}  opens: {{threshold_crossings: {{signal: a, threshold: 0.5, edge: open}}}}
emit: [{{event: e0, at: closes}}, {{event: e1, at: \"opens\"}}]
expected_order: []
windows: {{default: {{back: 0, forward: 0}}}}
"
    ));
    let r = label_signals(&t, &short_signals(), &LabelOptions { diagnostics: true }).unwrap();
    let d = r.diagnostics.as_ref().unwrap();
    assert_eq!(d.lists["closes"], vec![2, 8]);
    assert_eq!(d.lists["opens"], vec![6, 9]);
    // frames-list emit: one event per crossing
    let e1: Vec<usize> = r
        .events
        .iter()
        .filter(|e| e.event == "e1")
        .map(|e| e.trigger)
        .collect();
    assert_eq!(e1, vec![6, 9]);
}

#[test]
fn plateau() {
    let r = short_run(
        &format!("{CLOSES}  plat: {{plateau: {{signal: a, from: \"closes[0]\", length: 10, tol: 0.05}}}}\n"),
        "plat",
    );
    assert_eq!(r.diagnostics.unwrap().frames["plat"], Some(4)); // max 1.0 in [2, 12): first >= 0.95
}

#[test]
fn lift_apex() {
    let r = short_run(
        &format!("{APEX}  cut: {{lift_apex: {{signal: b, from: 1, to: 3}}}}\n"),
        "apex",
    );
    let f = r.diagnostics.unwrap().frames;
    assert_eq!(f["apex"], Some(3));
    assert_eq!(f["cut"], None); // to is exclusive: the fall at 3 is outside [1, 3)
}

#[test]
fn first_where_settles() {
    let r = short_run(&format!("{APEX}{STILL}"), "still");
    assert_eq!(r.diagnostics.unwrap().frames["still"], Some(5));
}

#[test]
fn activity_stop() {
    let r = short_run(
        &format!(
            "{APEX}{STILL}  stop: {{activity_stop: {{signals: [b], from: 0, to: still, width: 40, threshold: 0.1}}}}\n"
        ),
        "stop",
    );
    assert_eq!(r.diagnostics.unwrap().frames["stop"], Some(5)); // last |b| > 0.1 before 5 is 4 → 5
}

#[test]
fn run_start() {
    let r = short_run(
        "  fall: {run_start: {from: 0, run: {signal: b, lt: 0, length: 2}, net: {signal: a, rise: 0.1}}}\n",
        "fall",
    );
    assert_eq!(r.diagnostics.unwrap().frames["fall"], Some(2)); // b[3], b[4] < 0 and a[4] - a[2] = 0.4 >= 0.1
}

#[test]
fn repeat_over_groups_takes_the_first_count() {
    let n = 40;
    let a: Vec<f64> = (0..n)
        .map(|i| if i % 10 < 2 { 10.0 } else { 0.0 })
        .collect();
    let t = task(
        r#"steps:
  groups: {mask_groups: {where: [{signal: a, gt: 5}], gap: 2}}
  cyc:
    repeat:
      over: groups
      count: 2
      steps:
        start: {frame: item.start}
emit: [{event: e0, at: cyc.start}]
windows: {default: {back: 0, forward: 0}}
"#,
    );
    let s = signals(n, &[("a", a.clone()), ("b", a)]);
    let r = label_signals(&t, &s, &LabelOptions { diagnostics: true }).unwrap();
    let d = r.diagnostics.unwrap();
    assert_eq!(d.groups["groups"].len(), 4);
    assert_eq!(d.lists["cyc.start"], vec![0, 10]);
    assert!(r.missing.is_empty());
}

#[test]
fn when_picks_one_event_of_a_pair_at_the_same_trigger() {
    // a: 0..20 rising; b: +1 on [5, 15)
    let t = task(
        "params: {mid: 10}
steps:
  flips: {sign_flips: {signal: b, edge: neg_to_pos}}
  unflips: {sign_flips: {signal: b, edge: pos_to_neg}}
  up: {frame: \"flips[0]\"}
  down: {frame: \"unflips[0]\"}
emit:
  - {event: e0, at: up, when: [{signal: a, lt: mid}]}
  - {event: e1, at: up, when: [{signal: a, ge: mid}]}
  - {event: e0, at: down, when: [{signal: a, lt: mid}]}
  - {event: e1, at: down, when: [{signal: a, ge: mid}]}
windows: {default: {back: 0, forward: 0}}
",
    );
    let a: Vec<f64> = (0..20).map(|i| i as f64).collect();
    let b: Vec<f64> = (0..20)
        .map(|i| if (5..15).contains(&i) { 1.0 } else { -1.0 })
        .collect();
    let r = label_signals(
        &t,
        &signals(20, &[("a", a), ("b", b)]),
        &LabelOptions::default(),
    )
    .unwrap();
    let got: Vec<(&str, usize)> = r
        .events
        .iter()
        .map(|e| (e.event.as_str(), e.trigger))
        .collect();
    assert_eq!(got, vec![("e0", 5), ("e1", 15)]); // a[5] = 5 < 10, a[15] = 15 >= 10
    assert!(r.missing.is_empty(), "{:?}", r.missing); // a guard that fails is not missing
}

#[test]
fn expected_order_defaults_to_the_emit_order() {
    let body = |order: &str| {
        format!(
            "steps:
  flips: {{sign_flips: {{signal: b, edge: neg_to_pos}}}}
  unflips: {{sign_flips: {{signal: b, edge: pos_to_neg}}}}
  up: {{frame: \"flips[0]\"}}
  down: {{frame: \"unflips[0]\"}}
emit: [{{event: e0, at: down}}, {{event: e1, at: up}}]
{order}windows: {{default: {{back: 0, forward: 0}}}}
"
        )
    };
    let a: Vec<f64> = (0..20).map(|i| i as f64).collect();
    let b: Vec<f64> = (0..20)
        .map(|i| if (5..15).contains(&i) { 1.0 } else { -1.0 })
        .collect();
    let s = signals(20, &[("a", a), ("b", b)]);
    // emit says down (15) then up (5): out of order by default
    let e = label_signals(&task(&body("")), &s, &LabelOptions::default()).unwrap_err();
    assert!(e.to_string().contains("out of order"), "{e}");
    // an explicit order, or none, overrides it
    let ok = label_signals(
        &task(&body("expected_order: [{at: up}, {at: down}]\n")),
        &s,
        &LabelOptions::default(),
    )
    .unwrap();
    assert_eq!(ok.events.len(), 2);
    assert!(label_signals(
        &task(&body("expected_order: []\n")),
        &s,
        &LabelOptions::default()
    )
    .is_ok());
}

#[test]
fn repeat_over_groups_with_carry_and_sliding_window_stats() {
    let n = 60;
    // a: three bumps above 5 at [10,14], [30,33], [50,52]
    let a: Vec<f64> = (0..n)
        .map(|i| {
            if (10..=14).contains(&i) || (30..=33).contains(&i) || (50..=52).contains(&i) {
                10.0 + (i % 3) as f64
            } else {
                0.0
            }
        })
        .collect();
    let b: Vec<f64> = (0..n).map(|i| (i as f64 * 0.5).sin()).collect();
    let t = task(
        r#"steps:
  groups: {mask_groups: {where: [{signal: a, gt: 5}], gap: 2}}
  cyc:
    repeat:
      over: groups
      count: 4
      carry: {prev: {init: 0, next: item.end}}
      steps:
        top: {argmax: {signal: a, from: item.start, to: item.end + 1}}
        gap_start: {frame: prev}
  win:
    sliding_window:
      width: 5
      tests:
        - {signal: a, stat: min, ge: 10}
        - {signal: a, stat: range, le: 2}
        - {signal: b, stat: frac_positive, ge: 0.0}
        - {signal: a, stat: mean, within: [10, 12], either_sign: true}
emit:
  - interleave: [{event: e0, at: cyc.top}, {event: e1, at: cyc.gap_start}]
expected_order: []
windows: {default: {back: 0, forward: 0}}
"#,
    );
    let s = signals(n, &[("a", a), ("b", b)]);
    let r = label_signals(&t, &s, &LabelOptions { diagnostics: true }).unwrap();
    let d = r.diagnostics.as_ref().unwrap();
    assert_eq!(d.groups["groups"], vec![[10, 14], [30, 33], [50, 52]]);
    assert_eq!(d.lists["cyc.top"], vec![11, 32, 50]); // 10 + i%3 peaks at i%3 == 2
    assert_eq!(d.lists["cyc.gap_start"], vec![0, 14, 33]); // carry: init 0, then the previous group's end
    assert_eq!(d.frames["win"], Some(10));
    let order: Vec<(&str, usize)> = r
        .events
        .iter()
        .map(|e| (e.event.as_str(), e.trigger))
        .collect();
    assert_eq!(
        order,
        vec![
            ("e0", 11),
            ("e1", 0),
            ("e0", 32),
            ("e1", 14),
            ("e0", 50),
            ("e1", 33)
        ]
    );
    // count 4 (and so expect 4) but only 3 groups: the fourth occurrence is missing
    assert_eq!(r.missing, vec!["e0#3", "e1#3"]);
    assert!(d
        .series
        .keys()
        .any(|k| k.starts_with("win.tests.1.range(a)")));
    // deterministic: same input, same output, byte for byte
    let again = label_signals(&t, &s, &LabelOptions { diagnostics: true }).unwrap();
    assert_eq!(
        serde_json::to_string(&r).unwrap(),
        serde_json::to_string(&again).unwrap()
    );
}

#[test]
fn labeler_conversions_rotation_and_unwrap() {
    let yaml = r#"labeler: test_map
match: {all: [pose]}
signals:
  x: {column: pose, index: 0, unit: mm, convert: m_to_mm}
  roll: {column: pose, rotation: {kind: quat_xyzw, start: 1, component: roll}, unit: deg}
  yaw_u: {column: pose, index: 5, unit: deg, convert: rad_to_deg, unwrap: true}
  neg: {column: pose, index: 0, unit: raw, scale: -2, offset: 1}
  opt: {column: [missing_a, missing_b], unit: flag, optional: true}
"#;
    let lab = Labeler::parse(yaml, Path::new("labelers/test_map.yaml")).unwrap();
    let h = std::f64::consts::FRAC_1_SQRT_2;
    let yaw = [3.0, 3.1, -3.1, -3.0];
    let mut values = Vec::new();
    for (f, y) in yaw.iter().enumerate() {
        values.extend([0.001 * f as f64, h, 0.0, 0.0, h, *y]);
    }
    let mut columns = BTreeMap::new();
    columns.insert("pose".to_string(), RawColumn { dim: 6, values });
    let ep = RawEpisode {
        episode_index: 3,
        fps: 10.0,
        len: 4,
        columns,
    };
    let s = lab.extract(&ep, None).unwrap();
    assert!((s.map["x"][2] - 2.0).abs() < 1e-9);
    assert!(s.map["roll"].iter().all(|r| (r - 90.0).abs() < 1e-9));
    let yu = &s.map["yaw_u"];
    assert!(yu.windows(2).all(|w| (w[1] - w[0]).abs() < 10.0), "{yu:?}"); // no 360° jump
    assert!((yu[2] - (-3.1f64).to_degrees() - 360.0).abs() < 1e-9);
    assert!((s.map["neg"][1] - (1.0 - 0.002)).abs() < 1e-12);
    assert!(s.absent.contains("opt"));
    // bad labeler files
    let e = Labeler::parse(
        &yaml.replace("unit: mm", "unit: cm"),
        Path::new("labelers/test_map.yaml"),
    )
    .unwrap_err();
    assert!(
        e.to_string().starts_with("labelers/test_map.yaml:4:")
            && e.message.contains("unknown unit `cm`"),
        "{e}"
    );
    let e = Labeler::parse(
        &yaml.replace("unit: raw, scale", "unit: raw, unwrap: true, scale"),
        Path::new("l.yaml"),
    )
    .unwrap_err();
    assert!(e.message.contains("`unwrap` needs unit deg or rad"), "{e}");
    let e = Labeler::parse(&yaml.replace("index: 5", "indx: 5"), Path::new("l.yaml")).unwrap_err();
    assert!(
        e.line == 6 && e.column == 25 && e.message.contains("unknown field `indx`"),
        "{e}"
    );
    // a rotation needing more dims than the column has
    let mut ep2 = ep.clone();
    ep2.columns.insert(
        "pose".into(),
        RawColumn {
            dim: 2,
            values: vec![0.0; 8],
        },
    );
    let e = lab.extract(&ep2, None).unwrap_err().to_string();
    assert!(
        e.contains("episode 3") && e.contains("pose") && e.contains("dimension"),
        "{e}"
    );
}
