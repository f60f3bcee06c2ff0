//! Every camera frame of every fixture row decodes to the frame pattern of that row.

mod video_support;

use std::path::{Path, PathBuf};

use serde_json::Value;
use unimem::dataset::video::VideoReader;
use video_support::*;

const TOL: f64 = 1e-4; // lerobot's default tolerance_s

struct EpisodeVideo {
    episode: u32,
    length: u32,
    path: PathBuf,
    from_s: f64,
}

fn load(fixture: &str) -> (Value, PathBuf) {
    let root = fixtures_root().join(fixture);
    let text = std::fs::read_to_string(root.join("expected.json")).expect("expected.json");
    (serde_json::from_str(&text).unwrap(), root)
}

fn episodes_for(exp: &Value, root: &Path, camera: &str) -> Vec<EpisodeVideo> {
    exp["episodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| {
            let v = &e["videos"][camera];
            EpisodeVideo {
                episode: e["episode_index"].as_u64().unwrap() as u32,
                length: e["length"].as_u64().unwrap() as u32,
                path: root.join(v["path"].as_str().unwrap()),
                from_s: v["from_timestamp"].as_f64().unwrap_or(0.0), // v2.1: own file per episode
            }
        })
        .collect()
}

/// Row timestamps as lerobot stores them: float32(frame_index / fps), widened.
fn row_ts(fps: f64, from_s: f64, n: u32) -> Vec<f64> {
    (0..n)
        .map(|f| from_s + ((f as f64 / fps) as f32) as f64)
        .collect()
}

fn check_fixture(fixture: &str) {
    let (exp, root) = load(fixture);
    let fps = exp["fps"].as_f64().unwrap();
    let cams: Vec<String> = exp["video_keys"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c.as_str().unwrap().to_string())
        .collect();
    assert_eq!(cams.len(), 2);
    let mut checked = 0;
    for (cam_i, cam) in cams.iter().enumerate() {
        let color = &exp["frame_pattern"]["camera_colors"][cam];
        assert_eq!(
            color.as_array().unwrap()[0].as_u64().unwrap() as u8,
            CAMERA_COLORS[cam_i][0]
        );
        for ep in episodes_for(&exp, &root, cam) {
            let mut r = VideoReader::open(&ep.path).unwrap();
            let info = r.info().clone();
            assert_eq!(info.codec, exp["video_codec"][cam].as_str().unwrap());
            assert_eq!(info.height, 64);
            assert_eq!(info.fps, fps);
            let probe = &exp["mp4_probe"][ep.path.strip_prefix(&root).unwrap().to_str().unwrap()];
            assert_eq!(info.width as u64, probe["width"].as_u64().unwrap());
            assert_eq!(info.frames, probe["frames"].as_u64());
            let w = info.width as usize;

            let ts = row_ts(fps, ep.from_s, ep.length);
            let seeks0 = r.seek_count();
            let mut seq = Vec::new();
            r.frames_at(&ts, TOL, None, |i, f| {
                assert_eq!(
                    (f.width, f.height, f.data.len()),
                    (info.width, 64, w * 64 * 3)
                );
                assert!((f.pts_s - ts[i]).abs() <= TOL);
                let got = decode_pattern(&f.data, w, 64);
                assert_eq!(
                    got,
                    expected_pattern(w, i as u32, ep.episode, cam_i),
                    "{} row {i}",
                    ep.path.display()
                );
                seq.push(f);
                Ok(())
            })
            .unwrap();
            assert_eq!(seq.len(), ep.length as usize);
            assert_eq!(
                r.seek_count() - seeks0,
                1,
                "a whole episode must decode with one seek"
            );

            // Random access gives the same pixels, frame by frame.
            for (i, &t) in ts.iter().enumerate() {
                let f = r.frame_at(t, TOL, None).unwrap();
                assert_eq!(
                    f,
                    seq[i],
                    "frame_at vs frames_at differ at {} row {i}",
                    ep.path.display()
                );
            }
            checked += seq.len();
        }
    }
    let total = exp["total_frames"].as_u64().unwrap() as usize;
    assert_eq!(checked, 2 * total);
}

#[test]
fn v21_xarm_every_frame_matches_its_row() {
    check_fixture("v21_xarm");
}

#[test]
fn v30_panda_every_frame_matches_its_row() {
    check_fixture("v30_panda");
}

#[test]
fn v30_panda_packet_timestamps_match_probe() {
    let (exp, root) = load("v30_panda");
    for (rel, probe) in exp["mp4_probe"].as_object().unwrap() {
        if rel.starts_with('_') {
            continue;
        }
        let mut r = VideoReader::open(&root.join(rel)).unwrap();
        let ts = r.read_frame_timestamps().unwrap();
        let n = probe["frames"].as_u64().unwrap() as usize;
        assert_eq!(ts.len(), n);
        let tb = 1.0 / 10240.0;
        assert_eq!(ts[0], probe["first_pts"].as_f64().unwrap() * tb);
        assert_eq!(ts[n - 1], probe["last_pts"].as_f64().unwrap() * tb);
        for (k, t) in ts.iter().enumerate() {
            assert_eq!(*t, (k * 1024) as f64 * tb, "{rel} packet {k}");
        }
        // Decoding still works after the packet scan moved the demuxer.
        let f = r.frame_at(9.0, TOL, None).unwrap();
        assert_eq!(
            decode_pattern(&f.data, 64, 64),
            expected_pattern(64, 0, 2, if rel.contains("agentview") { 0 } else { 1 })
        );
    }
}

#[test]
fn v30_all_episodes_of_one_file_decode_with_one_seek() {
    let (exp, root) = load("v30_panda");
    let cam = "observation.images.eye_in_hand";
    let eps = episodes_for(&exp, &root, cam);
    let mut r = VideoReader::open(&eps[0].path).unwrap();
    let mut n = 0;
    for ep in &eps {
        assert_eq!(ep.path, eps[0].path);
        let ts = row_ts(10.0, ep.from_s, ep.length);
        r.frames_at(&ts, TOL, None, |i, f| {
            assert_eq!(
                decode_pattern(&f.data, 64, 64),
                expected_pattern(64, i as u32, ep.episode, 1)
            );
            n += 1;
            Ok(())
        })
        .unwrap();
    }
    assert_eq!(n, 160);
    assert_eq!(r.seek_count(), 1);
    // Going back to episode 0 needs a seek again, and still gives the right frames.
    r.frames_at(&row_ts(10.0, 0.0, 3), TOL, None, |i, f| {
        assert_eq!(
            decode_pattern(&f.data, 64, 64),
            expected_pattern(64, i as u32, 0, 1)
        );
        Ok(())
    })
    .unwrap();
    assert_eq!(r.seek_count(), 2);
}

#[test]
fn v30_episode_boundaries_need_from_timestamp() {
    // Without from_timestamp, episode 1 row 0 would show episode 0 frame 0.
    let (exp, root) = load("v30_panda");
    let cam = "observation.images.agentview";
    let eps = episodes_for(&exp, &root, cam);
    let mut r = VideoReader::open(&eps[1].path).unwrap();
    let f = r.frame_at(eps[1].from_s, TOL, None).unwrap();
    assert_eq!(
        decode_pattern(&f.data, 64, 64),
        expected_pattern(64, 0, 1, 0)
    );
    let last = eps[2].from_s + ((69.0f64 / 10.0) as f32) as f64;
    let f = r.frame_at(last, TOL, None).unwrap();
    assert_eq!(
        decode_pattern(&f.data, 64, 64),
        expected_pattern(64, 69, 2, 0)
    );
}

#[test]
fn resize_keeps_the_pattern_and_matches_ffmpeg_cli() {
    let (exp, root) = load("v21_xarm");
    let path = root.join(
        exp["episodes"][2]["videos"]["observation.images.wrist"]["path"]
            .as_str()
            .unwrap(),
    );
    let mut r = VideoReader::open(&path).unwrap();
    // Same libswscale in-process and in the CLI, so pixels must be identical.
    // 2x upscale: cell geometry doubles, so decode a 2x-downsampled copy.
    let f = r.frame_at(37.0 / 20.0, TOL, Some((160, 128))).unwrap();
    assert_eq!((f.width, f.height, f.data.len()), (160, 128, 160 * 128 * 3));
    let mut half = Vec::with_capacity(80 * 64 * 3);
    for y in 0..64 {
        for x in 0..80 {
            half.extend_from_slice(
                &f.data[((2 * y) * 160 + 2 * x) * 3..((2 * y) * 160 + 2 * x) * 3 + 3],
            );
        }
    }
    assert_eq!(
        decode_pattern(&half, 80, 64),
        expected_pattern(80, 37, 2, 1)
    );
    for size in [(80, 64), (160, 128), (40, 32), (224, 224)] {
        let ours = r.frame_at(37.0 / 20.0, TOL, Some(size)).unwrap();
        let cli = ffmpeg_cli_frame(&path, 37, size);
        assert_eq!(ours.data.len(), cli.len());
        let max_diff = ours
            .data
            .iter()
            .zip(&cli)
            .map(|(a, b)| a.abs_diff(*b))
            .max()
            .unwrap();
        eprintln!("resize {size:?}: max abs diff vs ffmpeg CLI = {max_diff}");
        assert_eq!(
            max_diff, 0,
            "size {size:?}: max abs diff vs ffmpeg CLI bilinear = {max_diff}"
        );
    }
}
