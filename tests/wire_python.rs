//! Interop with the real Python peers: unimem_sim's PolicyClient and env server (websockets 17,
//! msgpack 1.2) and openpi-client 0.1.2's WebsocketClientPolicy.
//!
//! Interpreters: `$UNIMEM_SIM_PYTHON` else `<crate>/sim/.venv/bin/python`; `$UNIMEM_OPENPI_PYTHON`
//! else `<crate>/.venv-openpi/bin/python` (openpi-client requires numpy<2, which pip cannot
//! resolve beside rerun-sdk's numpy==2.2.6 in `.venv`; pins in tests/py/openpi-requirements.txt).

use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread;
use std::time::Duration;

mod runtime_support;

use unimem::robots::robosuite::SimEnvClient;
use unimem::wire::{
    self, accept, decode, encode, Accepted, Limits, Message, NdArray, Value, WebSocket,
};

fn python(var: &str, default: &str, what: &str) -> PathBuf {
    let p = std::env::var_os(var)
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join(default));
    if !p.exists() {
        panic!(
            "{what} Python not found at {}: run ./setup.sh (or set {var})",
            p.display()
        );
    }
    p
}

fn sim_python() -> PathBuf {
    python("UNIMEM_SIM_PYTHON", "sim/.venv/bin/python", "the sim's")
}

/// The folder holding the `unimem_sim` package: `<crate>/sim`, else the venv's parent folder.
fn sim_dir(py: &Path) -> PathBuf {
    let own = Path::new(env!("CARGO_MANIFEST_DIR")).join("sim");
    if own.join("unimem_sim").is_dir() {
        return own;
    }
    py.ancestors().nth(3).map(Path::to_path_buf).unwrap_or(own)
}

// ---------------------------------------------------------------- a Rust policy server

/// A toy policy whose reply is a function of the request, so the Python side can check it.
fn policy_reply(req: &Value) -> Result<Value, String> {
    if req.get("fail").is_some() {
        return Err("ValueError: the request asked to fail".into());
    }
    let state = req
        .get("observation/state")
        .ok_or("missing observation/state")?
        .as_ndarray()
        .map_err(|e| e.to_string())?
        .to_f32_vec()
        .map_err(|e| e.to_string())?;
    let img = req
        .get("observation/image")
        .ok_or("missing observation/image")?
        .as_ndarray()
        .map_err(|e| e.to_string())?;
    let wrist = req
        .get("observation/wrist_image")
        .ok_or("missing wrist")?
        .as_ndarray()
        .map_err(|e| e.to_string())?;
    let img_sum: u64 = img
        .to_u8_vec()
        .map_err(|e| e.to_string())?
        .iter()
        .map(|&v| u64::from(v))
        .sum();
    let wrist_f: Vec<f32> = wrist.to_f32_vec().map_err(|e| e.to_string())?;
    let scalar = req
        .get("scale")
        .and_then(Value::as_f64)
        .ok_or("scale is not a number")?;
    let count = req
        .get("count")
        .and_then(Value::as_i64)
        .ok_or("count is not an integer")?;
    let flags = req
        .get("flags")
        .ok_or("missing flags")?
        .as_ndarray()
        .map_err(|e| e.to_string())?
        .to_f32_vec()
        .map_err(|e| e.to_string())?;
    let actions: Vec<f32> = (0..50 * 7)
        .map(|k| state[k % 7] * (k / 7 + 1) as f32 * scalar as f32)
        .collect();
    let probs: Vec<f32> = (0..12).map(|i| if i == 11 { 0.89 } else { 0.01 }).collect();
    Ok(Value::map([
        (
            "actions",
            Value::from_ndarray(&NdArray::f32(vec![1, 50, 7], &actions).unwrap()),
        ),
        (
            "event_id",
            Value::from_ndarray(&NdArray::f32(vec![12], &probs).unwrap()),
        ),
        ("image_sum", Value::UInt(img_sum)),
        (
            "image_shape",
            Value::Array(img.shape.iter().map(|&d| Value::UInt(d as u64)).collect()),
        ),
        ("wrist_dtype", Value::from(wrist.dtype.as_str())),
        (
            "wrist_max",
            Value::F64(wrist_f.iter().fold(f64::MIN, |m, &v| m.max(f64::from(v)))),
        ),
        ("count_plus_one", Value::Int(count + 1)),
        (
            "flags_sum",
            Value::F64(flags.iter().map(|&v| f64::from(v)).sum()),
        ),
        ("prompt", req.get("prompt").cloned().unwrap_or(Value::Nil)),
        ("server_timing", Value::map([("infer_ms", Value::F64(0.5))])),
    ]))
}

fn serve_policy(mut ws: WebSocket) {
    ws.set_read_timeout(Some(Duration::from_secs(60))).unwrap();
    let meta = Value::map([
        ("server", Value::from("unimem-wire-test")),
        ("action_horizon", Value::UInt(50)),
        ("checkpoint_dir", Value::from("/nonexistent")),
        (
            "auth",
            ws.request()
                .and_then(|r| r.header("authorization"))
                .map_or(Value::Nil, Value::from),
        ),
    ]);
    ws.send_binary(&encode(&meta)).unwrap();
    loop {
        match ws.recv() {
            Ok(Message::Binary(b)) => {
                let reply = decode(&b, ws.limits())
                    .map_err(|e| e.to_string())
                    .and_then(|req| policy_reply(&req));
                match reply {
                    Ok(v) => ws.send_binary(&encode(&v)).unwrap(),
                    Err(msg) => {
                        // As openpi's server: the error text as a text frame, then close 1011.
                        ws.send_text(&msg).unwrap();
                        let _ = ws.close(
                            1011,
                            "Internal server error. Traceback included in previous frame.",
                        );
                        return;
                    }
                }
            }
            Ok(Message::Text(_)) => {
                ws.send_text("expected a binary msgpack frame").unwrap();
                let _ = ws.close(1003, "binary frames only");
                return;
            }
            Ok(Message::Close(_)) | Err(_) => return,
        }
    }
}

/// Serves connections until dropped; returns the address.
struct PolicyServer {
    addr: String,
    stop: Arc<AtomicBool>,
}

impl PolicyServer {
    fn start() -> PolicyServer {
        let l = TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = l.local_addr().unwrap().to_string();
        let stop = Arc::new(AtomicBool::new(false));
        let s2 = stop.clone();
        thread::spawn(move || {
            for s in l.incoming() {
                if s2.load(Ordering::Relaxed) {
                    return;
                }
                let Ok(s) = s else { continue };
                thread::spawn(move || {
                    if let Ok(Accepted::Socket(ws)) = accept(s, &Limits::default()) {
                        serve_policy(ws);
                    }
                });
            }
        });
        PolicyServer { addr, stop }
    }
}

impl Drop for PolicyServer {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        let _ = std::net::TcpStream::connect(&self.addr);
    }
}

/// Client-side checks shared by both Python clients; `client` is an expression building the client
/// from HOST and PORT, and `meta` an expression reading its metadata.
const CLIENT_SCRIPT: &str = r#"
import json, sys, urllib.request
import numpy as np
HOST, PORT = sys.argv[1], int(sys.argv[2])
client = @CLIENT@
meta = @META@
assert meta["server"] == "unimem-wire-test", meta
assert meta["action_horizon"] == 50
assert meta["auth"] == @AUTH@, meta["auth"]
rng = np.random.default_rng(0)
img = rng.integers(0, 256, size=(64, 64, 3), dtype=np.uint8)
wrist = rng.random((32, 32, 3))  # float64
state = np.arange(8, dtype=np.float32) / 10 - 0.3
obs = {
    "observation/image": img,
    "observation/wrist_image": wrist,
    "observation/state": state,
    "prompt": "put the box back | History: grabbed box",
    "scale": np.float32(2.0),
    "count": np.int64(41),
    "flags": np.array([True, False, True]),
    "reset_cache": True,
}
out = client.infer(obs)
a = out["actions"]
assert a.dtype == np.float32 and a.shape == (1, 50, 7), (a.dtype, a.shape)
want = np.array([state[k % 7] * (k // 7 + 1) * 2.0 for k in range(350)], dtype=np.float32).reshape(1, 50, 7)
assert np.array_equal(a, want), (a[0, :2], want[0, :2])
e = out["event_id"]
assert e.shape == (12,) and e.dtype == np.float32 and abs(float(e.sum()) - 1.0) < 1e-5
assert out["image_sum"] == int(img.astype(np.int64).sum()), (out["image_sum"], int(img.sum()))
assert list(out["image_shape"]) == [64, 64, 3]
assert out["wrist_dtype"] == "<f8"
assert abs(out["wrist_max"] - float(np.float32(wrist.max()))) < 1e-6
assert out["count_plus_one"] == 42
assert out["flags_sum"] == 2.0
assert out["prompt"] == obs["prompt"]
assert out["server_timing"]["infer_ms"] == 0.5
r = urllib.request.urlopen(f"http://{HOST}:{PORT}/healthz", timeout=10)
assert r.status == 200 and r.read() == b"OK\n"
try:
    client.infer({"fail": True})
    raise SystemExit("expected a RuntimeError from the text frame")
except RuntimeError as err:
    assert "the request asked to fail" in str(err), str(err)
print("PYTHON-CLIENT-OK")
"#;

fn run_client(py: &Path, cwd: Option<&Path>, client: &str, meta: &str, auth: &str, prelude: &str) {
    let srv = PolicyServer::start();
    let (host, port) = srv.addr.split_once(':').unwrap();
    let script = format!(
        "{prelude}\n{}",
        CLIENT_SCRIPT
            .replace("@CLIENT@", client)
            .replace("@META@", meta)
            .replace("@AUTH@", auth)
    );
    let mut cmd = Command::new(py);
    cmd.arg("-c").arg(script).arg(host).arg(port);
    if let Some(d) = cwd {
        cmd.current_dir(d);
    }
    let out = cmd.output().expect("running python");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success() && stdout.contains("PYTHON-CLIENT-OK"),
        "python client failed ({}):\n{stdout}\n{stderr}",
        out.status
    );
}

#[test]
fn a_unimem_sim_policy_client_against_rust_server() {
    let py = sim_python();
    let dir = sim_dir(&py);
    run_client(
        &py,
        Some(&dir),
        "PolicyClient(f\"{HOST}:{PORT}\")",
        "client.metadata",
        "None",
        "from unimem_sim.protocol import PolicyClient",
    );
}

#[test]
fn c_openpi_client_against_rust_server() {
    let py = python(
        "UNIMEM_OPENPI_PYTHON",
        ".venv-openpi/bin/python",
        "the openpi-client",
    );
    run_client(
        &py,
        None,
        "WebsocketClientPolicy(host=HOST, port=PORT, api_key=\"k123\")",
        "client.get_server_metadata()",
        "\"Api-Key k123\"",
        "from openpi_client.websocket_client_policy import WebsocketClientPolicy",
    );
}

// ---------------------------------------------------------------- the Python env server

#[test]
fn b_sim_env_client_against_python_env_server() {
    let env = runtime_support::SimEnvServer::start();
    let addr = env.addr.clone();

    // An error reply (step before reset) arrives as a text frame and becomes an error.
    let mut bad = SimEnvClient::connect(&addr).unwrap();
    let err = format!("{:#}", bad.step(&[0.0; 7]).unwrap_err());
    assert!(err.contains("before reset"), "{err}");
    assert!(bad
        .step(&[0.0; 6])
        .unwrap_err()
        .to_string()
        .contains("7 finite floats"));

    let mut c = SimEnvClient::connect(&addr).unwrap();
    let m = c.meta().clone();
    assert_eq!(m.protocol, "unimem-sim-env/1");
    assert!(m.tasks.iter().any(|t| t == "UpDown"), "{:?}", m.tasks);
    assert_eq!(m.fps, 10.0);
    assert_eq!(m.cameras, vec!["agentview", "robot0_eye_in_hand"]);
    assert!(c.reset("NoSuchTask", 0, 64).is_err());

    let r = c.reset("UpDown", 0, 64).unwrap();
    for im in [&r.obs.image, &r.obs.wrist_image] {
        assert_eq!((im.width, im.height, im.data.len()), (64, 64, 64 * 64 * 3));
        assert!(
            im.data.iter().any(|&v| v != im.data[0]),
            "image is flat: rendering failed?"
        );
    }
    assert_eq!(r.obs.state.len(), 8);
    assert!(r.obs.state.iter().all(|v| v.is_finite()));
    assert!(!r.prompt.is_empty());
    assert!(r.layout.starts_with('{'), "{}", r.layout);
    assert!(r.max_steps > 3);
    assert_eq!(r.step, 0);

    let mut last = r.obs.clone();
    for i in 1..=3u64 {
        let s = c.step(&[0.0; 7]).unwrap();
        assert_eq!(s.step, i);
        assert_eq!(
            (
                s.obs.image.width,
                s.obs.image.height,
                s.obs.image.data.len()
            ),
            (64, 64, 64 * 64 * 3)
        );
        assert_eq!(
            (s.obs.wrist_image.width, s.obs.wrist_image.height),
            (64, 64)
        );
        assert_eq!(s.obs.state.len(), 8);
        assert!(s.events.is_empty(), "{:?}", s.events);
        last = s.obs;
    }
    // The obs re-encodes to the policy request's layout.
    let v = last.to_value();
    assert_eq!(
        v.get("observation/image")
            .unwrap()
            .as_ndarray()
            .unwrap()
            .shape,
        vec![64, 64, 3]
    );

    let sc = c.score().unwrap();
    assert!(!sc.success, "a zero action cannot solve UpDown");
    assert!(sc.metric.is_finite());
    assert!(sc.details.starts_with('{'), "{}", sc.details);
    c.close().unwrap();
}

/// websockets' keepalive (ping, then close 1011 without a pong) against a handler that computes
/// for 3 s: answered with `answer_pings_while`, dropped without it.
#[test]
fn d_python_keepalive_during_long_inference() {
    let py = sim_python();
    let l = TcpListener::bind("127.0.0.1:0").unwrap();
    let port = l.local_addr().unwrap().port();
    let srv = thread::spawn(move || {
        for wrap in [true, false] {
            let (s, _) = l.accept().unwrap();
            let Ok(Accepted::Socket(mut ws)) = accept(s, &Limits::default()) else {
                panic!("no upgrade")
            };
            ws.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
            let Ok(Message::Binary(req)) = ws.recv() else {
                panic!("no request")
            };
            let work = || {
                thread::sleep(Duration::from_millis(3000));
                req.clone()
            };
            let reply = if wrap {
                ws.answer_pings_while(work)
            } else {
                work()
            };
            let _ = ws.send_binary(&reply);
            let _ = ws.recv();
        }
    });
    let script = r#"
import sys
from websockets.sync.client import connect
from websockets.exceptions import ConnectionClosed
uri = f"ws://127.0.0.1:{sys.argv[1]}"
with connect(uri, compression=None, ping_interval=0.3, ping_timeout=1.0) as ws:
    ws.send(b"hello")
    assert ws.recv(timeout=10) == b"hello"
try:
    with connect(uri, compression=None, ping_interval=0.3, ping_timeout=1.0) as ws:
        ws.send(b"hello")
        ws.recv(timeout=10)
    raise SystemExit("expected the keepalive to drop the unanswered connection")
except ConnectionClosed as e:
    print("dropped as expected:", e)
print("KEEPALIVE-OK")
"#;
    let out = Command::new(&py)
        .arg("-c")
        .arg(script)
        .arg(port.to_string())
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success() && stdout.contains("KEEPALIVE-OK"),
        "{}\n{stdout}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    srv.join().unwrap();
}

fn openpi_python() -> PathBuf {
    python(
        "UNIMEM_OPENPI_PYTHON",
        ".venv-openpi/bin/python",
        "the openpi-client",
    )
}

fn unhex(s: &str) -> Vec<u8> {
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap())
        .collect()
}

/// numpy strings and float16 as openpi-client's msgpack_numpy packs them, decoded here; the
/// script first checks that its own unpackb sees the values this test expects.
#[test]
fn e_openpi_msgpack_numpy_strings_and_f16_decode() {
    let script = r#"
import msgpack, numpy as np
from openpi_client import msgpack_numpy as m
vals = {
    "u_arr": np.array(["a", "bcd", ""]),
    "u_2d": np.array([["hé", "x"], ["", "ünï"]]),
    "s_arr": np.array([b"xy", b"z"]),
    "u_0d": np.array("pick up the box"),
    "f2": np.array([1.0, -2.5, 65504.0, 6e-8], dtype=np.float16),
    "f2_be": np.array([0.5], dtype=">f2"),
    "str_scalar": np.str_("héllo"),
    "bytes_scalar": np.bytes_(b"ab"),
}
back = m.unpackb(m.packb(vals))
assert back["u_arr"].tolist() == ["a", "bcd", ""] and back["u_arr"].dtype.str == "<U3"
assert back["u_2d"].tolist() == [["hé", "x"], ["", "ünï"]]
assert back["s_arr"].tolist() == [b"xy", b"z"] and back["s_arr"].dtype.str == "|S2"
assert back["u_0d"].shape == () and back["u_0d"].item() == "pick up the box"
assert back["f2"].tolist() == [1.0, -2.5, 65504.0, 2.0**-24]
assert back["str_scalar"] == "héllo" and back["bytes_scalar"] == b"ab"
print(m.packb(vals).hex())
# Scalars through pack_array itself: strict_types stops msgpack packing str/bytes subclasses natively.
strict = {"u": np.str_("héllo"), "s": np.bytes_(b"ab"), "f2": np.float16(1.5), "u0": np.str_("")}
print(msgpack.packb(strict, default=m.pack_array, strict_types=True).hex())
"#;
    let out = Command::new(openpi_python())
        .arg("-c")
        .arg(script)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}\n{stdout}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    let lines: Vec<&str> = stdout.lines().collect();
    let v = decode(&unhex(lines[0]), &Limits::default()).unwrap();
    let arr = |k: &str| v.get(k).unwrap().as_ndarray().unwrap();
    assert_eq!(arr("u_arr").strings().unwrap(), vec!["a", "bcd", ""]);
    let u2 = arr("u_2d");
    assert_eq!(u2.shape, vec![2, 2]);
    assert_eq!(u2.strings().unwrap(), vec!["hé", "x", "", "ünï"]);
    assert_eq!(
        arr("s_arr").byte_strings().unwrap(),
        vec![b"xy".to_vec(), b"z".to_vec()]
    );
    assert!(arr("s_arr").to_u8_vec().is_err());
    assert_eq!(arr("u_0d").shape, Vec::<usize>::new());
    assert_eq!(
        v.get("u_0d").unwrap().text().as_deref(),
        Some("pick up the box")
    );
    assert_eq!(
        arr("f2").to_f32_vec().unwrap(),
        vec![1.0, -2.5, 65504.0, 2f32.powi(-24)]
    );
    assert_eq!(arr("f2_be").to_f32_vec().unwrap(), vec![0.5]);
    assert_eq!(
        v.get("str_scalar").unwrap().text().as_deref(),
        Some("héllo")
    );
    assert_eq!(v.get("bytes_scalar").unwrap().as_bin(), Some(&b"ab"[..]));

    let g = decode(&unhex(lines[1]), &Limits::default()).unwrap();
    assert_eq!(g.get("u").unwrap().text().as_deref(), Some("héllo"));
    assert_eq!(
        g.get("s").unwrap().npgeneric().unwrap(),
        Some(Value::Bin(b"ab".to_vec()))
    );
    assert_eq!(g.get("f2").unwrap().as_f64(), Some(1.5));
    assert_eq!(g.get("u0").unwrap().text().as_deref(), Some(""));
}

/// A python process killed on drop.
struct Child(std::process::Child);

impl Drop for Child {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// An env server on unimem_sim's own protocol.serve with a 0.2 s keepalive (ping every 0.2 s,
/// drop after 0.2 s without a pong), against a client whose "policy step" takes 1.5 s.
#[test]
fn f_sim_env_client_survives_slow_steps_under_a_short_keepalive() {
    use std::io::BufRead;
    let py = sim_python();
    let script = r#"
import sys
import numpy as np
from unimem_sim.protocol import serve

def obs(t):
    img = np.full((8, 8, 3), t, dtype=np.uint8)
    return {"observation/image": img, "observation/wrist_image": img,
            "observation/state": np.full(8, t, dtype=np.float32)}

class Session:
    def __init__(self):
        self.t = 0
    def __call__(self, req):
        cmd = req["cmd"]
        if cmd == "reset":
            self.t = 0
            return {"obs": obs(0), "prompt": "p", "layout": "{}", "max_steps": 10, "step": 0}
        if cmd == "step":
            self.t += 1
            return {"obs": obs(self.t), "step": self.t, "events": []}
        if cmd == "score":
            return {"success": False, "metric": 0.0, "details": "{}", "events": []}
        return {}

meta = {"protocol": "unimem-sim-env/1", "tasks": ["Fake"], "fps": 10.0, "cameras": ["a", "b"]}
with serve(Session, "127.0.0.1", int(sys.argv[1]), meta, ping_interval=0.2, ping_timeout=0.2) as srv:
    print("listening on", sys.argv[1], flush=True)
    srv.serve_forever()
"#;
    let port = TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let mut child = Child(
        Command::new(&py)
            .arg("-c")
            .arg(script)
            .arg(port.to_string())
            .current_dir(sim_dir(&py))
            .stdout(std::process::Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let mut lines = std::io::BufReader::new(child.0.stdout.take().unwrap()).lines();
    let first = lines.next().expect("the server printed nothing").unwrap();
    assert!(first.contains("listening on"), "{first}");
    let addr = format!("127.0.0.1:{port}");

    let mut c = SimEnvClient::connect(&addr).unwrap();
    assert_eq!(c.reset("Fake", 0, 8).unwrap().step, 0);
    for i in 1..=2u64 {
        // A policy step far longer than the server's ping interval + timeout.
        thread::sleep(Duration::from_millis(1500));
        let s = c.step(&[0.0; 7]).unwrap();
        assert_eq!((s.step, s.obs.state[0]), (i, i as f32));
    }
    assert!(!c.score().unwrap().success);
    c.close().unwrap();

    // The keepalive is real: a bare socket that reads nothing for as long is dropped.
    let mut bare = wire::connect(&addr, "/", Duration::from_secs(10)).unwrap();
    bare.set_read_timeout(Some(Duration::from_secs(10)))
        .unwrap();
    assert!(matches!(bare.recv(), Ok(Message::Binary(_))));
    thread::sleep(Duration::from_millis(1500));
    let req = encode(&Value::map([("cmd", Value::from("score"))]));
    let reply = bare.send_binary(&req).and_then(|_| bare.recv());
    assert!(
        !matches!(reply, Ok(Message::Binary(_))),
        "the server kept a peer that never answered its pings: {reply:?}"
    );
}
