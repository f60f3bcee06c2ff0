//! The fresh-dataset writer and `unimem import`: real datasets written, read back with the crate's
//! reader and video decoder, byte-identical on a second run, and nothing left behind on bad input.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::{json, Map, Value};
use unimem::dataset::video::VideoReader;
use unimem::dataset::{
    stats, ColumnData, CreateOptions, Dataset, DatasetWriter, Frames, Version, VideoCodec,
};

const FRONT: &str = "observation.images.front";
const WRIST: &str = "observation.images.wrist";

fn features(cam: &str, h: usize, w: usize) -> Map<String, Value> {
    json!({
        "observation.state": {"dtype": "float32", "shape": [4], "names": ["x", "y", "z", "g"]},
        "action": {"dtype": "float32", "shape": [3], "names": null},
        "phase": {"dtype": "int64", "shape": [1], "names": null},
        FRONT: {"dtype": cam, "shape": [64, 64, 3], "names": ["height", "width", "channels"]},
        WRIST: {"dtype": cam, "shape": [h, w, 3]},
    })
    .as_object()
    .unwrap()
    .clone()
}

/// Gray level of a frame: uniform frames survive yuv420p within a few levels.
fn gray(e: usize, f: usize, cam: usize) -> u8 {
    ((30 + e * 50 + f * 9 + cam * 80) % 220) as u8
}

fn frames(e: usize, n: usize, cam: usize, h: usize, w: usize) -> Frames {
    let mut data = Vec::with_capacity(n * h * w * 3);
    for f in 0..n {
        let g = gray(e, f, cam);
        data.extend(std::iter::repeat_n(g, h * w * 3));
    }
    Frames {
        frames: n,
        height: h,
        width: w,
        channels: 3,
        data,
    }
}

fn state(e: usize, f: usize) -> [f32; 4] {
    [
        e as f32 + f as f32 * 0.25,
        -(f as f32) / 8.0,
        1.5,
        if f.is_multiple_of(3) { 1.0 } else { 0.0 },
    ]
}

fn episode(
    e: usize,
    n: usize,
    wrist: (usize, usize),
) -> (BTreeMap<String, ColumnData>, BTreeMap<String, Frames>) {
    let cols = BTreeMap::from([
        (
            "observation.state".to_string(),
            ColumnData::F32List {
                dim: 4,
                values: (0..n).flat_map(|f| state(e, f)).collect(),
            },
        ),
        (
            "action".to_string(),
            ColumnData::F32List {
                dim: 3,
                values: (0..n).flat_map(|f| [f as f32, e as f32, -0.5]).collect(),
            },
        ),
        (
            "phase".to_string(),
            ColumnData::I64((0..n as i64).map(|f| f / 4 - 1).collect()),
        ),
    ]);
    let imgs = BTreeMap::from([
        (FRONT.to_string(), frames(e, n, 0, 64, 64)),
        (WRIST.to_string(), frames(e, n, 1, wrist.0, wrist.1)),
    ]);
    (cols, imgs)
}

const LENGTHS: [usize; 3] = [12, 15, 9];
const TASKS: [&str; 3] = ["pick the cube", "stack the cubes", "pick the cube"];

fn write(
    root: &Path,
    version: Version,
    cam: &str,
    codec: VideoCodec,
) -> unimem::dataset::CreateSummary {
    let wrist = (64, 80);
    let opts = CreateOptions {
        video_codec: codec,
        ..Default::default()
    };
    let mut w = DatasetWriter::create(
        root,
        version,
        10,
        Some("panda"),
        &features(cam, wrist.0, wrist.1),
        opts,
    )
    .unwrap();
    for (e, &n) in LENGTHS.iter().enumerate() {
        let (c, i) = episode(e, n, wrist);
        assert_eq!(w.add_episode(TASKS[e], c, i).unwrap(), e);
    }
    w.finish().unwrap()
}

fn files(root: &Path) -> Vec<PathBuf> {
    fn walk(base: &Path, d: &Path, out: &mut Vec<PathBuf>) {
        for e in std::fs::read_dir(d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                walk(base, &p, out)
            } else {
                out.push(p.strip_prefix(base).unwrap().to_path_buf())
            }
        }
    }
    let mut v = Vec::new();
    walk(root, root, &mut v);
    v.sort();
    v
}

fn check_values(ds: &Dataset) {
    assert_eq!(ds.num_episodes(), 3);
    assert_eq!(ds.meta.tasks, vec!["pick the cube", "stack the cubes"]);
    let mut index = 0i64;
    for (e, &n) in LENGTHS.iter().enumerate() {
        let ep = ds.read_episode(e).unwrap();
        assert_eq!(ep.len(), n);
        assert_eq!(ep.meta.tasks, vec![TASKS[e]]);
        let (d, s) = ep.numeric("observation.state").unwrap();
        assert_eq!(d, 4);
        let want: Vec<f64> = (0..n).flat_map(|f| state(e, f)).map(f64::from).collect();
        assert_eq!(s, want, "episode {e} state");
        let (_, a) = ep.numeric("action").unwrap();
        assert_eq!(a[3 * (n - 1)], (n - 1) as f64);
        let (_, ph) = ep.numeric("phase").unwrap();
        assert_eq!(
            ph,
            (0..n as i64)
                .map(|f| (f / 4 - 1) as f64)
                .collect::<Vec<_>>()
        );
        let (_, ts) = ep.numeric("timestamp").unwrap();
        assert_eq!(
            ts,
            (0..n)
                .map(|f| (f as f64 / 10.0) as f32 as f64)
                .collect::<Vec<_>>()
        );
        let (_, idx) = ep.numeric("index").unwrap();
        assert_eq!(
            idx,
            (index..index + n as i64)
                .map(|i| i as f64)
                .collect::<Vec<_>>()
        );
        let (_, ti) = ep.numeric("task_index").unwrap();
        assert_eq!(ti, vec![if e == 1 { 1.0 } else { 0.0 }; n]);
        index += n as i64;
    }
}

fn check_videos(ds: &Dataset) {
    for (e, &n) in LENGTHS.iter().enumerate() {
        let meta = ds.episode_meta(e).unwrap();
        for (cam, key, (h, w)) in [(0, FRONT, (64, 64)), (1, WRIST, (64, 80))] {
            let seg = &meta.videos[key];
            let mut r = VideoReader::open(&ds.path(&seg.path)).unwrap();
            let ts: Vec<f64> = (0..n)
                .map(|f| seg.from_timestamp + f as f64 / 10.0)
                .collect();
            let mut got = 0;
            r.frames_at(&ts, 1e-4, None, |i, fr| {
                assert_eq!((fr.width, fr.height), (w as u32, h as u32));
                let center = fr.data[(h / 2 * w + w / 2) * 3] as i32;
                let want = gray(e, i, cam) as i32;
                assert!(
                    (center - want).abs() <= 6,
                    "episode {e} {key} frame {i}: {center} vs {want}"
                );
                got += 1;
                Ok(())
            })
            .unwrap();
            assert_eq!(got, n);
        }
    }
}

/// Camera stats straight from the input frames: lerobot samples every frame below 100 frames.
fn camera_mean(cam: usize) -> f64 {
    let mut sum = 0.0;
    let mut count = 0.0;
    for (e, &n) in LENGTHS.iter().enumerate() {
        for f in 0..n {
            sum += gray(e, f, cam) as f64;
            count += 1.0;
        }
    }
    sum / count / 255.0
}

#[test]
fn v30_two_cameras_round_trip() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("ds");
    let s = write(&root, Version::V30, "video", VideoCodec::SvtAv1);
    assert_eq!(
        (s.episodes, s.frames, s.data_files, s.video_files),
        (3, 36, 1, 2)
    );
    let ds = Dataset::open(&root).unwrap();
    assert_eq!(ds.meta.info.version, Version::V30);
    assert_eq!(ds.meta.info.fps, 10.0);
    assert_eq!(ds.meta.info.robot_type.as_deref(), Some("panda"));
    check_values(&ds);
    check_videos(&ds);
    // one continuous stream per camera: episode e starts where e-1 ended
    let segs: Vec<(f64, f64)> = (0..3)
        .map(|e| {
            let v = &ds.episode_meta(e).unwrap().videos[FRONT];
            (v.from_timestamp, v.to_timestamp)
        })
        .collect();
    assert_eq!(segs, vec![(0.0, 1.2), (1.2, 2.7), (2.7, 3.6)]);

    let info = common::json(&root.join("meta/info.json"));
    assert_eq!(info["features"][FRONT]["info"]["video.codec"], "av1");
    assert_eq!(
        info["features"][WRIST]["names"],
        json!(["height", "width", "channels"])
    );
    assert_eq!(info["total_tasks"], 2);

    // stats.json: numeric features exactly as dataset::stats computes them on the result
    let st = common::json(&root.join("meta/stats.json"));
    let numeric = ds.numeric_features();
    let want = stats::lerobot_stats_json(&stats::dataset_stats(&ds, &numeric, &|| {}).unwrap());
    for f in &numeric {
        assert_eq!(st[f], want[f], "stats.json {f}");
    }
    for (cam, key) in [(0, FRONT), (1, WRIST)] {
        let mean = st[key]["mean"][0][0][0].as_f64().unwrap();
        assert!((mean - camera_mean(cam)).abs() < 1e-12, "{key}: {mean}");
        assert_eq!(st[key]["count"], json!([36]));
        assert_eq!(st[key]["q50"].as_array().unwrap().len(), 3);
    }

    // per-episode stats in the episodes parquet equal the episode's own stats
    let eps = unimem::dataset::parquet_io::read_all(
        &root.join("meta/episodes/chunk-000/file-000.parquet"),
    )
    .unwrap();
    let b = &eps[0];
    for e in 0..3 {
        let ep = ds.read_episode(e).unwrap();
        let own = stats::episode_stats(&ep, &["observation.state".to_string()]).unwrap();
        let col = b.column_by_name("stats/observation.state/mean").unwrap();
        let list = col
            .as_any()
            .downcast_ref::<arrow::array::ListArray>()
            .unwrap();
        let v = list.value(e);
        let v = v
            .as_any()
            .downcast_ref::<arrow::array::Float64Array>()
            .unwrap();
        assert_eq!(v.values().to_vec(), own["observation.state"].mean);
    }
    assert!(b.column_by_name(&format!("stats/{FRONT}/q99")).is_some());
    assert!(b
        .column_by_name(&format!("videos/{WRIST}/from_timestamp"))
        .is_some());
    python_check(&root);
}

#[test]
fn same_input_gives_identical_bytes() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    write(&a, Version::V30, "video", VideoCodec::X264);
    write(&b, Version::V30, "video", VideoCodec::X264);
    let fa = files(&a);
    assert_eq!(fa, files(&b));
    assert!(fa.iter().any(|p| p.extension().is_some_and(|x| x == "mp4")));
    for f in &fa {
        assert!(
            std::fs::read(a.join(f)).unwrap() == std::fs::read(b.join(f)).unwrap(),
            "{} differs",
            f.display()
        );
    }
}

#[test]
fn v21_with_image_cameras_round_trip() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("ds21");
    let s = write(&root, Version::V21, "image", VideoCodec::SvtAv1);
    assert_eq!((s.data_files, s.video_files), (3, 0));
    let ds = Dataset::open(&root).unwrap();
    assert_eq!(ds.meta.info.version, Version::V21);
    check_values(&ds);
    for (e, &n) in LENGTHS.iter().enumerate() {
        let ep = ds.read_episode(e).unwrap();
        for f in [0, n - 1] {
            let (w, h, rgb) = ep.image_rgb(WRIST, f).unwrap();
            assert_eq!((w, h), (80, 64));
            assert!(rgb.iter().all(|&p| p == gray(e, f, 1)), "PNG is lossless");
        }
    }
    let line = std::fs::read_to_string(root.join("meta/episodes_stats.jsonl")).unwrap();
    let first: Value = serde_json::from_str(line.lines().next().unwrap()).unwrap();
    assert_eq!(
        first["stats"]["phase"]["min"],
        json!([-1]),
        "v2.1 keeps integer min/max as integers"
    );
    assert_eq!(first["stats"]["observation.state"]["count"], json!([12]));
    assert!(first["stats"][FRONT]["mean"][0][0][0].is_f64());
    assert!(
        !root.join("meta/stats.json").exists(),
        "lerobot 0.3.3 writes no stats.json"
    );
    python_check(&root);
}

fn leftovers(dir: &Path) -> Vec<String> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect()
}

#[test]
fn bad_input_names_the_episode_and_feature_and_leaves_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("bad");
    let wrist = (64, 80);
    let feats = features("video", wrist.0, wrist.1);
    let opts = || CreateOptions {
        video_codec: VideoCodec::X264,
        ..Default::default()
    };
    let mut w = DatasetWriter::create(&root, Version::V30, 10, None, &feats, opts()).unwrap();
    let (c, i) = episode(0, 5, wrist);
    w.add_episode("t", c, i).unwrap();

    let err = |r: anyhow::Result<usize>| format!("{:#}", r.unwrap_err());
    let (mut c, i) = episode(1, 5, wrist);
    c.insert(
        "action".into(),
        ColumnData::F32List {
            dim: 3,
            values: vec![0.0; 12],
        },
    );
    let e = err(w.add_episode("t", c, i));
    assert!(
        e.contains("episode 1") && e.contains("\"action\"") && e.contains("4 frames"),
        "{e}"
    );

    let (c, mut i) = episode(1, 5, wrist);
    i.insert(WRIST.into(), frames(1, 5, 1, 64, 64));
    let e = err(w.add_episode("t", c, i));
    assert!(
        e.contains("episode 1") && e.contains(WRIST) && e.contains("5x64x80x3"),
        "{e}"
    );

    let (mut c, i) = episode(1, 5, wrist);
    c.remove("phase");
    let e = err(w.add_episode("t", c, i));
    assert!(
        e.contains("episode 1") && e.contains("missing feature(s) phase"),
        "{e}"
    );

    let (mut c, i) = episode(1, 5, wrist);
    c.insert(
        "observation.state".into(),
        ColumnData::F32List {
            dim: 4,
            values: [vec![0.0; 9], vec![f32::NAN], vec![0.0; 10]].concat(),
        },
    );
    let e = err(w.add_episode("t", c, i));
    assert!(
        e.contains("episode 1") && e.contains("frame 2, dim 1") && e.contains("not finite"),
        "{e}"
    );

    let (mut c, i) = episode(1, 5, wrist);
    c.insert("extra".into(), ColumnData::I64(vec![0; 5]));
    let e = err(w.add_episode("t", c, i));
    assert!(e.contains("undeclared feature(s) extra"), "{e}");

    // rejected episodes wrote nothing: the next good one is episode 1
    let (c, i) = episode(1, 5, wrist);
    assert_eq!(w.add_episode("t", c, i).unwrap(), 1);
    drop(w); // abandoned: the staging folder and the encoders go
    assert!(
        leftovers(tmp.path()).is_empty(),
        "{:?}",
        leftovers(tmp.path())
    );

    // an existing output without overwrite is refused up front
    std::fs::create_dir(&root).unwrap();
    let e = DatasetWriter::create(&root, Version::V30, 10, None, &feats, opts())
        .err()
        .unwrap();
    assert!(format!("{e:#}").contains("already exists"), "{e:#}");
    // bad declarations
    let mut f = feats.clone();
    f.insert(
        "cam".into(),
        json!({"dtype": "video", "shape": [40, 64, 3]}),
    );
    let o = CreateOptions::default();
    let e = DatasetWriter::create(&tmp.path().join("x"), Version::V30, 10, None, &f, o)
        .err()
        .unwrap();
    assert!(
        format!("{e:#}").contains("\"cam\": libsvtav1 needs H, W >= 64"),
        "{e:#}"
    );
    f.remove("cam");
    f.insert("index".into(), json!({"dtype": "int64", "shape": [1]}));
    let e = DatasetWriter::create(&tmp.path().join("x"), Version::V30, 10, None, &f, opts())
        .err()
        .unwrap();
    assert!(
        format!("{e:#}").contains("\"index\": is added by the writer"),
        "{e:#}"
    );
    assert_eq!(leftovers(tmp.path()), vec!["bad".to_string()]);
}

/// A raw folder as the Python recorder writes it (docs/import.md), built with the safetensors crate.
fn write_raw(raw: &Path, episodes: usize, bad_shape_in: Option<usize>) {
    std::fs::create_dir_all(raw.join("extra")).unwrap();
    let manifest = json!({
        "format": "unimem-raw/1", "codebase_version": "v3.0", "fps": 10, "robot_type": "panda",
        "features": features("video", 64, 80),
        "options": {"video_codec": "libx264", "crf": 30, "g": 2},
    });
    std::fs::write(
        raw.join("manifest.json"),
        serde_json::to_vec_pretty(&manifest).unwrap(),
    )
    .unwrap();
    std::fs::write(
        raw.join("extra/true_events.json"),
        b"{\"task\": \"t\", \"episodes\": {}}\n",
    )
    .unwrap();
    for e in 0..episodes {
        let n = LENGTHS[e];
        let (cols, imgs) = episode(e, n, (64, 80));
        let mut bufs: Vec<(String, safetensors::Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
        for (k, c) in &cols {
            match c {
                ColumnData::F32List { dim, values } => bufs.push((
                    k.clone(),
                    safetensors::Dtype::F32,
                    vec![n, *dim],
                    values.iter().flat_map(|x| x.to_le_bytes()).collect(),
                )),
                ColumnData::I64(v) => bufs.push((
                    k.clone(),
                    safetensors::Dtype::I64,
                    vec![n],
                    v.iter().flat_map(|x| x.to_le_bytes()).collect(),
                )),
                _ => unreachable!(),
            }
        }
        for (k, f) in imgs {
            let h = if bad_shape_in == Some(e) && k == WRIST {
                32
            } else {
                f.height
            };
            bufs.push((
                k,
                safetensors::Dtype::U8,
                vec![n * f.height / h, h, f.width, 3],
                f.data,
            ));
        }
        let views: Vec<(String, safetensors::tensor::TensorView)> = bufs
            .iter()
            .map(|(k, d, s, b)| {
                (
                    k.clone(),
                    safetensors::tensor::TensorView::new(*d, s.clone(), b).unwrap(),
                )
            })
            .collect();
        let meta = std::collections::HashMap::from([("task".to_string(), TASKS[e].to_string())]);
        let bytes = safetensors::serialize(views, Some(meta)).unwrap();
        std::fs::write(raw.join(format!("episode_{e:06}.safetensors")), bytes).unwrap();
    }
}

fn unimem() -> Command {
    Command::new(env!("CARGO_BIN_EXE_unimem"))
}

#[test]
fn import_cli_writes_the_dataset_and_refuses_bad_raw_input() {
    let tmp = tempfile::tempdir().unwrap();
    let raw = tmp.path().join("raw");
    write_raw(&raw, 3, None);
    let out = tmp.path().join("out");
    let o = unimem()
        .args(["import", "--quiet", "--raw"])
        .arg(&raw)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains("3 episodes, 36 frames"));
    let ds = Dataset::open(&out).unwrap();
    check_values(&ds);
    check_videos(&ds);
    assert_eq!(common::json(&out.join("true_events.json"))["task"], "t");

    // the output exists: refused without --overwrite, replaced with it
    let o = unimem()
        .args(["import", "-q", "--raw"])
        .arg(&raw)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("already exists (pass --overwrite"));
    let o = unimem()
        .args(["import", "-q", "--overwrite", "--raw"])
        .arg(&raw)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));

    // a camera of the wrong shape in episode 1: the error names file, episode and camera; no output
    let bad = tmp.path().join("rawbad");
    write_raw(&bad, 3, Some(1));
    let out2 = tmp.path().join("out2");
    let o = unimem()
        .args(["import", "-q", "--raw"])
        .arg(&bad)
        .arg("--out")
        .arg(&out2)
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(
        e.contains("episode_000001.safetensors") && e.contains("episode 1") && e.contains(WRIST),
        "{e}"
    );
    assert!(!out2.exists());
    let mut names = leftovers(tmp.path());
    names.sort();
    assert_eq!(names, vec!["out", "raw", "rawbad"]);

    let o = unimem().args(["import", "--help"]).output().unwrap();
    assert!(String::from_utf8_lossy(&o.stdout).contains("unimem import --raw"));
}

/// lerobot's reader rules (tests/py/check_lerobot.py, pyarrow + PyAV) when the Python peer is there.
fn python_check(root: &Path) {
    let py = std::env::var_os("UNIMEM_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python"));
    if !py.exists() {
        eprintln!(
            "check_lerobot.py skipped: {} missing (set UNIMEM_PYTHON)",
            py.display()
        );
        return;
    }
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/py/check_lerobot.py");
    let o = Command::new(&py)
        .arg(&script)
        .arg(root)
        .args(["--pattern", "none"])
        .output()
        .unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(
        o.status.success() && text.contains("OK"),
        "check_lerobot.py {}: {text}",
        root.display()
    );
}

#[test]
fn import_follow_streams_episodes_and_abandons_without_done() {
    use std::io::Write;
    let tmp = tempfile::tempdir().unwrap();
    let raw = tmp.path().join("raw");
    write_raw(&raw, 3, None);
    let out = tmp.path().join("out");
    let mut child = unimem()
        .args(["import", "-q", "--follow", "--raw"])
        .arg(&raw)
        .arg("--out")
        .arg(&out)
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut stdin = child.stdin.take().unwrap();
    for e in 0..3 {
        writeln!(stdin, "episode_{e:06}.safetensors").unwrap();
    }
    writeln!(stdin, "done").unwrap();
    drop(stdin);
    let o = child.wait_with_output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).starts_with("ready\n3 episodes"));
    let ds = Dataset::open(&out).unwrap();
    check_values(&ds);
    assert_eq!(common::json(&out.join("true_events.json"))["task"], "t");
    // each raw episode is deleted once it is in the dataset
    assert!(!raw.join("episode_000000.safetensors").exists());

    // the producer goes away after one episode: nothing is written, the error says so
    let raw2 = tmp.path().join("raw2");
    write_raw(&raw2, 2, None);
    let out2 = tmp.path().join("out2");
    let mut child = unimem()
        .args(["import", "-q", "--follow", "--raw"])
        .arg(&raw2)
        .arg("--out")
        .arg(&out2)
        .stdin(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut stdin = child.stdin.take().unwrap();
    writeln!(stdin, "episode_000000.safetensors").unwrap();
    drop(stdin);
    let o = child.wait_with_output().unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && e.contains("ended without \"done\" after 1 episodes"),
        "{e}"
    );
    assert!(!out2.exists());
    let mut names = leftovers(tmp.path());
    names.sort();
    assert_eq!(names, vec!["out", "raw", "raw2"]);
}
