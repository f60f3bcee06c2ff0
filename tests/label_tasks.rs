//! Each of the nine tasks on synthetic episodes whose true event frames are known by
//! construction; detections must be within ±2 frames.

mod label_support;

use label_support::*;
use unimem::label::{label_episode, LabelOptions, Outcome};

fn opts() -> LabelOptions {
    LabelOptions { diagnostics: true }
}

#[test]
fn tapscooppour() {
    let r = label_episode(
        &task("TapScoopPour"),
        &labeler("xarm_samples"),
        &tapscooppour_episode().episode(0),
        &opts(),
    )
    .unwrap();
    assert_eq!(r.outcome, Outcome::Complete, "{:?}", r.warnings);
    assert_within(
        &r,
        &[
            ("tap", &[100]),
            ("grab", &[215]),
            ("scoop", &[333]),
            ("pour", &[650]),
            ("place", &[911]),
        ],
    );
    // windows: tap [t+5, t+31], grab [t+4, t+20], scoop [t+29, t+60], pour [t-16, t+20], place [t-1, t+20]
    let w: Vec<_> = r.events.iter().map(|e| e.window.unwrap()).collect();
    assert_eq!(
        w,
        vec![[105, 131], [219, 235], [362, 393], [634, 670], [910, 931]]
    );
    assert_eq!(r.labels[104], -1);
    assert_eq!(r.labels[105], 0);
    assert_eq!(r.labels[131], 0);
    assert_eq!(r.labels[362], 2);
    // each phrase appears right after its window
    assert_eq!(r.history.frame(131), "History: none");
    assert_eq!(r.history.frame(132), "History: human tap");
    assert_eq!(
        r.history.frame(1199),
        "History: human tap, grabbed spoon, scooped beans, poured beans, placed spoon"
    );
    let d = r.diagnostics.as_ref().unwrap();
    assert_eq!(d.frames["scoop_window"], Some(303));
    assert!(d.series.contains_key("dpitch"));
    assert!(d
        .series
        .keys()
        .any(|k| k == "scoop_window.tests.4.count_positive(dpitch)"));
}

#[test]
fn tapscooppour_paper_profile_is_one_option_away() {
    let t = task("TapScoopPour").configure(Some("paper"), &[]).unwrap();
    let r = label_episode(
        &t,
        &labeler("xarm_samples"),
        &tapscooppour_episode().episode(0),
        &opts(),
    )
    .unwrap();
    assert_within(&r, &[("scoop", &[342])]); // end of the 40-frame window: 303 + 39
    assert!(r
        .events
        .iter()
        .all(|e| e.window.unwrap() == [e.trigger - 5, e.trigger + 20]));
    let t = task("TapScoopPour")
        .configure(None, &[("tb".into(), "5".into())])
        .unwrap();
    let r = label_episode(
        &t,
        &labeler("xarm_samples"),
        &tapscooppour_episode().episode(0),
        &opts(),
    )
    .unwrap();
    assert_eq!(r.events[1].window, Some([215, 235])); // function default: grab [t, t+20]
}

/// HammerMeasure at 20 fps, 1000 frames.
/// - grab plateau at 115 (close over [100, 115]); open over [800, 815] → place 811;
/// - y falls 300 → 0 over [200, 250] and rises back over [700, 750]: y_thr = 70, region ends at 712;
/// - x holds 500 until 400, falls 2 mm/frame to 300 at 500, holds until 600: smoothed dx < 0 from
///   399, so the 10-step run starts at 398 (attach); extend = first min of x = 500;
/// - z holds 250 (< 280 mm), rises 2 mm/frame from 620 to 300 at 645, falls back by 670: the last
///   smoothed frame within 10 mm of the valley is 625 (retract).
#[test]
fn hammermeasure() {
    let n = 1000;
    let mut e = Xarm::new(n);
    e.grip = gripper(n, &[(100, 800)]);
    e.y = ramp(n, &[(200, 300.0), (250, 0.0), (700, 0.0), (750, 300.0)]);
    e.x = ramp(n, &[(400, 500.0), (500, 300.0), (600, 300.0), (650, 500.0)]);
    e.z = ramp(n, &[(620, 250.0), (645, 300.0), (670, 250.0)]);
    let r = label_episode(
        &task("HammerMeasure"),
        &labeler("xarm_samples"),
        &e.episode(3),
        &opts(),
    )
    .unwrap();
    assert_eq!(r.outcome, Outcome::Complete, "{:?}", r.warnings);
    assert_within(
        &r,
        &[
            ("grab", &[115]),
            ("attach", &[398]),
            ("extend", &[500]),
            ("retract", &[625]),
            ("place", &[811]),
        ],
    );
    assert_eq!(r.diagnostics.as_ref().unwrap().values["y_thr"], Some(70.0));
    assert_eq!(
        r.diagnostics.as_ref().unwrap().frames["region_end"],
        Some(712)
    );
    // fixed history delay 51
    assert!(r
        .events
        .iter()
        .all(|e| e.history_from == e.trigger as i64 + 51));
}

/// BeanScoop at 20 fps, 1200 frames: grab plateau at 115; three cycles with base b = 200, 500, 800:
/// - z dips to 200 at b+50 in the scoop zone (y = -80) → scoop = b+50+30 = b+80;
/// - y moves to -300 over [b+110, b+130], back over [b+230, b+250]; roll dips 180 → 100 at b+180:
///   the pour group (roll < 145, y < -200) is [b+158, b+202], its roll minimum b+180 (pour);
/// - the gripper opens over [1050, 1065] → place 1061.
#[test]
fn beanscoop() {
    let n = 1200;
    let mut e = Xarm::new(n);
    e.grip = gripper(n, &[(100, 1050)]);
    let (mut y, mut z, mut roll) = (vec![(0, -80.0)], vec![(0, 300.0)], vec![(0, 180.0)]);
    for b in [200, 500, 800] {
        z.extend([(b, 300.0), (b + 50, 200.0), (b + 100, 300.0)]);
        y.extend([
            (b + 110, -80.0),
            (b + 130, -300.0),
            (b + 230, -300.0),
            (b + 250, -80.0),
        ]);
        roll.extend([(b + 140, 180.0), (b + 180, 100.0), (b + 220, 180.0)]);
    }
    e.y = ramp(n, &y);
    e.z = ramp(n, &z);
    e.roll = ramp(n, &roll);
    let r = label_episode(
        &task("BeanScoop"),
        &labeler("xarm_samples"),
        &e.episode(1),
        &opts(),
    )
    .unwrap();
    assert_eq!(r.outcome, Outcome::Complete, "{:?}", r.warnings);
    assert_within(
        &r,
        &[
            ("grab", &[115]),
            ("scoop", &[280, 580, 880]),
            ("pour", &[380, 680, 980]),
            ("place", &[1061]),
        ],
    );
    // written in trigger-sequence order 0,1,2,1,2,1,2,3
    let ids: Vec<i64> = r.events.iter().map(|e| e.id).collect();
    assert_eq!(ids, vec![0, 1, 2, 1, 2, 1, 2, 3]);
    assert!(r
        .history
        .frame(1199)
        .ends_with("scooped beans, poured beans, scooped beans, poured beans, placed spoon"));
}

#[test]
fn beanscoop_two_cycles_is_a_missing_event() {
    let n = 1200;
    let mut e = Xarm::new(n);
    e.grip = gripper(n, &[(100, 1050)]);
    let (mut y, mut z, mut roll) = (vec![(0, -80.0)], vec![(0, 300.0)], vec![(0, 180.0)]);
    for b in [200, 500] {
        z.extend([(b, 300.0), (b + 50, 200.0), (b + 100, 300.0)]);
        y.extend([
            (b + 110, -80.0),
            (b + 130, -300.0),
            (b + 230, -300.0),
            (b + 250, -80.0),
        ]);
        roll.extend([(b + 140, 180.0), (b + 180, 100.0), (b + 220, 180.0)]);
    }
    e.y = ramp(n, &y);
    e.z = ramp(n, &z);
    e.roll = ramp(n, &roll);
    let r = label_episode(
        &task("BeanScoop"),
        &labeler("xarm_samples"),
        &e.episode(1),
        &opts(),
    )
    .unwrap();
    assert_eq!(r.outcome, Outcome::Warned);
    assert_eq!(r.missing, vec!["scoop#2", "pour#2"]);
    // place follows the last found pour
    assert_within(&r, &[("pour", &[380, 680]), ("place", &[1061])]);
}

/// TableClean at 20 fps, 1000 frames: bottle grabbed over [100, 115] and released at [300, 315];
/// sponge grabbed over [400, 415]; z dips to 100 at 600 (wipe); sponge released over [800, 815].
#[test]
fn tableclean() {
    let n = 1000;
    let mut e = Xarm::new(n);
    e.grip = gripper(n, &[(100, 300), (400, 800)]);
    e.z = ramp(n, &[(550, 300.0), (600, 100.0), (650, 300.0)]);
    let r = label_episode(
        &task("TableClean"),
        &labeler("xarm_samples"),
        &e.episode(2),
        &opts(),
    )
    .unwrap();
    assert_eq!(r.outcome, Outcome::Complete, "{:?}", r.warnings);
    assert_within(
        &r,
        &[
            ("grab_bottle", &[115]),
            ("grab_sponge", &[415]),
            ("wipe", &[600]),
            ("place", &[811]),
        ],
    );
}

/// UpDown at 10 fps, 200 frames: close flip at 50; dz +0.5 over [60, 80), -0.5 over [80, 100),
/// then 0 → retract (apex) 80, place (settled) 100.
#[test]
fn updown() {
    let n = 200;
    let mut e = Panda::new(n);
    e.grip_cmd = steps(n, -1.0, &[(50, 1.0), (150, -1.0)]);
    e.dz = steps(n, 0.0, &[(60, 0.5), (80, -0.5), (100, 0.0)]);
    let r = label_episode(
        &task("UpDown"),
        &labeler("panda_samples"),
        &e.episode(0),
        &opts(),
    )
    .unwrap();
    assert_eq!(r.outcome, Outcome::Complete, "{:?}", r.warnings);
    assert_within(
        &r,
        &[("grab", &[50]), ("retract", &[80]), ("place", &[100])],
    );
    // LIBERO window [t-25, t+15], phrase at t+8 (inside the window)
    assert_eq!(r.events[0].window, Some([25, 65]));
    assert_eq!(r.history.frame(57), "History: none");
    assert_eq!(r.history.frame(58), "History: grabbed box");
}

/// UpDown3Times at 10 fps, 350 frames: cycle k at b = 30 + 100k: close at b, lift over
/// [b+10, b+30), lower over [b+30, b+50), open at b+60 → grab b, retract b+30, place b+60.
#[test]
fn updown3times() {
    let n = 350;
    let mut e = Panda::new(n);
    let (mut g, mut dz) = (Vec::new(), Vec::new());
    for k in 0..3 {
        let b = 30 + 100 * k;
        g.extend([(b, 1.0), (b + 60, -1.0)]);
        dz.extend([(b + 10, 0.5), (b + 30, -0.5), (b + 50, 0.0)]);
    }
    e.grip_cmd = steps(n, -1.0, &g);
    e.dz = steps(n, 0.0, &dz);
    let r = label_episode(
        &task("UpDown3Times"),
        &labeler("panda_samples"),
        &e.episode(0),
        &opts(),
    )
    .unwrap();
    assert_eq!(
        r.outcome,
        Outcome::Complete,
        "{:?} {:?}",
        r.warnings,
        r.missing
    ); // a 4th cycle is optional
    assert_within(
        &r,
        &[
            ("grab", &[30, 130, 230]),
            ("retract", &[60, 160, 260]),
            ("place", &[90, 190, 290]),
        ],
    );
    // written all grabs, then all retracts, then all places
    let ids: Vec<i64> = r.events.iter().map(|e| e.id).collect();
    assert_eq!(ids, vec![0, 0, 0, 3, 3, 3, 6, 6, 6]);
    // history is in time order
    assert_eq!(r.history.frame(349), "History: grabbed box, retracted, placed box, grabbed box, retracted, placed box, grabbed box, retracted, placed box");
}

/// OccludedTap at 10 fps, 200 frames: close at 40, open (drop) at 100; x falls to its minimum
/// at 150 after the drop (retract); tap fixed at n - 20 = 180. The side of each comes from y.
#[test]
fn occludedtap_sides_per_episode() {
    let n = 200;
    let mut e = Panda::new(n);
    e.grip_cmd = steps(n, -1.0, &[(40, 1.0), (100, -1.0)]);
    e.x = ramp(n, &[(0, 0.3), (100, 0.6), (150, 0.2), (200, 0.4)]);
    e.y = steps(n, 0.0, &[(60, 0.16), (160, -0.16)]); // drop over the left bin, tap the right one
    let t = task("OccludedTap");
    let r = label_episode(&t, &labeler("panda_samples"), &e.episode(0), &opts()).unwrap();
    assert_within(
        &r,
        &[
            ("grab", &[40]),
            ("drop_left", &[100]),
            ("retract", &[150]),
            ("tap_right", &[180]),
        ],
    );
    assert!(r.warnings.is_empty(), "{:?}", r.warnings);
    assert_eq!(r.events[3].window, Some([155, 180])); // [t-25, t]
    let ids: Vec<i64> = r.events.iter().map(|e| e.id).collect();
    assert_eq!(ids, vec![0, 1, 3, 5]);

    e.y = steps(n, 0.0, &[(60, -0.16), (160, 0.16)]);
    let r = label_episode(&t, &labeler("panda_samples"), &e.episode(0), &opts()).unwrap();
    assert_within(&r, &[("drop_right", &[100]), ("tap_left", &[180])]);

    // The reference's one-side-per-run setting.
    let t = t
        .configure(None, &[("left_min_y".into(), "1e9".into())])
        .unwrap();
    let r = label_episode(&t, &labeler("panda_samples"), &e.episode(0), &opts()).unwrap();
    assert_within(&r, &[("drop_right", &[100]), ("tap_right", &[180])]);
    let ids: Vec<i64> = r.events.iter().map(|e| e.id).collect();
    assert_eq!(ids, vec![0, 2, 3, 5]);
}

/// UpDownSpatial: one cycle; close at 50, lift [60, 80), lower [80, 100), open at 120.
#[test]
fn updownspatial() {
    let n = 200;
    let mut e = Panda::new(n);
    e.grip_cmd = steps(n, -1.0, &[(50, 1.0), (120, -1.0)]);
    e.dz = steps(n, 0.0, &[(60, 0.5), (80, -0.5), (100, 0.0)]);
    let r = label_episode(
        &task("UpDownSpatial"),
        &labeler("panda_samples"),
        &e.episode(0),
        &opts(),
    )
    .unwrap();
    assert_eq!(r.outcome, Outcome::Complete, "{:?}", r.warnings);
    assert_within(
        &r,
        &[("grab", &[50]), ("retract", &[80]), ("place", &[120])],
    );
}

/// PlateRecall: close at 50 (got butter); z lowest over the last 30 frames at 190 (tap); an even
/// lower z earlier (frame 100) must not count.
#[test]
fn platerecall() {
    let n = 200;
    let mut e = Panda::new(n);
    e.grip_cmd = steps(n, -1.0, &[(50, 1.0), (120, -1.0)]);
    e.z = ramp(
        n,
        &[
            (80, 1.0),
            (100, 0.8),
            (120, 1.0),
            (180, 1.0),
            (190, 0.95),
            (199, 1.0),
        ],
    );
    let r = label_episode(
        &task("PlateRecall"),
        &labeler("panda_samples"),
        &e.episode(0),
        &opts(),
    )
    .unwrap();
    assert_eq!(r.outcome, Outcome::Complete, "{:?}", r.warnings);
    assert_within(&r, &[("got_butter", &[50]), ("tap_plate", &[190])]);
}

/// The same TapScoopPour rules on the authors' xArm layout (angles in radians, `state`).
#[test]
fn tapscooppour_on_authors_layout() {
    use std::collections::BTreeMap;
    use unimem::label::{RawColumn, RawEpisode};
    let e = tapscooppour_episode();
    let rad = |v: &Vec<f64>| v.iter().map(|d| d.to_radians()).collect::<Vec<f64>>();
    let mut columns = BTreeMap::new();
    columns.insert(
        "state".into(),
        col(
            6,
            &[
                e.x.clone(),
                e.y.clone(),
                e.z.clone(),
                rad(&e.roll),
                rad(&e.pitch),
                rad(&e.yaw),
            ],
        ),
    );
    columns.insert(
        "gripper_position".into(),
        col(1, std::slice::from_ref(&e.grip)),
    );
    columns.insert(
        "human_event".into(),
        col(1, &[e.human_event.clone().unwrap()]),
    );
    columns.insert(
        "actions".into(),
        RawColumn {
            dim: 7,
            values: vec![0.0; 7 * e.n],
        },
    );
    let ep = RawEpisode {
        episode_index: 0,
        fps: 20.0,
        len: e.n,
        columns,
    };
    let r = label_episode(
        &task("TapScoopPour"),
        &labeler("xarm_authors"),
        &ep,
        &opts(),
    )
    .unwrap();
    assert_within(
        &r,
        &[
            ("tap", &[100]),
            ("grab", &[215]),
            ("scoop", &[333]),
            ("pour", &[650]),
            ("place", &[911]),
        ],
    );
}

/// Random-walk signals of many lengths through every task: results or errors, never a panic.
#[test]
fn random_signals_never_panic() {
    let mut seed: u64 = 0x9e3779b97f4a7c15;
    let mut rnd = move || {
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        (seed >> 11) as f64 / (1u64 << 53) as f64
    };
    let walk = |n: usize, scale: f64, base: f64, r: &mut dyn FnMut() -> f64| {
        let mut v = base;
        (0..n)
            .map(|_| {
                v += (r() - 0.5) * scale;
                v
            })
            .collect::<Vec<f64>>()
    };
    let xarm = ["HammerMeasure", "BeanScoop", "TableClean", "TapScoopPour"];
    let sim = [
        "UpDown",
        "UpDown3Times",
        "OccludedTap",
        "UpDownSpatial",
        "PlateRecall",
    ];
    let (xl, pl) = (labeler("xarm_samples"), labeler("panda_samples"));
    let (mut ok, mut err) = (0, 0);
    for n in [0usize, 1, 2, 39, 40, 41, 52, 60, 200, 700] {
        for _ in 0..3 {
            let mut e = Xarm::new(n);
            e.x = walk(n, 20.0, 400.0, &mut rnd);
            e.y = walk(n, 20.0, -100.0, &mut rnd);
            e.z = walk(n, 20.0, 260.0, &mut rnd);
            e.roll = walk(n, 10.0, 170.0, &mut rnd);
            e.pitch = walk(n, 4.0, 0.0, &mut rnd);
            e.yaw = walk(n, 4.0, 0.0, &mut rnd);
            e.grip = (0..n)
                .map(|_| if rnd() < 0.5 { 0.01 } else { 0.8 })
                .collect();
            e.human_event = Some(
                (0..n)
                    .map(|_| if rnd() < 0.01 { 1.0 } else { 0.0 })
                    .collect(),
            );
            for t in xarm {
                match label_episode(&task(t), &xl, &e.episode(0), &opts()) {
                    Ok(r) => {
                        assert_eq!(r.labels.len(), n);
                        assert_eq!(r.history.len(), n);
                        ok += 1
                    }
                    Err(_) => err += 1,
                }
            }
            let mut p = Panda::new(n);
            p.x = walk(n, 0.02, 0.5, &mut rnd);
            p.z = walk(n, 0.02, 1.0, &mut rnd);
            p.dz = (0..n)
                .map(|_| ((rnd() * 3.0).floor() - 1.0) * 0.5)
                .collect();
            p.grip_cmd = (0..n)
                .map(|_| if rnd() < 0.5 { -1.0 } else { 1.0 })
                .collect();
            for t in sim {
                match label_episode(&task(t), &pl, &p.episode(0), &opts()) {
                    Ok(r) => {
                        assert_eq!(r.labels.len(), n);
                        ok += 1
                    }
                    Err(_) => err += 1,
                }
            }
        }
    }
    assert!(ok > 100 && err > 0, "ok {ok}, err {err}");
}

/// Roll recorded in (-180°, 180°] (flipping between +179.x and -179.x around the spoon-down pose)
/// gives the same events: the data-samples map wraps roll into [0°, 360°) like the authors' recorder.
#[test]
fn tapscooppour_with_roll_wrapping_at_180() {
    let mut e = tapscooppour_episode();
    for (i, r) in e.roll.iter_mut().enumerate() {
        let v = *r + if i % 2 == 0 { 0.6 } else { -0.6 };
        *r = if v > 180.0 { v - 360.0 } else { v };
    }
    assert!(e.roll.iter().any(|&r| r < -179.0));
    let r = label_episode(
        &task("TapScoopPour"),
        &labeler("xarm_samples"),
        &e.episode(0),
        &opts(),
    )
    .unwrap();
    assert_within(
        &r,
        &[
            ("tap", &[100]),
            ("grab", &[215]),
            ("scoop", &[333]),
            ("pour", &[650]),
            ("place", &[911]),
        ],
    );
}
