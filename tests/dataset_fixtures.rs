//! Every lerobot-written fixture reads as lerobot reads it.

mod common;

use common::{json, lerobot_fixture};
use serde_json::Value;
use unimem::dataset::{Dataset, Version};

fn f64s(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

fn check_fixture(name: &str, version: Version) {
    let root = lerobot_fixture(name);
    let exp = json(&root.join("expected.json"));
    let ds = Dataset::open(&root).unwrap();
    assert_eq!(ds.meta.info.version, version);
    assert_eq!(ds.meta.info.fps, exp["fps"].as_f64().unwrap());
    assert_eq!(
        ds.num_episodes() as u64,
        exp["total_episodes"].as_u64().unwrap()
    );
    assert_eq!(
        ds.meta.total_frames() as u64,
        exp["total_frames"].as_u64().unwrap()
    );
    for (i, t) in exp["tasks"].as_object().unwrap() {
        assert_eq!(
            ds.meta.tasks[i.parse::<usize>().unwrap()],
            t.as_str().unwrap()
        );
    }
    for e in exp["episodes"].as_array().unwrap() {
        let idx = e["episode_index"].as_u64().unwrap() as usize;
        let ep = ds.read_episode(idx).unwrap();
        let n = e["length"].as_u64().unwrap() as usize;
        assert_eq!(ep.len(), n);
        assert_eq!(
            ep.meta.tasks,
            e["tasks"]
                .as_array()
                .unwrap()
                .iter()
                .map(|t| t.as_str().unwrap())
                .collect::<Vec<_>>()
        );
        let (_, index) = ep.numeric("index").unwrap();
        assert_eq!(index[0], e["first_index"].as_f64().unwrap());
        assert_eq!(index[n - 1], e["last_index"].as_f64().unwrap());
        assert_eq!(ep.meta.from_index as f64, index[0]);
        assert_eq!(ep.meta.to_index as f64, index[n - 1] + 1.0);
        let (_, ts) = ep.numeric("timestamp").unwrap();
        assert_eq!(ts[0], e["first_timestamp"].as_f64().unwrap());
        assert_eq!(ts[n - 1], e["last_timestamp"].as_f64().unwrap());
        let (d, state) = ep.numeric("observation.state").unwrap();
        assert_eq!(state[..d], f64s(&e["observation.state_first"])[..]);
        assert_eq!(state[(n - 1) * d..], f64s(&e["observation.state_last"])[..]);
        let (da, action) = ep.numeric("action").unwrap();
        assert_eq!(action[..da], f64s(&e["action_first"])[..]);
        if let Some(last) = e.get("action_last") {
            assert_eq!(action[(n - 1) * da..], f64s(last)[..]);
        }
        if let Some(frames) = e.get("human_event_frame_indices") {
            let (_, h) = ep.numeric("human_event").unwrap();
            let marked: Vec<f64> = h
                .iter()
                .enumerate()
                .filter(|(_, &v)| v > 0.5)
                .map(|(i, _)| i as f64)
                .collect();
            assert_eq!(marked, f64s(frames));
        }
        if let Some(videos) = e.get("videos") {
            for (key, v) in videos.as_object().unwrap() {
                let seg = &ep.meta.videos[key];
                assert_eq!(seg.path.to_str().unwrap(), v["path"].as_str().unwrap());
                if let Some(from) = v.get("from_timestamp") {
                    assert_eq!(seg.from_timestamp, from.as_f64().unwrap());
                    assert_eq!(seg.to_timestamp, v["to_timestamp"].as_f64().unwrap());
                }
            }
        }
    }
}

#[test]
fn v21_xarm_reads_like_lerobot() {
    check_fixture("v21_xarm", Version::V21);
}

#[test]
fn v30_panda_reads_like_lerobot() {
    check_fixture("v30_panda", Version::V30);
}

#[test]
fn v30_images_reads_like_lerobot() {
    check_fixture("v30_images", Version::V30);
}

/// Image-dtype columns decode to the exact lossless pattern (frame_index bits in rows 0–15).
#[test]
fn v30_images_png_pixels_encode_frame_index() {
    let ds = Dataset::open(&lerobot_fixture("v30_images")).unwrap();
    let ep = ds.read_episode(0).unwrap();
    for cam in [
        "observation.images.agentview",
        "observation.images.eye_in_hand",
    ] {
        for row in 0..ep.len() {
            let (w, h, rgb) = ep.image_rgb(cam, row).unwrap();
            assert_eq!((w, h), (64, 64));
            let cell = w as usize / 8;
            let mut value = 0usize;
            for bit in 0..8 {
                let (y, x) = (8usize, bit * cell + cell / 2);
                let px = rgb[(y * w as usize + x) * 3];
                value = value << 1 | usize::from(px > 127);
            }
            assert_eq!(value, row, "{cam} row {row}");
            // Camera colour: the first camera's square is yellow (R > B).
            let sq = row % 8;
            let (sy, sx) = (32 + 16 * (sq / 4) + 8, 16 * (sq % 4) + 8);
            let p = &rgb[(sy * 64 + sx) * 3..][..3];
            assert_eq!(
                p[0] > p[2],
                cam.ends_with("agentview"),
                "{cam} row {row} square {p:?}"
            );
        }
    }
}

#[test]
fn info_summary_lists_cameras_and_tasks() {
    let ds = Dataset::open(&lerobot_fixture("v30_panda")).unwrap();
    let s = unimem::dataset::reader::summary(&ds);
    assert_eq!(
        s["cameras"],
        serde_json::json!([
            "observation.images.agentview",
            "observation.images.eye_in_hand"
        ])
    );
    assert_eq!(s["episode_lengths"], serde_json::json!([50, 40, 70]));
    assert_eq!(s["tasks"].as_array().unwrap().len(), 2);
}
