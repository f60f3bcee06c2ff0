//! `unimem verify`: recordings of the labeled data-samples, checked with the rerun CLI and
//! reader of the crate's version (rerun-sdk 0.36.3).

mod verify_support;

use std::os::unix::process::CommandExt;
use std::path::Path;
use std::process::Command;

use arrow::array::{Array, AsArray};
use unimem::dataset::Dataset;
use unimem::verify::{self, Sink, VerifyOptions};
use verify_support::*;

fn opts() -> VerifyOptions {
    VerifyOptions {
        tasks_dir: repo().join("tasks"),
        labelers_dir: repo().join("labelers"),
        ..Default::default()
    }
}

fn history_changes(ds: &Dataset, ep: usize) -> Vec<(usize, String)> {
    let e = ds.read_episode(ep).unwrap();
    let c = arrow::compute::cast(
        e.column("phase_history").unwrap(),
        &arrow::datatypes::DataType::Utf8,
    )
    .unwrap();
    let s = c.as_string::<i32>();
    let mut out: Vec<(usize, String)> = Vec::new();
    for i in 0..s.len() {
        if out.last().is_none_or(|(_, h)| h != s.value(i)) {
            out.push((i, s.value(i).to_string()));
        }
    }
    out
}

#[test]
fn xarm_all_episodes_cameras_signals_events_history() {
    let tmp = tempfile::tempdir().unwrap();
    let root = labeled(tmp.path(), "xarm_tapscooppour_v21", "TapScoopPour");
    let rrd = tmp.path().join("x.rrd");
    let rep = verify::record(&root, &Sink::File(rrd.clone()), &opts(), &|| {}).unwrap();
    let ds = Dataset::open(&root).unwrap();
    assert_eq!(rep.episodes, ds.num_episodes());
    assert_eq!(
        rep.task.as_deref(),
        Some("TapScoopPour"),
        "task inferred from events.jsonl"
    );
    rrd_verify(&rrd);
    let d = dump(&rrd);
    assert!(
        d["blueprints"].as_i64().unwrap() >= 1,
        "a blueprint is in the file"
    );

    let events = verify::read_events(&root.join("meta/events.jsonl")).unwrap();
    assert!(!events.is_empty());
    let labeler =
        unimem::label::load_labeler(&repo().join("labelers"), rep.labeler.as_deref().unwrap())
            .unwrap();
    for ep in 0..ds.num_episodes() {
        let p = format!("/episode_{ep:06}");
        let len = ds.episode_meta(ep).unwrap().length as i64;
        for cam in ds.meta.info.camera_keys() {
            let c = format!("{p}/cameras/{cam}");
            assert!(has_component(&d, &c, "AssetVideo:blob"), "{c}: video asset");
            assert!(
                has_component(&d, &c, "VideoFrameReference:timestamp"),
                "{c}: frame references"
            );
            let frames = entity(&d, &c).unwrap()["frames"]
                .as_array()
                .unwrap()
                .iter()
                .filter(|f| !f.is_null())
                .count() as i64;
            assert_eq!(frames, len, "{c}: one frame reference per row");
        }
        for (name, spec) in &labeler.signals {
            if spec.optional
                && spec
                    .column
                    .names()
                    .iter()
                    .all(|c| ds.meta.info.feature(c).is_none())
            {
                continue;
            }
            let s = format!("{p}/signals");
            assert!(
                has_component(&d, &s, "Scalars:scalars"),
                "{s}: signal series"
            );
            let label = format!("{name} [{}]", spec.unit);
            assert!(
                entity(&d, &s).unwrap()["names"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .any(|x| x == label.as_str()),
                "{s}: a line named {label:?}"
            );
        }
        let raw = format!("{p}/raw");
        assert!(has_component(&d, &raw, "Scalars:scalars"));
        let state = ds.meta.info.feature("observation.state").unwrap();
        assert!(
            entity(&d, &raw).unwrap()["names"].as_array().unwrap().len() >= state.dim(),
            "{raw}: a line per dimension"
        );
        assert!(has_component(
            &d,
            &format!("{p}/labels/event_id"),
            "Scalars:scalars"
        ));
        assert!(has_component(
            &d,
            &format!("{p}/labels/phase"),
            "StateChange:state"
        ));

        let mine: Vec<_> = events
            .iter()
            .filter(|e| e.episode_index == ep as i64)
            .collect();
        let got = texts(&d, &format!("{p}/log/events"));
        assert_eq!(
            got.len(),
            mine.len(),
            "episode {ep}: one text entry per detection"
        );
        for (e, (f, t)) in mine.iter().zip(&got) {
            assert_eq!(*f, Some(e.trigger as i64));
            let w = format!(
                "@ {} (window {}–{})",
                e.trigger,
                e.window_start.unwrap(),
                e.window_end.unwrap()
            );
            assert!(
                t.starts_with(&e.phrase) && t.ends_with(&w),
                "episode {ep}: {t:?} vs {w:?}"
            );
        }
        let want = history_changes(&ds, ep);
        let got: Vec<(Option<i64>, String)> = texts(&d, &format!("{p}/log/history"));
        assert_eq!(
            got,
            want.iter()
                .map(|(f, h)| (Some(*f as i64), h.clone()))
                .collect::<Vec<_>>(),
            "episode {ep}: History changes"
        );
        assert!(want.len() >= 2, "History changes at least once");
        assert!(
            entity(&d, &format!("{p}/rules")).is_some()
                || d["entities"]
                    .as_object()
                    .unwrap()
                    .keys()
                    .any(|k| k.starts_with(&format!("{p}/rules/"))),
            "episode {ep}: rule diagnostics"
        );
        if !mine.is_empty() {
            let cam = &ds.meta.info.camera_keys()[0];
            assert!(
                has_component(
                    &d,
                    &format!("{p}/cameras/{cam}/keyframe"),
                    "Boxes2D:half_sizes"
                ),
                "keyframe marks"
            );
        }
    }
}

#[test]
fn v30_subset_shares_one_asset_per_file() {
    let tmp = tempfile::tempdir().unwrap();
    let root = labeled(tmp.path(), "panda_sim_v30", "UpDown");
    let rrd = tmp.path().join("p.rrd");
    let o = VerifyOptions {
        episodes: Some(vec![1, 2]),
        task: Some("UpDown".into()),
        ..opts()
    };
    let rep = verify::record(&root, &Sink::File(rrd.clone()), &o, &|| {}).unwrap();
    assert_eq!(rep.episodes, 2);
    rrd_verify(&rrd);
    let d = dump(&rrd);
    let ds = Dataset::open(&root).unwrap();
    let ents = d["entities"].as_object().unwrap();
    assert!(
        !ents.keys().any(|k| k.starts_with("/episode_000000")),
        "episode 0 was not asked for"
    );
    for cam in ds.meta.info.camera_keys() {
        let assets: Vec<_> = ents
            .keys()
            .filter(|k| {
                k.starts_with(&format!("/videos/{cam}/")) && has_component(&d, k, "AssetVideo:blob")
            })
            .collect();
        assert_eq!(
            assets.len(),
            1,
            "{cam}: the shared mp4 is logged once: {assets:?}"
        );
        for ep in [1, 2] {
            let c = format!("/episode_{ep:06}/cameras/{cam}");
            assert!(
                has_component(&d, &c, "VideoFrameReference:video_reference"),
                "{c} points at the shared asset"
            );
            assert!(!has_component(&d, &c, "AssetVideo:blob"));
            // The segment starts at from_timestamp inside the shared file, one reference per row.
            let seg = &ds.meta.episodes[ep].videos[&cam];
            let ts = entity(&d, &c).unwrap()["video_ts"].as_array().unwrap();
            assert_eq!(ts.len(), ds.meta.episodes[ep].length, "{c}");
            let first = ts[0].as_i64().unwrap() as f64 / 1e9;
            assert!(
                (first - seg.from_timestamp).abs() < 0.5 / ds.meta.info.fps,
                "{c}: first frame at {first}, segment at {}",
                seg.from_timestamp
            );
            assert!(
                ts.windows(2).all(|w| w[0].as_i64() < w[1].as_i64()),
                "{c}: references ascend"
            );
        }
    }
    // The bundled mp4 bytes are in the file once, so the recording is about their size plus signals.
    let size = std::fs::metadata(&rrd).unwrap().len();
    assert!(size >= rep.video_bytes, "{size} < {}", rep.video_bytes);
}

#[test]
fn unlabeled_dataset_is_refused_then_shown_with_unlabeled() {
    let tmp = tempfile::tempdir().unwrap();
    let root = repo().join("data-samples/panda_sim_v30");
    let rrd = tmp.path().join("u.rrd");
    let err = verify::record(&root, &Sink::File(rrd.clone()), &opts(), &|| {}).unwrap_err();
    let msg = format!("{err:#}");
    assert!(
        msg.contains("not labeled") && msg.contains("unimem label") && msg.contains("--unlabeled"),
        "{msg}"
    );

    let o = VerifyOptions {
        unlabeled: true,
        ..opts()
    };
    let rep = verify::record(&root, &Sink::File(rrd.clone()), &o, &|| {}).unwrap();
    assert_eq!(rep.events, 0);
    rrd_verify(&rrd);
    let d = dump(&rrd);
    assert!(has_component(
        &d,
        "/episode_000000/signals",
        "Scalars:scalars"
    ));
    assert!(entity(&d, "/episode_000000/log/events").is_none());

    // With a task, the live run's detections are shown and flagged as not stored.
    let o = VerifyOptions {
        unlabeled: true,
        task: Some("UpDown".into()),
        ..opts()
    };
    let rep = verify::record(&root, &Sink::File(rrd.clone()), &o, &|| {}).unwrap();
    assert!(rep.events > 0);
    assert!(rep.warnings.iter().any(|w| w.contains("live run")));
    rrd_verify(&rrd);
}

#[test]
fn missing_video_is_a_warning_and_the_recording_goes_on() {
    let tmp = tempfile::tempdir().unwrap();
    let root = labeled(tmp.path(), "xarm_tapscooppour_v21", "TapScoopPour");
    let ds = Dataset::open(&root).unwrap();
    let seg = ds.meta.episodes[2].videos.values().next().unwrap().clone();
    let gone_cam = ds.meta.episodes[2].videos.keys().next().unwrap().clone();
    std::fs::remove_file(root.join(&seg.path)).unwrap();
    let rrd = tmp.path().join("m.rrd");
    let o = VerifyOptions {
        episodes: Some(vec![1, 2]),
        ..opts()
    };
    let rep = verify::record(&root, &Sink::File(rrd.clone()), &o, &|| {}).unwrap();
    assert!(
        rep.warnings
            .iter()
            .any(|w| w.contains("episode 2") && w.contains("missing")),
        "{:?}",
        rep.warnings
    );
    rrd_verify(&rrd);
    let d = dump(&rrd);
    assert!(entity(&d, &format!("/episode_000002/cameras/{gone_cam}")).is_none());
    assert!(has_component(
        &d,
        &format!("/episode_000001/cameras/{gone_cam}"),
        "AssetVideo:blob"
    ));
    let w = texts(&d, "/episode_000002/log/warnings");
    assert!(w.iter().any(|(_, t)| t.contains("missing")), "{w:?}");
    assert!(
        has_component(&d, "/episode_000002/signals", "Scalars:scalars"),
        "the rest of the episode is there"
    );
}

#[test]
fn decoded_frame_fallback() {
    let tmp = tempfile::tempdir().unwrap();
    let root = labeled(tmp.path(), "xarm_tapscooppour_v21", "TapScoopPour");
    let rrd = tmp.path().join("d.rrd");
    let o = VerifyOptions {
        episodes: Some(vec![0]),
        decode_frames: true,
        ..opts()
    };
    let rep = verify::record(&root, &Sink::File(rrd.clone()), &o, &|| {}).unwrap();
    assert_eq!(rep.video_streams, 0);
    assert!(rep.image_streams >= 1);
    rrd_verify(&rrd);
    let d = dump(&rrd);
    let cam = Dataset::open(&root).unwrap().meta.info.camera_keys()[0].clone();
    assert!(has_component(
        &d,
        &format!("/episode_000000/cameras/{cam}"),
        "Image:buffer"
    ));
}

#[test]
fn cli_writes_a_file_and_prints_how_to_open_it() {
    let tmp = tempfile::tempdir().unwrap();
    let root = labeled(tmp.path(), "xarm_tapscooppour_v21", "TapScoopPour");
    let rrd = tmp.path().join("c.rrd");
    let out = Command::new(env!("CARGO_BIN_EXE_unimem"))
        .args(["verify", "--quiet", "--episodes", "0,3..5", "--dataset"])
        .arg(&root)
        .arg("--out")
        .arg(&rrd)
        .output()
        .unwrap();
    let so = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{so}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        so.contains("recorded 3 episode(s)") && so.contains(&format!("rerun {}", rrd.display())),
        "{so}"
    );
    rrd_verify(&rrd);

    let out = Command::new(env!("CARGO_BIN_EXE_unimem"))
        .args(["verify", "--quiet", "--dataset"])
        .arg(repo().join("data-samples/xarm_tapscooppour_v21"))
        .arg("--out")
        .arg(tmp.path().join("no.rrd"))
        .output()
        .unwrap();
    let se = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && se.contains("unimem label"), "{se}");
    assert!(!Path::new(&tmp.path().join("no.rrd")).exists());
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

#[test]
fn connect_streams_to_a_running_viewer_server_and_fails_cleanly_without_one() {
    let tmp = tempfile::tempdir().unwrap();
    let root = labeled(tmp.path(), "xarm_tapscooppour_v21", "TapScoopPour");
    let o = VerifyOptions {
        episodes: Some(vec![0]),
        ..opts()
    };

    let port = free_port();
    let err = verify::record(
        &root,
        &Sink::Connect(format!("127.0.0.1:{port}")),
        &o,
        &|| {},
    )
    .unwrap_err();
    assert!(format!("{err:#}").contains("unable to connect"), "{err:#}");

    let port = free_port();
    // Own process group: the pip `rerun` is a Python wrapper whose viewer child outlives a kill.
    let mut server = Command::new(rerun_cli())
        .args(["--serve-grpc", "--port", &port.to_string()])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .process_group(0)
        .spawn()
        .unwrap();
    let t0 = std::time::Instant::now();
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(
            t0.elapsed().as_secs() < 30,
            "rerun --serve-grpc did not listen on {port}"
        );
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    let res = verify::record(
        &root,
        &Sink::Connect(format!("127.0.0.1:{port}")),
        &o,
        &|| {},
    );
    Command::new("kill")
        .args(["-KILL", "--", &format!("-{}", server.id())])
        .status()
        .ok();
    server.wait().ok();
    let rep = res.unwrap();
    assert_eq!(rep.episodes, 1);
    assert!(rep.events > 0, "detections streamed");
}

#[test]
fn sample_builder_keyframes_are_marked() {
    use unimem::samples::{plan_at, SampleIndex, SamplesConfig, Slot};
    let tmp = tempfile::tempdir().unwrap();
    let root = labeled(tmp.path(), "xarm_tapscooppour_v21", "TapScoopPour");
    let cfg = SamplesConfig::load(&repo().join("configs/samples/TapScoopPour.yaml")).unwrap();
    let rrd = tmp.path().join("k.rrd");
    let t = 500;
    let o = VerifyOptions {
        episodes: Some(vec![1]),
        diagnostics: false,
        sample_keyframes: Some((cfg.clone(), t)),
        ..opts()
    };
    verify::record(&root, &Sink::File(rrd.clone()), &o, &|| {}).unwrap();
    rrd_verify(&rrd);
    let d = dump(&rrd);
    let ds = Dataset::open(&root).unwrap();
    let idx = SampleIndex::load(&ds, &cfg).unwrap();
    let plan = plan_at(&idx, &cfg, 1, t, 0);
    let p = format!("/episode_{:06}", ds.meta.episodes[1].index);
    let got = texts(&d, &format!("{p}/log/sample"));
    assert_eq!(got.len(), 1, "{got:?}");
    assert_eq!(got[0].0, Some(t as i64));
    let mut kf = 0;
    for (ci, cam) in idx.cameras.iter().enumerate() {
        for s in &plan.slots[ci] {
            if let Slot::Keyframe { frame, event } = s {
                kf += 1;
                let want = format!("{}@{frame}", idx.event_name(*event));
                assert!(got[0].1.contains(&want), "{} lacks {want}", got[0].1);
            }
        }
        assert!(got[0].1.contains(&format!("current@{t}")));
        if kf > 0 {
            assert!(
                has_component(
                    &d,
                    &format!("{p}/cameras/{cam}/sample_keyframe"),
                    "Boxes2D:half_sizes"
                ),
                "{cam}: no keyframe outline"
            );
        }
    }
    assert!(
        kf > 0,
        "frame {t} of episode 1 should have past events in memory: {:?}",
        plan.slots
    );
}

/// Same input, same recording: row and chunk ids, blueprint ids and every message are equal.
/// Only rerun's trailing chunk index (footer) may differ in order, since rerun 0.36.3 builds it
/// from hash maps.
#[test]
fn recordings_of_the_same_input_are_identical() {
    let tmp = tempfile::tempdir().unwrap();
    let root = labeled(tmp.path(), "xarm_tapscooppour_v21", "TapScoopPour");
    let mut o = opts();
    o.episodes = Some(vec![0, 2]);
    let files: Vec<_> = (0..2)
        .map(|k| {
            let f = tmp.path().join(format!("r{k}.rrd"));
            let rep = verify::record(&root, &Sink::File(f.clone()), &o, &|| {}).unwrap();
            assert_eq!(rep.file_bytes, Some(std::fs::metadata(&f).unwrap().len()));
            f
        })
        .collect();
    let (a, b) = (rrd_print(&files[0]), rrd_print(&files[1]));
    assert!(
        a.contains("row_") && a.contains("/view/"),
        "the dump shows ids"
    );
    assert_eq!(a, b, "every message, id and value is equal");
    // The messages come first and are byte-equal; the footer (about an eighth of this file) may
    // differ in order, and so by a few bytes of padding in size.
    let (x, y) = (
        std::fs::read(&files[0]).unwrap(),
        std::fs::read(&files[1]).unwrap(),
    );
    let total = x.len().min(y.len());
    let first_diff = x.iter().zip(&y).position(|(p, q)| p != q).unwrap_or(total);
    assert!(
        first_diff > total * 3 / 4,
        "bytes differ at {first_diff} of {total}: only the footer may"
    );
    // No temporary file is left beside the output.
    let left: Vec<_> = std::fs::read_dir(tmp.path())
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().ends_with(".partial"))
        .collect();
    assert!(left.is_empty(), "{left:?}");
}

#[test]
fn a_failed_recording_leaves_no_file() {
    let tmp = tempfile::tempdir().unwrap();
    let root = labeled(tmp.path(), "xarm_tapscooppour_v21", "TapScoopPour");
    // Episode 1's data is cut short: the error comes after episode 0 was recorded.
    let data = root.join("data/chunk-000/episode_000001.parquet");
    let bytes = std::fs::read(&data).unwrap();
    std::fs::write(&data, &bytes[..bytes.len() / 2]).unwrap();
    let mut o = opts();
    o.episodes = Some(vec![0, 1]);
    let f = tmp.path().join("bad.rrd");
    let err = verify::record(&root, &Sink::File(f.clone()), &o, &|| {}).unwrap_err();
    assert!(
        format!("{err:#}").contains("episode_000001.parquet"),
        "{err:#}"
    );
    assert!(!f.exists());
    assert!(std::fs::read_dir(tmp.path())
        .unwrap()
        .filter_map(|e| e.ok())
        .all(|e| !e.file_name().to_string_lossy().ends_with(".partial")));
}
