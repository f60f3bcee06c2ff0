//! Detections against a truth file: precision/recall at ±k, frame errors, false positives.

mod label_support;

use label_support::*;
use unimem::label::eval::{evaluate, Truth};
use unimem::label::{label_episode, LabelOptions};

#[test]
fn eval_scores_against_truth_json() {
    let n = 200;
    let lab = labeler("panda_samples");
    let t = task("UpDown");
    let mut results = Vec::new();
    for (i, shift) in [0usize, 10].iter().enumerate() {
        let mut e = Panda::new(n);
        e.grip_cmd = steps(n, -1.0, &[(50 + shift, 1.0), (150, -1.0)]);
        e.dz = steps(
            n,
            0.0,
            &[(60 + shift, 0.5), (80 + shift, -0.5), (100 + shift, 0.0)],
        );
        results
            .push(label_episode(&t, &lab, &e.episode(i as i64), &LabelOptions::default()).unwrap());
    }
    // episode 0 exact; episode 1: retract truth 3 frames off (outside ±2), no place truth;
    // episode 2 in the truth only.
    let truth_json = r#"{"task": "UpDown", "episodes": [
        {"episode_index": 0, "events": [{"event": "grab", "frame": 50}, {"event": "retract", "frame": 81}, {"event": "place", "frame": 100}]},
        {"episode_index": 1, "events": [{"event": "grab", "frame": 60}, {"event": "retract", "frame": 93}]},
        {"episode_index": 2, "events": [{"event": "grab", "frame": 5}]}
    ]}"#;
    let dir = std::env::temp_dir().join(format!("unimem-label-eval-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join("truth.json");
    std::fs::write(&p, truth_json).unwrap();
    let truth = Truth::load(&p).unwrap();
    let rep = evaluate("UpDown", &results, &truth, 2);
    assert_eq!(rep.episodes, 2);
    assert_eq!(rep.unlabeled_episodes, vec![2]);
    let by = |e: &str| rep.events.iter().find(|s| s.event == e).unwrap().clone();
    let g = by("grab");
    assert_eq!(
        (
            g.truths,
            g.detections,
            g.true_positives,
            g.precision,
            g.recall
        ),
        (2, 2, 2, 1.0, 1.0)
    );
    assert_eq!(g.max_abs_error, Some(0));
    let r = by("retract");
    assert_eq!(
        (r.true_positives, r.false_positives, r.false_negatives),
        (1, 1, 1)
    );
    assert_eq!(r.mean_abs_error, Some(2.0)); // |80-81| and |90-93|
    assert_eq!(r.max_abs_error, Some(3));
    let pl = by("place");
    assert_eq!(
        (
            pl.truths,
            pl.detections,
            pl.true_positives,
            pl.false_positives
        ),
        (1, 2, 1, 1)
    );
    assert!((pl.precision - 0.5).abs() < 1e-12 && pl.recall == 1.0);
    assert!(rep.false_positives.iter().any(|m| m.episode_index == 1
        && m.event == "place"
        && m.frame == 110
        && m.paired_with.is_none()));
    assert!(rep.false_positives.iter().any(|m| m.episode_index == 1
        && m.event == "retract"
        && m.frame == 90
        && m.paired_with == Some(93)));
    // with k = 3 the off-by-3 retract counts
    assert_eq!(
        evaluate("UpDown", &results, &truth, 3)
            .events
            .iter()
            .find(|s| s.event == "retract")
            .unwrap()
            .true_positives,
        2
    );
    let table = rep.table();
    assert!(
        table.contains("retract")
            && table.contains("false positive: episode 1 `place` at frame 110"),
        "{table}"
    );
    let json = serde_json::to_string(&rep).unwrap();
    assert!(json.contains("\"precision\""));
    assert!(Truth::load(&dir.join("nope.json")).is_err());
    std::fs::write(&p, "{\"episodes\": [{\"episode_index\": 0}]}").unwrap();
    let e = format!("{:#}", Truth::load(&p).unwrap_err());
    assert!(e.contains("truth.json") && e.contains("events"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn run_summary_and_event_rows() {
    use unimem::label::summary::{event_rows, RunSummary};
    let n = 200;
    let lab = labeler("panda_samples");
    let t = task("UpDown");
    let mut sum = RunSummary::default();
    let mut e = Panda::new(n);
    e.grip_cmd = steps(n, -1.0, &[(50, 1.0), (150, -1.0)]);
    e.dz = steps(n, 0.0, &[(60, 0.5), (80, -0.5), (100, 0.0)]);
    let r = label_episode(&t, &lab, &e.episode(0), &LabelOptions::default()).unwrap();
    let rows = event_rows(&r);
    assert_eq!(rows.len(), 3);
    assert_eq!(
        (
            rows[1].event.as_str(),
            rows[1].trigger,
            rows[1].window_start,
            rows[1].window_end,
            rows[1].history_from
        ),
        ("retract", 80, Some(55), Some(95), 88)
    );
    sum.add(&r);
    // no grab at all: everything missing
    let r2 = label_episode(
        &t,
        &lab,
        &Panda::new(n).episode(1),
        &LabelOptions::default(),
    )
    .unwrap();
    sum.add(&r2);
    let err = label_episode(
        &t,
        &lab,
        &Panda::new(10).episode(2),
        &LabelOptions::default(),
    )
    .unwrap_err();
    sum.add_error(&err);
    assert_eq!(sum.episodes, 3);
    assert_eq!(sum.found["grab"], 1);
    assert_eq!(sum.missing[&1], vec!["grab", "retract", "place"]);
    let text = sum.render();
    assert!(
        text.contains("episodes with missing events: 1") && text.contains("episode 2: 10 frames"),
        "{text}"
    );
}
