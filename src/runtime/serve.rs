//! `unimem serve`: an openpi-compatible WebSocket policy server (msgpack with numpy arrays, the
//! metadata frame first, `actions` in the reply, errors as text frames, `GET /healthz`). Each
//! connection has its own session, so its memory (History + keyframes) lives server-side;
//! `reset_cache: true` (the reference's key) or `reset: true` starts a rollout over. A client that
//! keeps memory itself (the authors' clients) sends `phase_history` and `(K, H, W, 3)` stacks,
//! which are used as given.

use std::net::{SocketAddr, TcpListener};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, ensure, Context, Result};

use super::image::Frame;
use super::policy::{EncoderPath, Observation, PolicyModel, Session, StepOut};
use crate::wire::{self, Accepted, Limits, Message, NdArray, Value, WebSocket};

/// openpi's usual image keys, by camera slot, accepted when a request does not use the dataset's
/// camera names.
pub const IMAGE_ALIASES: [&str; 3] = [
    "observation/image",
    "observation/wrist_image",
    "observation/image_2",
];

#[derive(Debug, Clone)]
pub struct ServeConfig {
    /// `host:port`; 127.0.0.1 unless told otherwise.
    pub addr: String,
    pub limits: Limits,
    pub max_clients: usize,
    pub seed: u64,
    pub path: EncoderPath,
}

impl Default for ServeConfig {
    fn default() -> Self {
        ServeConfig {
            addr: "127.0.0.1:8000".into(),
            limits: Limits {
                max_message: 32 << 20,
                ..Limits::default()
            },
            max_clients: 8,
            seed: 0,
            path: EncoderPath::Cached,
        }
    }
}

fn metadata(model: &PolicyModel) -> Value {
    let p = &model.bundle.policy;
    let events = Value::Array(
        p.events
            .iter()
            .map(|e| {
                Value::map([
                    ("id", Value::Int(e.id)),
                    ("name", Value::from(e.name.as_str())),
                    ("phrase", Value::from(e.phrase.as_str())),
                ])
            })
            .collect(),
    );
    let cams: Vec<Value> = p.cameras.iter().map(|c| Value::from(c.as_str())).collect();
    let aliases: Vec<Value> = IMAGE_ALIASES
        .iter()
        .take(p.cameras.len())
        .map(|c| Value::from(*c))
        .collect();
    Value::map([
        ("server", Value::from("unimem")),
        ("version", Value::from(env!("CARGO_PKG_VERSION"))),
        (
            "checkpoint_dir",
            Value::from(model.bundle.dir.display().to_string()),
        ),
        (
            "checkpoint_config",
            Value::from(format!(
                "unimem bundle, task {}, step {}",
                p.task, model.bundle.manifest.step
            )),
        ),
        ("task", Value::from(p.task.as_str())),
        ("events", events),
        ("cameras", Value::Array(cams)),
        ("image_keys", Value::Array(aliases)),
        ("state_key", Value::from("observation/state")),
        ("num_frames", Value::UInt(p.num_frames as u64)),
        ("image_size", Value::UInt(p.image_size as u64)),
        ("action_horizon", Value::UInt(p.action_horizon as u64)),
        ("action_dim", Value::UInt(p.action_dim as u64)),
        ("event_threshold", Value::F64(p.event_threshold as f64)),
        (
            "memory",
            Value::from(
                "server-side per connection; send reset_cache: true at the start of a rollout",
            ),
        ),
    ])
}

fn frame_of(a: &NdArray, what: &str) -> Result<Vec<Frame>> {
    let sh = &a.shape;
    let data = a.to_u8_vec().map_err(|e| anyhow!("{what}: {e}"))?;
    let (k, h, w) = match sh.as_slice() {
        [h, w, 3] => (1, *h, *w),
        [k, h, w, 3] => (*k, *h, *w),
        _ => bail!("{what}: shape {sh:?}; expected (H, W, 3) or (K, H, W, 3) uint8"),
    };
    ensure!(k > 0 && h > 0 && w > 0, "{what}: empty image {sh:?}");
    let fb = h * w * 3;
    Ok((0..k)
        .map(|i| Frame {
            width: w as u32,
            height: h as u32,
            data: data[i * fb..(i + 1) * fb].to_vec(),
        })
        .collect())
}

/// Parses one request into frames per camera (`[camera][slot]`), state, prompt, History.
struct Request {
    frames: Vec<Vec<Frame>>,
    state: Vec<f32>,
    prompt: String,
    history: Option<String>,
    reset: bool,
    new_keyframe: bool,
    has_obs: bool,
}

fn parse(req: &Value, model: &PolicyModel) -> Result<Request> {
    ensure!(
        req.as_map().is_some(),
        "the request must be a msgpack map, got {}",
        req.kind()
    );
    let p = &model.bundle.policy;
    let flag = |k: &str| req.get(k).and_then(|v| v.as_bool()).unwrap_or(false);
    let reset = flag("reset_cache") || flag("reset");
    let new_keyframe = flag("new_keyframe");
    let mut frames = Vec::new();
    for (i, cam) in p.cameras.iter().enumerate() {
        let v = req
            .get(cam)
            .or_else(|| IMAGE_ALIASES.get(i).and_then(|a| req.get(a)));
        match v {
            Some(v) => {
                let a = v.as_ndarray().map_err(|e| anyhow!("camera {cam:?}: {e}"))?;
                frames.push(frame_of(&a, cam)?);
            }
            None => frames.push(Vec::new()),
        }
    }
    let present = frames.iter().filter(|f| !f.is_empty()).count();
    let has_obs = present > 0 || req.get("observation/state").is_some();
    if !has_obs && !reset {
        // Not a reset either: most likely the client's keys are named differently (`state`,
        // `image`), and answering as if it had reset would hide that.
        let got: Vec<String> = req
            .as_map()
            .unwrap_or_default()
            .iter()
            .take(16)
            .map(|(k, _)| match k.as_str() {
                Some(k) => format!("{:?}", k.chars().take(64).collect::<String>()),
                None => format!("<{} key>", k.kind()),
            })
            .collect();
        let want: Vec<String> = p
            .cameras
            .iter()
            .enumerate()
            .map(|(i, c)| format!("{c} (or {})", IMAGE_ALIASES.get(i).unwrap_or(&"-")))
            .chain(["observation/state".to_string(), "prompt".to_string()])
            .collect();
        bail!(
            "the request has none of the observation keys this policy expects: {}; got [{}]{}. \
             To only reset the memory, send reset_cache: true",
            want.join(", "),
            got.join(", "),
            if req.as_map().is_some_and(|m| m.len() > got.len()) {
                ", ..."
            } else {
                ""
            }
        );
    }
    if !has_obs {
        return Ok(Request {
            frames,
            state: Vec::new(),
            prompt: String::new(),
            history: None,
            reset,
            new_keyframe,
            has_obs,
        });
    }
    if present < p.cameras.len() {
        let want: Vec<String> = p
            .cameras
            .iter()
            .enumerate()
            .map(|(i, c)| format!("{c} (or {})", IMAGE_ALIASES.get(i).unwrap_or(&"-")))
            .collect();
        bail!(
            "the request lacks camera images: expected {}",
            want.join(", ")
        );
    }
    let sv = req
        .get("observation/state")
        .context("the request has no observation/state")?;
    let state = sv
        .as_ndarray()
        .map_err(|e| anyhow!("observation/state: {e}"))?
        .to_f32_vec()
        .map_err(|e| anyhow!("observation/state: {e}"))?;
    ensure!(
        state.len() >= p.state_dim,
        "observation/state has {} values, the policy needs {}",
        state.len(),
        p.state_dim
    );
    let state = state[..p.state_dim].to_vec();
    let prompt = req
        .get("prompt")
        .and_then(Value::text)
        .context("the request has no prompt string")?;
    let history = req.get("phase_history").and_then(Value::text);
    Ok(Request {
        frames,
        state,
        prompt,
        history,
        reset,
        new_keyframe,
        has_obs,
    })
}

fn reply(
    out: &StepOut,
    model: &PolicyModel,
    infer_ms: f64,
    prev_total_ms: Option<f64>,
    history_after: &str,
) -> Result<Value> {
    let p = &model.bundle.policy;
    let actions = NdArray::f32(vec![p.action_horizon, p.action_dim], &out.actions)?;
    let probs = NdArray::f32(vec![out.probs.len()], &out.probs)?;
    let event = match out.decision.best {
        Some((id, prob)) => Value::map([
            ("id", Value::Int(id)),
            ("name", Value::from(p.event_name(id))),
            ("p", Value::F64(prob as f64)),
            ("accepted", Value::from(out.decision.accepted.is_some())),
        ]),
        None => Value::Nil,
    };
    let mut server = vec![("infer_ms", Value::F64(infer_ms))];
    if let Some(t) = prev_total_ms {
        server.push(("prev_total_ms", Value::F64(t)));
    }
    Ok(Value::map([
        ("actions", Value::from(actions)),
        ("event_id", Value::from(probs)),
        ("event", event),
        ("phase_history", Value::from(history_after)),
        ("keyframes", Value::UInt(out.keyframes as u64)),
        (
            "policy_timing",
            Value::map([("infer_ms", Value::F64(out.timing.total_ms))]),
        ),
        ("server_timing", Value::map(server)),
    ]))
}

/// One request: control keys, then inference with the session's memory (or the client's).
fn handle(
    session: &mut Session,
    model: &PolicyModel,
    req: &Value,
) -> Result<Option<(StepOut, String)>> {
    let r = parse(req, model)?;
    if r.reset {
        session.reset()?;
    }
    if !r.has_obs {
        return Ok(None);
    }
    let k = model.num_frames();
    let stacked = r.frames.iter().any(|f| f.len() > 1);
    let out = if stacked || r.history.is_some() {
        // client-managed memory: frames as given (a single frame is padded with black slots)
        let size = |f: &Frame| (f.width, f.height);
        let mut slots: Vec<Vec<Frame>> = vec![Vec::new(); k];
        for cam in &r.frames {
            ensure!(
                cam.len() == k || cam.len() == 1,
                "image stacks must hold K = {k} frames, got {}",
                cam.len()
            );
            for t in 0..k {
                let f = if cam.len() == k {
                    cam[t].clone()
                } else if t + 1 == k {
                    cam[0].clone()
                } else {
                    let (w, h) = size(&cam[0]);
                    Frame::black(w, h)
                };
                slots[t].push(f);
            }
        }
        let out = session.step_window(&slots, &r.state, &r.prompt, r.history.as_deref())?;
        let h = out.history.clone();
        (out, h)
    } else {
        let cur: Vec<Frame> = r.frames.iter().map(|f| f[0].clone()).collect();
        let obs = Observation {
            frames: cur.clone(),
            state: r.state.clone(),
            prompt: r.prompt.clone(),
        };
        let mut out = session.step(&obs, None)?;
        if r.new_keyframe && out.decision.accepted.is_none() {
            session.add_keyframe(&cur)?;
            out.keyframes = session.keyframes();
        }
        (out, session.memory.history_string())
    };
    Ok(Some(out))
}

fn serve_connection(
    mut ws: WebSocket,
    model: Arc<PolicyModel>,
    cfg: &ServeConfig,
    stop: &AtomicBool,
) {
    let _ = ws.set_read_timeout(Some(Duration::from_millis(200)));
    let mut session = match Session::new(model.clone(), cfg.path, cfg.seed) {
        Ok(s) => s,
        Err(e) => {
            let _ = ws.send_text(&format!("cannot start a session: {e:#}"));
            let _ = ws.close(1011, "session failed");
            return;
        }
    };
    if ws.send_binary(&wire::encode(&metadata(&model))).is_err() {
        return;
    }
    let mut prev_total: Option<f64> = None;
    while !stop.load(Ordering::Relaxed) {
        let msg = match ws.recv() {
            Ok(m) => m,
            Err(e) if e.is_timeout() => continue,
            Err(_) => return, // closed, or a protocol error the socket already answered with a close code
        };
        let started = Instant::now();
        match msg {
            Message::Binary(b) => {
                let limits = ws.limits().clone();
                let result = ws.answer_pings_while(|| -> Result<Option<Value>> {
                    let req =
                        wire::decode(&b, &limits).map_err(|e| anyhow!("malformed request: {e}"))?;
                    match handle(&mut session, &model, &req)? {
                        Some((out, hist)) => Ok(Some(reply(
                            &out,
                            &model,
                            started.elapsed().as_secs_f64() * 1e3,
                            prev_total,
                            &hist,
                        )?)),
                        None => Ok(None),
                    }
                });
                let sent = match result {
                    Ok(Some(v)) => ws.send_binary(&wire::encode(&v)),
                    Ok(None) => {
                        ws.send_binary(&wire::encode(&Value::map([("reset", Value::from(true))])))
                    }
                    Err(e) => ws.send_text(&format!("error: {e:#}")),
                };
                if sent.is_err() {
                    return;
                }
                prev_total = Some(started.elapsed().as_secs_f64() * 1e3);
            }
            Message::Text(_) => {
                if ws.send_text("error: expected a binary msgpack frame (openpi protocol), got a text frame").is_err() {
                    return;
                }
            }
            Message::Close(_) => return,
        }
    }
    let _ = ws.close(1001, "server shutting down");
}

/// Connections being turned away (503) at once; each lives at most [`REFUSAL_TIMEOUT`] plus a
/// short linger.
const REFUSALS_MAX: usize = 16;
const REFUSAL_TIMEOUT: Duration = Duration::from_secs(2);

/// Releases a counted slot when the connection's thread ends, panics included.
struct Slot<'a>(&'a AtomicUsize);

impl Drop for Slot<'_> {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
    }
}

/// Serves until `stop` is set. `bound` gets the listening address (port 0 picks a free one).
pub fn serve(
    model: Arc<PolicyModel>,
    cfg: ServeConfig,
    stop: Arc<AtomicBool>,
    bound: impl FnOnce(SocketAddr),
) -> Result<()> {
    let listener =
        TcpListener::bind(&cfg.addr).with_context(|| format!("cannot listen on {}", cfg.addr))?;
    listener.set_nonblocking(true)?;
    bound(listener.local_addr()?);
    let mut cfg = cfg;
    // Without a handshake timeout a silent peer would hold its slot for good.
    cfg.limits
        .handshake_timeout
        .get_or_insert(Duration::from_secs(10));
    let active = Arc::new(AtomicUsize::new(0));
    let refusing = Arc::new(AtomicUsize::new(0));
    let cfg = Arc::new(cfg);
    std::thread::scope(|scope| -> Result<()> {
        while !stop.load(Ordering::Relaxed) {
            let (stream, _) = match listener.accept() {
                Ok(x) => x,
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                    std::thread::sleep(Duration::from_millis(20));
                    continue;
                }
                Err(e) => return Err(e.into()),
            };
            if stream.set_nonblocking(false).is_err() {
                continue;
            }
            // The slot is taken before the handshake, so a peer that connects and then stalls
            // holds one of `max_clients` threads (until the handshake timeout), never more.
            if active.fetch_add(1, Ordering::SeqCst) >= cfg.max_clients {
                active.fetch_sub(1, Ordering::SeqCst);
                // A refusal also reads the head (so the peer gets a 503 rather than a reset),
                // under its own cap and a short timeout; beyond the cap the socket is just closed.
                if refusing.fetch_add(1, Ordering::SeqCst) >= REFUSALS_MAX {
                    refusing.fetch_sub(1, Ordering::SeqCst);
                    continue;
                }
                let (cfg, refusing) = (cfg.clone(), refusing.clone());
                scope.spawn(move || {
                    let _slot = Slot(&refusing);
                    let limits = Limits {
                        handshake_timeout: Some(
                            cfg.limits
                                .handshake_timeout
                                .map_or(REFUSAL_TIMEOUT, |t| t.min(REFUSAL_TIMEOUT)),
                        ),
                        ..cfg.limits.clone()
                    };
                    let why = format!(
                        "the server is busy ({} clients); try again later",
                        cfg.max_clients
                    );
                    let _ = wire::refuse(stream, &limits, &why);
                });
                continue;
            }
            let (model, cfg, stop, active) =
                (model.clone(), cfg.clone(), stop.clone(), active.clone());
            scope.spawn(move || {
                let _slot = Slot(&active);
                if let Ok(Accepted::Socket(ws)) = wire::accept(stream, &cfg.limits) {
                    serve_connection(ws, model, &cfg, &stop);
                }
                // /healthz and bad handshakes are answered inside accept
            });
        }
        Ok(())
    })
}
