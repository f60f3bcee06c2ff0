//! WebSocket over a blocking `TcpStream`, on tungstenite. What this layer adds for openpi peers:
//! a plain-HTTP front on the same port (`GET /healthz`, clear 4xx replies, a bounded head read
//! under a timeout, so the caller can also refuse before any handshake), close codes for what
//! tungstenite rejects (1002 protocol, 1007 UTF-8, 1009 size), and a reader that keeps answering
//! pings while the caller computes. No extensions: permessage-deflate is never negotiated.

use std::collections::VecDeque;
use std::io::{Read, Write};
use std::net::{Shutdown, SocketAddr, TcpStream, ToSocketAddrs};
use std::os::fd::{AsRawFd, RawFd};
use std::os::unix::net::UnixStream;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use tungstenite::client::IntoClientRequest;
use tungstenite::error::{CapacityError, Error as TError, ProtocolError};
use tungstenite::handshake::server as hs;
use tungstenite::handshake::HandshakeError;
use tungstenite::http;
use tungstenite::protocol::frame::coding::CloseCode;
use tungstenite::protocol::{CloseFrame, Role, WebSocketConfig};
use tungstenite::Message as TMessage;

use super::{Limits, WireError};

/// How long a failing or closing side waits for the peer's close/EOF before dropping the socket.
const CLOSE_LINGER: Duration = Duration::from_secs(2);

/// Messages kept while the caller is busy; a request/reply peer never has more than a few in
/// flight, so more than this is a flood and reading pauses.
const STASH_MAX: usize = 16;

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

pub struct WebSocket {
    ws: tungstenite::WebSocket<TcpStream>,
    limits: Limits,
    request: Option<Request>,
    /// Set once nothing more can be sent or received (close handshake done, failure, EOF).
    closed: bool,
    peer_close: Option<(u16, String)>,
    /// What the ping-answering reader received while the caller was busy; `recv` hands it out first.
    stash: VecDeque<Result<Message, WireError>>,
}

fn config(limits: &Limits) -> WebSocketConfig {
    // A single frame can never be larger than the message it belongs to.
    WebSocketConfig::default()
        .max_message_size(Some(limits.max_message))
        .max_frame_size(Some(limits.max_message))
}

// ---------------------------------------------------------------- HTTP head

/// Reads up to and including the blank line; returns (head bytes, bytes read past it).
fn read_head(stream: &mut TcpStream, max: usize) -> Result<(Vec<u8>, Vec<u8>), WireError> {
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
            return Ok((buf, rest));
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

/// A parsed request head: ours for the caller, http's for tungstenite's upgrade checks.
struct Head {
    req: Request,
    http: Result<http::Request<()>, String>,
}

/// Reads and parses the request head under the handshake timeout; malformed heads are answered
/// (400/431) here.
fn read_request(stream: &mut TcpStream, limits: &Limits) -> Result<(Head, Vec<u8>), WireError> {
    stream.set_read_timeout(limits.handshake_timeout)?;
    stream.set_write_timeout(limits.handshake_timeout)?;
    let (head, rest) = match read_head(stream, limits.max_header) {
        Ok(h) => h,
        Err(e @ WireError::TooLarge { .. }) => {
            respond(
                stream,
                "431 Request Header Fields Too Large",
                "",
                "request head too large\n",
            );
            return Err(WireError::Handshake(e.to_string()));
        }
        Err(e) => return Err(e),
    };
    let mut slots = [httparse::EMPTY_HEADER; 64];
    let mut p = httparse::Request::new(&mut slots);
    let why = match p.parse(&head) {
        Ok(httparse::Status::Complete(_)) => None,
        Ok(httparse::Status::Partial) => Some("incomplete request head".to_string()),
        Err(httparse::Error::TooManyHeaders) => {
            respond(
                stream,
                "431 Request Header Fields Too Large",
                "",
                "too many request headers\n",
            );
            return Err(WireError::Handshake("more than 64 request headers".into()));
        }
        Err(e) => Some(format!("malformed request head: {e}")),
    };
    if let Some(why) = why {
        respond(stream, "400 Bad Request", "", &format!("{why}\n"));
        return Err(WireError::Handshake(why));
    }
    let (method, path) = (p.method.unwrap_or(""), p.path.unwrap_or(""));
    let req = Request {
        method: method.to_string(),
        path: path.to_string(),
        headers: p
            .headers
            .iter()
            .map(|h| {
                (
                    h.name.to_string(),
                    String::from_utf8_lossy(h.value).trim().to_string(),
                )
            })
            .collect(),
    };
    let version = match p.version {
        Some(1) => http::Version::HTTP_11,
        _ => http::Version::HTTP_10,
    };
    let http = p
        .headers
        .iter()
        .fold(
            http::Request::builder()
                .method(method)
                .uri(path)
                .version(version),
            |b, h| b.header(h.name, h.value),
        )
        .body(())
        .map_err(|e| format!("malformed request: {e}"));
    Ok((Head { req, http }, rest))
}

/// Answers a request that is not a WebSocket upgrade.
fn plain_http(stream: &mut TcpStream, req: &Request) {
    let path = req.path.split('?').next().unwrap_or("");
    match (req.method.as_str(), path) {
        ("GET", "/healthz") => respond(stream, "200 OK", "", "OK\n"),
        ("GET", _) => respond(
            stream,
            "404 Not Found",
            "",
            "not found; this is a WebSocket server\n",
        ),
        _ => respond(
            stream,
            "400 Bad Request",
            "",
            "expected a WebSocket upgrade or GET /healthz\n",
        ),
    }
}

// ---------------------------------------------------------------- server side

/// Server handshake on an accepted connection. `GET /healthz` (no upgrade) is answered 200 `OK`.
/// The head is read under `limits.handshake_timeout`, so a silent peer cannot hold the thread.
pub fn accept(mut stream: TcpStream, limits: &Limits) -> Result<Accepted, WireError> {
    let prev = (stream.read_timeout()?, stream.write_timeout()?);
    let (head, rest) = read_request(&mut stream, limits)?;
    if !head.req.has_token("upgrade", "websocket") {
        plain_http(&mut stream, &head.req);
        return Ok(Accepted::Handled);
    }
    let refused = |stream: &mut TcpStream, status: &str, extra: &str, why: String| {
        let why = format!("websocket upgrade refused: {why}");
        respond(stream, status, extra, &format!("{why}\n"));
        Err(WireError::Handshake(why))
    };
    let http_req = match head.http {
        Ok(r) => r,
        Err(why) => return refused(&mut stream, "400 Bad Request", "", why),
    };
    let resp = match hs::create_response(&http_req) {
        Ok(r) => r,
        // A version mismatch gets 426 with the one we speak (RFC 6455 4.4).
        Err(e @ TError::Protocol(ProtocolError::MissingSecWebSocketVersionHeader)) => {
            return refused(
                &mut stream,
                "426 Upgrade Required",
                "Sec-WebSocket-Version: 13\r\n",
                e.to_string(),
            )
        }
        Err(e) => return refused(&mut stream, "400 Bad Request", "", e.to_string()),
    };
    // Written out rather than with `hs::write_response`, which sends http's lower-case names:
    // legal, but this keeps the canonical spelling that naive clients compare byte for byte.
    let accept_key = resp
        .headers()
        .get("sec-websocket-accept")
        .and_then(|v| v.to_str().ok())
        .unwrap_or_default();
    let out = format!(
        "HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Accept: {accept_key}\r\n\r\n"
    );
    stream.write_all(out.as_bytes())?;
    stream.set_read_timeout(prev.0)?;
    stream.set_write_timeout(prev.1)?;
    let _ = stream.set_nodelay(true);
    let ws = tungstenite::WebSocket::from_partially_read(
        stream,
        rest,
        Role::Server,
        Some(config(limits)),
    );
    Ok(Accepted::Socket(WebSocket::new(
        ws,
        limits.clone(),
        Some(head.req),
    )))
}

/// Turns a connection away before any handshake: reads its head under the handshake timeout,
/// answers `GET /healthz` 200 (the server is up, only full) and anything else 503 with `why`.
pub fn refuse(mut stream: TcpStream, limits: &Limits, why: &str) -> Result<(), WireError> {
    let (head, _) = read_request(&mut stream, limits)?;
    let path = head.req.path.split('?').next().unwrap_or("");
    if head.req.method == "GET" && path == "/healthz" && !head.req.has_token("upgrade", "websocket")
    {
        respond(&mut stream, "200 OK", "", "OK\n");
    } else {
        respond(
            &mut stream,
            "503 Service Unavailable",
            "Retry-After: 1\r\n",
            &format!("{why}\n"),
        );
    }
    Ok(())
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
    let stream = match (stream, last) {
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

    let path = if path.is_empty() { "/" } else { path };
    let url = format!("ws://{addr}{path}");
    let mut req = url
        .as_str()
        .into_client_request()
        .map_err(|e| WireError::Handshake(format!("bad address {url:?}: {e}")))?;
    for (k, v) in headers {
        let name = http::HeaderName::from_bytes(k.as_bytes())
            .map_err(|_| WireError::Handshake(format!("invalid extra header name {k:?}")))?;
        let value = http::HeaderValue::from_str(v)
            .map_err(|_| WireError::Handshake(format!("invalid value for extra header {k:?}")))?;
        req.headers_mut().append(name, value);
    }
    let limits = Limits::default();
    // The key and, later, every frame mask come from tungstenite's `rand` (an OS-seeded CSPRNG).
    let (ws, resp) = tungstenite::client::client_with_config(req, stream, Some(config(&limits)))
        .map_err(|e| match e {
            HandshakeError::Interrupted(_) => {
                WireError::Handshake(format!("{url}: no handshake reply within {timeout:?}"))
            }
            HandshakeError::Failure(TError::Http(r)) => {
                let body = r.body().as_deref().unwrap_or_default();
                let body = String::from_utf8_lossy(&body[..body.len().min(300)]).into_owned();
                WireError::Handshake(format!("{url} answered {} {}", r.status(), body.trim()))
            }
            HandshakeError::Failure(TError::Protocol(
                ProtocolError::SecWebSocketAcceptKeyMismatch,
            )) => WireError::Handshake(format!(
                "{url}: Sec-WebSocket-Accept does not match the key we sent"
            )),
            HandshakeError::Failure(TError::Io(e)) => WireError::Handshake(format!("{url}: {e}")),
            HandshakeError::Failure(e) => WireError::Handshake(format!("{url}: {e}")),
        })?;
    if let Some(ext) = resp.headers().get("sec-websocket-extensions") {
        return Err(WireError::Handshake(format!(
            "server selected extensions {ext:?} that were not offered"
        )));
    }
    ws.get_ref().set_read_timeout(None)?;
    ws.get_ref().set_write_timeout(None)?;
    Ok(WebSocket::new(ws, limits, None))
}

// ---------------------------------------------------------------- the socket

fn valid_close_code(c: u16) -> bool {
    matches!(c, 1000..=1003 | 1007..=1014 | 3000..=4999)
}

/// A close reason fits a control frame (125 bytes) after the 2-byte code.
fn clip(reason: &str) -> &str {
    let mut cut = reason.len().min(123);
    while !reason.is_char_boundary(cut) {
        cut -= 1;
    }
    &reason[..cut]
}

/// Blocks until one of `fds` is readable, or `timeout_ms` passes (errors count as a wake-up).
fn wait_readable(fds: &[RawFd], timeout_ms: i32) {
    let mut p: Vec<libc::pollfd> = fds
        .iter()
        .map(|&fd| libc::pollfd {
            fd,
            events: libc::POLLIN,
            revents: 0,
        })
        .collect();
    // SAFETY: `p` is a live, exclusively borrowed array of `p.len()` pollfd structs for the whole
    // call, and poll only writes their `revents` fields.
    unsafe {
        libc::poll(p.as_mut_ptr(), p.len() as libc::nfds_t, timeout_ms);
    }
}

struct WakeOnDrop<'a> {
    stop: &'a AtomicBool,
    tx: &'a UnixStream,
}

// On unwind too, so a panicking `work` does not leave the reader waiting for its safety timeout.
impl Drop for WakeOnDrop<'_> {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Release);
        let _ = (&*self.tx).write_all(&[1]);
    }
}

impl WebSocket {
    fn new(
        ws: tungstenite::WebSocket<TcpStream>,
        limits: Limits,
        request: Option<Request>,
    ) -> WebSocket {
        WebSocket {
            ws,
            limits,
            request,
            closed: false,
            peer_close: None,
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
        let l = limits.max_message;
        self.ws.set_config(|c| {
            c.max_message_size = Some(l);
            c.max_frame_size = Some(l);
        });
        self.limits = limits;
    }

    pub fn peer_addr(&self) -> std::io::Result<SocketAddr> {
        self.ws.get_ref().peer_addr()
    }

    /// A timed-out `recv` leaves the connection usable: partial frames stay buffered.
    pub fn set_read_timeout(&self, t: Option<Duration>) -> std::io::Result<()> {
        self.ws.get_ref().set_read_timeout(t)
    }

    /// A timed-out send closes the socket (a frame may be half written).
    pub fn set_write_timeout(&self, t: Option<Duration>) -> std::io::Result<()> {
        self.ws.get_ref().set_write_timeout(t)
    }

    pub fn is_closed(&self) -> bool {
        self.closed
    }

    /// Receives the next data or close message; answers pings on the way.
    pub fn recv(&mut self) -> Result<Message, WireError> {
        if let Some(r) = self.stash.pop_front() {
            return r;
        }
        self.read_message()
    }

    fn read_message(&mut self) -> Result<Message, WireError> {
        if self.closed {
            return Err(WireError::Closed(self.peer_close.clone()));
        }
        loop {
            // Each `read` first flushes the pong tungstenite queued for the last ping.
            match self.ws.read() {
                Ok(TMessage::Binary(b)) => return Ok(Message::Binary(b.into())),
                Ok(TMessage::Text(t)) => return Ok(Message::Text(t.as_str().to_owned())),
                Ok(TMessage::Ping(_) | TMessage::Pong(_) | TMessage::Frame(_)) => {}
                Ok(TMessage::Close(c)) => {
                    // Sends the close reply tungstenite queued; the server side reports the
                    // finished handshake as an error, which is no failure here.
                    let _ = self.ws.flush();
                    let close = c.map(|f| (u16::from(f.code), f.reason.as_str().to_owned()));
                    self.closed = true;
                    self.peer_close = close.clone();
                    // Nothing more will be sent either way; the EOF lets a lingering peer finish.
                    let _ = self.ws.get_ref().shutdown(Shutdown::Write);
                    return Ok(Message::Close(close));
                }
                // A blocking socket call under a timeout fails with EINTR when the process is
                // stopped and continued (Ctrl-Z, a debugger, SIGSTOP; signal(7)) or a handler
                // runs: nothing was read, the partial frame stays buffered, so read again.
                Err(TError::Io(e)) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => return Err(self.read_error(e)),
            }
        }
    }

    fn read_error(&mut self, e: TError) -> WireError {
        match e {
            TError::Io(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                WireError::Io(e)
            }
            TError::Io(e) => {
                self.closed = true;
                WireError::Io(e)
            }
            TError::ConnectionClosed
            | TError::AlreadyClosed
            | TError::Protocol(ProtocolError::ResetWithoutClosingHandshake) => {
                self.closed = true;
                WireError::Closed(self.peer_close.clone())
            }
            TError::Capacity(CapacityError::MessageTooLong { size, max_size }) => {
                let reason = format!("message of {size} bytes exceeds {max_size}");
                self.fail(
                    1009,
                    &reason,
                    WireError::MessageTooBig {
                        size: size as u64,
                        limit: max_size as u64,
                    },
                )
            }
            TError::Utf8(_) => self.fail(
                1007,
                "invalid UTF-8 in text message",
                WireError::InvalidUtf8,
            ),
            TError::Protocol(p) => {
                let msg = p.to_string();
                self.fail(1002, &msg, WireError::Protocol(msg.clone()))
            }
            other => {
                let msg = other.to_string();
                self.fail(1002, &msg, WireError::Protocol(msg.clone()))
            }
        }
    }

    /// Sends a close with `code`, shuts down, lingers briefly, and returns `err`.
    fn fail(&mut self, code: u16, reason: &str, err: WireError) -> WireError {
        // The ping reader may have the socket non-blocking; the close and the linger must block.
        let _ = self.ws.get_ref().set_nonblocking(false);
        if !self.closed && self.ws.can_write() {
            let _ = self.ws.close(Some(CloseFrame {
                code: CloseCode::from(code),
                reason: clip(reason).into(),
            }));
        }
        self.closed = true;
        let s = self.ws.get_mut();
        let _ = s.shutdown(Shutdown::Write);
        let max = self.limits.max_message.saturating_mul(2).max(1 << 20);
        linger(s, max);
        err
    }

    fn check_open(&self) -> Result<(), WireError> {
        if self.closed || !self.ws.can_write() {
            return Err(WireError::Closed(self.peer_close.clone()));
        }
        Ok(())
    }

    fn write(&mut self, m: TMessage) -> Result<(), WireError> {
        self.check_open()?;
        let mut r = self.ws.send(m);
        // Interrupted as in `read_message`: the frame is in tungstenite's buffer; write it on.
        while matches!(&r, Err(TError::Io(e)) if e.kind() == std::io::ErrorKind::Interrupted) {
            r = self.ws.flush();
        }
        r.map_err(|e| {
            self.closed = true;
            match e {
                TError::Io(e) => WireError::Io(e),
                TError::ConnectionClosed | TError::AlreadyClosed => {
                    WireError::Closed(self.peer_close.clone())
                }
                other => WireError::Protocol(other.to_string()),
            }
        })
    }

    pub fn send_binary(&mut self, data: &[u8]) -> Result<(), WireError> {
        self.write(TMessage::Binary(data.to_vec().into()))
    }

    pub fn send_text(&mut self, text: &str) -> Result<(), WireError> {
        self.write(TMessage::Text(text.into()))
    }

    pub fn send_ping(&mut self, payload: &[u8]) -> Result<(), WireError> {
        if payload.len() > 125 {
            return Err(WireError::Protocol("ping payload over 125 bytes".into()));
        }
        self.write(TMessage::Ping(payload.to_vec().into()))
    }

    /// Starts the close handshake and waits briefly for the peer's close (data still arriving is
    /// dropped). Closing an already closed socket is a no-op.
    pub fn close(&mut self, code: u16, reason: &str) -> Result<(), WireError> {
        if self.closed {
            return Ok(());
        }
        if !valid_close_code(code) {
            return Err(WireError::Protocol(format!(
                "close code {code} may not be sent"
            )));
        }
        let sent = self.ws.close(Some(CloseFrame {
            code: CloseCode::from(code),
            reason: clip(reason).into(),
        }));
        if let Err(e) = sent {
            self.closed = true;
            let _ = self.ws.get_ref().shutdown(Shutdown::Both);
            return Err(match e {
                TError::Io(e) => WireError::Io(e),
                other => WireError::Protocol(other.to_string()),
            });
        }
        let prev = self.ws.get_ref().read_timeout().ok().flatten();
        let deadline = Instant::now() + CLOSE_LINGER;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() || self.ws.get_ref().set_read_timeout(Some(left)).is_err() {
                break;
            }
            match self.read_message() {
                Ok(Message::Close(_)) | Err(_) => break,
                Ok(_) => {}
            }
        }
        let _ = self.ws.get_ref().set_read_timeout(prev);
        self.closed = true;
        let _ = self.ws.get_ref().shutdown(Shutdown::Both);
        Ok(())
    }

    /// Reads until `stop` is set, so pings get their pongs; messages and errors go to the stash.
    /// The socket is non-blocking meanwhile and the wait is a poll on it and on `wake`, so the
    /// caller gets the socket back the moment it signals, not after a read timeout.
    fn pump(&mut self, wake: &UnixStream, stop: &AtomicBool) {
        if self.ws.get_ref().set_nonblocking(true).is_err() {
            return;
        }
        let fds = [self.ws.get_ref().as_raw_fd(), wake.as_raw_fd()];
        while !stop.load(Ordering::Acquire) && !self.closed {
            if self.stash.len() >= STASH_MAX {
                // A peer flooding a request/reply protocol: stop reading until the caller is back.
                wait_readable(&fds[1..], 1000);
                continue;
            }
            match self.read_message() {
                Err(e) if e.is_timeout() => wait_readable(&fds, 1000),
                r => self.stash.push_back(r),
            }
        }
        let _ = self.ws.get_ref().set_nonblocking(false);
    }

    /// Runs `work` on this thread while a helper thread keeps reading: pings get pongs, and any
    /// message (or error) that arrives is kept for the next `recv`. Python `websockets` peers ping
    /// every 20 s and drop the connection after 20 s more without a pong, so a handler that may
    /// compute longer than that (CPU inference) should wrap the computation in this.
    pub fn answer_pings_while<R>(&mut self, work: impl FnOnce() -> R) -> R {
        if self.closed {
            return work();
        }
        let Ok((rx, tx)) = UnixStream::pair() else {
            // Out of descriptors: the work still runs, only without pongs meanwhile.
            return work();
        };
        let stop = AtomicBool::new(false);
        std::thread::scope(|sc| {
            let me = &mut *self;
            let (stop, rx) = (&stop, &rx);
            sc.spawn(move || me.pump(rx, stop));
            let _wake = WakeOnDrop { stop, tx: &tx };
            work()
        })
    }

    /// Hands the socket to a thread that answers pings until [`Keepalive::resume`] takes it back:
    /// for a client that computes between request/reply exchanges (a policy step between env
    /// steps) without wrapping every computation in [`WebSocket::answer_pings_while`].
    pub fn keepalive(self) -> Keepalive {
        if self.closed {
            return Keepalive {
                stop: Arc::new(AtomicBool::new(false)),
                wake: None,
                state: KeepaliveState::Idle(Box::new(self)),
            };
        }
        let (rx, tx) = match UnixStream::pair() {
            Ok(p) => p,
            Err(_) => {
                return Keepalive {
                    stop: Arc::new(AtomicBool::new(false)),
                    wake: None,
                    state: KeepaliveState::Idle(Box::new(self)),
                }
            }
        };
        let stop = Arc::new(AtomicBool::new(false));
        let s2 = stop.clone();
        let mut ws = self;
        let spawned = std::thread::Builder::new()
            .name("ws-keepalive".into())
            .spawn(move || {
                ws.pump(&rx, &s2);
                ws
            });
        Keepalive {
            stop,
            wake: Some(tx),
            state: match spawned {
                Ok(h) => KeepaliveState::Thread(h),
                Err(e) => KeepaliveState::Lost(e.to_string()),
            },
        }
    }
}

enum KeepaliveState {
    Thread(JoinHandle<WebSocket>),
    /// Already closed, or no wake-up pipe: nothing to answer, or no way to answer it.
    Idle(Box<WebSocket>),
    /// The thread could not be started; the socket went down with its closure.
    Lost(String),
    Taken,
}

/// A [`WebSocket`] parked in a ping-answering thread; see [`WebSocket::keepalive`].
pub struct Keepalive {
    stop: Arc<AtomicBool>,
    wake: Option<UnixStream>,
    state: KeepaliveState,
}

impl Keepalive {
    /// Stops the thread and returns the socket; what arrived meanwhile comes first from `recv`.
    pub fn resume(mut self) -> Result<WebSocket, WireError> {
        self.take()
    }

    fn take(&mut self) -> Result<WebSocket, WireError> {
        self.stop.store(true, Ordering::Release);
        if let Some(w) = &self.wake {
            let _ = (&*w).write_all(&[1]);
        }
        match std::mem::replace(&mut self.state, KeepaliveState::Taken) {
            KeepaliveState::Thread(h) => h
                .join()
                .map_err(|_| WireError::Protocol("the keepalive thread panicked".into())),
            KeepaliveState::Idle(ws) => Ok(*ws),
            KeepaliveState::Lost(e) => Err(WireError::Io(std::io::Error::other(format!(
                "cannot start the keepalive thread: {e}"
            )))),
            KeepaliveState::Taken => Err(WireError::Closed(None)),
        }
    }
}

impl Drop for Keepalive {
    fn drop(&mut self) {
        if !matches!(self.state, KeepaliveState::Taken) {
            let _ = self.take();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::net::TcpListener;

    extern "C" fn ignore(_: libc::c_int) {}

    /// A read blocked under a timeout returns EINTR when a handler installed without
    /// SA_RESTART runs (as after a stop and continue): `recv` reads on and gets the message.
    #[test]
    fn recv_reads_on_after_an_interrupted_read() {
        // SAFETY: a handler that does nothing, for SIGUSR1, which nothing else here uses.
        unsafe {
            let mut sa: libc::sigaction = std::mem::zeroed();
            sa.sa_sigaction = ignore as extern "C" fn(libc::c_int) as usize;
            libc::sigemptyset(&mut sa.sa_mask);
            assert_eq!(libc::sigaction(libc::SIGUSR1, &sa, std::ptr::null_mut()), 0);
        }
        let l = TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = l.local_addr().unwrap().to_string();
        let (go, wait) = std::sync::mpsc::channel::<()>();
        let server = std::thread::spawn(move || {
            let (s, _) = l.accept().unwrap();
            let Ok(Accepted::Socket(mut ws)) = accept(s, &Limits::default()) else {
                panic!("no websocket");
            };
            wait.recv().unwrap();
            ws.send_binary(b"after the signal").unwrap();
            ws
        });
        let mut c = connect(&addr, "/", Duration::from_secs(5)).unwrap();
        c.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
        // SAFETY: pthread_self has no preconditions.
        let me = unsafe { libc::pthread_self() };
        let kicker = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(300));
            // SAFETY: `me` is the test thread, alive and blocked in `recv` below.
            unsafe { libc::pthread_kill(me, libc::SIGUSR1) };
            std::thread::sleep(Duration::from_millis(200));
            go.send(()).unwrap();
        });
        match c.recv() {
            Ok(Message::Binary(b)) => assert_eq!(b, b"after the signal"),
            other => panic!("expected the message, got {other:?}"),
        }
        kicker.join().unwrap();
        drop(server.join().unwrap());
    }
}
