//! The marking page's HTTP server (tiny_http, 127.0.0.1 only): the embedded page, the dataset's
//! mp4 files (with byte ranges, so the browser can seek) and a JSON API.
//!
//! | request | answer |
//! |---|---|
//! | `GET /` | the page |
//! | `GET /api/episodes` | task, labeler, marks file, event types, episodes with their mark counts |
//! | `GET /api/episodes/{i}` | fps, length, videos (URL, start/end seconds in the file), signals, detections, marks |
//! | `GET /api/marks` | the marks file's contents |
//! | `PUT`/`POST /api/marks` | replace every mark: a marks document |
//! | `PUT`/`POST /api/episodes/{i}/marks` | replace episode i's marks: `{"events": [{"event", "frame"}]}` |
//! | `GET /video/{i}/{camera}` | the mp4 holding that camera of episode i |
//!
//! Errors are `{"error": "…"}` with status 400 (a bad request), 404 or 500. Writes must be
//! `application/json` and come from the page's own origin, so other web pages cannot change marks.

use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::net::{SocketAddr, TcpListener};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use anyhow::{anyhow, Context, Result};
use serde::{Deserialize, Serialize};
use tiny_http::{Header, Method, Request, Response, ResponseBox, Server};

use super::{Invalid, Session};
use crate::label::eval::{Truth, TruthEvent};

/// The page: one self-contained file (no external URLs).
pub const PAGE: &str = include_str!("page.html");

/// Request threads: a long video transfer must not hold up the API.
const WORKERS: usize = 4;

/// Largest request body accepted (a whole marks file).
const MAX_BODY: usize = 16 << 20;

/// A bound server; [`MarkServer::run`] answers requests until the stop flag is set.
pub struct MarkServer {
    session: Session,
    server: Server,
    addr: SocketAddr,
}

#[derive(Deserialize)]
struct EpisodeMarks {
    events: Vec<TruthEvent>,
}

#[derive(Serialize)]
struct SavedMarks<'a> {
    episode_index: i64,
    events: &'a [TruthEvent],
    saved_to: String,
}

impl MarkServer {
    /// Binds 127.0.0.1:`port` (0: any free port). A port in use is an error that says what to do.
    pub fn bind(session: Session, port: u16) -> Result<MarkServer> {
        let listener = TcpListener::bind(("127.0.0.1", port)).map_err(|e| {
            if e.kind() == std::io::ErrorKind::AddrInUse {
                anyhow!(
                    "port {port} on 127.0.0.1 is already in use (another `unimem mark`, or another server): \
                     stop it, or pick another port with --port N (--port 0 takes any free one)"
                )
            } else {
                anyhow!(e).context(format!("cannot listen on 127.0.0.1:{port}"))
            }
        })?;
        let addr = listener.local_addr()?;
        let server = Server::from_listener(listener, None)
            .map_err(|e| anyhow!("cannot serve on {addr}: {e}"))?;
        Ok(MarkServer {
            session,
            server,
            addr,
        })
    }

    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// The page's address, e.g. `http://127.0.0.1:8765/`.
    pub fn url(&self) -> String {
        format!("http://{}/", self.addr)
    }

    pub fn session(&self) -> &Session {
        &self.session
    }

    /// Answers requests until `stop` is set (checked every 100 ms), then returns.
    pub fn run(&self, stop: &AtomicBool) -> Result<()> {
        std::thread::scope(|s| {
            let workers: Vec<_> = (0..WORKERS)
                .map(|_| {
                    s.spawn(|| -> Result<()> {
                        while !stop.load(Ordering::SeqCst) {
                            let req = self
                                .server
                                .recv_timeout(Duration::from_millis(100))
                                .context("receiving a request")?;
                            if let Some(req) = req {
                                // A client that goes away mid-answer (a video seek) is not an error.
                                let _ = handle(&self.session, self.addr, req);
                            }
                        }
                        Ok(())
                    })
                })
                .collect();
            let mut first = Ok(());
            for w in workers {
                let r = w
                    .join()
                    .unwrap_or_else(|_| Err(anyhow!("a request thread panicked")));
                if first.is_ok() {
                    first = r;
                }
            }
            first
        })
    }
}

fn header(name: &str, value: &str) -> Header {
    Header::from_bytes(name.as_bytes(), value.as_bytes()).expect("ASCII header")
}

fn request_header<'a>(req: &'a Request, name: &'static str) -> Option<&'a str> {
    req.headers()
        .iter()
        .find(|h| h.field.equiv(name))
        .map(|h| h.value.as_str())
}

fn json<T: Serialize>(status: u16, value: &T) -> ResponseBox {
    let body = serde_json::to_vec(value)
        .unwrap_or_else(|e| format!("{{\"error\": \"serializing the answer: {e}\"}}").into_bytes());
    let len = body.len();
    Response::new(
        status.into(),
        vec![
            header("Content-Type", "application/json"),
            header("Cache-Control", "no-store"),
        ],
        std::io::Cursor::new(body),
        Some(len),
        None,
    )
    .with_chunked_threshold(usize::MAX)
    .boxed()
}

fn error(status: u16, msg: impl Into<String>) -> ResponseBox {
    json(status, &serde_json::json!({ "error": msg.into() }))
}

/// 400 for a request the page got wrong, 500 for the rest; the message has the whole chain.
fn failure(e: &anyhow::Error) -> ResponseBox {
    let status = if e.chain().any(|c| c.downcast_ref::<Invalid>().is_some()) {
        400
    } else {
        500
    };
    error(status, format!("{e:#}"))
}

/// `%XX` escapes decoded (camera keys may arrive escaped).
fn percent_decode(s: &str) -> String {
    let b = s.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        if b[i] == b'%' && i + 2 < b.len() {
            let hex = |c: u8| (c as char).to_digit(16);
            if let (Some(h), Some(l)) = (hex(b[i + 1]), hex(b[i + 2])) {
                out.push((h * 16 + l) as u8);
                i += 3;
                continue;
            }
        }
        out.push(b[i]);
        i += 1;
    }
    String::from_utf8_lossy(&out).into_owned()
}

/// Host and Origin must name this server: a page on another site (or a rebound DNS name) gets
/// no answer.
fn same_origin(req: &Request, addr: SocketAddr) -> bool {
    let port = addr.port();
    let ok_host = |h: &str| {
        [
            format!("127.0.0.1:{port}"),
            format!("localhost:{port}"),
            format!("[::1]:{port}"),
        ]
        .iter()
        .any(|a| a.eq_ignore_ascii_case(h))
    };
    if request_header(req, "Host").is_some_and(|h| !ok_host(h)) {
        return false;
    }
    match request_header(req, "Origin") {
        None => true,
        Some(o) => o
            .strip_prefix("http://")
            .is_some_and(|rest| ok_host(rest.trim_end_matches('/'))),
    }
}

fn read_body(req: &mut Request) -> Result<Vec<u8>> {
    let mut body = Vec::new();
    req.as_reader()
        .take(MAX_BODY as u64 + 1)
        .read_to_end(&mut body)
        .context("reading the request body")?;
    if body.len() > MAX_BODY {
        return Err(Invalid(format!("request body over {MAX_BODY} bytes")).into());
    }
    Ok(body)
}

fn parse_episode(s: &str) -> Option<i64> {
    s.parse::<i64>().ok()
}

fn handle(session: &Session, addr: SocketAddr, mut req: Request) -> std::io::Result<()> {
    if !same_origin(&req, addr) {
        return req.respond(error(403, "requests must come from the page itself"));
    }
    let method = req.method().clone();
    let url = req
        .url()
        .split(['?', '#'])
        .next()
        .unwrap_or("/")
        .to_string();
    let parts: Vec<&str> = url.trim_matches('/').split('/').collect();
    let write = matches!(method, Method::Put | Method::Post);
    if write
        && !request_header(&req, "Content-Type").is_some_and(|c| c.starts_with("application/json"))
    {
        return req.respond(error(415, "writes must be sent as application/json"));
    }
    let resp = match (&method, parts.as_slice()) {
        (Method::Get | Method::Head, [""] | ["index.html"]) => {
            let body = PAGE.as_bytes();
            Response::new(
                200.into(),
                vec![
                    header("Content-Type", "text/html; charset=utf-8"),
                    header("Cache-Control", "no-store"),
                ],
                body,
                Some(body.len()),
                None,
            )
            .with_chunked_threshold(usize::MAX)
            .boxed()
        }
        (Method::Get, ["api", "episodes"]) => json(200, &session.overview()),
        (Method::Get, ["api", "episodes", i]) => match parse_episode(i) {
            Some(i) => match session.episode(i) {
                Ok(d) => json(200, &d),
                Err(e) => failure(&e),
            },
            None => error(404, format!("no episode {i:?}")),
        },
        (Method::Get, ["api", "marks"]) => json(200, &session.marks()),
        (Method::Put | Method::Post, ["api", "marks"]) => {
            let r = read_body(&mut req).and_then(|b| {
                let t: Truth = serde_json::from_slice(&b).map_err(|e| {
                    Invalid(format!(
                        "not a marks document ({{\"task\", \"episodes\": [{{\"episode_index\", \"events\"}}]}}): {e}"
                    ))
                })?;
                session.set_marks(t)
            });
            match r {
                Ok(t) => json(200, &t),
                Err(e) => failure(&e),
            }
        }
        (Method::Put | Method::Post, ["api", "episodes", i, "marks"]) => match parse_episode(i) {
            Some(i) => {
                let r = read_body(&mut req).and_then(|b| {
                    let m: EpisodeMarks = serde_json::from_slice(&b).map_err(|e| {
                        Invalid(format!(
                            "episode {i}: expected {{\"events\": [{{\"event\", \"frame\"}}]}}: {e}"
                        ))
                    })?;
                    session.set_episode_marks(i, m.events)
                });
                match r {
                    Ok(events) => json(
                        200,
                        &SavedMarks {
                            episode_index: i,
                            events: &events,
                            saved_to: session.marks_path.display().to_string(),
                        },
                    ),
                    Err(e) => failure(&e),
                }
            }
            None => error(404, format!("no episode {i:?}")),
        },
        (Method::Get | Method::Head, ["video", i, camera]) => {
            let camera = percent_decode(camera);
            match parse_episode(i).and_then(|i| session.video_file(i, &camera)) {
                Some(p) => video(&req, &p),
                None => error(404, format!("episode {i} has no camera {camera:?}")),
            }
        }
        (_, ["api", ..]) if write || method == Method::Get => {
            error(404, format!("no API {method} {url}"))
        }
        _ => error(404, format!("nothing at {method} {url}")),
    };
    req.respond(resp)
}

/// `bytes=a-b`, `bytes=a-` or `bytes=-n` against a file of `len` bytes: the inclusive range, or
/// `Err` when it cannot be satisfied. Several ranges are answered with the whole file (`Ok(None)`).
fn parse_range(h: &str, len: u64) -> Result<Option<(u64, u64)>, ()> {
    let Some(spec) = h.trim().strip_prefix("bytes=") else {
        return Ok(None);
    };
    if spec.contains(',') {
        return Ok(None);
    }
    let (a, b) = spec.split_once('-').ok_or(())?;
    let (a, b) = (a.trim(), b.trim());
    let (from, to) = if a.is_empty() {
        let n: u64 = b.parse().map_err(|_| ())?;
        if n == 0 {
            return Err(());
        }
        (len.saturating_sub(n), len.saturating_sub(1))
    } else {
        let from: u64 = a.parse().map_err(|_| ())?;
        let to = if b.is_empty() {
            len.saturating_sub(1)
        } else {
            b.parse::<u64>().map_err(|_| ())?.min(len.saturating_sub(1))
        };
        (from, to)
    };
    if len == 0 || from > to || from >= len {
        return Err(());
    }
    Ok(Some((from, to)))
}

fn video(req: &Request, path: &std::path::Path) -> ResponseBox {
    let mut f = match File::open(path) {
        Ok(f) => f,
        Err(e) => return error(404, format!("{}: {e}", path.display())),
    };
    let len = match f.metadata() {
        Ok(m) => m.len(),
        Err(e) => return error(500, format!("{}: {e}", path.display())),
    };
    let mut headers = vec![
        header("Content-Type", "video/mp4"),
        header("Accept-Ranges", "bytes"),
        header("Cache-Control", "no-cache"),
    ];
    let range = request_header(req, "Range").map(|h| parse_range(h, len));
    let (status, from, to) = match range {
        None | Some(Ok(None)) => (200, 0, len.saturating_sub(1)),
        Some(Ok(Some((a, b)))) => {
            headers.push(header("Content-Range", &format!("bytes {a}-{b}/{len}")));
            (206, a, b)
        }
        Some(Err(())) => {
            let mut r = error(416, format!("range outside the file ({len} bytes)"));
            r.add_header(header("Content-Range", &format!("bytes */{len}")));
            return r;
        }
    };
    let n = if len == 0 { 0 } else { to - from + 1 };
    if let Err(e) = f.seek(SeekFrom::Start(from)) {
        return error(500, format!("{}: {e}", path.display()));
    }
    Response::new(status.into(), headers, f.take(n), Some(n as usize), None)
        .with_chunked_threshold(usize::MAX)
        .boxed()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges() {
        assert_eq!(parse_range("bytes=0-", 100), Ok(Some((0, 99))));
        assert_eq!(parse_range("bytes=10-19", 100), Ok(Some((10, 19))));
        assert_eq!(parse_range("bytes=90-200", 100), Ok(Some((90, 99))));
        assert_eq!(parse_range("bytes=-10", 100), Ok(Some((90, 99))));
        assert_eq!(parse_range("bytes=0-1,5-6", 100), Ok(None));
        assert_eq!(parse_range("bytes=100-", 100), Err(()));
        assert_eq!(parse_range("bytes=5-2", 100), Err(()));
        assert_eq!(parse_range("bytes=x-", 100), Err(()));
    }

    #[test]
    fn percent_decoding() {
        assert_eq!(
            percent_decode("observation.images.wrist"),
            "observation.images.wrist"
        );
        assert_eq!(percent_decode("a%2Fb%20c"), "a/b c");
        assert_eq!(percent_decode("100%"), "100%");
        assert_eq!(percent_decode("%zz"), "%zz");
    }
}
