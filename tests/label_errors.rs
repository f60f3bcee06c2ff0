//! Bad rule files and bad episodes: clear errors naming file:line:column, or episode and frame.

mod label_support;

use label_support::*;
use unimem::label::{label_episode, LabelError, LabelOptions, Outcome};

fn opts() -> LabelOptions {
    LabelOptions::default()
}

fn line_of(text: &str, needle: &str) -> usize {
    text.lines().position(|l| l.contains(needle)).unwrap() + 1
}

/// 1-based line and column of the first occurrence of `needle`.
fn pos_of(text: &str, needle: &str) -> (usize, usize) {
    let line = line_of(text, needle);
    let col = text.lines().nth(line - 1).unwrap().find(needle).unwrap() + 1;
    (line, col)
}

#[test]
fn typo_in_a_key_gives_line_and_column() {
    let text =
        task_text("TapScoopPour").replace("      width: scoop_width", "      widht: scoop_width");
    let e = parse_task(&text, "TapScoopPour").unwrap_err();
    let line = line_of(&text, "widht: scoop_width");
    assert_eq!(e.line, line, "{e}");
    assert_eq!(e.column, 7, "{e}");
    let s = e.to_string();
    assert!(
        s.starts_with(&format!("tasks/TapScoopPour.yaml:{line}:7: ")),
        "{s}"
    );
    assert!(
        s.contains("unknown field `widht`") && s.contains("width"),
        "{s}"
    );
}

#[test]
fn typo_in_a_signal_name_points_at_the_key() {
    let text = task_text("TapScoopPour").replace(
        "{signal: yaw, stat: std, le: yaw_std_max}",
        "{signal: yaww, stat: std, le: yaw_std_max}",
    );
    let e = parse_task(&text, "TapScoopPour").unwrap_err();
    assert_eq!(e.line, line_of(&text, "signal: yaww"), "{e}");
    let col = text
        .lines()
        .nth(e.line - 1)
        .unwrap()
        .find("signal: yaww")
        .unwrap()
        + 1;
    assert_eq!(e.column, col, "{e}");
    assert!(
        e.message.contains("unknown signal `yaww`") && e.message.contains("roll"),
        "{e}"
    );
}

#[test]
fn typo_in_a_primitive_and_an_expression() {
    let text = task_text("TapScoopPour").replace("    sliding_window:", "    sliding_windw:");
    let e = parse_task(&text, "TapScoopPour").unwrap_err();
    assert_eq!((e.line, e.column), pos_of(&text, "sliding_windw:"), "{e}");
    assert!(
        e.message.contains("unknown variant `sliding_windw`")
            && e.message.contains("sliding_window"),
        "{e}"
    );

    let text = task_text("TapScoopPour").replace(
        "frame: min(scoop_window + scoop_anchor, n - 1)",
        "frame: min(scoop_windw + scoop_anchor, n - 1)",
    );
    let e = parse_task(&text, "TapScoopPour").unwrap_err();
    assert_eq!(
        (e.line, e.column),
        pos_of(&text, "frame: min(scoop_windw"),
        "{e}"
    );
    assert!(e.message.contains("unknown name `scoop_windw`"), "{e}");

    let text = task_text("TapScoopPour").replace(
        "frame: min(scoop_window + scoop_anchor, n - 1)",
        "frame: min(scoop_window + , n - 1)",
    );
    let e = parse_task(&text, "TapScoopPour").unwrap_err();
    assert!(e.message.contains("bad expression"), "{e}");
    assert_eq!(
        (e.line, e.column),
        pos_of(&text, "frame: min(scoop_window + ,"),
        "{e}"
    );
}

/// Each retired spelling, written into a shipped task file, fails at load with its own line
/// and column and a message that names the replacement.
#[test]
fn retired_spellings_name_their_replacement() {
    let cases: &[(&str, &str, &str, &str, &str)] = &[
        // (task, shipped text, retired text, the key the error points at, the message part)
        (
            "UpDown",
            "    frame: \"closes[0]\"",
            "    nth: {list: closes, k: 0}",
            "nth:",
            "use `frame: \"LIST[K]\"`",
        ),
        (
            "TapScoopPour",
            "    first_of: {list: closes, from: tap + 1}",
            "    first_after: {list: closes, after: tap}",
            "first_after:",
            "renamed `first_of`",
        ),
        (
            "UpDown",
            "    lift_apex: {signal: dz, from: grab + 1}",
            "    lift_apex: {signal: dz, after: grab}",
            "after:",
            "`after: X` became `from: X + 1`",
        ),
        (
            "HammerMeasure",
            "{signal: z_smooth, from: extend,",
            "{signal: z_smooth, start: extend,",
            "start: extend",
            "`start` became `from`",
        ),
        (
            "TableClean",
            "{signal: grip, from: \"closes[0]\"",
            "{signal: grip, at: \"closes[0]\"",
            "at: \"closes[0]\"",
            "`at` became `from`",
        ),
        (
            "OccludedTap",
            "    frame: max(n - tap_from_end, 0)",
            "    from_end: {frames: tap_from_end}",
            "from_end: {",
            "use `frame: max(n - K, 0)`",
        ),
        (
            "BeanScoop",
            "      gap: 30\n",
            "      gap: 30\n      max_groups: 3\n",
            "max_groups:",
            "takes the first `count`",
        ),
        (
            "UpDown3Times",
            "      count: 4\n",
            "      count: 4\n      max: 4\n",
            "max: 4",
            "`max` was removed",
        ),
        (
            "UpDown",
            "    history: {delay: after_window}",
            "    history_delay: after_window",
            "history_delay: after_window",
            "use `history: {delay: ...}`",
        ),
        (
            "UpDown",
            "    first_where: {from: retract + 1, where: [{signal: dz, abs: true, le: 0.000001}]}",
            "    settle: {signal: dz, after: retract, tol: 0.000001}",
            "settle:",
            "`settle` was removed: use `first_where",
        ),
    ];
    for (task, new, old, key, msg) in cases {
        let shipped = task_text(task);
        assert!(
            shipped.contains(new),
            "{task}: `{new}` is not in the shipped file"
        );
        parse_task(&shipped, task).unwrap_or_else(|e| panic!("{task}: {e}"));
        let text = shipped.replacen(new, old, 1);
        let e = parse_task(&text, task).unwrap_err();
        let (line, col) = pos_of(&text, key);
        assert_eq!((e.line, e.column), (line, col), "{task} `{old}`: {e}");
        assert!(e.message.contains(msg), "{task} `{old}`: {e}");
        assert!(
            e.to_string()
                .starts_with(&format!("tasks/{task}.yaml:{line}:{col}: ")),
            "{e}"
        );
    }
}

#[test]
fn a_bad_when_guard_points_at_its_line() {
    let text = task_text("OccludedTap").replacen(
        "when: [{signal: y, gt: left_min_y}]",
        "when: [{signal: yy, gt: left_min_y}]",
        1,
    );
    let e = parse_task(&text, "OccludedTap").unwrap_err();
    assert_eq!(e.line, line_of(&text, "signal: yy"), "{e}");
    assert!(e.message.contains("unknown signal `yy`"), "{e}");
    let text = task_text("OccludedTap").replacen(
        "when: [{signal: y, gt: left_min_y}]",
        "when: [{signal: y}]",
        1,
    );
    let e = parse_task(&text, "OccludedTap").unwrap_err();
    assert_eq!(e.line, line_of(&text, "when: [{signal: y}]"), "{e}");
    assert!(e.message.contains("has no bound"), "{e}");
}

#[test]
fn unknown_event_cycle_and_bad_parameter() {
    let text = task_text("TapScoopPour").replace(
        "  - {event: pour, at: pour}",
        "  - {event: pours, at: pour}",
    );
    let e = parse_task(&text, "TapScoopPour").unwrap_err();
    assert_eq!((e.line, e.column), pos_of(&text, "event: pours"), "{e}");
    assert!(
        e.message.contains("unknown event `pours`") && e.message.contains("place"),
        "{e}"
    );

    let text = task_text("TapScoopPour").replace(
        "    first_of: {list: closes, from: tap + 1}",
        "    first_of: {list: closes, from: grab + 1}",
    );
    let e = parse_task(&text, "TapScoopPour").unwrap_err();
    // steps are visited by name, so the cycle is found from `grab` and reported at its key
    assert_eq!(
        e.message, "cycle in step references: grab -> grab_close -> grab",
        "{e}"
    );
    let line = text.lines().position(|l| l == "  grab:").unwrap() + 1;
    assert_eq!((e.line, e.column), (line, 3), "{e}");
    assert_eq!(
        e.to_string(),
        format!("tasks/TapScoopPour.yaml:{line}:3: {}", e.message)
    );

    let text = task_text("TapScoopPour").replace("      width: scoop_width", "      width: 0");
    let e = parse_task(&text, "TapScoopPour").unwrap_err();
    assert_eq!((e.line, e.column), pos_of(&text, "width: 0"), "{e}");
    assert!(
        e.message
            .contains("width must be a whole number of frames, at least 1 (got 0)"),
        "{e}"
    );

    let text = task_text("TapScoopPour").replace("      width: scoop_width", "      width: -4");
    let e = parse_task(&text, "TapScoopPour").unwrap_err();
    assert_eq!((e.line, e.column), pos_of(&text, "width: -4"), "{e}");
    assert!(e.message.contains("(got -4)"), "{e}");

    // a tunable parameter set outside its range, and a range that is empty
    let e = task("TapScoopPour")
        .configure(None, &[("close_threshold".into(), "0.9".into())])
        .unwrap_err();
    assert!(
        e.message
            .contains("value 0.9 is outside its tunable range [0.05, 0.75]"),
        "{e}"
    );
    let text = task_text("TapScoopPour").replace(
        "tunable: {min: 220, max: 300, step: 5}",
        "tunable: {min: 300, max: 220, step: 5}",
    );
    let e = parse_task(&text, "TapScoopPour").unwrap_err();
    assert_eq!(e.line, line_of(&text, "min: 300, max: 220"), "{e}");
    assert!(e.message.contains("range [300, 220] is empty"), "{e}");

    let e = task("TapScoopPour")
        .configure(Some("papr"), &[])
        .unwrap_err();
    assert!(
        e.message.contains("unknown profile `papr`") && e.message.contains("paper"),
        "{e}"
    );
    let e = task("TapScoopPour")
        .configure(None, &[("tbb".into(), "2".into())])
        .unwrap_err();
    assert!(
        e.message.contains("unknown parameter `tbb`") && e.message.contains("tb"),
        "{e}"
    );
}

#[test]
fn semantic_errors_in_windows_history_and_profiles_have_lines() {
    let text = task_text("TapScoopPour").replace(
        "  pour: {back: tb + 15, forward: tf - 30}",
        "  poor: {back: tb + 15, forward: tf - 30}",
    );
    let e = parse_task(&text, "TapScoopPour").unwrap_err();
    assert_eq!((e.line, e.column), pos_of(&text, "poor: {back"), "{e}");
    assert!(e.message.contains("window for unknown event `poor`"), "{e}");
    let text = task_text("TapScoopPour").replace("    params: {tb: 5}", "    params: {tbx: 5}");
    let e = task("TapScoopPour");
    let t = parse_task(&text, "TapScoopPour").unwrap(); // profiles are checked when chosen
    let err = t.configure(Some("function_defaults"), &[]).unwrap_err();
    assert_eq!((err.line, err.column), pos_of(&text, "tbx: 5"), "{err}");
    assert!(err.message.contains("unknown parameter `tbx`"), "{err}");
    let text = task_text("TapScoopPour").replace(
        "  grab: {back: tb - 5, forward: tf - 30}",
        "  grab: {back: grab - 5, forward: tf - 30}",
    );
    let err = parse_task(&text, "TapScoopPour").unwrap_err();
    assert_eq!(
        (err.line, err.column),
        pos_of(&text, "back: grab - 5"),
        "{err}"
    );
    assert!(err.message.contains("`grab` is not a parameter"), "{err}");
    assert!(
        e.describe().contains("scooped beans")
            && e.describe().contains("profiles: function_defaults, paper")
    );
}

#[test]
fn labeler_without_a_task_signal_is_a_check_error() {
    let e = task("TapScoopPour")
        .check_labeler(&labeler("panda_samples"))
        .unwrap_err();
    assert!(
        e.message.contains("has no signal `human_event`")
            || e.message.contains("has no signal `grip`"),
        "{e}"
    );
    let e = unimem::label::check(&task_path("UpDown"), Some(&labeler("xarm_samples"))).unwrap_err();
    assert!(
        e.to_string().contains("UpDown.yaml:") && e.message.contains("no signal"),
        "{e}"
    );
    assert!(unimem::label::check(&task_path("UpDown"), Some(&labeler("libero_lerobot"))).is_ok());
}

#[test]
fn duplicate_tap_marker_warns_and_uses_the_first() {
    let mut e = tapscooppour_episode();
    let h = e.human_event.as_mut().unwrap();
    h[150] = 1.0;
    let r = label_episode(
        &task("TapScoopPour"),
        &labeler("xarm_samples"),
        &e.episode(4),
        &opts(),
    )
    .unwrap();
    assert_eq!(triggers(&r, "tap"), vec![100]);
    let w = r
        .warnings
        .iter()
        .find(|w| w.contains("markers"))
        .expect("a duplicate-marker warning");
    assert!(
        w.contains("episode 4")
            && w.contains("2 `human_event` markers")
            && w.contains("100, 150")
            && w.contains("using the first"),
        "{w}"
    );
}

#[test]
fn missing_event_follows_the_policy() {
    // no scoop: z never goes low
    let mut e = tapscooppour_episode();
    e.z = vec![300.0; e.n];
    let lab = labeler("xarm_samples");
    let r = label_episode(&task("TapScoopPour"), &lab, &e.episode(5), &opts()).unwrap();
    assert_eq!(r.outcome, Outcome::Warned);
    assert_eq!(r.missing, vec!["scoop", "pour"]);
    assert!(
        r.warnings
            .iter()
            .any(|w| w.contains("episode 5") && w.contains("MISSING scoop, pour")),
        "{:?}",
        r.warnings
    );
    // place falls back to the first open after the grab
    assert_eq!(triggers(&r, "place"), vec![911]);
    assert_eq!(r.labels[911], 4);

    let skip = parse_task(
        &task_text("TapScoopPour").replace("missing: warn", "missing: skip"),
        "TapScoopPour",
    )
    .unwrap();
    let r = label_episode(&skip, &lab, &e.episode(5), &opts()).unwrap();
    assert_eq!(r.outcome, Outcome::Skipped);

    let fail = parse_task(
        &task_text("TapScoopPour").replace("missing: warn", "missing: fail"),
        "TapScoopPour",
    )
    .unwrap();
    let err = label_episode(&fail, &lab, &e.episode(5), &opts()).unwrap_err();
    assert!(
        matches!(&err, LabelError::MissingEvents { episode: 5, missing, .. } if missing == &vec!["scoop".to_string(), "pour".to_string()]),
        "{err}"
    );
    assert!(err.to_string().contains("episode 5"));

    // no flag column at all: the tap (and all that follows it) is missing, with a warning naming it
    let mut e = tapscooppour_episode();
    e.human_event = None;
    let r = label_episode(&task("TapScoopPour"), &lab, &e.episode(6), &opts()).unwrap();
    assert_eq!(r.missing, vec!["tap", "grab", "scoop", "pour", "place"]);
    assert!(r.labels.iter().all(|&l| l == -1));
    assert!(
        r.warnings
            .iter()
            .any(|w| w.contains("`human_event`") && w.contains("does not have")),
        "{:?}",
        r.warnings
    );
}

#[test]
fn nan_in_a_signal_names_episode_and_frame() {
    let mut e = tapscooppour_episode();
    e.z[500] = f64::NAN;
    let err = label_episode(
        &task("TapScoopPour"),
        &labeler("xarm_samples"),
        &e.episode(7),
        &opts(),
    )
    .unwrap_err();
    assert_eq!(
        err,
        LabelError::NanInSignal {
            episode: 7,
            signal: "z".into(),
            column: "observation.state".into(),
            frame: 500
        }
    );
    assert_eq!(
        err.to_string(),
        "episode 7: NaN in signal `z` (column `observation.state`) at frame 500"
    );
    // a NaN in a column the task does not read is ignored
    let mut e = tapscooppour_episode();
    e.x[10] = f64::NAN;
    assert!(label_episode(
        &task("TapScoopPour"),
        &labeler("xarm_samples"),
        &e.episode(7),
        &opts()
    )
    .is_ok());
}

#[test]
fn missing_signal_column() {
    let mut ep = tapscooppour_episode().episode(8);
    ep.columns.remove("observation.gripper_position");
    let err = label_episode(
        &task("TapScoopPour"),
        &labeler("xarm_samples"),
        &ep,
        &opts(),
    )
    .unwrap_err();
    let s = err.to_string();
    assert!(
        matches!(err, LabelError::MissingSignal { episode: 8, .. }),
        "{s}"
    );
    assert!(
        s.contains("episode 8")
            && s.contains("`grip`")
            && s.contains("observation.gripper_position")
            && s.contains("observation.state"),
        "{s}"
    );
    // a column with the wrong shape
    let mut ep = tapscooppour_episode().episode(8);
    ep.columns
        .get_mut("observation.state")
        .unwrap()
        .values
        .pop();
    let s = label_episode(
        &task("TapScoopPour"),
        &labeler("xarm_samples"),
        &ep,
        &opts(),
    )
    .unwrap_err()
    .to_string();
    assert!(
        s.contains("episode 8") && s.contains("observation.state"),
        "{s}"
    );
}

#[test]
fn too_short_episode() {
    let n = 30;
    let e = Xarm::new(n);
    let err = label_episode(
        &task("TapScoopPour"),
        &labeler("xarm_samples"),
        &e.episode(9),
        &opts(),
    )
    .unwrap_err();
    assert!(
        matches!(
            err,
            LabelError::TooShort {
                episode: 9,
                len: 30,
                ..
            }
        ),
        "{err}"
    );
    assert!(
        err.to_string()
            .contains("episode 9: 30 frames is shorter than"),
        "{err}"
    );
    // the sliding window has its own check when the label windows are shorter
    let n = 39;
    let mut e = Xarm::new(n);
    e.human_event = Some(vec![0.0; n]);
    let err = label_episode(
        &task("TapScoopPour"),
        &labeler("xarm_samples"),
        &e.episode(9),
        &opts(),
    )
    .unwrap_err();
    assert!(
        err.to_string()
            .contains("40-frame window of step `scoop_window`"),
        "{err}"
    );
    let err = label_episode(
        &task("UpDown"),
        &labeler("panda_samples"),
        &Panda::new(20).episode(10),
        &opts(),
    )
    .unwrap_err();
    assert!(
        matches!(
            err,
            LabelError::TooShort {
                episode: 10,
                len: 20,
                needed: 41,
                ..
            }
        ),
        "{err}"
    );
}

#[test]
fn events_out_of_order() {
    // the gripper opens (place) 100 frames after the scoop, before the pour minimum
    let mut e = tapscooppour_episode();
    e.grip = gripper(e.n, &[(200, 420)]);
    let err = label_episode(
        &task("TapScoopPour"),
        &labeler("xarm_samples"),
        &e.episode(11),
        &opts(),
    )
    .unwrap_err();
    assert_eq!(
        err,
        LabelError::OutOfOrder {
            episode: 11,
            earlier: "pour".into(),
            earlier_frame: 650,
            later: "place".into(),
            later_frame: 431
        }
    );
    assert!(err.to_string().contains("episode 11: events out of order: `place` at frame 431 comes before `pour` at frame 650"), "{err}");
    // the policy can make it a warning
    let warn = parse_task(
        &task_text("TapScoopPour").replace("missing: warn", "missing: warn\nout_of_order: warn"),
        "TapScoopPour",
    )
    .unwrap();
    let r = label_episode(&warn, &labeler("xarm_samples"), &e.episode(11), &opts()).unwrap();
    assert!(
        r.warnings
            .iter()
            .any(|w| w.contains("events out of order") && w.contains("frame 431")),
        "{:?}",
        r.warnings
    );
    assert_eq!(r.outcome, Outcome::Complete);
}
