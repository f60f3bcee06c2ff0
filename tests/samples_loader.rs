//! The loader on real AV1 video: decode + letterbox resize, batches, determinism across thread
//! counts, the frame cache, the endless stream and its shutdown, the contact sheet and the CLI;
//! and on image columns (PNG in parquet, as lerobot writes with use_videos=False).

mod samples_support;

use std::sync::Arc;

use samples_support::*;
use unimem::samples::{plan_at, Loader, Mode, Padding, Slot};

fn small(task: &str) -> unimem::samples::SamplesConfig {
    let mut cfg = config(task);
    cfg.loader.batch_size = 6;
    cfg
}

#[test]
fn same_batches_for_any_thread_count_cache_or_prefetch() {
    let cfg = small("TapScoopPour");
    let idx = index(xarm(), &cfg);
    let one = Loader::new(idx.clone(), cfg.clone(), 1, false).unwrap();
    let two = Loader::new(idx.clone(), cfg.clone(), 2, false).unwrap();
    let mut nocache_cfg = cfg.clone();
    nocache_cfg.loader.cache_mib = 0;
    nocache_cfg.loader.resized_cache_mib = 0;
    let nocache = Loader::new(idx.clone(), nocache_cfg, 2, false).unwrap();
    assert_eq!((one.threads(), two.threads()), (1, 2));
    let a: Vec<_> = (0..3).map(|b| one.batch(b).unwrap()).collect();
    // Reverse order on the other loader: its cache and readers see a different history.
    let mut b: Vec<_> = (0..3).rev().map(|b| two.batch(b).unwrap()).collect();
    b.reverse();
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(x.plans, y.plans);
        assert!(
            x.images == y.images,
            "batch {} differs between 1 and 2 threads",
            x.number
        );
        assert_eq!(
            x.images,
            nocache.batch(x.number).unwrap().images,
            "the cache changes no bytes"
        );
    }
    assert!(
        two.stats
            .cache_hits
            .load(std::sync::atomic::Ordering::Relaxed)
            > 0
            && two.cache_bytes().0 > 0
            && two.cache_bytes().1 > 0
    );
    assert_eq!(nocache.cache_bytes(), (0, 0));
    // The prefetching stream yields the same batches in order.
    let l = Arc::new(Loader::new(idx, cfg, 2, false).unwrap());
    let mut s = l.stream(0);
    for x in &a {
        let y = s.next().unwrap().unwrap();
        assert_eq!(y.number, x.number);
        assert!(y.images == x.images);
    }
    s.shutdown();
    assert!(s.next().is_none(), "a shut-down stream ends");
}

#[test]
fn stream_is_endless_and_drops_cleanly() {
    let mut cfg = small("TapScoopPour");
    cfg.loader.batch_size = 2;
    cfg.loader.prefetch = 1;
    cfg.mode = Mode::NoMemory;
    let idx = index(xarm(), &cfg);
    let frames = idx.total_frames() as u64;
    let l = Arc::new(Loader::new(idx, cfg, 1, false).unwrap());
    {
        let s = l.stream(frames / 2 - 1);
        // Past one "epoch" of draws: the stream keeps going.
        let got: Vec<_> = s.take(3).map(|b| b.unwrap().number).collect();
        assert_eq!(got, vec![frames / 2 - 1, frames / 2, frames / 2 + 1]);
    } // dropped while the producer is blocked on a full channel: must join, not hang
    assert!(
        Arc::strong_count(&l) == 1,
        "the producer thread released the loader"
    );
}

/// A dropped batch's buffer is written into by the next batch: every byte of it, so that a
/// slot that is black now shows nothing of the frame it held before.
#[test]
fn a_reused_batch_buffer_carries_nothing_over() {
    let cfg = small("TapScoopPour");
    let idx = index(xarm(), &cfg);
    let l = Loader::new(idx.clone(), cfg.clone(), 2, false).unwrap();
    let ep = &idx.episodes[1];
    // late in the episode: every keyframe slot holds a frame; frame 0: all of them are pads
    let late = plan_at(&idx, &cfg, 1, ep.windows[2].frames[0] + 5, 3);
    let first = plan_at(&idx, &cfg, 1, 0, 0);
    assert!(first.slots[0][..3].iter().all(|s| matches!(s, Slot::Pad)));
    let a = l.load(vec![late.clone(), late]).unwrap();
    assert!(
        a.image(1, 0, 0).iter().any(|&x| x > 16),
        "a keyframe slot with a picture"
    );
    let used = a.images.as_ptr();
    drop(a);
    let b = l.load(vec![first.clone(), first.clone()]).unwrap();
    assert_eq!(
        b.images.as_ptr(),
        used,
        "the second batch reuses the first one's buffer"
    );
    let fresh = Loader::new(idx, cfg, 2, false).unwrap();
    assert!(b.images == fresh.load(vec![first.clone(), first]).unwrap().images);
    assert!(
        b.image(1, 0, 0).iter().all(|&x| x == 0),
        "a pad slot is black"
    );
}

#[test]
fn images_are_letterboxed_frames_of_the_right_source() {
    let cfg = small("TapScoopPour");
    let idx = index(xarm(), &cfg);
    let l = Loader::new(idx.clone(), cfg.clone(), 2, false).unwrap();
    let ep = &idx.episodes[1];
    let t = ep.windows[2].frames[0] + 5;
    let p = plan_at(&idx, &cfg, 1, t, 3);
    let b = l.load(vec![p.clone()]).unwrap();
    assert_eq!((b.width, b.height, b.cameras, b.slots), (224, 224, 2, 4));
    // 96x72 fits as 224x168: 28 black rows above and below.
    for c in 0..2 {
        let cur = b.image(0, c, 3);
        assert!(
            cur[..28 * 224 * 3].iter().all(|&x| x == 0)
                && cur[196 * 224 * 3..].iter().all(|&x| x == 0)
        );
        assert!(
            cur[28 * 224 * 3..196 * 224 * 3].iter().any(|&x| x > 16),
            "picture content"
        );
        for (j, s) in p.slots[c].iter().enumerate() {
            let img = b.image(0, c, j);
            match *s {
                Slot::Pad => assert!(img.iter().all(|&x| x == 0)),
                Slot::Keyframe { frame, .. } => {
                    // The same pixels as that frame loaded as a current frame.
                    let q = plan_at(&idx, &cfg, 1, frame, 0);
                    let bq = l.load(vec![q]).unwrap();
                    assert!(
                        bq.image(0, c, 3) == img,
                        "camera {c} slot {j}: keyframe pixels are frame {frame}'s"
                    );
                }
                _ => {}
            }
        }
    }
    // Initial padding puts frame 0 in the empty slots.
    let mut ic = cfg.clone();
    ic.padding = Padding::Initial;
    let li = Loader::new(idx.clone(), ic.clone(), 1, false).unwrap();
    let b0 = li.load(vec![plan_at(&idx, &ic, 1, 0, 0)]).unwrap();
    assert!(b0.image(0, 0, 0) == b0.image(0, 0, 3) && b0.image(0, 1, 1) == b0.image(0, 1, 3));
    // Keyframe dropout blanks keyframes only.
    let mut dc = cfg.clone();
    dc.keyframe_dropout = 1.0;
    let ld = Loader::new(idx.clone(), dc.clone(), 1, false).unwrap();
    let pd = plan_at(&idx, &dc, 1, t, 3);
    let bd = ld.load(vec![pd.clone()]).unwrap();
    for j in 0..3 {
        assert!(matches!(pd.slots[0][j], Slot::Dropped { .. } | Slot::Pad));
        assert!(bd.image(0, 0, j).iter().all(|&x| x == 0));
    }
    assert!(bd.image(0, 0, 3) == b.image(0, 0, 3));
}

#[test]
fn v30_video_baseline_batches() {
    let mut cfg = small("UpDown");
    cfg.mode = Mode::Video;
    let idx = index(panda(), &cfg);
    let l = Loader::new(idx.clone(), cfg.clone(), 2, false).unwrap();
    let b = l.batch(0).unwrap();
    assert_eq!((b.cameras, b.slots, b.width), (2, 4, 224));
    assert!(b.plans.iter().all(|p| p.history.is_none()));
    // 128x128 fills 224x224 exactly.
    assert!(b.image(0, 0, 3).iter().filter(|&&x| x == 0).count() < 224 * 224);
}

#[test]
fn cli_prints_counts_and_writes_a_contact_sheet() {
    let tmp = tempfile::tempdir().unwrap();
    let sheet = tmp.path().join("sheet.png");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_unimem"))
        .args([
            "samples",
            "--task",
            "TapScoopPour",
            "--draws",
            "2000",
            "--sheet",
        ])
        .arg(&sheet)
        .arg("--dataset")
        .arg(xarm())
        .current_dir(root())
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}\n{}",
        stdout,
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("effective decisive share"), "{stdout}");
    assert!(
        stdout.contains("History: human tap, grabbed spoon"),
        "{stdout}"
    );
    assert!(stdout.contains("scoop"), "{stdout}");
    let dec = png::Decoder::new(std::io::BufReader::new(
        std::fs::File::open(&sheet).unwrap(),
    ));
    let r = dec.read_info().unwrap();
    assert!(r.info().width > 224 * 4 && r.info().height > 4 * 112);
}

/// `unimem samples --sheet PATH` under a file-size limit `limit` (bytes; None: no limit).
fn sheet_run(sheet: &std::path::Path, limit: Option<u64>) -> std::process::Output {
    use std::os::unix::process::CommandExt;
    let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_unimem"));
    cmd.args([
        "samples",
        "--task",
        "TapScoopPour",
        "--draws",
        "2000",
        "--sheet",
    ])
    .arg(sheet)
    .arg("--dataset")
    .arg(xarm())
    .current_dir(root());
    if let Some(limit) = limit {
        // SAFETY: signal and setrlimit are async-signal-safe; nothing else runs before exec.
        unsafe {
            cmd.pre_exec(move || {
                // Writes past the limit then fail with EFBIG instead of killing the process.
                libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
                let r = libc::rlimit {
                    rlim_cur: limit,
                    rlim_max: limit,
                };
                if libc::setrlimit(libc::RLIMIT_FSIZE, &r) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                Ok(())
            });
        }
    }
    cmd.output().unwrap()
}

#[test]
fn a_sheet_that_cannot_be_written_whole_is_an_error_naming_it() {
    let tmp = tempfile::tempdir().unwrap();
    let good = tmp.path().join("good.png");
    let out = sheet_run(&good, None);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let size = std::fs::metadata(&good).unwrap().len();
    assert_eq!(
        std::fs::read(&good).unwrap()[size as usize - 8..][..4],
        *b"IEND"
    );
    // Only the last bytes (the end of the image data and the IEND chunk) cannot be written: an
    // encoder whose final flush happens on drop loses exactly this error.
    let bad = tmp.path().join("bad.png");
    let out = sheet_run(&bad, Some(size - 16));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success(),
        "a truncated sheet was reported as written"
    );
    assert!(stderr.contains("bad.png"), "{stderr}");
    // Neither a truncated sheet nor a temporary file is left.
    let left: Vec<String> = std::fs::read_dir(tmp.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(left, vec!["good.png"]);
}

#[test]
fn frame_cache_stays_within_budget_and_evicts_least_recently_used() {
    use unimem::samples::loader::{FrameCache, FrameKey, Native};
    let frame = |v: u8| {
        Arc::new(Native {
            width: 10,
            height: 10,
            data: vec![v; 300],
        })
    };
    let key = |f: usize| FrameKey {
        camera: 0,
        episode: 0,
        frame: f,
    };
    let mut c = FrameCache::new(1000); // room for 3 frames of 300 bytes
    for f in 0..3 {
        c.insert(key(f), frame(f as u8));
    }
    assert!(c.get(&key(0)).is_some()); // 0 is now the most recent
    c.insert(key(3), frame(3));
    assert_eq!((c.len(), c.bytes()), (3, 900));
    assert!(
        c.get(&key(1)).is_none(),
        "the least recently used frame went first"
    );
    assert!(c.get(&key(0)).is_some() && c.get(&key(2)).is_some() && c.get(&key(3)).is_some());
    let mut none = FrameCache::new(0);
    none.insert(key(0), frame(0));
    assert!(none.is_empty());
}

/// The loader letterboxes with the runtime's function (openpi-client's resize_with_pad), so a
/// trained policy is served the same pixels: a loaded slot equals `dataset::image::resize_with_pad`
/// of the decoded frame. It used to go through swscale instead.
#[test]
fn slots_are_the_runtime_resize_of_the_decoded_frame() {
    let cfg = small("TapScoopPour");
    let idx = index(xarm(), &cfg);
    let l = Loader::new(idx.clone(), cfg.clone(), 1, false).unwrap();
    let [tw, th] = cfg.image_size;
    for (e, t) in [(0, 3), (1, 17)] {
        let b = l.load(vec![plan_at(&idx, &cfg, e, t, 0)]).unwrap();
        let ep = &idx.episodes[e];
        for (c, seg) in ep.videos.iter().enumerate() {
            let seg = seg.as_ref().expect("the xArm sample stores videos");
            let mut r =
                unimem::dataset::video::VideoReader::open(&idx.root.join(&seg.path)).unwrap();
            let f = r
                .frame_at(seg.from_timestamp + ep.timestamps[t], cfg.tolerance_s, None)
                .unwrap();
            let want = unimem::dataset::image::resize_with_pad(&f.data, f.width, f.height, tw, th)
                .unwrap();
            assert!(
                b.image(0, c, b.slots - 1) == want.as_slice(),
                "episode {e}, camera {c}, frame {t}"
            );
        }
    }
}

#[test]
fn random_shift_moves_every_slot_of_a_camera_alike_and_changes_nothing_else() {
    let cfg = small("TapScoopPour");
    let idx = index(xarm(), &cfg);
    let mut sc = cfg.clone();
    sc.shift_px = 3;
    let plain = Loader::new(idx.clone(), cfg.clone(), 1, false).unwrap();
    let shifted = Loader::new(idx.clone(), sc.clone(), 1, false).unwrap();
    let (a, b) = (plain.batch(0).unwrap(), shifted.batch(0).unwrap());
    let (w, h) = (a.width, a.height);
    let mut moved = 0;
    for (i, (pa, pb)) in a.plans.iter().zip(&b.plans).enumerate() {
        // the augmentation is drawn last: every other choice of the draw is the same
        let mut pb_plain = pb.clone();
        pb_plain.shift.clear();
        assert_eq!(pa, &pb_plain);
        assert!(pa.shift.is_empty());
        assert_eq!(pb.shift.len(), a.cameras);
        for c in 0..a.cameras {
            let [dx, dy] = pb.shift[c];
            assert!(dx.abs() <= 3 && dy.abs() <= 3);
            moved += (dx != 0 || dy != 0) as usize;
            for s in 0..a.slots {
                let mut want = a.image(i, c, s).to_vec();
                unimem::dataset::image::shift_in_place(&mut want, w, h, dx, dy);
                assert!(
                    b.image(i, c, s) == want.as_slice(),
                    "sample {i} camera {c} slot {s}"
                );
            }
        }
    }
    assert!(moved > 0, "some camera of batch 0 must move");
    // deterministic: the same seed and draw give the same bytes
    let again = Loader::new(idx, sc, 2, false).unwrap().batch(0).unwrap();
    assert!(again.images == b.images && again.plans == b.plans);
}

#[test]
fn a_shift_of_half_the_image_is_refused_naming_the_key() {
    let text = "image_size: [16, 16]\nshift_px: 8\n";
    let err = unimem::samples::SamplesConfig::parse(text, std::path::Path::new("s.yaml"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("s.yaml") && err.contains("shift_px"), "{err}");
}

/// lerobot's own image-dtype fixture (PNG frames in the data parquet): the loader reads both
/// cameras without a video decoder, and each slot is the planned frame, as the pixels encode
/// `frame_index` (rows 0-15, 8 cells of 8 px, leftmost = bit 7; tests/fixtures/lerobot/README.md).
#[test]
fn image_column_cameras_load_the_planned_frame() {
    let dir = tempfile::tempdir().unwrap();
    let lab = dir.path().join("images");
    label_path(
        &root().join("tests/fixtures/lerobot/v30_images"),
        "UpDown",
        // its one episode has 20 frames: windows of 11
        &[("tb", "5"), ("tf", "5"), ("history_delay", "2")],
        &lab,
    );
    let mut cfg = small("UpDown");
    cfg.image_size = [64, 64];
    let idx = index(&lab, &cfg);
    assert_eq!(
        idx.cameras,
        [
            "observation.images.agentview",
            "observation.images.eye_in_hand"
        ]
    );
    assert!(idx.episodes[0].videos.iter().all(Option::is_none));
    let l = Loader::new(idx.clone(), cfg.clone(), 1, false).unwrap();
    for t in [3, 17, 19] {
        let b = l.load(vec![plan_at(&idx, &cfg, 0, t, 0)]).unwrap();
        for c in 0..2 {
            let img = b.image(0, c, b.slots - 1);
            let bits = (0..8).fold(0usize, |v, j| {
                let px = &img[(8 * 64 + 8 * j + 4) * 3..][..3];
                (v << 1) | (px[0] > 127) as usize
            });
            assert_eq!(
                bits, t,
                "camera {c}: the slot shows frame {bits}, planned {t}"
            );
        }
    }
    // the replayed observation reads the same column
    let src = unimem::runtime::source::ReplaySource::open(&lab, 0, None).unwrap();
    assert_eq!(src.cameras, idx.cameras);
    assert_eq!(src.len(), 20);
    assert_eq!((src.frames[5][1].width, src.frames[5][1].height), (64, 64));
}
