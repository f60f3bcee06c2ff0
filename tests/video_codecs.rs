//! AV1 (libsvtav1, lerobot's default) and H.264 files made here with the ffmpeg CLI, plus bad input.

mod video_support;

use std::path::Path;

use unimem::dataset::video::VideoReader;
use video_support::*;

const TOL: f64 = 1e-4;

fn check_all_frames(path: &Path, w: usize, n: u32, ep: u32, cam: usize, fps: f64, codec: &str) {
    let mut r = VideoReader::open(path).unwrap();
    let info = r.info().clone();
    assert_eq!(
        (info.codec.as_str(), info.width, info.height),
        (codec, w as u32, 64)
    );
    assert_eq!(info.fps, fps);
    assert_eq!(info.frames, Some(n as u64));
    assert!(
        (info.duration_s - n as f64 / fps).abs() < 1e-6,
        "duration {}",
        info.duration_s
    );

    let pkt = r.read_frame_timestamps().unwrap();
    assert_eq!(pkt.len(), n as usize);
    for (k, t) in pkt.iter().enumerate() {
        assert!(
            (t - k as f64 / fps).abs() < 1e-9,
            "{}: packet {k} at {t}",
            path.display()
        );
    }

    let ts: Vec<f64> = (0..n).map(|f| ((f as f64 / fps) as f32) as f64).collect();
    let s0 = r.seek_count();
    let mut seq = Vec::new();
    r.frames_at(&ts, TOL, None, |i, f| {
        assert_eq!(
            decode_pattern(&f.data, w, 64),
            expected_pattern(w, i as u32, ep, cam),
            "{} frame {i}",
            path.display()
        );
        seq.push(f);
        Ok(())
    })
    .unwrap();
    assert_eq!(seq.len(), n as usize);
    assert_eq!(r.seek_count() - s0, 1);
    // Random access in scrambled order gives the same pixels.
    let mut order: Vec<usize> = (0..n as usize).collect();
    order.sort_by_key(|&i| (i * 37) % n as usize);
    for i in order {
        let f = r.frame_at(ts[i], TOL, None).unwrap();
        assert_eq!(
            f,
            seq[i],
            "{} frame_at({}) differs from frames_at",
            path.display(),
            ts[i]
        );
    }
    // Resized output: sequential and random access agree too.
    let mut small = Vec::new();
    r.frames_at(&ts[..10], TOL, Some((w as u32 / 2, 32)), |_, f| {
        small.push(f);
        Ok(())
    })
    .unwrap();
    assert_eq!(
        small[7],
        r.frame_at(ts[7], TOL, Some((w as u32 / 2, 32))).unwrap()
    );
}

#[test]
fn av1_libsvtav1_lerobot_settings() {
    let d = TempDir::new("av1");
    let p = d.0.join("av1.mp4");
    // lerobot's encoder settings (g=2, crf=30), preset 8 as in the fixtures.
    encode_pattern(
        &p,
        96,
        60,
        3,
        0,
        10,
        &["-c:v", "libsvtav1", "-g", "2", "-crf", "30", "-preset", "8"],
    );
    check_all_frames(&p, 96, 60, 3, 0, 10.0, "av1");
}

#[test]
fn av1_long_gop() {
    let d = TempDir::new("av1g");
    let p = d.0.join("av1_g24.mp4");
    encode_pattern(
        &p,
        64,
        50,
        1,
        1,
        20,
        &[
            "-c:v",
            "libsvtav1",
            "-g",
            "24",
            "-crf",
            "30",
            "-preset",
            "10",
        ],
    );
    check_all_frames(&p, 64, 50, 1, 1, 20.0, "av1");
}

#[test]
fn h264_default_gop_with_bframes() {
    let d = TempDir::new("h264");
    let p = d.0.join("h264.mp4");
    // libx264 defaults: B-frames (pts reordered, edit list), one keyframe for the whole clip.
    encode_pattern(
        &p,
        80,
        70,
        5,
        1,
        30,
        &["-c:v", "libx264", "-preset", "veryfast", "-crf", "18"],
    );
    check_all_frames(&p, 80, 70, 5, 1, 30.0, "h264");
}

#[test]
fn h264_short_gop_bframes_and_gap_seeks() {
    let d = TempDir::new("h264g");
    let p = d.0.join("h264_g10.mp4");
    let n = 200; // 20 s at 10 fps, keyframe every 10 frames, 3 B-frames
    encode_pattern(
        &p,
        64,
        n,
        9,
        0,
        10,
        &[
            "-c:v", "libx264", "-preset", "veryfast", "-crf", "18", "-g", "10", "-bf", "3",
        ],
    );
    check_all_frames(&p, 64, n, 9, 0, 10.0, "h264");

    let mut r = VideoReader::open(&p).unwrap();
    // Two clusters far apart: one seek each, not one per frame.
    let idx = [3u32, 4, 5, 6, 150, 151, 152, 160];
    let ts: Vec<f64> = idx.iter().map(|&f| f as f64 / 10.0).collect();
    let s0 = r.seek_count();
    r.frames_at(&ts, TOL, None, |i, f| {
        assert_eq!(decode_pattern(&f.data, 64, 64).frame_index, idx[i]);
        Ok(())
    })
    .unwrap();
    assert_eq!(r.seek_count() - s0, 2);
    // A short gap is decoded through, without a seek.
    let ts: Vec<f64> = [0u32, 12, 25].iter().map(|&f| f as f64 / 10.0).collect();
    let s0 = r.seek_count();
    r.frames_at(&ts, TOL, None, |_, _| Ok(())).unwrap();
    assert_eq!(r.seek_count() - s0, 1);
    // The same timestamp twice gives the same frame twice.
    let mut got = Vec::new();
    r.frames_at(&[4.0, 4.0, 4.1], TOL, None, |_, f| {
        got.push(decode_pattern(&f.data, 64, 64).frame_index);
        Ok(())
    })
    .unwrap();
    assert_eq!(got, vec![40, 40, 41]);
}

fn err_text<T>(r: anyhow::Result<T>) -> String {
    match r {
        Ok(_) => panic!("expected an error"),
        Err(e) => format!("{e:#}"),
    }
}

#[test]
fn tolerance_and_query_errors() {
    let d = TempDir::new("tol");
    let p = d.0.join("tol.mp4");
    encode_pattern(
        &p,
        64,
        20,
        0,
        0,
        10,
        &["-c:v", "libx264", "-preset", "veryfast"],
    );
    let mut r = VideoReader::open(&p).unwrap();
    // Halfway between frames 3 and 4.
    let e = err_text(r.frame_at(0.35, TOL, None));
    assert!(e.contains("tol.mp4") && e.contains("tolerance"), "{e}");
    // Within a loose tolerance the nearest frame wins (0.33 -> frame 3).
    let f = r.frame_at(0.33, 0.04, None).unwrap();
    assert_eq!(decode_pattern(&f.data, 64, 64).frame_index, 3);
    assert!((f.pts_s - 0.3).abs() < 1e-9);
    let f = r.frame_at(0.37, 0.04, None).unwrap();
    assert_eq!(decode_pattern(&f.data, 64, 64).frame_index, 4);
    // Past the end and before the start.
    let e = err_text(r.frame_at(2.5, TOL, None));
    assert!(e.contains("nearest frame is at 1.9"), "{e}");
    let e = err_text(r.frame_at(-0.2, TOL, None));
    assert!(e.contains("nearest frame is at 0.0"), "{e}");
    // frames_at stops at the first violation, after delivering the good frames.
    let mut n = 0;
    let e = err_text(r.frames_at(&[0.0, 0.1, 0.15, 0.2], TOL, None, |_, _| {
        n += 1;
        Ok(())
    }));
    assert_eq!(n, 2);
    assert!(e.contains("t=0.150000"), "{e}");
    let e = err_text(r.frames_at(&[0.5, 0.2], TOL, None, |_, _| Ok(())));
    assert!(e.contains("ascending"), "{e}");
    let e = err_text(r.frame_at(f64::NAN, TOL, None));
    assert!(e.contains("bad query"), "{e}");
    let e = err_text(r.frame_at(0.0, TOL, Some((0, 10))));
    assert!(e.contains("empty"), "{e}");
    // The callback's error propagates.
    let e = err_text(r.frames_at(&[0.0], TOL, None, |_, _| anyhow::bail!("stop here")));
    assert!(e.contains("stop here"), "{e}");
}

#[test]
fn missing_and_truncated_files_name_the_file() {
    let d = TempDir::new("bad");
    let e = err_text(VideoReader::open(&d.0.join("nope.mp4")));
    assert!(e.contains("nope.mp4"), "{e}");

    let empty = d.0.join("empty.mp4");
    std::fs::write(&empty, b"").unwrap();
    let e = err_text(VideoReader::open(&empty));
    assert!(e.contains("empty.mp4"), "{e}");

    let junk = d.0.join("junk.mp4");
    std::fs::write(&junk, vec![7u8; 4096]).unwrap();
    let e = err_text(VideoReader::open(&junk));
    assert!(e.contains("junk.mp4"), "{e}");

    // Fixtures: v2.1 files keep moov at the end, v3.0 files are faststart (moov first).
    let root = fixtures_root();
    for rel in [
        "v21_xarm/videos/chunk-000/observation.images.exterior/episode_000000.mp4",
        "v30_panda/videos/observation.images.agentview/chunk-000/file-000.mp4",
    ] {
        let bytes = std::fs::read(root.join(rel)).unwrap();
        for frac in [0.5, 0.9] {
            let cut =
                d.0.join(format!("cut_{}_{}.mp4", frac, rel.replace('/', "_")));
            std::fs::write(&cut, &bytes[..(bytes.len() as f64 * frac) as usize]).unwrap();
            let e = err_text(VideoReader::open(&cut));
            assert!(
                e.contains(cut.file_name().unwrap().to_str().unwrap()),
                "{e}"
            );
            assert!(e.contains("truncated"), "{e}");
        }
    }
}

#[test]
fn h264_in_mpegts_and_matroska() {
    // Not what lerobot writes, but other containers seek less exactly (MPEG-TS lands after the
    // target and the reader must back off), and pts need not start at 0.
    let d = TempDir::new("containers");
    for name in ["c.ts", "c.mkv"] {
        let p = d.0.join(name);
        encode_pattern(
            &p,
            64,
            120,
            2,
            1,
            10,
            &[
                "-c:v", "libx264", "-preset", "veryfast", "-g", "10", "-bf", "3",
            ],
        );
        let mut r = VideoReader::open(&p).unwrap();
        let ts = r.read_frame_timestamps().unwrap();
        assert_eq!(ts.len(), 120, "{name}");
        let mut seq = Vec::new();
        r.frames_at(&ts, TOL, None, |i, f| {
            assert_eq!(
                decode_pattern(&f.data, 64, 64),
                expected_pattern(64, i as u32, 2, 1),
                "{name} frame {i}"
            );
            seq.push(f);
            Ok(())
        })
        .unwrap();
        let s0 = r.seek_count();
        for i in (0..120).rev() {
            assert_eq!(
                r.frame_at(ts[i], TOL, None).unwrap(),
                seq[i],
                "{name} frame_at {i}"
            );
        }
        eprintln!(
            "{name}: first pts {:.3}s, {} seeks for 120 frame_at calls",
            ts[0],
            r.seek_count() - s0
        );
    }
}
