//! WebSocket transport over real 127.0.0.1 sockets: Rust client <-> Rust server, and hand-written
//! raw peers for what our own client never sends (fragments, pings, unmasked frames).

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::thread;
use std::time::{Duration, Instant};

use unimem::wire::{
    accept, connect, decode, encode, refuse, Accepted, Limits, Message, NdArray, Value, WebSocket,
    WireError,
};

const T: Duration = Duration::from_secs(10);

/// Binds an ephemeral port and runs `f` on the first accepted connection in a thread.
fn server<R: Send + 'static>(
    limits: Limits,
    f: impl FnOnce(Result<Accepted, WireError>) -> R + Send + 'static,
) -> (String, thread::JoinHandle<R>) {
    let l = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = l.local_addr().unwrap().to_string();
    let h = thread::spawn(move || {
        let (s, _) = l.accept().unwrap();
        s.set_read_timeout(Some(T)).unwrap();
        f(accept(s, &limits))
    });
    (addr, h)
}

fn socket(a: Result<Accepted, WireError>) -> WebSocket {
    match a {
        Ok(Accepted::Socket(ws)) => {
            ws.set_read_timeout(Some(T)).unwrap();
            ws
        }
        Ok(Accepted::Handled) => panic!("expected an upgrade, got a plain HTTP request"),
        Err(e) => panic!("handshake failed: {e}"),
    }
}

fn frame(fin: bool, opcode: u8, mask: Option<[u8; 4]>, payload: &[u8]) -> Vec<u8> {
    let mut f = vec![(if fin { 0x80 } else { 0 }) | opcode];
    let m = if mask.is_some() { 0x80 } else { 0 };
    let n = payload.len();
    if n < 126 {
        f.push(m | n as u8);
    } else if n <= 0xffff {
        f.push(m | 126);
        f.extend_from_slice(&(n as u16).to_be_bytes());
    } else {
        f.push(m | 127);
        f.extend_from_slice(&(n as u64).to_be_bytes());
    }
    match mask {
        Some(k) => {
            f.extend_from_slice(&k);
            f.extend(payload.iter().enumerate().map(|(i, b)| b ^ k[i % 4]));
        }
        None => f.extend_from_slice(payload),
    }
    f
}

const MASK: Option<[u8; 4]> = Some([0x37, 0xfa, 0x21, 0x3d]);

/// Raw client handshake; returns the stream positioned after the 101 head.
fn raw_client(addr: &str, extra: &str) -> (TcpStream, String) {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(T)).unwrap();
    let req = format!(
        "GET /ws HTTP/1.1\r\nHost: {addr}\r\nUpgrade: WebSocket\r\nConnection: keep-alive, Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n{extra}\r\n"
    );
    s.write_all(req.as_bytes()).unwrap();
    let mut head = Vec::new();
    let mut b = [0u8; 1];
    while !head.ends_with(b"\r\n\r\n") {
        s.read_exact(&mut b).unwrap();
        head.push(b[0]);
    }
    (s, String::from_utf8(head).unwrap())
}

/// Reads one unmasked server frame: (fin, opcode, payload).
fn read_frame(s: &mut TcpStream) -> (bool, u8, Vec<u8>) {
    let mut h = [0u8; 2];
    s.read_exact(&mut h).unwrap();
    assert_eq!(h[1] & 0x80, 0, "server frames must not be masked");
    let n = match h[1] & 0x7f {
        126 => {
            let mut e = [0u8; 2];
            s.read_exact(&mut e).unwrap();
            u16::from_be_bytes(e) as usize
        }
        127 => {
            let mut e = [0u8; 8];
            s.read_exact(&mut e).unwrap();
            u64::from_be_bytes(e) as usize
        }
        n => n as usize,
    };
    let mut p = vec![0u8; n];
    s.read_exact(&mut p).unwrap();
    (h[0] & 0x80 != 0, h[0] & 0x0f, p)
}

fn http(addr: &str, req: &str) -> String {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(T)).unwrap();
    s.write_all(req.as_bytes()).unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).unwrap();
    out
}

#[test]
fn msgpack_round_trip_rust_client_server() {
    let (addr, h) = server(Limits::default(), |a| {
        let mut ws = socket(a);
        assert_eq!(ws.request().unwrap().path, "/policy");
        ws.send_binary(&encode(&Value::map([("server", Value::from("rust"))])))
            .unwrap();
        let Message::Binary(b) = ws.recv().unwrap() else {
            panic!("expected binary")
        };
        let req = decode(&b, &Limits::default()).unwrap();
        let img = req.get("observation/image").unwrap().as_ndarray().unwrap();
        let state = req
            .get("observation/state")
            .unwrap()
            .as_ndarray()
            .unwrap()
            .to_f32_vec()
            .unwrap();
        // Reply with values derived from the request, so the client can check both directions.
        let mean = img.data.iter().map(|&v| f32::from(v)).sum::<f32>() / img.data.len() as f32;
        let actions: Vec<f32> = (0..50 * 7)
            .map(|i| state[i % state.len()] + i as f32)
            .collect();
        let reply = Value::map([
            (
                "actions",
                Value::from_ndarray(&NdArray::f32(vec![1, 50, 7], &actions).unwrap()),
            ),
            ("image_mean", Value::F64(f64::from(mean))),
            ("prompt", req.get("prompt").unwrap().clone()),
        ]);
        ws.send_binary(&encode(&reply)).unwrap();
        assert_eq!(
            ws.recv().unwrap(),
            Message::Close(Some((1000, "done".into())))
        );
        assert!(matches!(ws.recv(), Err(WireError::Closed(Some((1000, _))))));
    });
    let mut c = connect(&addr, "/policy", T).unwrap();
    c.set_read_timeout(Some(T)).unwrap();
    let Message::Binary(m) = c.recv().unwrap() else {
        panic!()
    };
    assert_eq!(
        decode(&m, &Limits::default())
            .unwrap()
            .get("server")
            .and_then(Value::as_str),
        Some("rust")
    );
    let img: Vec<u8> = (0..64 * 64 * 3).map(|i| (i % 251) as u8).collect();
    let want_mean = img.iter().map(|&v| f32::from(v)).sum::<f32>() / img.len() as f32;
    let state = [0.1f32, -0.2, 0.3, 0.0, 1.0, 2.0, 0.04, -0.04];
    let obs = Value::map([
        (
            "observation/image",
            Value::from_ndarray(&NdArray::u8(vec![64, 64, 3], img).unwrap()),
        ),
        (
            "observation/state",
            Value::from_ndarray(&NdArray::f32(vec![8], &state).unwrap()),
        ),
        ("prompt", Value::from("pick up the box")),
    ]);
    c.send_binary(&encode(&obs)).unwrap();
    let Message::Binary(r) = c.recv().unwrap() else {
        panic!()
    };
    let r = decode(&r, &Limits::default()).unwrap();
    let a = r.get("actions").unwrap().as_ndarray().unwrap();
    assert_eq!(a.shape, vec![1, 50, 7]);
    let av = a.to_f32_vec().unwrap();
    assert_eq!(av[9], state[1] + 9.0);
    assert_eq!(
        r.get("image_mean").unwrap().as_f64().unwrap() as f32,
        want_mean
    );
    assert_eq!(
        r.get("prompt").and_then(Value::as_str),
        Some("pick up the box")
    );
    c.close(1000, "done").unwrap();
    assert!(c.is_closed());
    h.join().unwrap();
}

#[test]
fn large_message_round_trip() {
    // 5 MB: 64-bit length headers and many reads.
    let (addr, h) = server(Limits::default(), |a| {
        let mut ws = socket(a);
        let Message::Binary(b) = ws.recv().unwrap() else {
            panic!()
        };
        ws.send_binary(&b.iter().rev().copied().collect::<Vec<u8>>())
            .unwrap();
        ws.recv().unwrap();
    });
    let mut c = connect(&addr, "/", T).unwrap();
    c.set_read_timeout(Some(T)).unwrap();
    let data: Vec<u8> = (0..5_000_000u32).map(|i| (i * 7 % 256) as u8).collect();
    c.send_binary(&data).unwrap();
    let Message::Binary(back) = c.recv().unwrap() else {
        panic!()
    };
    assert_eq!(back.len(), data.len());
    assert!(back.iter().rev().eq(data.iter()));
    c.close(1000, "").unwrap();
    h.join().unwrap();
}

#[test]
fn fragmented_messages_with_interleaved_ping_from_raw_client() {
    let (addr, h) = server(Limits::default(), |a| {
        let mut ws = socket(a);
        let got1 = ws.recv().unwrap();
        let got2 = ws.recv().unwrap();
        ws.send_text("echo").unwrap();
        let got3 = ws.recv().unwrap();
        (got1, got2, got3)
    });
    let (mut s, head) = raw_client(&addr, "");
    assert!(head.starts_with("HTTP/1.1 101"), "{head}");
    assert!(
        head.contains("Sec-WebSocket-Accept: s3pPLMBiTxaQ9kYGzzhZRbK+xOo=\r\n"),
        "{head}"
    );
    // Text in 3 fragments (a UTF-8 char split across frames) with a ping in between.
    let txt = "Hé, world".as_bytes();
    let mut bytes = frame(false, 0x1, MASK, &txt[..2]);
    bytes.extend(frame(false, 0x0, MASK, &txt[2..4]));
    bytes.extend(frame(true, 0x9, MASK, b"are you there"));
    bytes.extend(frame(true, 0x0, MASK, &txt[4..]));
    // Binary in 2 fragments, the first empty.
    bytes.extend(frame(false, 0x2, MASK, b""));
    bytes.extend(frame(true, 0x0, MASK, &[1, 2, 3]));
    s.write_all(&bytes).unwrap();
    assert_eq!(read_frame(&mut s), (true, 0xA, b"are you there".to_vec()));
    assert_eq!(read_frame(&mut s), (true, 0x1, b"echo".to_vec()));
    s.write_all(&frame(true, 0x8, MASK, &[0x03, 0xe8, b'o', b'k']))
        .unwrap();
    // The reply close echoes the code (RFC 6455 5.5.1); the reason is the replier's choice.
    let (fin, op, p) = read_frame(&mut s);
    assert_eq!((fin, op, &p[..2]), (true, 0x8, &[0x03, 0xe8][..]));
    let (a, b, c) = h.join().unwrap();
    assert_eq!(a, Message::Text("Hé, world".into()));
    assert_eq!(b, Message::Binary(vec![1, 2, 3]));
    assert_eq!(c, Message::Close(Some((1000, "ok".into()))));
    // The server shut its side after the close.
    let mut rest = Vec::new();
    assert_eq!(s.read_to_end(&mut rest).unwrap(), 0);
}

#[test]
fn ping_is_answered_with_pong_and_frames_pipelined_with_the_handshake() {
    let (addr, h) = server(Limits::default(), |a| {
        let mut ws = socket(a);
        ws.recv().unwrap()
    });
    // Handshake and frames in a single write: the server must keep bytes read past the head.
    let mut s = TcpStream::connect(&addr).unwrap();
    s.set_read_timeout(Some(T)).unwrap();
    let mut req = format!(
        "GET / HTTP/1.1\r\nHost: {addr}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Key: AQIDBAUGBwgJCgsMDQ4PEA==\r\nSec-WebSocket-Version: 13\r\n\r\n"
    )
    .into_bytes();
    req.extend(frame(true, 0x9, MASK, b"p1"));
    req.extend(frame(true, 0x9, MASK, b""));
    req.extend(frame(true, 0x2, MASK, b"data"));
    s.write_all(&req).unwrap();
    let mut head = Vec::new();
    let mut b = [0u8; 1];
    while !head.ends_with(b"\r\n\r\n") {
        s.read_exact(&mut b).unwrap();
        head.push(b[0]);
    }
    assert!(String::from_utf8(head)
        .unwrap()
        .starts_with("HTTP/1.1 101 "));
    assert_eq!(read_frame(&mut s), (true, 0xA, b"p1".to_vec()));
    assert_eq!(read_frame(&mut s), (true, 0xA, vec![]));
    assert_eq!(h.join().unwrap(), Message::Binary(b"data".to_vec()));
}

#[test]
fn rust_client_answers_server_ping() {
    // A raw server pings; our client must pong while waiting in recv.
    let l = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = l.local_addr().unwrap().to_string();
    let h = thread::spawn(move || {
        let (mut s, _) = l.accept().unwrap();
        s.set_read_timeout(Some(T)).unwrap();
        let mut head = Vec::new();
        let mut b = [0u8; 1];
        while !head.ends_with(b"\r\n\r\n") {
            s.read_exact(&mut b).unwrap();
            head.push(b[0]);
        }
        let head = String::from_utf8(head).unwrap();
        let key = head
            .lines()
            .find_map(|l| l.strip_prefix("Sec-WebSocket-Key: "))
            .unwrap()
            .trim()
            .to_string();
        let acc = tungstenite::handshake::derive_accept_key(key.as_bytes());
        let resp = format!("HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Accept: {acc}\r\n\r\n");
        let mut out = resp.into_bytes();
        out.extend(frame(true, 0x9, None, b"hb"));
        s.write_all(&out).unwrap();
        // Client's pong is masked.
        let mut h2 = [0u8; 2];
        s.read_exact(&mut h2).unwrap();
        assert_eq!(h2[0], 0x8A);
        assert_eq!(h2[1], 0x80 | 2);
        let mut m = [0u8; 4];
        s.read_exact(&mut m).unwrap();
        let mut p = [0u8; 2];
        s.read_exact(&mut p).unwrap();
        assert_eq!([p[0] ^ m[0], p[1] ^ m[1]], *b"hb");
        // Half a frame, a pause (client times out), then the rest.
        let f = frame(true, 0x2, None, b"after pong");
        s.write_all(&f[..5]).unwrap();
        thread::sleep(Duration::from_millis(800));
        s.write_all(&f[5..]).unwrap();
        thread::sleep(Duration::from_millis(200));
    });
    let mut c = connect(&addr, "/", T).unwrap();
    c.set_read_timeout(Some(Duration::from_millis(100)))
        .unwrap();
    let mut timeouts = 0;
    let msg = loop {
        match c.recv() {
            Ok(m) => break m,
            Err(e) if e.is_timeout() => timeouts += 1,
            Err(e) => panic!("{e}"),
        }
        assert!(timeouts < 50, "no message");
    };
    assert_eq!(msg, Message::Binary(b"after pong".to_vec()));
    assert!(
        timeouts >= 1,
        "the pause should have timed out at least once"
    );
    h.join().unwrap();
}

#[test]
fn oversized_message_gets_1009_and_server_error() {
    let limits = Limits {
        max_message: 1024,
        ..Limits::default()
    };
    let (addr, h) = server(limits.clone(), |a| {
        let mut ws = socket(a);
        ws.recv()
    });
    let mut c = connect(&addr, "/", T).unwrap();
    c.set_read_timeout(Some(T)).unwrap();
    c.send_binary(&vec![7u8; 2000]).unwrap();
    let Message::Close(Some((code, reason))) = c.recv().unwrap() else {
        panic!("expected a close")
    };
    assert_eq!(code, 1009);
    assert!(
        reason.contains("2000") && reason.contains("1024"),
        "{reason}"
    );
    let err = h.join().unwrap().unwrap_err();
    assert!(
        matches!(
            err,
            WireError::MessageTooBig {
                size: 2000,
                limit: 1024
            }
        ),
        "{err}"
    );
    let text = err.to_string();
    assert!(text.contains("2000") && text.contains("1024"), "{text}");

    // Fragments that only together pass the limit.
    let (addr, h) = server(limits, |a| {
        let mut ws = socket(a);
        ws.recv()
    });
    let (mut s, _) = raw_client(&addr, "");
    let mut b = frame(false, 0x2, MASK, &[0; 600]);
    b.extend(frame(true, 0x0, MASK, &[0; 600]));
    s.write_all(&b).unwrap();
    let (_, op, p) = read_frame(&mut s);
    assert_eq!((op, u16::from_be_bytes([p[0], p[1]])), (0x8, 1009));
    drop(s);
    assert!(matches!(
        h.join().unwrap(),
        Err(WireError::MessageTooBig {
            size: 1200,
            limit: 1024
        })
    ));
}

#[test]
fn unmasked_client_frame_is_rejected_with_1002() {
    let (addr, h) = server(Limits::default(), |a| {
        let mut ws = socket(a);
        let e = ws.recv();
        (e, ws.send_binary(b"x").is_err())
    });
    let (mut s, _) = raw_client(&addr, "");
    s.write_all(&frame(true, 0x2, None, b"no mask")).unwrap();
    let (_, op, p) = read_frame(&mut s);
    assert_eq!((op, u16::from_be_bytes([p[0], p[1]])), (0x8, 1002));
    drop(s);
    let (e, send_fails) = h.join().unwrap();
    assert!(
        matches!(e, Err(WireError::Protocol(ref m)) if m.contains("unmasked")),
        "{e:?}"
    );
    assert!(send_fails, "a failed socket must refuse to send");
}

#[test]
fn protocol_violations_close_with_the_right_code() {
    let cases: Vec<(Vec<u8>, u16)> = vec![
        (frame(true, 0x1, MASK, &[0xff, 0xfe]), 1007), // invalid UTF-8 text
        (frame(true, 0x0, MASK, b"x"), 1002),          // continuation with nothing to continue
        (frame(false, 0x9, MASK, b"x"), 1002),         // fragmented ping
        (frame(true, 0x9, MASK, &[0; 126]), 1002),     // control frame over 125 bytes
        (frame(true, 0x3, MASK, b"x"), 1002),          // reserved opcode
        (vec![0xC2, 0x81, 1, 2, 3, 4, 5], 1002),       // RSV1 (compression) without extension
        (frame(true, 0x8, MASK, &[0x03]), 1002),       // 1-byte close payload
        (frame(true, 0x8, MASK, &[0x03, 0xed]), 1002), // close code 1005 may not be sent
        (
            [frame(false, 0x2, MASK, b"a"), frame(true, 0x2, MASK, b"b")].concat(),
            1002,
        ), // new message mid-fragment
    ];
    for (bytes, want) in cases {
        let (addr, h) = server(Limits::default(), |a| socket(a).recv());
        let (mut s, _) = raw_client(&addr, "");
        s.write_all(&bytes).unwrap();
        let (_, op, p) = read_frame(&mut s);
        assert_eq!(op, 0x8);
        assert_eq!(u16::from_be_bytes([p[0], p[1]]), want, "frame {bytes:02x?}");
        drop(s);
        match h.join().unwrap() {
            Err(WireError::InvalidUtf8) => assert_eq!(want, 1007),
            Err(_) => assert_ne!(want, 1007, "frame {bytes:02x?}"),
            // A close with a code no one may send still ends the connection; it is answered 1002.
            Ok(Message::Close(Some((1002, _)))) if bytes[0] == 0x88 => {}
            other => panic!("frame {bytes:02x?}: expected an error, got {other:?}"),
        }
    }
}

#[test]
fn healthz_and_plain_http() {
    let (addr, h) = server(Limits::default(), |a| matches!(a, Ok(Accepted::Handled)));
    let r = http(&addr, "GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n");
    assert!(r.starts_with("HTTP/1.1 200 OK\r\n"), "{r}");
    assert!(r.ends_with("\r\n\r\nOK\n"), "{r}");
    assert!(h.join().unwrap());

    let (addr, h) = server(Limits::default(), |a| matches!(a, Ok(Accepted::Handled)));
    let r = http(&addr, "GET /other HTTP/1.1\r\nHost: x\r\n\r\n");
    assert!(r.starts_with("HTTP/1.1 404 "), "{r}");
    assert!(h.join().unwrap());

    let (addr, h) = server(Limits::default(), |a| matches!(a, Ok(Accepted::Handled)));
    let r = http(
        &addr,
        "POST /healthz HTTP/1.1\r\nHost: x\r\nContent-Length: 0\r\n\r\n",
    );
    assert!(r.starts_with("HTTP/1.1 400 "), "{r}");
    assert!(h.join().unwrap());
}

#[test]
fn bad_upgrades_are_refused() {
    let base = "GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n";
    let cases = [
        (format!("{base}Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 8\r\n\r\n"), "426"),
        (format!("{base}Sec-WebSocket-Version: 13\r\n\r\n"), "400"),
        (format!("{base}Sec-WebSocket-Key: c2hvcnQ=\r\nSec-WebSocket-Version: 13\r\n\r\n"), "400"),
        ("GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n".to_string(), "400"),
        ("garbage\r\n\r\n".to_string(), "400"),
        (format!("GET / HTTP/1.1\r\nX: {}\r\n\r\n", "a".repeat(20_000)), "431"),
    ];
    for (req, code) in cases {
        let (addr, h) = server(Limits::default(), |a| a.is_err());
        let r = http(&addr, &req);
        assert!(r.starts_with(&format!("HTTP/1.1 {code} ")), "{code}: {r}");
        assert!(h.join().unwrap(), "accept should fail for a {code}");
    }
}

#[test]
fn deflate_offer_is_declined() {
    let (addr, h) = server(Limits::default(), |a| {
        let mut ws = socket(a);
        ws.send_binary(b"plain").unwrap();
    });
    let (mut s, head) = raw_client(
        &addr,
        "Sec-WebSocket-Extensions: permessage-deflate; client_max_window_bits\r\n",
    );
    assert!(head.starts_with("HTTP/1.1 101 "));
    assert!(
        !head
            .to_ascii_lowercase()
            .contains("sec-websocket-extensions"),
        "{head}"
    );
    assert_eq!(read_frame(&mut s), (true, 0x2, b"plain".to_vec()));
    h.join().unwrap();
}

#[test]
fn text_error_frame_and_server_close_reach_the_client() {
    let (addr, h) = server(Limits::default(), |a| {
        let mut ws = socket(a);
        ws.recv().unwrap();
        ws.send_text("Traceback: boom").unwrap();
        ws.close(1011, "internal error").unwrap();
    });
    let mut c = connect(&addr, "/", T).unwrap();
    c.set_read_timeout(Some(T)).unwrap();
    c.send_binary(&encode(&Value::Nil)).unwrap();
    assert_eq!(c.recv().unwrap(), Message::Text("Traceback: boom".into()));
    assert_eq!(
        c.recv().unwrap(),
        Message::Close(Some((1011, "internal error".into())))
    );
    assert!(c.send_binary(b"late").is_err());
    h.join().unwrap();
}

/// A raw server answering the upgrade with `resp`; returns connect's error text.
fn connect_against(resp: &'static str) -> String {
    let l = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = l.local_addr().unwrap().to_string();
    let t = thread::spawn(move || {
        let (mut s, _) = l.accept().unwrap();
        let mut buf = [0u8; 4096];
        let _ = s.read(&mut buf).unwrap();
        s.write_all(resp.as_bytes()).unwrap();
    });
    let err = connect(&addr, "/", T).err().expect("connect must fail");
    t.join().unwrap();
    err.to_string()
}

#[test]
fn client_rejects_bad_handshake_replies() {
    let e = connect_against("HTTP/1.1 200 OK\r\nContent-Length: 5\r\n\r\nhello");
    assert!(e.contains("200") && e.contains("hello"), "{e}");
    let e = connect_against("HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Accept: s3pPLMBiTxaQ9kYGzzhZRbK+xOo=\r\n\r\n");
    assert!(e.contains("does not match"), "{e}");
    // Nothing listening.
    let l = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = l.local_addr().unwrap().to_string();
    drop(l);
    assert!(connect(&addr, "/", T).is_err());
}

#[test]
fn garbage_frames_never_panic_the_server() {
    let mut x = 0x2545_f491_4f6c_dd1du64;
    for round in 0..40 {
        let (addr, h) = server(
            Limits {
                max_message: 4096,
                ..Limits::default()
            },
            |a| {
                let mut ws = socket(a);
                ws.set_read_timeout(Some(Duration::from_millis(300)))
                    .unwrap();
                let mut n = 0;
                while ws.recv().is_ok() && n < 100 {
                    n += 1;
                }
            },
        );
        let (mut s, _) = raw_client(&addr, "");
        // Half the rounds start with a valid masked frame, then random bytes.
        let mut bytes = if round % 2 == 0 {
            frame(true, 0x2, MASK, b"ok")
        } else {
            vec![]
        };
        for _ in 0..(x % 300) as usize + 1 {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            bytes.push(x as u8);
        }
        let _ = s.write_all(&bytes);
        drop(s);
        h.join().expect("server thread panicked");
    }
}

#[test]
fn pings_are_answered_while_the_server_is_busy() {
    let (addr, h) = server(Limits::default(), |a| {
        let mut ws = socket(a);
        let Message::Binary(req) = ws.recv().unwrap() else {
            panic!()
        };
        // Long "inference": the client pings meanwhile and also sends its next request early.
        let reply = ws.answer_pings_while(|| {
            thread::sleep(Duration::from_millis(700));
            req.iter().map(|b| b + 1).collect::<Vec<u8>>()
        });
        ws.send_binary(&reply).unwrap();
        let early = ws.recv().unwrap();
        // A panic inside the closure propagates instead of hanging the helper thread.
        let p = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            ws.answer_pings_while(|| panic!("boom"))
        }));
        (early, p.is_err())
    });
    let (mut s, _) = raw_client(&addr, "");
    s.write_all(&frame(true, 0x2, MASK, &[1, 2, 3])).unwrap();
    thread::sleep(Duration::from_millis(150));
    s.write_all(&frame(true, 0x9, MASK, b"alive?")).unwrap();
    s.write_all(&frame(true, 0x2, MASK, b"next")).unwrap();
    // Without the helper the ping would only be read after the reply was sent.
    assert_eq!(read_frame(&mut s), (true, 0xA, b"alive?".to_vec()));
    assert_eq!(read_frame(&mut s), (true, 0x2, vec![2, 3, 4]));
    drop(s);
    let (early, panicked) = h.join().unwrap();
    assert_eq!(early, Message::Binary(b"next".to_vec()));
    assert!(panicked);
}

/// Accepts one connection on `l` and completes its WebSocket handshake by hand; returns the stream
/// positioned after it and the client's `Sec-WebSocket-Key`.
fn accept_handshake(l: &TcpListener) -> (TcpStream, String) {
    let (mut s, _) = l.accept().unwrap();
    s.set_read_timeout(Some(T)).unwrap();
    let mut head = Vec::new();
    let mut b = [0u8; 1];
    while !head.ends_with(b"\r\n\r\n") {
        s.read_exact(&mut b).unwrap();
        head.push(b[0]);
    }
    let head = String::from_utf8(head).unwrap();
    let key = head
        .lines()
        .find_map(|l| l.strip_prefix("Sec-WebSocket-Key: "))
        .unwrap()
        .trim()
        .to_string();
    let acc = tungstenite::handshake::derive_accept_key(key.as_bytes());
    s.write_all(format!("HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Accept: {acc}\r\n\r\n").as_bytes()).unwrap();
    (s, key)
}

/// A raw server that completes the handshake and returns the stream positioned after it.
fn raw_server() -> (String, thread::JoinHandle<TcpStream>) {
    let l = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = l.local_addr().unwrap().to_string();
    let h = thread::spawn(move || accept_handshake(&l).0);
    (addr, h)
}

/// Reads one masked client frame: (opcode, unmasked payload).
fn read_client_frame(s: &mut TcpStream) -> (u8, Vec<u8>) {
    let mut h = [0u8; 2];
    s.read_exact(&mut h).unwrap();
    assert_eq!(h[1] & 0x80, 0x80, "client frames must be masked");
    let n = match h[1] & 0x7f {
        126 => {
            let mut e = [0u8; 2];
            s.read_exact(&mut e).unwrap();
            u16::from_be_bytes(e) as usize
        }
        127 => {
            let mut e = [0u8; 8];
            s.read_exact(&mut e).unwrap();
            u64::from_be_bytes(e) as usize
        }
        n => n as usize,
    };
    let mut m = [0u8; 4];
    s.read_exact(&mut m).unwrap();
    let mut p = vec![0u8; n];
    s.read_exact(&mut p).unwrap();
    for (i, b) in p.iter_mut().enumerate() {
        *b ^= m[i % 4];
    }
    (h[0] & 0x0f, p)
}

#[test]
fn a_parked_client_answers_pings_and_keeps_what_arrives() {
    let (addr, h) = raw_server();
    let c = connect(&addr, "/", T).unwrap();
    let mut s = h.join().unwrap();
    // The caller "computes" (holds no socket) while the keepalive thread owns it.
    let parked = c.keepalive();
    for i in 0..3u8 {
        s.write_all(&frame(true, 0x9, None, &[b'p', i])).unwrap();
        assert_eq!(read_client_frame(&mut s), (0xA, vec![b'p', i]));
    }
    s.write_all(&frame(true, 0x2, None, b"while parked"))
        .unwrap();
    thread::sleep(Duration::from_millis(200));
    // Getting the socket back is immediate (a wake-up, not a read timeout running out).
    let t0 = Instant::now();
    let mut c = parked.resume().unwrap();
    assert!(
        t0.elapsed() < Duration::from_millis(500),
        "{:?}",
        t0.elapsed()
    );
    c.set_read_timeout(Some(T)).unwrap();
    assert_eq!(c.recv().unwrap(), Message::Binary(b"while parked".to_vec()));
    // Still a working socket in both directions, with masked frames.
    c.send_binary(b"after").unwrap();
    assert_eq!(read_client_frame(&mut s), (0x2, b"after".to_vec()));
    // A close that arrives while parked is the next thing `recv` reports.
    let parked = c.keepalive();
    s.write_all(&frame(true, 0x8, None, &[0x03, 0xe8])).unwrap();
    assert_eq!(read_client_frame(&mut s).0, 0x8);
    thread::sleep(Duration::from_millis(100));
    let mut c = parked.resume().unwrap();
    assert_eq!(
        c.recv().unwrap(),
        Message::Close(Some((1000, String::new())))
    );
    assert!(c.is_closed() && c.send_binary(b"x").is_err());
}

#[test]
fn client_keys_and_masks_are_random() {
    let mut keys = Vec::new();
    let mut masks = Vec::new();
    for _ in 0..2 {
        let l = TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = l.local_addr().unwrap().to_string();
        let h = thread::spawn(move || {
            let (mut s, key) = accept_handshake(&l);
            let mut fr = [0u8; 6];
            s.read_exact(&mut fr).unwrap();
            (key, [fr[2], fr[3], fr[4], fr[5]])
        });
        let mut c = connect(&addr, "/", T).unwrap();
        c.send_binary(b"").unwrap();
        let (key, mask) = h.join().unwrap();
        assert_eq!(key.len(), 24, "base64 of 16 bytes: {key}");
        keys.push(key);
        masks.push(mask);
    }
    assert_ne!(keys[0], keys[1]);
    assert_ne!(masks[0], masks[1]);
}

#[test]
fn silent_peer_times_out_in_the_handshake() {
    let limits = Limits {
        handshake_timeout: Some(Duration::from_millis(300)),
        ..Limits::default()
    };
    let (addr, h) = server(limits, |a| a.is_err());
    let t0 = Instant::now();
    let _s = TcpStream::connect(&addr).unwrap(); // connects, never sends a byte
    assert!(h.join().unwrap(), "accept must fail on a silent peer");
    assert!(t0.elapsed() < Duration::from_secs(5), "{:?}", t0.elapsed());
}

#[test]
fn refused_connections_get_503_but_health_checks_200() {
    let refusing = |n: usize| {
        let l = TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = l.local_addr().unwrap().to_string();
        let h = thread::spawn(move || {
            for _ in 0..n {
                let (s, _) = l.accept().unwrap();
                refuse(s, &Limits::default(), "the server is busy (1 clients)").unwrap();
            }
        });
        (addr, h)
    };
    let (addr, h) = refusing(2);
    let e = connect(&addr, "/", T)
        .err()
        .expect("a refused upgrade")
        .to_string();
    assert!(e.contains("503") && e.contains("busy"), "{e}");
    let r = http(&addr, "GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n");
    assert!(r.starts_with("HTTP/1.1 200 OK\r\n"), "{r}");
    h.join().unwrap();
}
