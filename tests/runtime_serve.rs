//! `unimem serve` on a trained tiny bundle: the official openpi-client gets actions unchanged,
//! two clients keep separate memories, malformed and oversized frames get error replies, and the
//! server stays up.

mod runtime_support;

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use unimem::runtime::serve::{serve, ServeConfig};
use unimem::runtime::PolicyModel;
use unimem::wire::{self, Limits, Message, NdArray, Value};

struct Server {
    addr: SocketAddr,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Drop for Server {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn start(limits: Limits) -> Server {
    start_with(ServeConfig {
        addr: "127.0.0.1:0".into(),
        limits,
        ..ServeConfig::default()
    })
}

fn start_with(cfg: ServeConfig) -> Server {
    let model = PolicyModel::load(runtime_support::bundle(), false).unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let (tx, rx) = std::sync::mpsc::channel();
    let s2 = stop.clone();
    let thread = std::thread::spawn(move || {
        serve(model, cfg, s2, |a| tx.send(a).unwrap()).unwrap();
    });
    let addr = rx
        .recv_timeout(Duration::from_secs(60))
        .expect("server binds");
    Server {
        addr,
        stop,
        thread: Some(thread),
    }
}

fn obs(t: usize, extra: Vec<(&str, Value)>) -> Value {
    let src = runtime_support::replay(0);
    let f = &src.frames[t];
    let img = |i: usize| {
        Value::from(
            NdArray::u8(
                vec![f[i].height as usize, f[i].width as usize, 3],
                f[i].data.clone(),
            )
            .unwrap(),
        )
    };
    let mut pairs = vec![
        ("observation/image", img(0)),
        ("observation/wrist_image", img(1)),
        (
            "observation/state",
            Value::from(NdArray::f32(vec![src.states[t].len()], &src.states[t]).unwrap()),
        ),
        ("prompt", Value::from(src.task.as_str())),
    ];
    for (k, v) in extra {
        match pairs.iter_mut().find(|(n, _)| *n == k) {
            Some(slot) => slot.1 = v,
            None => pairs.push((k, v)),
        }
    }
    Value::map(pairs)
}

fn client(addr: SocketAddr) -> (wire::WebSocket, Value) {
    let mut ws = wire::connect(&addr.to_string(), "/", Duration::from_secs(10)).unwrap();
    ws.set_read_timeout(Some(Duration::from_secs(120))).unwrap();
    let meta = match ws.recv().unwrap() {
        Message::Binary(b) => wire::decode(&b, &Limits::default()).unwrap(),
        other => panic!("expected the metadata frame, got {other:?}"),
    };
    (ws, meta)
}

fn call(ws: &mut wire::WebSocket, req: &Value) -> Result<Value, String> {
    ws.send_binary(&wire::encode(req)).unwrap();
    match ws.recv().unwrap() {
        Message::Binary(b) => Ok(wire::decode(&b, &Limits::default()).unwrap()),
        Message::Text(t) => Err(t),
        Message::Close(c) => Err(format!("closed {c:?}")),
    }
}

fn openpi_python() -> PathBuf {
    let p = std::env::var_os("UNIMEM_OPENPI_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv-openpi/bin/python"));
    assert!(p.exists(), "{} missing: run ./setup.sh (it creates .venv-openpi with openpi-client 0.1.2), or set UNIMEM_OPENPI_PYTHON", p.display());
    p
}

const OPENPI_SCRIPT: &str = r#"
import sys, numpy as np
from openpi_client import websocket_client_policy as wcp
host, port, h, w, sd = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
c = wcp.WebsocketClientPolicy(host=host, port=port)
meta = c.get_server_metadata()
assert meta["server"] == "unimem", meta
H, D = meta["action_horizon"], meta["action_dim"]
rng = np.random.default_rng(0)
def obs(reset=False):
    o = {"observation/image": rng.integers(0, 255, (h, w, 3), dtype=np.uint8),
         "observation/wrist_image": rng.integers(0, 255, (h, w, 3), dtype=np.uint8),
         "observation/state": np.zeros(sd, dtype=np.float32) + 1.0,
         "prompt": "tap a cup, then scoop"}
    if reset:
        o["reset_cache"] = True
    return o
r = c.infer(obs(reset=True))
assert r["actions"].shape == (H, D) and r["actions"].dtype == np.float32, r["actions"].shape
assert np.isfinite(r["actions"]).all()
assert r["event_id"].shape == (len(meta["events"]) + 1,), r["event_id"].shape
assert abs(float(r["event_id"].sum()) - 1.0) < 1e-4
assert r["phase_history"].startswith("History: ")
assert "infer_ms" in r["server_timing"]
o2 = obs()
# A 0-d string array, as prompts read from datasets often are (openpi itself calls .item()).
o2["prompt"] = np.array(o2["prompt"])
r2 = c.infer(o2)
assert "prev_total_ms" in r2["server_timing"]
c.reset()
print("OPENPI_OK", H, D, r["phase_history"])
"#;

#[test]
fn the_official_openpi_client_gets_actions() {
    let s = start(Limits::default());
    let src = runtime_support::replay(0);
    let f = &src.frames[0][0];
    let dir = tempfile::tempdir().unwrap();
    let script = dir.path().join("client.py");
    std::fs::write(&script, OPENPI_SCRIPT).unwrap();
    let out = std::process::Command::new(openpi_python())
        .arg(&script)
        .args([
            "127.0.0.1",
            &s.addr.port().to_string(),
            &f.height.to_string(),
            &f.width.to_string(),
            &src.states[0].len().to_string(),
        ])
        .output()
        .unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        out.status.success() && text.contains("OPENPI_OK 8 7"),
        "{text}"
    );
}

#[test]
fn two_clients_keep_separate_memories_and_reset_clears_one() {
    let s = start(Limits::default());
    let (mut a, meta) = client(s.addr);
    let (mut b, _) = client(s.addr);
    assert_eq!(meta.get("num_frames").and_then(|v| v.as_u64()), Some(4));
    let ka = |v: &Value| v.get("keyframes").and_then(|x| x.as_u64()).unwrap();
    // A captures a keyframe on every call; B never does
    let r1 = call(
        &mut a,
        &obs(
            0,
            vec![("reset_cache", true.into()), ("new_keyframe", true.into())],
        ),
    )
    .unwrap();
    let r2 = call(&mut a, &obs(10, vec![("new_keyframe", true.into())])).unwrap();
    let rb = call(&mut b, &obs(10, vec![("reset_cache", true.into())])).unwrap();
    assert!(
        ka(&r1) >= 1 && ka(&r2) >= 2,
        "A: {} then {}",
        ka(&r1),
        ka(&r2)
    );
    assert_eq!(
        ka(&rb),
        rb.get("event")
            .and_then(|e| e.get("accepted"))
            .and_then(|x| x.as_bool())
            .map_or(0, |x| x as u64)
    );
    let acts = rb.get("actions").unwrap().as_ndarray().unwrap();
    assert_eq!(acts.shape, vec![8, 7]);
    // an explicit reset on A only
    let r = call(&mut a, &Value::map([("reset_cache", Value::from(true))])).unwrap();
    assert_eq!(r.get("reset").and_then(|v| v.as_bool()), Some(true));
    let r3 = call(&mut a, &obs(20, vec![])).unwrap();
    assert!(
        ka(&r3) <= 1,
        "A's memory was not reset: {} keyframes",
        ka(&r3)
    );
    let rb2 = call(&mut b, &obs(20, vec![])).unwrap();
    assert!(ka(&rb2) <= 2);
    // client-managed memory: a History string and K-frame stacks are used as given
    let src = runtime_support::replay(0);
    let f = &src.frames[5];
    let stack = |i: usize| {
        let mut d = Vec::new();
        for _ in 0..4 {
            d.extend_from_slice(&f[i].data);
        }
        Value::from(NdArray::u8(vec![4, f[i].height as usize, f[i].width as usize, 3], d).unwrap())
    };
    let r = call(
        &mut b,
        &Value::map([
            ("observation/image", stack(0)),
            ("observation/wrist_image", stack(1)),
            (
                "observation/state",
                Value::from(NdArray::f32(vec![6], &src.states[5]).unwrap()),
            ),
            ("prompt", Value::from(src.task.as_str())),
            ("phase_history", Value::from("History: human tap")),
        ]),
    )
    .unwrap();
    assert_eq!(
        r.get("phase_history").and_then(|v| v.as_str()),
        Some("History: human tap")
    );
}

#[test]
fn malformed_and_oversized_frames_get_error_replies() {
    let s = start(Limits {
        max_message: 1 << 20,
        ..Limits::default()
    });
    let (mut ws, _) = client(s.addr);
    // garbage msgpack
    ws.send_binary(&[0xc1, 0x00, 0x01]).unwrap();
    match ws.recv().unwrap() {
        Message::Text(t) => assert!(t.contains("malformed"), "{t}"),
        other => panic!("{other:?}"),
    }
    // not a map
    let e = call(&mut ws, &Value::Array(vec![Value::UInt(1)])).unwrap_err();
    assert!(e.contains("map"), "{e}");
    // a camera missing, a wrong image shape, a wrong state type
    let e = call(
        &mut ws,
        &Value::map([
            (
                "observation/state",
                Value::from(NdArray::f32(vec![6], &[0.0; 6]).unwrap()),
            ),
            ("prompt", Value::from("x")),
        ]),
    )
    .unwrap_err();
    assert!(e.contains("camera"), "{e}");
    let bad = obs(
        0,
        vec![(
            "observation/image",
            Value::from(NdArray::u8(vec![4, 4], vec![0; 16]).unwrap()),
        )],
    );
    let e = call(&mut ws, &bad).unwrap_err();
    assert!(e.contains("shape"), "{e}");
    // a text frame
    ws.send_text("hello").unwrap();
    match ws.recv().unwrap() {
        Message::Text(t) => assert!(t.contains("binary"), "{t}"),
        other => panic!("{other:?}"),
    }
    // still serving on the same connection
    assert!(call(&mut ws, &obs(0, vec![])).is_ok());
    // oversized: closed with 1009 and a reason
    ws.send_binary(&vec![0u8; 2 << 20]).unwrap();
    match ws.recv() {
        Ok(Message::Close(Some((code, _)))) => assert_eq!(code, 1009),
        other => panic!("expected close 1009, got {other:?}"),
    }
    // the server is still up for new clients, and answers health checks
    let (mut ws2, _) = client(s.addr);
    assert!(call(&mut ws2, &obs(3, vec![])).is_ok());
    let mut h = std::net::TcpStream::connect(s.addr).unwrap();
    h.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        .unwrap();
    let mut buf = String::new();
    let _ = h.read_to_string(&mut buf);
    assert!(buf.starts_with("HTTP/1.1 200"), "{buf}");
}

fn healthz(addr: SocketAddr) -> String {
    let mut h = TcpStream::connect(addr).unwrap();
    h.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    h.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        .unwrap();
    let mut buf = String::new();
    let _ = h.read_to_string(&mut buf);
    buf
}

#[test]
fn requests_without_observation_keys_are_errors_not_resets() {
    let s = start(Limits::default());
    let (mut ws, _) = client(s.addr);
    let ka = |v: &Value| v.get("keyframes").and_then(|x| x.as_u64()).unwrap();
    call(
        &mut ws,
        &obs(
            0,
            vec![("reset_cache", true.into()), ("new_keyframe", true.into())],
        ),
    )
    .unwrap();
    let r = call(&mut ws, &obs(5, vec![("new_keyframe", true.into())])).unwrap();
    let before = ka(&r);
    assert!(before >= 2, "{before} keyframes");
    // The same observation under names without the `observation/` prefix.
    let src = runtime_support::replay(0);
    let f = &src.frames[10];
    let img = |i: usize| {
        Value::from(
            NdArray::u8(
                vec![f[i].height as usize, f[i].width as usize, 3],
                f[i].data.clone(),
            )
            .unwrap(),
        )
    };
    let wrong = Value::map([
        ("image", img(0)),
        ("wrist_image", img(1)),
        (
            "state",
            Value::from(NdArray::f32(vec![src.states[10].len()], &src.states[10]).unwrap()),
        ),
        ("prompt", Value::from(src.task.as_str())),
    ]);
    let e = call(&mut ws, &wrong).unwrap_err();
    assert!(
        e.contains("observation/state")
            && e.contains("observation/image")
            && e.contains("\"state\"")
            && e.contains("reset_cache"),
        "{e}"
    );
    // An empty map and a false reset flag are no resets either.
    let e = call(&mut ws, &Value::map(Vec::<(&str, Value)>::new())).unwrap_err();
    assert!(e.contains("observation/state"), "{e}");
    let e = call(&mut ws, &Value::map([("reset", Value::from(false))])).unwrap_err();
    assert!(e.contains("observation/state"), "{e}");
    // The memory survived all three.
    let r = call(&mut ws, &obs(10, vec![])).unwrap();
    assert!(
        ka(&r) >= before,
        "memory was reset: {} keyframes, had {before}",
        ka(&r)
    );
    // Only an explicit reset resets.
    let r = call(&mut ws, &Value::map([("reset", Value::from(true))])).unwrap();
    assert_eq!(r.get("reset").and_then(|v| v.as_bool()), Some(true));
    let r = call(&mut ws, &obs(10, vec![])).unwrap();
    assert!(ka(&r) <= 1, "{} keyframes after a reset", ka(&r));
}

#[test]
fn a_stalled_handshake_takes_a_slot_until_its_timeout() {
    let s = start_with(ServeConfig {
        addr: "127.0.0.1:0".into(),
        limits: Limits {
            handshake_timeout: Some(Duration::from_millis(1500)),
            ..Limits::default()
        },
        max_clients: 1,
        ..ServeConfig::default()
    });
    // Connects and never sends its upgrade request.
    let mut stalled = TcpStream::connect(s.addr).unwrap();
    let t0 = Instant::now();
    std::thread::sleep(Duration::from_millis(300));
    // The only slot is taken: refused with 503 before any handshake; health checks still answered.
    let e = wire::connect(&s.addr.to_string(), "/", Duration::from_secs(10))
        .err()
        .expect("a second client while the slot is taken")
        .to_string();
    assert!(e.contains("503") && e.contains("busy"), "{e}");
    let h = healthz(s.addr);
    assert!(h.starts_with("HTTP/1.1 200"), "{h}");
    // The handshake timeout drops the stalled peer and frees the slot.
    stalled
        .set_read_timeout(Some(Duration::from_secs(10)))
        .unwrap();
    let mut b = [0u8; 64];
    assert!(matches!(stalled.read(&mut b), Ok(0) | Err(_)));
    let waited = t0.elapsed();
    assert!(
        waited >= Duration::from_millis(1000) && waited < Duration::from_secs(8),
        "{waited:?}"
    );
    std::thread::sleep(Duration::from_millis(100));
    let (mut ws, _) = client(s.addr);
    assert!(call(&mut ws, &obs(0, vec![])).is_ok());
}
