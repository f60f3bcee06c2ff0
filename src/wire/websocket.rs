//! RFC 6455 WebSocket over a blocking `TcpStream`: server handshake (plus a plain `GET /healthz`),
//! client handshake, framing with fragmentation, automatic pongs and the close handshake.
//! No extensions: permessage-deflate is never negotiated.

use std::collections::VecDeque;
use std::io::{ErrorKind, Read, Write};
use std::net::{Shutdown, SocketAddr, TcpStream, ToSocketAddrs};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use super::{base64, sha1, Limits, WireError};

const OP_CONT: u8 = 0x0;
const OP_TEXT: u8 = 0x1;
const OP_BINARY: u8 = 0x2;
const OP_CLOSE: u8 = 0x8;
const OP_PING: u8 = 0x9;
const OP_PONG: u8 = 0xA;

/// How long a failing or closing side waits for the peer's close/EOF before dropping the socket.
const CLOSE_LINGER: Duration = Duration::from_secs(2);

#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Message {
    Binary(Vec<u8>),
    Text(String),
    /// The peer's close frame (code, reason); the reply close has already been sent.
    Close(Option<(u16, String)>),
}

/// The HTTP request that opened a server-side socket.
#[derive(Debug, Clone)]
pub struct Request {
    pub method: String,
    pub path: String,
    pub headers: Vec<(String, String)>,
}

impl Request {
    /// First header with this name (case-insensitive).
    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers
            .iter()
            .find(|(k, _)| k.eq_ignore_ascii_case(name))
            .map(|(_, v)| v.as_str())
    }

    fn has_token(&self, name: &str, token: &str) -> bool {
        self.headers
            .iter()
            .filter(|(k, _)| k.eq_ignore_ascii_case(name))
            .flat_map(|(_, v)| v.split(','))
            .any(|t| t.trim().eq_ignore_ascii_case(token))
    }
}

// Returned once per connection, so the size difference does not matter.
#[allow(clippy::large_enum_variant)]
pub enum Accepted {
    Socket(WebSocket),
    /// A plain HTTP request was answered (`GET /healthz` 200, else 404/400) and the connection closed.
    Handled,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum State {
    Open,
    Closed,
}

pub struct WebSocket {
    stream: TcpStream,
    server: bool,
    limits: Limits,
    rbuf: Vec<u8>,
    rpos: usize,
    /// Opcode and bytes of a fragmented message in progress.
    partial: Option<(u8, Vec<u8>)>,
    close_sent: bool,
    state: State,
    peer_close: Option<(u16, String)>,
    request: Option<Request>,
    /// What `answer_pings_while` received while the caller was busy, handed out by `recv` first.
    stash: VecDeque<Result<Message, WireError>>,
}

// ---------------------------------------------------------------- randomness (masks, keys)

static RNG: AtomicU64 = AtomicU64::new(0);

/// splitmix64 over a counter seeded from the clock; masks need unpredictability only against
/// cache poisoning by intermediaries, not cryptographic strength.
fn rand_u64() -> u64 {
    let t = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0);
    let mut z = RNG.fetch_add(0x9E37_79B9_7F4A_7C15, Ordering::Relaxed)
        ^ t
        ^ u64::from(std::process::id()) << 32;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

// ---------------------------------------------------------------- HTTP head

/// Reads up to and including the blank line; returns (head text, bytes read past it).
fn read_head(stream: &mut TcpStream, max: usize) -> Result<(String, Vec<u8>), WireError> {
    let mut buf = Vec::with_capacity(1024);
    let mut chunk = [0u8; 2048];
    loop {
        let n = stream.read(&mut chunk)?;
        if n == 0 {
            return Err(WireError::Handshake(format!(
                "connection closed after {} byte(s) of HTTP head",
                buf.len()
            )));
        }
        let from = buf.len().saturating_sub(3);
        buf.extend_from_slice(&chunk[..n]);
        if let Some(i) = buf[from..].windows(4).position(|w| w == b"\r\n\r\n") {
            let end = from + i + 4;
            if end > max {
                return Err(WireError::TooLarge {
                    what: "HTTP head",
                    size: end as u64,
                    limit: max as u64,
                });
            }
            let rest = buf.split_off(end);
            let head = String::from_utf8(buf)
                .map_err(|_| WireError::Handshake("HTTP head is not UTF-8".into()))?;
            return Ok((head, rest));
        }
        if buf.len() > max {
            return Err(WireError::TooLarge {
                what: "HTTP head",
                size: buf.len() as u64,
                limit: max as u64,
            });
        }
    }
}

/// Splits a head into its start line and headers.
fn parse_head(head: &str) -> Result<(String, Vec<(String, String)>), WireError> {
    let mut lines = head.split("\r\n");
    let start = lines.next().unwrap_or("").to_string();
    let mut headers = Vec::new();
    for line in lines.filter(|l| !l.is_empty()) {
        let (k, v) = line
            .split_once(':')
            .ok_or_else(|| WireError::Handshake(format!("malformed header line {line:?}")))?;
        if k.is_empty() || k.contains(|c: char| c.is_ascii_whitespace()) {
            return Err(WireError::Handshake(format!(
                "malformed header name in {line:?}"
            )));
        }
        headers.push((k.to_string(), v.trim().to_string()));
    }
    Ok((start, headers))
}

fn respond(stream: &mut TcpStream, status: &str, extra: &str, body: &str) {
    let msg = format!(
        "HTTP/1.1 {status}\r\nContent-Type: text/plain; charset=utf-8\r\nContent-Length: {}\r\nConnection: close\r\n{extra}\r\n{body}",
        body.len()
    );
    // The peer may already be gone; nothing useful to do about a failed error reply.
    let _ = stream.write_all(msg.as_bytes());
    let _ = stream.flush();
    let _ = stream.shutdown(Shutdown::Write);
    linger(stream, 64 << 10);
}

/// Reads and drops what the peer still sends, until EOF, a short deadline or `max` bytes, so that
/// closing does not reset the connection before the peer has read our last bytes.
fn linger(stream: &mut TcpStream, max: usize) {
    let deadline = Instant::now() + CLOSE_LINGER;
    let mut buf = [0u8; 8192];
    let mut seen = 0usize;
    while seen < max {
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() || stream.set_read_timeout(Some(left)).is_err() {
            return;
        }
        match stream.read(&mut buf) {
            Ok(0) | Err(_) => return,
            Ok(n) => seen += n,
        }
    }
}

// ---------------------------------------------------------------- server side

/// Server handshake on an accepted connection. `GET /healthz` (no upgrade) is answered 200 `OK`.
pub fn accept(mut stream: TcpStream, limits: &Limits) -> Result<Accepted, WireError> {
    let prev_timeout = stream.read_timeout()?;
    stream.set_read_timeout(limits.handshake_timeout)?;
    let (head, rest) = match read_head(&mut stream, limits.max_header) {
        Ok(h) => h,
        Err(e @ WireError::TooLarge { .. }) => {
            respond(
                &mut stream,
                "431 Request Header Fields Too Large",
                "",
                "request head too large\n",
            );
            return Err(WireError::Handshake(e.to_string()));
        }
        Err(e) => return Err(e),
    };
    let (start, headers) = match parse_head(&head) {
        Ok(p) => p,
        Err(e) => {
            respond(&mut stream, "400 Bad Request", "", &format!("{e}\n"));
            return Err(e);
        }
    };
    let mut parts = start.split(' ');
    let (method, target, version) = match (parts.next(), parts.next(), parts.next(), parts.next()) {
        (Some(m), Some(t), Some(v), None) if v.starts_with("HTTP/") => {
            (m.to_string(), t.to_string(), v.to_string())
        }
        _ => {
            respond(
                &mut stream,
                "400 Bad Request",
                "",
                "malformed request line\n",
            );
            return Err(WireError::Handshake(format!(
                "malformed request line {start:?}"
            )));
        }
    };
    let req = Request {
        method,
        path: target,
        headers,
    };

    if !req.has_token("upgrade", "websocket") {
        let path = req.path.split('?').next().unwrap_or("");
        match (req.method.as_str(), path) {
            ("GET", "/healthz") => respond(&mut stream, "200 OK", "", "OK\n"),
            ("GET", _) => respond(
                &mut stream,
                "404 Not Found",
                "",
                "not found; this is a WebSocket server\n",
            ),
            _ => respond(
                &mut stream,
                "400 Bad Request",
                "",
                "expected a WebSocket upgrade or GET /healthz\n",
            ),
        }
        return Ok(Accepted::Handled);
    }

    let reject = |stream: &mut TcpStream, status: &str, extra: &str, why: String| {
        respond(stream, status, extra, &format!("{why}\n"));
        Err(WireError::Handshake(why))
    };
    if req.method != "GET" || version != "HTTP/1.1" {
        return reject(
            &mut stream,
            "400 Bad Request",
            "",
            format!(
                "upgrade needs GET over HTTP/1.1, got {} {version}",
                req.method
            ),
        );
    }
    if !req.has_token("connection", "upgrade") {
        return reject(
            &mut stream,
            "400 Bad Request",
            "",
            "upgrade request without `Connection: Upgrade`".into(),
        );
    }
    if req.header("sec-websocket-version").map(str::trim) != Some("13") {
        return reject(
            &mut stream,
            "426 Upgrade Required",
            "Sec-WebSocket-Version: 13\r\n",
            format!(
                "unsupported Sec-WebSocket-Version {:?}; expected 13",
                req.header("sec-websocket-version")
            ),
        );
    }
    let key = match req.header("sec-websocket-key") {
        Some(k) if base64::decode(k.trim()).map(|b| b.len()) == Some(16) => k.trim().to_string(),
        other => {
            return reject(
                &mut stream,
                "400 Bad Request",
                "",
                format!("bad Sec-WebSocket-Key {other:?}: must be base64 of 16 bytes"),
            )
        }
    };
    let reply = format!(
        "HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Accept: {}\r\n\r\n",
        sha1::websocket_accept(&key)
    );
    stream.write_all(reply.as_bytes())?;
    stream.set_read_timeout(prev_timeout)?;
    let _ = stream.set_nodelay(true);
    Ok(Accepted::Socket(WebSocket::new(
        stream,
        true,
        limits.clone(),
        rest,
        Some(req),
    )))
}

// ---------------------------------------------------------------- client side

/// Opens `ws://{addr}{path}`. `timeout` bounds the TCP connect and the handshake; afterwards reads
/// and writes block without a timeout until one is set.
pub fn connect(addr: &str, path: &str, timeout: Duration) -> Result<WebSocket, WireError> {
    connect_with_headers(addr, path, &[], timeout)
}

/// [`connect`] with extra request headers (e.g. `("Authorization", "Api-Key ...")`).
pub fn connect_with_headers(
    addr: &str,
    path: &str,
    headers: &[(&str, &str)],
    timeout: Duration,
) -> Result<WebSocket, WireError> {
    let addrs: Vec<SocketAddr> = addr
        .to_socket_addrs()
        .map_err(|e| WireError::Handshake(format!("cannot resolve {addr:?}: {e}")))?
        .collect();
    let mut last = None;
    let mut stream = None;
    for a in &addrs {
        match TcpStream::connect_timeout(a, timeout) {
            Ok(s) => {
                stream = Some(s);
                break;
            }
            Err(e) => last = Some(e),
        }
    }
    let mut stream = match (stream, last) {
        (Some(s), _) => s,
        (None, Some(e)) => {
            return Err(WireError::Handshake(format!(
                "cannot connect to {addr}: {e}"
            )))
        }
        (None, None) => {
            return Err(WireError::Handshake(format!(
                "{addr:?} resolved to no address"
            )))
        }
    };
    stream.set_read_timeout(Some(timeout))?;
    stream.set_write_timeout(Some(timeout))?;
    let _ = stream.set_nodelay(true);

    let key_bytes: Vec<u8> = rand_u64()
        .to_le_bytes()
        .into_iter()
        .chain(rand_u64().to_le_bytes())
        .collect();
    let key = base64::encode(&key_bytes);
    let path = if path.is_empty() { "/" } else { path };
    let mut req = format!(
        "GET {path} HTTP/1.1\r\nHost: {addr}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
    );
    for (k, v) in headers {
        if k.contains(['\r', '\n', ':']) || v.contains(['\r', '\n']) {
            return Err(WireError::Handshake(format!("invalid extra header {k:?}")));
        }
        req.push_str(&format!("{k}: {v}\r\n"));
    }
    req.push_str("\r\n");
    stream.write_all(req.as_bytes())?;

    let limits = Limits::default();
    let (head, rest) = read_head(&mut stream, limits.max_header)?;
    let (status, hdrs) = parse_head(&head)?;
    let resp = Request {
        method: String::new(),
        path: String::new(),
        headers: hdrs,
    };
    if status.split(' ').nth(1) != Some("101") {
        let body = String::from_utf8_lossy(&rest[..rest.len().min(300)]).into_owned();
        return Err(WireError::Handshake(format!(
            "ws://{addr}{path} answered {status:?} {}",
            body.trim()
        )));
    }
    if !resp.has_token("upgrade", "websocket") || !resp.has_token("connection", "upgrade") {
        return Err(WireError::Handshake(
            "101 reply without Upgrade: websocket / Connection: Upgrade".into(),
        ));
    }
    let want = sha1::websocket_accept(&key);
    if resp.header("sec-websocket-accept").map(str::trim) != Some(want.as_str()) {
        return Err(WireError::Handshake(format!(
            "Sec-WebSocket-Accept {:?} does not match the key (expected {want:?})",
            resp.header("sec-websocket-accept")
        )));
    }
    if let Some(ext) = resp.header("sec-websocket-extensions") {
        return Err(WireError::Handshake(format!(
            "server selected extensions {ext:?} that were not offered"
        )));
    }
    stream.set_read_timeout(None)?;
    stream.set_write_timeout(None)?;
    Ok(WebSocket::new(stream, false, limits, rest, None))
}

// ---------------------------------------------------------------- framing

struct Header {
    fin: bool,
    rsv: u8,
    opcode: u8,
    mask: Option<[u8; 4]>,
    len: u64,
    head_len: usize,
}

struct SetOnDrop<'a>(&'a AtomicBool);

impl Drop for SetOnDrop<'_> {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Release);
    }
}

fn valid_close_code(c: u16) -> bool {
    matches!(c, 1000..=1003 | 1007..=1014 | 3000..=4999)
}

impl WebSocket {
    fn new(
        stream: TcpStream,
        server: bool,
        limits: Limits,
        leftover: Vec<u8>,
        request: Option<Request>,
    ) -> WebSocket {
        WebSocket {
            stream,
            server,
            limits,
            rbuf: leftover,
            rpos: 0,
            partial: None,
            close_sent: false,
            state: State::Open,
            peer_close: None,
            request,
            stash: VecDeque::new(),
        }
    }

    /// The upgrade request (server side only): path, headers such as `Authorization`.
    pub fn request(&self) -> Option<&Request> {
        self.request.as_ref()
    }

    pub fn limits(&self) -> &Limits {
        &self.limits
    }

    /// Replaces the limits (e.g. a client expecting large replies raises `max_message`).
    pub fn set_limits(&mut self, limits: Limits) {
        self.limits = limits;
    }

    pub fn peer_addr(&self) -> std::io::Result<SocketAddr> {
        self.stream.peer_addr()
    }

    /// A timed-out `recv` leaves the connection usable: partial frames stay buffered.
    pub fn set_read_timeout(&self, t: Option<Duration>) -> std::io::Result<()> {
        self.stream.set_read_timeout(t)
    }

    /// A timed-out send closes the socket (a frame may be half written).
    pub fn set_write_timeout(&self, t: Option<Duration>) -> std::io::Result<()> {
        self.stream.set_write_timeout(t)
    }

    pub fn is_closed(&self) -> bool {
        self.state == State::Closed
    }

    fn buffered(&self) -> usize {
        self.rbuf.len() - self.rpos
    }

    /// Ensures at least `n` unread bytes are buffered.
    fn fill(&mut self, n: usize) -> Result<(), WireError> {
        if self.rpos > 0 && (self.rpos == self.rbuf.len() || self.rpos >= 1 << 20) {
            self.rbuf.drain(..self.rpos);
            self.rpos = 0;
        }
        if n > self.buffered() {
            self.rbuf.reserve(n - self.buffered());
        }
        while self.buffered() < n {
            let have = self.rbuf.len();
            // Bounded read window: zero-filling all of a large frame on every read would be quadratic.
            let want = (n - self.buffered()).clamp(64 << 10, 4 << 20);
            self.rbuf.resize(have + want, 0);
            let r = self.stream.read(&mut self.rbuf[have..]);
            let got = *r.as_ref().unwrap_or(&0);
            self.rbuf.truncate(have + got);
            match r {
                Ok(0) if self.buffered() == 0 && self.partial.is_none() => {
                    self.state = State::Closed;
                    return Err(WireError::Closed(None));
                }
                Ok(0) => {
                    self.state = State::Closed;
                    return Err(WireError::Io(std::io::Error::new(
                        ErrorKind::UnexpectedEof,
                        "connection closed mid-message",
                    )));
                }
                Ok(_) => {}
                Err(e) if e.kind() == ErrorKind::Interrupted => {}
                Err(e) => return Err(e.into()),
            }
        }
        Ok(())
    }

    fn parse_header(&mut self) -> Result<Header, WireError> {
        self.fill(2)?;
        let b0 = self.rbuf[self.rpos];
        let b1 = self.rbuf[self.rpos + 1];
        let masked = b1 & 0x80 != 0;
        let len7 = b1 & 0x7f;
        let ext = match len7 {
            126 => 2,
            127 => 8,
            _ => 0,
        };
        let head_len = 2 + ext + if masked { 4 } else { 0 };
        self.fill(head_len)?;
        let h = &self.rbuf[self.rpos..self.rpos + head_len];
        let len = match ext {
            2 => u64::from(u16::from_be_bytes([h[2], h[3]])),
            8 => u64::from_be_bytes(h[2..10].try_into().expect("8 bytes")),
            _ => u64::from(len7),
        };
        let mask = masked.then(|| {
            let m = &h[2 + ext..2 + ext + 4];
            [m[0], m[1], m[2], m[3]]
        });
        Ok(Header {
            fin: b0 & 0x80 != 0,
            rsv: b0 & 0x70,
            opcode: b0 & 0x0f,
            mask,
            len,
            head_len,
        })
    }

    /// Receives the next data or close message; answers pings on the way.
    pub fn recv(&mut self) -> Result<Message, WireError> {
        if let Some(r) = self.stash.pop_front() {
            return r;
        }
        self.recv_frames()
    }

    /// Runs `work` on this thread while a helper thread keeps reading: pings get pongs, and any
    /// message (or error) that arrives is kept for the next `recv`. Python `websockets` peers ping
    /// every 20 s and drop the connection after 20 s more without a pong, so a handler that may
    /// compute longer than that (CPU inference) should wrap the computation in this.
    pub fn answer_pings_while<R>(&mut self, work: impl FnOnce() -> R) -> R {
        if self.state == State::Closed {
            return work();
        }
        let prev = self.stream.read_timeout().ok().flatten();
        let done = AtomicBool::new(false);
        let r = std::thread::scope(|sc| {
            let me = &mut *self;
            let done = &done;
            sc.spawn(move || {
                let _ = me.stream.set_read_timeout(Some(Duration::from_millis(50)));
                while !done.load(Ordering::Acquire) && me.state == State::Open {
                    if me.stash.len() >= 16 {
                        // A peer flooding a request/reply protocol; stop buffering.
                        std::thread::sleep(Duration::from_millis(10));
                        continue;
                    }
                    match me.recv_frames() {
                        Err(e) if e.is_timeout() => {}
                        r => me.stash.push_back(r),
                    }
                }
            });
            // Set on unwind too, so a panicking `work` does not leave the helper looping.
            let _stop = SetOnDrop(done);
            work()
        });
        let _ = self.stream.set_read_timeout(prev);
        r
    }

    fn recv_frames(&mut self) -> Result<Message, WireError> {
        if self.state == State::Closed {
            return Err(WireError::Closed(self.peer_close.clone()));
        }
        loop {
            let h = self.parse_header()?;
            if h.rsv != 0 {
                let e = WireError::Protocol(format!(
                    "reserved bits {:#x} set but no extension was negotiated",
                    h.rsv
                ));
                return Err(self.fail(1002, "reserved bits set", e));
            }
            if h.len >> 63 != 0 {
                return Err(self.fail(
                    1002,
                    "bad frame length",
                    WireError::Protocol("64-bit length with the top bit set".into()),
                ));
            }
            match (self.server, h.mask.is_some()) {
                (true, false) => {
                    return Err(self.fail(
                        1002,
                        "client frames must be masked",
                        WireError::Protocol("unmasked frame from a client".into()),
                    ))
                }
                (false, true) => {
                    return Err(self.fail(
                        1002,
                        "server frames must not be masked",
                        WireError::Protocol("masked frame from a server".into()),
                    ))
                }
                _ => {}
            }
            let control = h.opcode & 0x08 != 0;
            if control && (!h.fin || h.len > 125) {
                return Err(self.fail(
                    1002,
                    "bad control frame",
                    WireError::Protocol(format!(
                        "control frame opcode {} fragmented or over 125 bytes",
                        h.opcode
                    )),
                ));
            }
            match h.opcode {
                OP_CONT if self.partial.is_none() => {
                    return Err(self.fail(
                        1002,
                        "unexpected continuation",
                        WireError::Protocol(
                            "continuation frame with no message in progress".into(),
                        ),
                    ))
                }
                OP_TEXT | OP_BINARY if self.partial.is_some() => {
                    return Err(self.fail(
                        1002,
                        "expected continuation",
                        WireError::Protocol("new data frame inside a fragmented message".into()),
                    ))
                }
                OP_CONT | OP_TEXT | OP_BINARY | OP_CLOSE | OP_PING | OP_PONG => {}
                op => {
                    return Err(self.fail(
                        1002,
                        "unknown opcode",
                        WireError::Protocol(format!("unknown opcode {op:#x}")),
                    ))
                }
            }
            if !control {
                let so_far = self.partial.as_ref().map_or(0, |(_, b)| b.len() as u64);
                let size = so_far.saturating_add(h.len);
                let limit = self.limits.max_message as u64;
                if size > limit {
                    let reason = format!("message of {size} bytes exceeds {limit}");
                    return Err(self.fail(1009, &reason, WireError::MessageTooBig { size, limit }));
                }
            }
            let total = h.head_len + h.len as usize;
            self.fill(total)?;
            let start = self.rpos + h.head_len;
            let mut payload = self.rbuf[start..start + h.len as usize].to_vec();
            self.rpos += total;
            if let Some(m) = h.mask {
                for (i, b) in payload.iter_mut().enumerate() {
                    *b ^= m[i & 3];
                }
            }
            match h.opcode {
                OP_PING => {
                    if !self.close_sent {
                        self.send_frame(OP_PONG, &payload)?;
                    }
                }
                OP_PONG => {}
                OP_CLOSE => return self.on_close(&payload),
                op => {
                    let (op, mut data) = match self.partial.take() {
                        Some((first, mut acc)) => {
                            acc.extend_from_slice(&payload);
                            (first, acc)
                        }
                        None => (op, payload),
                    };
                    if !h.fin {
                        self.partial = Some((op, data));
                        continue;
                    }
                    if op == OP_BINARY {
                        return Ok(Message::Binary(data));
                    }
                    return match String::from_utf8(std::mem::take(&mut data)) {
                        Ok(s) => Ok(Message::Text(s)),
                        Err(_) => Err(self.fail(
                            1007,
                            "invalid UTF-8 in text message",
                            WireError::InvalidUtf8,
                        )),
                    };
                }
            }
        }
    }

    fn on_close(&mut self, payload: &[u8]) -> Result<Message, WireError> {
        let close = match payload.len() {
            0 => None,
            1 => {
                return Err(self.fail(
                    1002,
                    "bad close frame",
                    WireError::Protocol("close frame with a 1-byte payload".into()),
                ))
            }
            _ => {
                let code = u16::from_be_bytes([payload[0], payload[1]]);
                if !valid_close_code(code) {
                    return Err(self.fail(
                        1002,
                        "bad close code",
                        WireError::Protocol(format!("invalid close code {code}")),
                    ));
                }
                match std::str::from_utf8(&payload[2..]) {
                    Ok(r) => Some((code, r.to_string())),
                    Err(_) => {
                        return Err(self.fail(
                            1007,
                            "invalid UTF-8 in close reason",
                            WireError::InvalidUtf8,
                        ))
                    }
                }
            }
        };
        if !self.close_sent {
            let echo = close
                .as_ref()
                .map(|(c, _)| c.to_be_bytes().to_vec())
                .unwrap_or_default();
            let _ = self.send_frame(OP_CLOSE, &echo);
            self.close_sent = true;
        }
        // Nothing more will be sent either way; the EOF lets a lingering peer finish at once.
        let _ = self.stream.shutdown(Shutdown::Write);
        self.state = State::Closed;
        self.peer_close = close.clone();
        Ok(Message::Close(close))
    }

    /// Sends a close with `code`, shuts down, lingers briefly, and returns `err`.
    fn fail(&mut self, code: u16, reason: &str, err: WireError) -> WireError {
        if !self.close_sent && self.state == State::Open {
            let _ = self.send_close_frame(code, reason);
        }
        self.state = State::Closed;
        let _ = self.stream.shutdown(Shutdown::Write);
        let max = self.limits.max_message.saturating_mul(2).max(1 << 20);
        linger(&mut self.stream, max);
        err
    }

    fn send_close_frame(&mut self, code: u16, reason: &str) -> Result<(), WireError> {
        let mut r = reason;
        while r.len() > 123 {
            let mut cut = 123;
            while !r.is_char_boundary(cut) {
                cut -= 1;
            }
            r = &r[..cut];
        }
        let mut p = code.to_be_bytes().to_vec();
        p.extend_from_slice(r.as_bytes());
        self.close_sent = true;
        self.send_frame(OP_CLOSE, &p)
    }

    fn send_frame(&mut self, opcode: u8, payload: &[u8]) -> Result<(), WireError> {
        let n = payload.len();
        let mut f = Vec::with_capacity(n + 14);
        f.push(0x80 | opcode);
        let mbit = if self.server { 0 } else { 0x80 };
        if n < 126 {
            f.push(mbit | n as u8);
        } else if n <= 0xffff {
            f.push(mbit | 126);
            f.extend_from_slice(&(n as u16).to_be_bytes());
        } else {
            f.push(mbit | 127);
            f.extend_from_slice(&(n as u64).to_be_bytes());
        }
        if self.server {
            f.extend_from_slice(payload);
        } else {
            let m = (rand_u64() as u32).to_ne_bytes();
            f.extend_from_slice(&m);
            f.extend(payload.iter().enumerate().map(|(i, b)| b ^ m[i & 3]));
        }
        if let Err(e) = self.stream.write_all(&f) {
            self.state = State::Closed;
            return Err(e.into());
        }
        Ok(())
    }

    fn check_open(&self) -> Result<(), WireError> {
        if self.state == State::Closed || self.close_sent {
            return Err(WireError::Closed(self.peer_close.clone()));
        }
        Ok(())
    }

    pub fn send_binary(&mut self, data: &[u8]) -> Result<(), WireError> {
        self.check_open()?;
        self.send_frame(OP_BINARY, data)
    }

    pub fn send_text(&mut self, text: &str) -> Result<(), WireError> {
        self.check_open()?;
        self.send_frame(OP_TEXT, text.as_bytes())
    }

    pub fn send_ping(&mut self, payload: &[u8]) -> Result<(), WireError> {
        self.check_open()?;
        if payload.len() > 125 {
            return Err(WireError::Protocol("ping payload over 125 bytes".into()));
        }
        self.send_frame(OP_PING, payload)
    }

    /// Starts the close handshake and waits briefly for the peer's close (data still arriving is
    /// dropped). Closing an already closed socket is a no-op.
    pub fn close(&mut self, code: u16, reason: &str) -> Result<(), WireError> {
        if self.state == State::Closed {
            return Ok(());
        }
        if !valid_close_code(code) {
            return Err(WireError::Protocol(format!(
                "close code {code} may not be sent"
            )));
        }
        self.send_close_frame(code, reason)?;
        let prev = self.stream.read_timeout().ok().flatten();
        let deadline = Instant::now() + CLOSE_LINGER;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() || self.stream.set_read_timeout(Some(left)).is_err() {
                break;
            }
            match self.recv() {
                Ok(Message::Close(_)) | Err(_) => break,
                Ok(_) => {}
            }
        }
        let _ = self.stream.set_read_timeout(prev);
        self.state = State::Closed;
        let _ = self.stream.shutdown(Shutdown::Both);
        Ok(())
    }
}
