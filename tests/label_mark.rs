//! `unimem mark`'s JSON API over a real socket: the server on a free port of 127.0.0.1, a plain
//! HTTP/1.1 client, the marks file read back. (The page itself is tested in a browser by
//! tests/py/test_mark_page.py.)

mod common;

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};

use serde_json::{json, Value};
use unimem::label::mark::{MarkOptions, MarkServer, Session};

fn repo() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// A writable copy of the bundled xArm sample and the options to mark TapScoopPour on it.
fn options(tmp: &Path, marks: Option<PathBuf>) -> MarkOptions {
    let ds = tmp.join("xarm");
    if !ds.exists() {
        common::copy_tree(&repo().join("data-samples/xarm_tapscooppour_v21"), &ds);
    }
    let mut o = MarkOptions::new(&ds, "TapScoopPour");
    o.tasks_dir = repo().join("tasks");
    o.labelers_dir = repo().join("labelers");
    o.marks = marks;
    o
}

struct Reply {
    status: u16,
    headers: String,
    body: Vec<u8>,
}

impl Reply {
    fn json(&self) -> Value {
        serde_json::from_slice(&self.body).unwrap_or_else(|e| {
            panic!(
                "status {}: not JSON ({e}): {}",
                self.status,
                String::from_utf8_lossy(&self.body)
            )
        })
    }
}

/// One request on its own connection (`Connection: close`), read to the end.
fn request(addr: SocketAddr, method: &str, path: &str, extra: &[&str], body: &str) -> Reply {
    let mut s = TcpStream::connect(addr).unwrap();
    let mut head = format!(
        "{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\nContent-Length: {}\r\n",
        body.len()
    );
    for h in extra {
        head.push_str(h);
        head.push_str("\r\n");
    }
    head.push_str("\r\n");
    s.write_all(head.as_bytes()).unwrap();
    s.write_all(body.as_bytes()).unwrap();
    let mut raw = Vec::new();
    s.read_to_end(&mut raw).unwrap();
    let split = raw
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .expect("an HTTP answer");
    let headers = String::from_utf8_lossy(&raw[..split]).into_owned();
    let status = headers.split(' ').nth(1).unwrap().parse().unwrap();
    Reply {
        status,
        headers,
        body: raw[split + 4..].to_vec(),
    }
}

fn put_json(addr: SocketAddr, path: &str, body: &Value) -> Reply {
    request(
        addr,
        "PUT",
        path,
        &["Content-Type: application/json"],
        &body.to_string(),
    )
}

/// Runs the server on a free port while `f` talks to it, then stops it as Ctrl-C would.
fn with_server(opts: &MarkOptions, f: impl FnOnce(SocketAddr)) {
    let server = MarkServer::bind(Session::open(opts).unwrap(), 0).unwrap();
    let addr = server.addr();
    assert!(addr.ip().is_loopback(), "{addr}");
    let stop = AtomicBool::new(false);
    std::thread::scope(|s| {
        let h = s.spawn(|| server.run(&stop));
        let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| f(addr)));
        stop.store(true, Ordering::SeqCst);
        h.join().unwrap().unwrap();
        if let Err(p) = r {
            std::panic::resume_unwind(p);
        }
    });
}

#[test]
fn the_api_lists_episodes_saves_marks_and_serves_videos() {
    let tmp = tempfile::tempdir().unwrap();
    let marks = tmp.path().join("marks/tap.json");
    let opts = options(tmp.path(), Some(marks.clone()));
    with_server(&opts, |addr| {
        let r = request(addr, "GET", "/", &[], "");
        assert_eq!(r.status, 200);
        let page = String::from_utf8(r.body).unwrap();
        assert!(page.contains("<title>unimem mark</title>"));
        assert!(
            !page.contains("http://") && !page.contains("https://"),
            "the page must not name external URLs"
        );

        let list = request(addr, "GET", "/api/episodes", &[], "").json();
        assert_eq!(list["task"], "TapScoopPour");
        assert_eq!(list["labeler"], "xarm_samples");
        assert_eq!(list["episodes"].as_array().unwrap().len(), 7);
        assert_eq!(list["episodes"][1]["length"], 603);
        let names: Vec<&str> = list["events"]
            .as_array()
            .unwrap()
            .iter()
            .map(|e| e["name"].as_str().unwrap())
            .collect();
        assert_eq!(names, ["tap", "grab", "scoop", "pour", "place"]);

        let ep = request(addr, "GET", "/api/episodes/1", &[], "").json();
        assert_eq!(ep["fps"], 20.0);
        assert_eq!(ep["length"], 603);
        assert_eq!(ep["videos"].as_array().unwrap().len(), 2);
        assert_eq!(ep["signals"].as_array().unwrap().len(), 6);
        assert_eq!(ep["signals"][0]["values"].as_array().unwrap().len(), 603);
        let dets: Vec<(&str, u64)> = ep["detections"]
            .as_array()
            .unwrap()
            .iter()
            .map(|d| (d["event"].as_str().unwrap(), d["frame"].as_u64().unwrap()))
            .collect();
        assert_eq!(dets.len(), 5, "{dets:?}");
        assert!(ep["rules_error"].is_null());
        assert_eq!(ep["marks"], json!([]));

        // a phrase is accepted and stored as the event's name; marks come back sorted by frame
        let saved = put_json(
            addr,
            "/api/episodes/1/marks",
            &json!({"events": [{"event": "grab", "frame": 118}, {"event": "human tap", "frame": 25}]}),
        );
        assert_eq!(
            saved.status,
            200,
            "{}",
            String::from_utf8_lossy(&saved.body)
        );
        let want = json!({"task": "TapScoopPour", "episodes": [{"episode_index": 1, "events": [
            {"event": "tap", "frame": 25}, {"event": "grab", "frame": 118}]}]});
        assert_eq!(common::json(&marks), want);
        assert_eq!(request(addr, "GET", "/api/marks", &[], "").json(), want);
        assert_eq!(
            request(addr, "GET", "/api/episodes/1", &[], "").json()["marks"],
            want["episodes"][0]["events"]
        );
        assert_eq!(
            request(addr, "GET", "/api/episodes", &[], "").json()["episodes"][1]["marks"],
            2
        );

        // bad marks are a 400 that says why, and leave the file as it was
        for (body, says) in [
            (
                json!({"events": [{"event": "jump", "frame": 3}]}),
                "not an event of task TapScoopPour",
            ),
            (
                json!({"events": [{"event": "tap", "frame": 603}]}),
                "past the episode's end",
            ),
        ] {
            let r = put_json(addr, "/api/episodes/1/marks", &body);
            assert_eq!(r.status, 400);
            assert!(
                r.json()["error"].as_str().unwrap().contains(says),
                "{}",
                r.json()
            );
        }
        assert_eq!(
            put_json(addr, "/api/episodes/9/marks", &json!({"events": []})).status,
            400
        );
        assert_eq!(common::json(&marks), want);

        // writes must be JSON from the page's own origin
        let r = request(
            addr,
            "POST",
            "/api/episodes/1/marks",
            &["Content-Type: text/plain"],
            "{\"events\": []}",
        );
        assert_eq!(r.status, 415);
        let r = request(
            addr,
            "PUT",
            "/api/episodes/1/marks",
            &[
                "Content-Type: application/json",
                "Origin: http://example.com",
            ],
            "{\"events\": []}",
        );
        assert_eq!(r.status, 403);
        assert_eq!(common::json(&marks), want);

        // the whole document at once; an episode left without marks leaves the file
        let all = json!({"task": "TapScoopPour", "episodes": [
            {"episode_index": 1, "events": []},
            {"episode_index": 4, "events": [{"event": "place", "frame": 500}]}]});
        let r = request(
            addr,
            "POST",
            "/api/marks",
            &["Content-Type: application/json"],
            &all.to_string(),
        );
        assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
        assert_eq!(
            common::json(&marks),
            json!({"task": "TapScoopPour", "episodes": [
                {"episode_index": 4, "events": [{"event": "place", "frame": 500}]}]})
        );
        let leftovers: Vec<_> = std::fs::read_dir(marks.parent().unwrap())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(leftovers, ["tap.json"], "temporary files left behind");

        // the camera files, with byte ranges for seeking
        let url = ep["videos"][0]["url"].as_str().unwrap();
        let file = opts
            .dataset
            .join("videos/chunk-000/observation.images.exterior/episode_000001.mp4");
        let bytes = std::fs::read(&file).unwrap();
        let whole = request(addr, "GET", url, &[], "");
        assert_eq!(whole.status, 200);
        assert_eq!(whole.body, bytes);
        let part = request(addr, "GET", url, &["Range: bytes=100-199"], "");
        assert_eq!(part.status, 206);
        assert!(part
            .headers
            .contains(&format!("Content-Range: bytes 100-199/{}", bytes.len())));
        assert_eq!(part.body, &bytes[100..200]);
        assert_eq!(
            request(addr, "GET", "/video/1/observation.images.nope", &[], "").status,
            404
        );
        assert_eq!(request(addr, "GET", "/api/nothing", &[], "").status, 404);
    });

    // a new session loads what the last one saved
    let again = Session::open(&opts).unwrap();
    assert_eq!(again.marks().episodes.len(), 1);
    assert_eq!(again.marks().episodes[0].episode_index, 4);
}

#[test]
fn errors_name_the_port_the_task_and_the_marks_file() {
    let tmp = tempfile::tempdir().unwrap();
    let opts = options(tmp.path(), None);
    assert_eq!(
        opts.marks_path(),
        opts.dataset.join("meta/unimem_marks.json")
    );

    let taken = TcpListener::bind("127.0.0.1:0").unwrap();
    let port = taken.local_addr().unwrap().port();
    let e = MarkServer::bind(Session::open(&opts).unwrap(), port)
        .err()
        .expect("the port is taken");
    let msg = format!("{e:#}");
    assert!(
        msg.contains(&format!("port {port}")) && msg.contains("in use") && msg.contains("--port"),
        "{msg}"
    );

    let mut unknown = opts.clone();
    unknown.task = "NoSuchTask".into();
    let msg = format!("{:#}", Session::open(&unknown).err().unwrap());
    assert!(
        msg.contains("no task `NoSuchTask`") && msg.contains("TapScoopPour"),
        "{msg}"
    );

    // the Panda sample lacks the xArm signals TapScoopPour reads
    let mut panda = opts.clone();
    panda.dataset = repo().join("data-samples/panda_sim_v30");
    let msg = format!("{:#}", Session::open(&panda).err().unwrap());
    assert!(
        msg.contains("panda_sim_v30") && msg.contains("no labeler matches"),
        "{msg}"
    );
    panda.labeler = Some("xarm_samples".into());
    let msg = format!("{:#}", Session::open(&panda).err().unwrap());
    assert!(
        msg.contains("episode 0") && msg.contains("observation.gripper_position"),
        "{msg}"
    );

    let wrong = tmp.path().join("wrong.json");
    std::fs::write(
        &wrong,
        r#"{"task": "TapScoopPour", "episodes": [{"episode_index": 2, "events": [{"event": "scoop", "frame": 5000}]}]}"#,
    )
    .unwrap();
    let mut bad = opts.clone();
    bad.marks = Some(wrong.clone());
    let msg = format!("{:#}", Session::open(&bad).err().unwrap());
    assert!(
        msg.contains(&wrong.display().to_string())
            && msg.contains("episode 2")
            && msg.contains("frame 5000"),
        "{msg}"
    );
    std::fs::write(&wrong, r#"{"task": "UpDown", "episodes": []}"#).unwrap();
    let msg = format!("{:#}", Session::open(&bad).err().unwrap());
    assert!(msg.contains("is for task UpDown"), "{msg}");
}
