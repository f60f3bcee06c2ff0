//! The History format travels from the task file to the server: a task with its own prefix,
//! separator and `none` text is labeled, trained for a few steps, exported and served, and the
//! strings the runtime renders are the dataset's `phase_history` strings for the same events.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use arrow::array::{Array, AsArray};
use unimem::label::history::HistoryFormat;
use unimem::label::summary::{read_event_rows, LabelsMeta};
use unimem::runtime::memory::Memory;
use unimem::runtime::serve::{serve, ServeConfig};
use unimem::runtime::PolicyModel;
use unimem::wire::{self, Limits, Message, NdArray, Value};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn unimem(args: &[&str], tasks: &Path) {
    let out = Command::new(env!("CARGO_BIN_EXE_unimem"))
        .args(args)
        .env("UNIMEM_TASKS", tasks)
        .current_dir(repo())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "unimem {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

fn custom() -> HistoryFormat {
    HistoryFormat {
        prefix: "Done so far: ".into(),
        separator: " then ".into(),
        none: "Done so far: nothing".into(),
    }
}

/// The tasks folder with TapScoopPour's History rendered in [`custom`].
fn tasks_with_custom_history(dir: &Path) -> PathBuf {
    let tasks = dir.join("tasks");
    std::fs::create_dir_all(&tasks).unwrap();
    let text = std::fs::read_to_string(repo().join("tasks/TapScoopPour.yaml")).unwrap();
    let f = custom();
    let text = text.replacen(
        "history:\n",
        &format!(
            "history:\n  prefix: {:?}\n  separator: {:?}\n  none: {:?}\n",
            f.prefix, f.separator, f.none
        ),
        1,
    );
    assert!(
        text.contains("Done so far"),
        "the task file has a history: section"
    );
    std::fs::write(tasks.join("TapScoopPour.yaml"), text).unwrap();
    tasks
}

/// The distinct `phase_history` strings of episode `ep`, in frame order.
fn dataset_histories(root: &Path, ep: usize) -> Vec<String> {
    let ds = unimem::dataset::Dataset::open(root).unwrap();
    let e = ds
        .read_episode_columns(ep, Some(&["phase_history"]))
        .unwrap();
    let col = e.column("phase_history").unwrap();
    let col = arrow::compute::cast(col, &arrow::datatypes::DataType::Utf8).unwrap();
    let s = col.as_string::<i32>();
    let mut out: Vec<String> = Vec::new();
    for i in 0..s.len() {
        if out.last().map(String::as_str) != Some(s.value(i)) {
            out.push(s.value(i).to_string());
        }
    }
    out
}

#[test]
fn a_custom_history_format_is_served_as_it_was_labeled() {
    let tmp = tempfile::tempdir().unwrap();
    let tasks = tasks_with_custom_history(tmp.path());
    let labeled = tmp.path().join("labeled");
    unimem(
        &[
            "label",
            "-q",
            "--task",
            "TapScoopPour",
            "--out",
            labeled.to_str().unwrap(),
        ],
        &tasks,
    );
    let meta = LabelsMeta::load(&labeled).unwrap().expect("labels file");
    assert_eq!(meta.history, custom());

    // Train two steps on it and export the bundle.
    let text = std::fs::read_to_string(repo().join("configs/tiny-cpu.yaml")).unwrap();
    let mut v: serde_norway::Value = serde_norway::from_str(&text).unwrap();
    let run = tmp.path().join("run");
    v["run_dir"] = run.display().to_string().into();
    v["datasets"][0]["path"] = labeled.display().to_string().into();
    v["steps"] = 2.into();
    v["optim"]["warmup_steps"] = 1.into();
    v["optim"]["decay_steps"] = 2.into();
    v["eval"]["interval"] = 0.into();
    v["eval"]["train_episodes"] = 0.into();
    let cfg = tmp.path().join("cfg.yaml");
    std::fs::write(&cfg, serde_norway::to_string(&v).unwrap()).unwrap();
    unimem(&["train", "-q", "--config", cfg.to_str().unwrap()], &tasks);
    let bundle = tmp.path().join("bundle");
    unimem(
        &[
            "export",
            "--checkpoint",
            run.to_str().unwrap(),
            "--out",
            bundle.to_str().unwrap(),
        ],
        &tasks,
    );
    let model = PolicyModel::load(&bundle, false).unwrap();
    assert_eq!(model.bundle.policy.history, custom());

    // The runtime's memory, fed the dataset's event sequence, renders the dataset's strings.
    let rows = read_event_rows(&labeled.join("meta/events.jsonl")).unwrap();
    let len0 = unimem::dataset::Dataset::open(&labeled)
        .unwrap()
        .meta
        .episodes[0]
        .length;
    // Events whose phrase shows up only after the episode's last frame leave no string behind.
    let mut ep0: Vec<_> = rows
        .iter()
        .filter(|r| r.episode_index == 0 && r.history_from < len0 as i64)
        .collect();
    ep0.sort_by_key(|r| (r.history_from, r.trigger));
    assert!(ep0.len() >= 3, "episode 0 has {} events", ep0.len());
    let expected = dataset_histories(&labeled, 0);
    let p = &model.bundle.policy;
    let n = p.events.iter().map(|e| e.id as usize + 1).max().unwrap();
    let mut mem = Memory::new(p.events.clone(), p.history.clone(), 0.5, n);
    let mut rendered = vec![mem.history_string()];
    for r in &ep0 {
        let mut probs = vec![0.0; n + 1];
        probs[r.id as usize] = 1.0;
        assert_eq!(mem.observe(&probs).accepted, Some(r.id));
        rendered.push(mem.history_string());
    }
    assert_eq!(rendered, expected);
    assert!(expected[2].contains(" then "), "{expected:?}");

    // And the server answers a fresh connection with the format's `none` text.
    let stop = Arc::new(AtomicBool::new(false));
    let (tx, rx) = std::sync::mpsc::channel();
    let s2 = stop.clone();
    let cfg = ServeConfig {
        addr: "127.0.0.1:0".into(),
        ..ServeConfig::default()
    };
    let m2 = model.clone();
    let thread = std::thread::spawn(move || {
        serve(m2, cfg, s2, |a| tx.send(a).unwrap()).unwrap();
    });
    let addr = rx.recv_timeout(Duration::from_secs(60)).expect("binds");
    let mut ws = wire::connect(&addr.to_string(), "/", Duration::from_secs(10)).unwrap();
    ws.set_read_timeout(Some(Duration::from_secs(120))).unwrap();
    let _meta = ws.recv().unwrap();
    let src = unimem::runtime::source::ReplaySource::open(&labeled, 0, None).unwrap();
    let img = |i: usize| {
        let f = &src.frames[0][i];
        Value::from(
            NdArray::u8(vec![f.height as usize, f.width as usize, 3], f.data.clone()).unwrap(),
        )
    };
    let req = Value::map([
        ("observation/image", img(0)),
        ("observation/wrist_image", img(1)),
        (
            "observation/state",
            Value::from(NdArray::f32(vec![src.states[0].len()], &src.states[0]).unwrap()),
        ),
        ("prompt", Value::from(src.task.as_str())),
        ("reset_cache", Value::Bool(true)),
    ]);
    ws.send_binary(&wire::encode(&req)).unwrap();
    let reply = match ws.recv().unwrap() {
        Message::Binary(b) => wire::decode(&b, &Limits::default()).unwrap(),
        other => panic!("expected a reply, got {other:?}"),
    };
    let served = reply.get("phase_history").and_then(|v| v.as_str()).unwrap();
    // An untrained head may or may not accept an event on the first call; either way the string
    // is rendered in the bundle's format, as the dataset's strings are.
    assert!(
        expected.iter().any(|e| e == served) || served.starts_with(&custom().prefix),
        "served {served:?}, dataset has {expected:?}"
    );
    assert!(!served.starts_with("History:"), "{served:?}");
    drop(ws);
    stop.store(true, Ordering::SeqCst);
    thread.join().unwrap();
}
