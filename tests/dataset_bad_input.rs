//! Bad input gets an error that names the file and episode, a non-zero exit, and no output.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::{copy_tree, lerobot_fixture};
use unimem::dataset::Dataset;

fn broken(name: &str, tmp: &Path, edit: impl FnOnce(&Path)) -> PathBuf {
    let root = tmp.join("ds");
    copy_tree(&lerobot_fixture(name), &root);
    edit(&root);
    root
}

fn open_err(root: &Path) -> String {
    format!(
        "{:#}",
        Dataset::open(root)
            .and_then(|d| d.episodes().collect::<anyhow::Result<Vec<_>>>().map(|_| d))
            .unwrap_err()
    )
}

/// Runs `unimem stats` on `root`; asserts failure and that no output folder appeared.
fn cli_fails(root: &Path, tmp: &Path) -> String {
    let out = tmp.join("stats-out");
    let o = Command::new(env!("CARGO_BIN_EXE_unimem"))
        .args(["stats", "--quiet", "--dataset"])
        .arg(root)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(!out.exists(), "nothing may be written on error");
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn edit_json(path: &Path, f: impl FnOnce(&mut serde_json::Value)) {
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    f(&mut v);
    std::fs::write(path, serde_json::to_string_pretty(&v).unwrap()).unwrap();
}

#[test]
fn missing_info_json() {
    let tmp = tempfile::tempdir().unwrap();
    let root = broken("v21_xarm", tmp.path(), |r| {
        std::fs::remove_file(r.join("meta/info.json")).unwrap()
    });
    let e = cli_fails(&root, tmp.path());
    assert!(e.contains("info.json") && e.contains("cannot read"), "{e}");
}

#[test]
fn unknown_codebase_version() {
    let tmp = tempfile::tempdir().unwrap();
    let root = broken("v30_panda", tmp.path(), |r| {
        edit_json(&r.join("meta/info.json"), |v| {
            v["codebase_version"] = "v9.9".into()
        })
    });
    let e = cli_fails(&root, tmp.path());
    assert!(e.contains("v9.9") && e.contains("info.json"), "{e}");
}

#[test]
fn missing_and_truncated_parquet() {
    let tmp = tempfile::tempdir().unwrap();
    let root = broken("v21_xarm", tmp.path(), |r| {
        std::fs::remove_file(r.join("data/chunk-000/episode_000001.parquet")).unwrap()
    });
    let e = open_err(&root);
    assert!(
        e.contains("episode_000001.parquet") && e.contains("episode 1"),
        "{e}"
    );

    let tmp = tempfile::tempdir().unwrap();
    let root = broken("v21_xarm", tmp.path(), |r| {
        let p = r.join("data/chunk-000/episode_000002.parquet");
        let bytes = std::fs::read(&p).unwrap();
        std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
    });
    let e = cli_fails(&root, tmp.path());
    assert!(
        e.contains("episode_000002.parquet") && e.contains("truncated"),
        "{e}"
    );
}

#[test]
fn missing_and_truncated_mp4() {
    let tmp = tempfile::tempdir().unwrap();
    let root = broken("v21_xarm", tmp.path(), |r| {
        std::fs::remove_file(r.join("videos/chunk-000/observation.images.wrist/episode_000001.mp4"))
            .unwrap()
    });
    let e = cli_fails(&root, tmp.path());
    assert!(
        e.contains("episode_000001.mp4") && e.contains("episode 1") && e.contains("missing"),
        "{e}"
    );

    let tmp = tempfile::tempdir().unwrap();
    let root = broken("v30_panda", tmp.path(), |r| {
        let p = r.join("videos/observation.images.agentview/chunk-000/file-000.mp4");
        let bytes = std::fs::read(&p).unwrap();
        std::fs::write(&p, &bytes[..bytes.len() - 100]).unwrap();
    });
    let e = cli_fails(&root, tmp.path());
    assert!(e.contains("file-000.mp4") && e.contains("truncated"), "{e}");
}

#[test]
fn declared_feature_absent_from_data() {
    let tmp = tempfile::tempdir().unwrap();
    let root = broken("v21_xarm", tmp.path(), |r| {
        edit_json(&r.join("meta/info.json"), |v| {
            v["features"]["observation.effort"] =
                serde_json::json!({"dtype": "float32", "shape": [6], "names": null});
        })
    });
    let e = cli_fails(&root, tmp.path());
    assert!(
        e.contains("observation.effort")
            && e.contains("episode 0")
            && e.contains("episode_000000.parquet"),
        "{e}"
    );
}

#[test]
fn episode_length_disagrees_with_data() {
    let tmp = tempfile::tempdir().unwrap();
    let root = broken("v21_xarm", tmp.path(), |r| {
        let p = r.join("meta/episodes.jsonl");
        let t = std::fs::read_to_string(&p)
            .unwrap()
            .replace("\"length\": 45", "\"length\": 46");
        std::fs::write(&p, t).unwrap();
        edit_json(&r.join("meta/info.json"), |v| {
            v["total_frames"] = 186.into()
        });
    });
    let e = cli_fails(&root, tmp.path());
    assert!(
        e.contains("episode 1") && e.contains("46") && e.contains("45"),
        "{e}"
    );
}

#[test]
fn nan_in_a_vector() {
    use arrow::array::{Array, AsArray, FixedSizeListArray, Float32Array, RecordBatch};
    use std::sync::Arc;
    let tmp = tempfile::tempdir().unwrap();
    let root = broken("v21_xarm", tmp.path(), |r| {
        let p = r.join("data/chunk-000/episode_000001.parquet");
        let b = &unimem::dataset::parquet_io::read_all(&p).unwrap()[0];
        let idx = b.schema().index_of("observation.state").unwrap();
        let l = b.column(idx).as_fixed_size_list();
        let mut vals: Vec<f32> = l
            .values()
            .as_primitive::<arrow::datatypes::Float32Type>()
            .values()
            .to_vec();
        vals[7 * 6 + 2] = f32::NAN;
        let field = match l.data_type() {
            arrow::datatypes::DataType::FixedSizeList(f, _) => f.clone(),
            _ => unreachable!(),
        };
        let nl = FixedSizeListArray::new(field, 6, Arc::new(Float32Array::from(vals)), None);
        let mut cols = b.columns().to_vec();
        cols[idx] = Arc::new(nl);
        let nb = RecordBatch::try_new(b.schema(), cols).unwrap();
        let mut s = unimem::dataset::parquet_io::ParquetSink::create(&p, nb.schema()).unwrap();
        s.write_group(&nb).unwrap();
        s.finish().unwrap();
    });
    let e = cli_fails(&root, tmp.path());
    assert!(
        e.contains("episode 1") && e.contains("observation.state") && e.contains("frame 7"),
        "{e}"
    );
}

#[test]
fn stats_output_that_exists_is_kept_without_overwrite() {
    // The labeled-dataset writer refuses an existing output; see dataset_roundtrip.rs. Here: the CLI
    // names the dataset when it does not exist.
    let o = Command::new(env!("CARGO_BIN_EXE_unimem"))
        .args(["info", "--dataset", "/nonexistent/ds"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("/nonexistent/ds"));
}

/// `unimem info | head`: the reader going away ends the output quietly (it used to panic).
#[test]
fn info_into_a_closed_pipe_exits_cleanly() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("data-samples/xarm_tapscooppour_v21");
    for _ in 0..3 {
        let mut child = Command::new(env!("CARGO_BIN_EXE_unimem"))
            .args(["info", "--dataset"])
            .arg(&root)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        drop(child.stdout.take()); // the read end closes before the output is written
        let o = child.wait_with_output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(o.status.success() && !err.contains("panicked"), "{err}");
    }
}
