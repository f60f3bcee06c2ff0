//! read → write → read, with and without added columns, for both versions.

mod common;

use common::{copy_tree, json, lerobot_fixture};
use unimem::dataset::{write_dataset, ColumnData, Dataset, NewColumn, WriteOptions};

fn roundtrip_identical(name: &str) {
    let src = Dataset::open(&lerobot_fixture(name)).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("copy");
    write_dataset(&src, &out, &WriteOptions::default(), |_| Ok(vec![]), &|| {}).unwrap();
    let back = Dataset::open(&out).unwrap();
    assert_eq!(back.meta.info.version, src.meta.info.version);
    assert_eq!(back.meta.tasks, src.meta.tasks);
    for i in 0..src.num_episodes() {
        let a = src.read_episode(i).unwrap();
        let b = back.read_episode(i).unwrap();
        assert_eq!(a.batch.columns(), b.batch.columns(), "{name} episode {i}");
        assert_eq!(a.batch.schema().fields(), b.batch.schema().fields());
        assert_eq!(a.meta.videos, b.meta.videos);
    }
    // Videos and untouched metadata are byte-identical.
    for ep in &src.meta.episodes {
        for seg in ep.videos.values() {
            assert_eq!(
                std::fs::read(src.path(&seg.path)).unwrap(),
                std::fs::read(back.path(&seg.path)).unwrap()
            );
        }
    }
    assert_eq!(
        json(&src.root().join("meta/info.json")),
        json(&out.join("meta/info.json"))
    );
}

#[test]
fn roundtrip_v21_is_identical() {
    roundtrip_identical("v21_xarm");
}

#[test]
fn roundtrip_v30_is_identical() {
    roundtrip_identical("v30_panda");
    roundtrip_identical("v30_images");
}

fn labels(ep: &unimem::dataset::Episode) -> Vec<NewColumn> {
    let n = ep.len();
    let ids: Vec<i64> = (0..n as i64)
        .map(|f| if f < 10 { -1 } else { f % 3 })
        .collect();
    let hist: Vec<String> = (0..n)
        .map(|f| {
            if f < 10 {
                "History: none".into()
            } else {
                format!("History: step {}", f / 10)
            }
        })
        .collect();
    vec![
        NewColumn::new("labels", ColumnData::I64(ids)),
        NewColumn::new("phase_history", ColumnData::Str(hist)),
    ]
}

fn added_columns(name: &str) {
    let src = Dataset::open(&lerobot_fixture(name)).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("labeled");
    let sum = write_dataset(
        &src,
        &out,
        &WriteOptions::default(),
        |ep| Ok(labels(ep)),
        &|| {},
    )
    .unwrap();
    assert_eq!(sum.new_features, vec!["labels", "phase_history"]);
    let back = Dataset::open(&out).unwrap();
    let f = back.meta.info.feature("labels").unwrap();
    assert_eq!(
        (f.dtype.as_str(), f.shape.as_slice()),
        ("int64", &[1usize][..])
    );
    assert_eq!(
        back.meta.info.feature("phase_history").unwrap().dtype,
        "string"
    );
    for i in 0..src.num_episodes() {
        let a = src.read_episode(i).unwrap();
        let b = back.read_episode(i).unwrap();
        for field in a.batch.schema().fields() {
            assert_eq!(
                a.column(field.name()).unwrap(),
                b.column(field.name()).unwrap()
            );
        }
        let (_, ids) = b.numeric("labels").unwrap();
        assert_eq!(ids[11], (11 % 3) as f64);
        assert_eq!(ids[0], -1.0);
    }
    // Data files carry the huggingface metadata in the version's spelling, including the new columns.
    let data0 = back.path(&back.meta.episodes[0].data_path);
    let schema = unimem::dataset::parquet_io::schema(&data0).unwrap();
    let hf: serde_json::Value = serde_json::from_str(&schema.metadata()["huggingface"]).unwrap();
    let feats = &hf["info"]["features"];
    assert_eq!(
        feats["labels"],
        serde_json::json!({"dtype": "int64", "_type": "Value"})
    );
    assert_eq!(
        feats["phase_history"],
        serde_json::json!({"dtype": "string", "_type": "Value"})
    );
    let want = if name == "v21_xarm" {
        "Sequence"
    } else {
        "List"
    };
    assert_eq!(feats["action"]["_type"], want);
    // Stats for the new numeric column.
    match back.meta.info.version {
        unimem::dataset::Version::V21 => {
            let text = std::fs::read_to_string(out.join("meta/episodes_stats.jsonl")).unwrap();
            let first: serde_json::Value =
                serde_json::from_str(text.lines().next().unwrap()).unwrap();
            // lerobot 0.3.3 writes integer features' min/max as integers here.
            assert_eq!(first["stats"]["labels"]["min"], serde_json::json!([-1]));
            assert_eq!(
                first["stats"]["labels"]["mean"].as_array().unwrap().len(),
                1
            );
            assert!(first["stats"].get("observation.state").is_some());
            assert!(
                text.contains("\"episode_index\": 0"),
                "python jsonlines separators"
            );
        }
        unimem::dataset::Version::V30 => {
            let st = json(&out.join("meta/stats.json"));
            // v3.0 stats.json holds floats for every feature, as lerobot 0.6.1 writes it.
            assert_eq!(st["labels"]["min"], serde_json::json!([-1.0]));
            assert!(st.get("observation.state").is_some());
            let eps = unimem::dataset::parquet_io::read_all(
                &out.join("meta/episodes/chunk-000/file-000.parquet"),
            )
            .unwrap();
            let mean = eps[0].column_by_name("stats/labels/mean").unwrap();
            match mean.data_type() {
                arrow::datatypes::DataType::List(f) => {
                    assert_eq!(f.name(), "element", "lerobot's inner list field name")
                }
                other => panic!("stats/labels/mean is {other}"),
            }
            assert!(
                eps[0]
                    .column_by_name("videos/observation.images.agentview/from_timestamp")
                    .is_some()
                    || name == "v30_images"
            );
        }
    }
    // Relabeling a labeled dataset replaces the columns instead of duplicating them.
    let out2 = tmp.path().join("relabeled");
    write_dataset(
        &back,
        &out2,
        &WriteOptions::default(),
        |ep| Ok(labels(ep)),
        &|| {},
    )
    .unwrap();
    let again = Dataset::open(&out2).unwrap();
    assert_eq!(
        again.meta.info.features.len(),
        back.meta.info.features.len()
    );
}

#[test]
fn added_columns_v21() {
    added_columns("v21_xarm");
}

#[test]
fn added_columns_v30() {
    added_columns("v30_panda");
    added_columns("v30_images");
}

#[test]
fn output_is_deterministic() {
    let src = Dataset::open(&lerobot_fixture("v30_panda")).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    write_dataset(
        &src,
        &a,
        &WriteOptions::default(),
        |ep| Ok(labels(ep)),
        &|| {},
    )
    .unwrap();
    write_dataset(
        &src,
        &b,
        &WriteOptions::default(),
        |ep| Ok(labels(ep)),
        &|| {},
    )
    .unwrap();
    for rel in [
        "data/chunk-000/file-000.parquet",
        "meta/info.json",
        "meta/stats.json",
        "meta/episodes/chunk-000/file-000.parquet",
    ] {
        assert_eq!(
            std::fs::read(a.join(rel)).unwrap(),
            std::fs::read(b.join(rel)).unwrap(),
            "{rel}"
        );
    }
}

#[test]
fn existing_output_needs_overwrite_and_is_replaced_whole() {
    let src = Dataset::open(&lerobot_fixture("v21_xarm")).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("stale.txt"), "old").unwrap();
    let err =
        write_dataset(&src, &out, &WriteOptions::default(), |_| Ok(vec![]), &|| {}).unwrap_err();
    assert!(format!("{err:#}").contains("--overwrite"), "{err:#}");
    assert!(out.join("stale.txt").exists());
    let opts = WriteOptions {
        overwrite: true,
        ..Default::default()
    };
    write_dataset(&src, &out, &opts, |_| Ok(vec![]), &|| {}).unwrap();
    assert!(!out.join("stale.txt").exists());
    assert!(Dataset::open(&out).is_ok());
    // No staging folders are left behind.
    let left: Vec<_> = std::fs::read_dir(tmp.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(left, vec![std::ffi::OsString::from("out")]);
}

#[test]
fn failing_column_builder_leaves_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let work = tmp.path().join("src");
    copy_tree(&lerobot_fixture("v21_xarm"), &work);
    let src = Dataset::open(&work).unwrap();
    let out = tmp.path().join("out");
    let err = write_dataset(
        &src,
        &out,
        &WriteOptions::default(),
        |ep| {
            if ep.meta.index == 2 {
                anyhow::bail!("rule failed")
            } else {
                Ok(labels(ep))
            }
        },
        &|| {},
    )
    .unwrap_err();
    assert!(format!("{err:#}").contains("episode 2"), "{err:#}");
    assert!(!out.exists());
    let left: Vec<_> = std::fs::read_dir(tmp.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(left, vec![std::ffi::OsString::from("src")]);
}

/// The columns a write keeps are copied as encoded chunks, byte for byte and row group by row
/// group; a second labeling replaces the label columns instead of adding a second pair; and with
/// `columns: Some([])` the column builder sees only the index columns.
#[test]
fn kept_columns_are_copied_encoded_and_relabeling_replaces() {
    use parquet::file::reader::{FileReader, SerializedFileReader};
    let src = Dataset::open(&lerobot_fixture("v30_panda")).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let (once, twice) = (tmp.path().join("once"), tmp.path().join("twice"));
    write_dataset(
        &src,
        &once,
        &WriteOptions::default(),
        |ep| Ok(labels(ep)),
        &|| {},
    )
    .unwrap();
    let first = Dataset::open(&once).unwrap();
    let opts = WriteOptions {
        columns: Some(vec![]),
        ..Default::default()
    };
    let seen = std::sync::Mutex::new(Vec::new());
    write_dataset(
        &first,
        &twice,
        &opts,
        |ep| {
            seen.lock().unwrap().push(ep.batch.num_columns());
            let n = ep.len();
            Ok(vec![NewColumn::new("labels", ColumnData::I64(vec![7; n]))])
        },
        &|| {},
    )
    .unwrap();
    assert!(seen.lock().unwrap().iter().all(|&c| c == 2), "{seen:?}");
    let back = Dataset::open(&twice).unwrap();
    for i in 0..back.num_episodes() {
        let ep = back.read_episode(i).unwrap();
        let names: Vec<&str> = ep
            .batch
            .schema_ref()
            .fields()
            .iter()
            .map(|f| f.name().as_str())
            .collect();
        assert_eq!(names.iter().filter(|n| **n == "labels").count(), 1);
        assert_eq!(
            names[names.len() - 2..],
            ["phase_history", "labels"],
            "episode {i}"
        );
        assert!(ep.numeric("labels").unwrap().1.iter().all(|&v| v == 7.0));
    }
    let rel = &src.meta.episodes[0].data_path;
    let read = |root: &std::path::Path| {
        let bytes = std::fs::read(root.join(rel)).unwrap();
        let r = SerializedFileReader::new(bytes::Bytes::from(bytes.clone())).unwrap();
        (bytes, r.metadata().clone())
    };
    let ((a, ma), (b, mb)) = (read(src.root()), read(&twice));
    assert_eq!(ma.num_row_groups(), mb.num_row_groups());
    let mut compared = 0;
    for (ga, gb) in ma.row_groups().iter().zip(mb.row_groups()) {
        assert_eq!(ga.num_rows(), gb.num_rows());
        for ca in ga.columns() {
            let cb = gb
                .columns()
                .iter()
                .find(|c| c.column_path() == ca.column_path())
                .unwrap_or_else(|| panic!("{} missing", ca.column_path()));
            let (sa, la) = ca.byte_range();
            let (sb, lb) = cb.byte_range();
            assert_eq!(
                a[sa as usize..(sa + la) as usize],
                b[sb as usize..(sb + lb) as usize],
                "{}",
                ca.column_path()
            );
            compared += 1;
        }
    }
    assert!(compared > 5, "{compared}");
}
