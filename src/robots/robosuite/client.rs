//! Client for `python -m unimem_sim serve-env` (sim/unimem_sim/envserver.py), protocol
//! `unimem-sim-env/1`: openpi's transport; requests are maps with `cmd` = reset/step/score/close.

use std::time::Duration;

use anyhow::{anyhow, bail, Context, Result};

use crate::wire::{self, Keepalive, Limits, Message, NdArray, Value, WebSocket};

pub const PROTOCOL: &str = "unimem-sim-env/1";

/// The metadata frame the server sends on connect.
#[derive(Debug, Clone, PartialEq)]
pub struct EnvMeta {
    pub protocol: String,
    pub tasks: Vec<String>,
    pub fps: f64,
    pub cameras: Vec<String>,
}

/// An RGB image, row-major `height x width x 3` (the dataset's orientation).
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

/// The observation, with the policy request's keys `observation/{image,wrist_image,state}`.
#[derive(Debug, Clone, PartialEq)]
pub struct Obs {
    pub image: Image,
    pub wrist_image: Image,
    /// eef_pos(3) + axis-angle(3) + gripper_qpos(2).
    pub state: Vec<f32>,
}

/// One env-tracked event, e.g. `{"event": "grabbed box", "frame": 31}`, plus any extra keys.
#[derive(Debug, Clone, PartialEq)]
pub struct SimEvent {
    pub event: String,
    pub frame: i64,
    pub extra: Vec<(String, Value)>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Reset {
    pub obs: Obs,
    pub prompt: String,
    /// JSON text of the episode layout (object positions, sides).
    pub layout: String,
    pub max_steps: u64,
    pub step: u64,
}

#[derive(Debug, Clone, PartialEq)]
pub struct StepReply {
    pub obs: Obs,
    pub step: u64,
    pub events: Vec<SimEvent>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Score {
    pub success: bool,
    pub metric: f64,
    /// JSON text with the task's scoring details.
    pub details: String,
    pub events: Vec<SimEvent>,
}

/// Between calls the socket sits in a [`Keepalive`] thread that answers the server's pings, so a
/// policy step of any length between env steps does not trip python websockets' keepalive
/// (ping every 20 s, close after 20 s more without a pong).
pub struct SimEnvClient {
    ws: Option<WebSocket>,
    parked: Option<Keepalive>,
    addr: String,
    meta: EnvMeta,
    reply_timeout: Duration,
}

impl SimEnvClient {
    /// Connects to `host:port` with a 10 s connect timeout and a 120 s reply timeout (the first
    /// reset builds the robosuite env, which takes seconds).
    pub fn connect(addr: &str) -> Result<SimEnvClient> {
        SimEnvClient::connect_timeout(addr, Duration::from_secs(10), Duration::from_secs(120))
    }

    pub fn connect_timeout(addr: &str, connect: Duration, reply: Duration) -> Result<SimEnvClient> {
        let addr = addr
            .strip_prefix("ws://")
            .unwrap_or(addr)
            .trim_end_matches('/')
            .to_string();
        let ws = wire::connect(&addr, "/", connect)
            .with_context(|| format!("connecting to the sim env server at ws://{addr}"))?;
        let mut c = SimEnvClient {
            ws: Some(ws),
            parked: None,
            reply_timeout: reply,
            addr,
            meta: EnvMeta {
                protocol: String::new(),
                tasks: vec![],
                fps: 0.0,
                cameras: vec![],
            },
        };
        let m = c.read_reply();
        c.park();
        let m = m.context("reading the metadata frame")?;
        c.meta = parse_meta(&m).with_context(|| format!("metadata from ws://{}", c.addr))?;
        Ok(c)
    }

    pub fn meta(&self) -> &EnvMeta {
        &self.meta
    }

    /// Applies from the next call on.
    pub fn set_reply_timeout(&mut self, t: Duration) {
        self.reply_timeout = t;
    }

    /// Resets to `task` with `seed`; cameras render `camera_size` x `camera_size`.
    pub fn reset(&mut self, task: &str, seed: i64, camera_size: u32) -> Result<Reset> {
        if !self.meta.tasks.iter().any(|t| t == task) {
            bail!(
                "unknown task {task:?}; the sim env server offers {:?}",
                self.meta.tasks
            );
        }
        let r = self
            .call(Value::map([
                ("cmd", Value::from("reset")),
                ("task", Value::from(task)),
                ("seed", Value::Int(seed)),
                ("camera_size", Value::UInt(u64::from(camera_size))),
            ]))
            .with_context(|| format!("reset task {task} seed {seed}"))?;
        (|| -> Result<_> {
            Ok(Reset {
                obs: parse_obs(field(&r, "obs")?)?,
                prompt: str_field(&r, "prompt")?,
                layout: str_field(&r, "layout")?,
                max_steps: uint_field(&r, "max_steps")?,
                step: uint_field(&r, "step")?,
            })
        })()
        .with_context(|| format!("reset reply for task {task} seed {seed}"))
    }

    /// One 10 Hz step with a 7-dim action (the server clips to [-1, 1]).
    pub fn step(&mut self, action: &[f32]) -> Result<StepReply> {
        if action.len() != 7 || action.iter().any(|a| !a.is_finite()) {
            bail!("action must be 7 finite floats, got {action:?}");
        }
        let a = NdArray::f32(vec![7], action)?;
        let r = self
            .call(Value::map([
                ("cmd", Value::from("step")),
                ("action", Value::from(a)),
            ]))
            .context("step")?;
        (|| -> Result<_> {
            Ok(StepReply {
                obs: parse_obs(field(&r, "obs")?)?,
                step: uint_field(&r, "step")?,
                events: parse_events(field(&r, "events")?)?,
            })
        })()
        .context("step reply")
    }

    pub fn score(&mut self) -> Result<Score> {
        let r = self
            .call(Value::map([("cmd", Value::from("score"))]))
            .context("score")?;
        (|| -> Result<_> {
            Ok(Score {
                success: field(&r, "success")?
                    .as_bool()
                    .ok_or_else(|| anyhow!("`success` is not a bool"))?,
                metric: field(&r, "metric")?
                    .as_f64()
                    .ok_or_else(|| anyhow!("`metric` is not a number"))?,
                details: str_field(&r, "details")?,
                events: parse_events(field(&r, "events")?)?,
            })
        })()
        .context("score reply")
    }

    /// Sends `close`, reads the `{}` reply and closes the socket.
    pub fn close(mut self) -> Result<()> {
        let r = self
            .call(Value::map([("cmd", Value::from("close"))]))
            .context("close")?;
        if r.as_map().map(|m| m.is_empty()) != Some(true) {
            bail!("close reply is not an empty map: {r:?}");
        }
        self.socket()?
            .close(1000, "")
            .context("closing the websocket")?;
        Ok(())
    }

    /// The socket back from the keepalive thread, with this client's reply timeout.
    fn socket(&mut self) -> Result<&mut WebSocket> {
        if let Some(k) = self.parked.take() {
            let ws = k
                .resume()
                .with_context(|| format!("the connection to ws://{} was lost", self.addr))?;
            self.ws = Some(ws);
        }
        let t = self.reply_timeout;
        let ws = self
            .ws
            .as_mut()
            .ok_or_else(|| anyhow!("the connection to ws://{} was lost", self.addr))?;
        ws.set_read_timeout(Some(t))?;
        ws.set_write_timeout(Some(t))?;
        Ok(ws)
    }

    /// Hands the socket to a keepalive thread until the next call.
    fn park(&mut self) {
        if let Some(ws) = self.ws.take() {
            self.parked = Some(ws.keepalive());
        }
    }

    fn call(&mut self, req: Value) -> Result<Value> {
        let r = self.exchange(&req);
        self.park();
        r
    }

    fn exchange(&mut self, req: &Value) -> Result<Value> {
        let addr = self.addr.clone();
        self.socket()?
            .send_binary(&wire::encode(req))
            .with_context(|| format!("sending to ws://{addr}"))?;
        self.read_reply()
    }

    fn read_reply(&mut self) -> Result<Value> {
        let addr = self.addr.clone();
        let ws = self.socket()?;
        let limits: Limits = ws.limits().clone();
        match ws
            .recv()
            .with_context(|| format!("waiting for ws://{addr}"))?
        {
            Message::Binary(b) => Ok(wire::decode(&b, &limits).context("decoding the reply")?),
            Message::Text(t) => bail!(
                "sim env server ws://{addr} answered with an error:\n{}",
                t.trim_end()
            ),
            Message::Close(c) => bail!("sim env server ws://{addr} closed the connection ({c:?})"),
        }
    }
}

fn field<'a>(m: &'a Value, key: &str) -> Result<&'a Value> {
    m.get(key).ok_or_else(|| anyhow!("missing key `{key}`"))
}

fn str_field(m: &Value, key: &str) -> Result<String> {
    Ok(field(m, key)?
        .as_str()
        .ok_or_else(|| anyhow!("`{key}` is not a string"))?
        .to_string())
}

fn uint_field(m: &Value, key: &str) -> Result<u64> {
    field(m, key)?
        .as_u64()
        .ok_or_else(|| anyhow!("`{key}` is not a non-negative integer"))
}

fn str_list(m: &Value, key: &str) -> Result<Vec<String>> {
    field(m, key)?
        .as_array()
        .ok_or_else(|| anyhow!("`{key}` is not a list"))?
        .iter()
        .map(|v| {
            v.as_str()
                .map(str::to_string)
                .ok_or_else(|| anyhow!("`{key}` has a non-string entry"))
        })
        .collect()
}

fn parse_meta(m: &Value) -> Result<EnvMeta> {
    let protocol = str_field(m, "protocol")?;
    if protocol != PROTOCOL {
        bail!("server speaks {protocol:?}, expected {PROTOCOL:?}");
    }
    let fps = field(m, "fps")?
        .as_f64()
        .ok_or_else(|| anyhow!("`fps` is not a number"))?;
    if !fps.is_finite() || fps <= 0.0 {
        bail!("`fps` is {fps}");
    }
    Ok(EnvMeta {
        protocol,
        tasks: str_list(m, "tasks")?,
        fps,
        cameras: str_list(m, "cameras")?,
    })
}

fn parse_image(v: &Value, key: &str) -> Result<Image> {
    let a = v.as_ndarray().with_context(|| format!("`{key}`"))?;
    match a.shape[..] {
        [h, w, 3] => Ok(Image {
            width: w,
            height: h,
            data: a.to_u8_vec().with_context(|| format!("`{key}`"))?,
        }),
        _ => bail!("`{key}` has shape {:?}, expected (H, W, 3)", a.shape),
    }
}

fn parse_obs(o: &Value) -> Result<Obs> {
    let state = field(o, "observation/state")?
        .as_ndarray()
        .context("`observation/state`")?;
    if state.shape.len() != 1 {
        bail!(
            "`observation/state` has shape {:?}, expected (N,)",
            state.shape
        );
    }
    Ok(Obs {
        image: parse_image(field(o, "observation/image")?, "observation/image")?,
        wrist_image: parse_image(
            field(o, "observation/wrist_image")?,
            "observation/wrist_image",
        )?,
        state: state.to_f32_vec()?,
    })
}

fn parse_events(v: &Value) -> Result<Vec<SimEvent>> {
    let list = v
        .as_array()
        .ok_or_else(|| anyhow!("`events` is not a list"))?;
    list.iter()
        .enumerate()
        .map(|(i, e)| {
            let pairs = e
                .as_map()
                .ok_or_else(|| anyhow!("event {i} is not a map"))?;
            let mut extra = Vec::new();
            for (k, val) in pairs {
                let k = k
                    .as_str()
                    .ok_or_else(|| anyhow!("event {i} has a non-string key"))?;
                if k != "event" && k != "frame" {
                    extra.push((k.to_string(), val.clone()));
                }
            }
            Ok(SimEvent {
                event: str_field(e, "event").with_context(|| format!("event {i}"))?,
                frame: field(e, "frame")?
                    .as_i64()
                    .ok_or_else(|| anyhow!("event {i} `frame` is not an integer"))?,
                extra,
            })
        })
        .collect()
}

impl Image {
    fn to_value(&self) -> Value {
        Value::from_ndarray(&NdArray {
            dtype: "|u1".into(),
            shape: vec![self.height, self.width, 3],
            data: self.data.clone(),
        })
    }
}

impl Obs {
    /// The observation as the policy request's map (same keys and dtypes the server sent).
    pub fn to_value(&self) -> Value {
        Value::map([
            ("observation/image", self.image.to_value()),
            ("observation/wrist_image", self.wrist_image.to_value()),
            (
                "observation/state",
                Value::from_ndarray(&NdArray {
                    dtype: "<f4".into(),
                    shape: vec![self.state.len()],
                    data: self.state.iter().flat_map(|v| v.to_le_bytes()).collect(),
                }),
            ),
        ])
    }
}
