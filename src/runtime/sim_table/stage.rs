//! A stage: its folder and key, its DONE.json, and the runner that starts its subprocesses
//! (with the `serve-env` guard) and logs them.

use std::collections::{BTreeMap, BTreeSet};
use std::ffi::OsString;
use std::fs;
use std::io::Write as _;
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::{bail, ensure, Context, Result};
use indicatif::ProgressBar;
use serde::{Deserialize, Serialize};
use serde_json::Value;

use super::jobs::Stopped;
use super::results::fmt_secs;
use super::stats::stage_key;
use crate::util::atomic::write_file;

/// How long `serve-env` may take to accept connections (robosuite's import on a loaded machine).
const ENV_START_TIMEOUT: Duration = Duration::from_secs(180);

/// Lines of a failed stage's log shown in the error.
const LOG_TAIL_LINES: usize = 40;

/// `DONE.json`: written last, atomically, when a stage finished.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Done {
    pub stage: String,
    pub folder: String,
    pub key: String,
    pub inputs: Value,
    pub upstream: Option<String>,
    pub started_unix_s: f64,
    pub duration_s: f64,
    pub outputs: BTreeMap<String, Value>,
}

/// One stage of one task or cell.
#[derive(Debug, Clone)]
pub(super) struct Stage {
    pub(super) kind: &'static str,
    pub(super) folder: String,
    pub(super) dir: PathBuf,
    pub(super) key: String,
    pub(super) inputs: Value,
    pub(super) upstream: Option<String>,
}

impl Stage {
    pub(super) fn new(
        out: &Path,
        kind: &'static str,
        who: &str,
        inputs: Value,
        upstream: Option<&str>,
    ) -> Stage {
        let key = stage_key(kind, &inputs, upstream);
        let folder = format!("{who}-{}", &key[..12]);
        Stage {
            kind,
            dir: out.join(stage_root(kind)).join(&folder),
            folder,
            key,
            inputs,
            upstream: upstream.map(String::from),
        }
    }

    pub(super) fn done_path(&self) -> PathBuf {
        self.dir.join("DONE.json")
    }

    /// The stage's DONE.json, when it is there and belongs to this key.
    pub(super) fn done(&self) -> Result<Option<Done>> {
        let p = self.done_path();
        if !p.exists() {
            return Ok(None);
        }
        let text = fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?;
        let d: Done = serde_json::from_str(&text).with_context(|| {
            format!(
                "{}: not a DONE.json (remove it to redo the stage)",
                p.display()
            )
        })?;
        ensure!(
            d.key == self.key,
            "{}: key {} does not match the folder's {} (remove the folder to redo the stage)",
            p.display(),
            d.key,
            self.key
        );
        Ok(Some(d))
    }

    pub(super) fn finish(
        &self,
        started: (f64, Instant),
        outputs: BTreeMap<String, Value>,
    ) -> Result<Done> {
        let d = Done {
            stage: self.kind.into(),
            folder: self.folder.clone(),
            key: self.key.clone(),
            inputs: self.inputs.clone(),
            upstream: self.upstream.clone(),
            started_unix_s: started.0,
            duration_s: started.1.elapsed().as_secs_f64(),
            outputs,
        };
        write_file(
            &self.done_path(),
            serde_json::to_string_pretty(&d)?.as_bytes(),
        )?;
        Ok(d)
    }

    /// Empties the folder for a fresh attempt.
    pub(super) fn reset_dir(&self) -> Result<()> {
        if self.dir.exists() {
            fs::remove_dir_all(&self.dir).with_context(|| {
                format!(
                    "{}: cannot remove the unfinished stage folder",
                    self.dir.display()
                )
            })?;
        }
        fs::create_dir_all(&self.dir)
            .with_context(|| format!("{}: cannot create the stage folder", self.dir.display()))
    }
}

pub(super) fn stage_root(kind: &str) -> &'static str {
    match kind {
        "demos" => "demos",
        "label" => "labeled",
        "train" => "train",
        "export" => "bundles",
        _ => "eval",
    }
}

pub(super) fn now_unix() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

pub(super) fn text_of(p: &Path, what: &str) -> Result<String> {
    fs::read_to_string(p).with_context(|| format!("{}: cannot read {what}", p.display()))
}

pub(super) fn abs(p: &Path) -> PathBuf {
    std::path::absolute(p).unwrap_or_else(|_| p.to_path_buf())
}

pub(super) fn out_str(v: &BTreeMap<String, Value>, k: &str, d: &Done) -> Result<PathBuf> {
    v.get(k)
        .and_then(Value::as_str)
        .map(PathBuf::from)
        .with_context(|| format!("{}/DONE.json: no output `{k}`", d.folder))
}

/// The last `n` lines of a log file.
pub fn log_tail(p: &Path, n: usize) -> String {
    let Ok(b) = fs::read(p) else {
        return String::from("(no log)");
    };
    let t = String::from_utf8_lossy(&b);
    // progress bars redraw with \r: keep the last state of each line
    let lines: Vec<&str> = t
        .lines()
        .map(|l| l.rsplit('\r').next().unwrap_or(l))
        .collect();
    lines[lines.len().saturating_sub(n)..].join("\n")
}

/// The current commit (`git rev-parse --short HEAD`), or "unknown".
pub fn git_commit() -> String {
    Command::new("git")
        .args(["rev-parse", "--short", "HEAD"])
        .stderr(Stdio::null())
        .output()
        .ok()
        .filter(|o| o.status.success())
        .and_then(|o| String::from_utf8(o.stdout).ok())
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty())
        .unwrap_or_else(|| "unknown".into())
}

/// Kills a spawned `unimem sim serve-env` and everything it started (its process group) when
/// dropped: on success, on error and on unwinding.
pub(super) struct EnvServer {
    child: Child,
    pub(super) addr: SocketAddr,
}

impl EnvServer {
    fn pgid(&self) -> libc::pid_t {
        self.child.id() as libc::pid_t
    }
}

impl Drop for EnvServer {
    fn drop(&mut self) {
        let pgid = self.pgid();
        let signal = |sig| {
            // SAFETY: kill(2) on the process group this struct created (process_group(0) made
            // the child its leader); it touches no memory.
            unsafe {
                libc::kill(-pgid, sig);
            }
        };
        signal(libc::SIGTERM);
        let deadline = Instant::now() + Duration::from_secs(5);
        while Instant::now() < deadline {
            if let Ok(Some(_)) = self.child.try_wait() {
                break;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        // the group may hold the Python server even after the wrapper exited
        signal(libc::SIGKILL);
        let _ = self.child.wait();
    }
}

fn free_port() -> Result<u16> {
    let l = TcpListener::bind("127.0.0.1:0").context("finding a free port for serve-env")?;
    Ok(l.local_addr()?.port())
}

/// The stages one chain (a task's demos and label, or a cell's train, export and eval) ran and
/// found cached.
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct Chain {
    pub(super) ran: usize,
    pub(super) cached: usize,
}

/// Starts the stages' subprocesses; shared by the chains that run at the same time.
pub(super) struct Runner {
    pub(super) exe: PathBuf,
    pub(super) python: Option<PathBuf>,
    pub(super) logs: PathBuf,
    pub(super) pb: ProgressBar,
    pub(super) dry_run: bool,
    pub(super) plan: Mutex<Vec<String>>,
    /// Set when a chain failed: a chain that already ran a stage starts no further one.
    pub(super) stop: AtomicBool,
    /// The serve-env ports handed out in this run (never twice, so that two evals at the same
    /// time cannot be given one port).
    pub(super) ports: Mutex<BTreeSet<u16>>,
}

impl Runner {
    pub(super) fn new(
        exe: PathBuf,
        python: Option<PathBuf>,
        logs: PathBuf,
        pb: ProgressBar,
        dry_run: bool,
    ) -> Runner {
        Runner {
            exe,
            python,
            logs,
            pb,
            dry_run,
            plan: Mutex::new(Vec::new()),
            stop: AtomicBool::new(false),
            ports: Mutex::new(BTreeSet::new()),
        }
    }

    pub(super) fn plan_line(&self, line: String) {
        self.plan
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .push(line);
    }

    /// A free port for `serve-env` that no other eval of this run was given.
    fn env_port(&self) -> Result<u16> {
        let mut given = self.ports.lock().unwrap_or_else(|e| e.into_inner());
        for _ in 0..64 {
            let p = free_port()?;
            if given.insert(p) {
                return Ok(p);
            }
        }
        bail!("finding a free port for serve-env: the system keeps offering ports already in use")
    }

    pub(super) fn say(&self, msg: &str) {
        self.pb.suspend(|| eprintln!("{msg}"));
    }

    pub(super) fn log_path(&self, st: &Stage) -> PathBuf {
        self.logs.join(format!("{}-{}.log", st.kind, st.folder))
    }

    pub(super) fn log_file(&self, st: &Stage, args: &[OsString]) -> Result<(PathBuf, fs::File)> {
        fs::create_dir_all(&self.logs)
            .with_context(|| format!("creating {}", self.logs.display()))?;
        let p = self.log_path(st);
        let mut f = fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&p)
            .with_context(|| format!("opening the log {}", p.display()))?;
        writeln!(
            f,
            "== {} {} (unix time {:.0})",
            self.exe.display(),
            shell_words(args),
            now_unix()
        )?;
        Ok((p, f))
    }

    pub(super) fn sim_prefix(&self) -> Vec<OsString> {
        let mut v: Vec<OsString> = vec!["sim".into()];
        if let Some(p) = &self.python {
            v.push("--python".into());
            v.push(p.into());
        }
        v
    }

    /// Runs `unimem ARGS` with its output in the stage's log; a failure is an error with the
    /// log's tail.
    pub(super) fn run(&self, st: &Stage, args: Vec<OsString>) -> Result<()> {
        if crate::util::interrupt_flag().load(std::sync::atomic::Ordering::SeqCst) {
            bail!("interrupted before stage {} {}", st.kind, st.folder);
        }
        let (log, f) = self.log_file(st, &args)?;
        let status = Command::new(&self.exe)
            .args(&args)
            .stdin(Stdio::null())
            .stdout(f.try_clone()?)
            .stderr(f)
            .status()
            .with_context(|| format!("starting {} {}", self.exe.display(), shell_words(&args)))?;
        if crate::util::interrupt_flag().load(std::sync::atomic::Ordering::SeqCst) {
            bail!(
                "interrupted during stage {} {}; log {}",
                st.kind,
                st.folder,
                log.display()
            );
        }
        if !status.success() {
            bail!(
                "stage {} {} failed ({status}): `unimem {}`\nlast lines of {}:\n{}",
                st.kind,
                st.folder,
                shell_words(&args),
                log.display(),
                log_tail(&log, LOG_TAIL_LINES)
            );
        }
        Ok(())
    }

    /// Starts `unimem sim serve-env` on a free port and waits until it accepts connections.
    pub(super) fn start_env(&self, st: &Stage) -> Result<EnvServer> {
        use std::os::unix::process::CommandExt as _;
        let port = self.env_port()?;
        let mut args = self.sim_prefix();
        args.extend(
            [
                "serve-env",
                "--host",
                "127.0.0.1",
                "--port",
                &port.to_string(),
            ]
            .map(OsString::from),
        );
        let (log, f) = self.log_file(st, &args)?;
        let child = Command::new(&self.exe)
            .args(&args)
            .stdin(Stdio::null())
            .stdout(f.try_clone()?)
            .stderr(f)
            // its own process group, so the guard can stop the Python server with it
            .process_group(0)
            .spawn()
            .with_context(|| format!("starting {} {}", self.exe.display(), shell_words(&args)))?;
        let mut env = EnvServer {
            child,
            addr: SocketAddr::from(([127, 0, 0, 1], port)),
        };
        let t0 = Instant::now();
        loop {
            if TcpStream::connect_timeout(&env.addr, Duration::from_millis(500)).is_ok() {
                return Ok(env);
            }
            if let Ok(Some(s)) = env.child.try_wait() {
                bail!(
                    "stage {} {}: `unimem {}` exited ({s}) before accepting connections\nlast lines of {}:\n{}",
                    st.kind,
                    st.folder,
                    shell_words(&args),
                    log.display(),
                    log_tail(&log, LOG_TAIL_LINES)
                );
            }
            if t0.elapsed() > ENV_START_TIMEOUT {
                bail!(
                    "stage {} {}: `unimem {}` did not accept connections on {} within {} s\nlast lines of {}:\n{}",
                    st.kind,
                    st.folder,
                    shell_words(&args),
                    env.addr,
                    ENV_START_TIMEOUT.as_secs(),
                    log.display(),
                    log_tail(&log, LOG_TAIL_LINES)
                );
            }
            if crate::util::interrupt_flag().load(std::sync::atomic::Ordering::SeqCst) {
                bail!("interrupted while starting serve-env");
            }
            std::thread::sleep(Duration::from_millis(200));
        }
    }

    /// Runs a stage of `chain` unless its DONE.json is there: `work` does it and returns its
    /// outputs. After a failure elsewhere ([`Runner::stop`]) a chain that already ran a stage
    /// ends with [`Stopped`] instead of starting this one.
    pub(super) fn stage(
        &self,
        chain: &mut Chain,
        st: &Stage,
        label: &str,
        status_if_todo: &str,
        commands: &[String],
        work: impl FnOnce(&Runner) -> Result<BTreeMap<String, Value>>,
    ) -> Result<Option<Done>> {
        if let Some(d) = st.done()? {
            chain.cached += 1;
            if self.dry_run {
                self.plan_line(format!(
                    "{label} {:<6} done    {}",
                    st.kind,
                    st.dir.display()
                ));
            } else {
                self.say(&format!(
                    "{label} {} {}: cached ({})",
                    st.kind,
                    st.folder,
                    st.done_path().display()
                ));
            }
            return Ok(Some(d));
        }
        if self.dry_run {
            self.plan_line(format!(
                "{label} {:<6} {status_if_todo:<7} {}",
                st.kind,
                st.dir.display()
            ));
            for c in commands {
                self.plan_line(format!("        $ unimem {c}"));
            }
            return Ok(None);
        }
        if chain.ran > 0 && self.stop.load(Ordering::SeqCst) {
            self.say(&format!(
                "{label} {} {}: not started (another stage chain failed)",
                st.kind, st.folder
            ));
            return Err(Stopped.into());
        }
        let started = (now_unix(), Instant::now());
        let word = match status_if_todo {
            "todo" => "start",
            w => w,
        };
        self.say(&format!(
            "{label} {} {}: {word} (log {})",
            st.kind,
            st.folder,
            self.log_path(st).display()
        ));
        let outputs = work(self)?;
        let d = st.finish(started, outputs)?;
        chain.ran += 1;
        self.say(&format!(
            "{label} {} {}: done in {}",
            st.kind,
            st.folder,
            fmt_secs(d.duration_s)
        ));
        Ok(Some(d))
    }
}

pub(super) fn shell_words(args: &[OsString]) -> String {
    args.iter()
        .map(|a| {
            let s = a.to_string_lossy();
            if s.is_empty()
                || s.chars()
                    .any(|c| c.is_whitespace() || "'\"$`\\".contains(c))
            {
                format!("'{}'", s.replace('\'', r"'\''"))
            } else {
                s.into_owned()
            }
        })
        .collect::<Vec<_>>()
        .join(" ")
}

pub(super) fn os(v: &[&str]) -> Vec<OsString> {
    v.iter().map(OsString::from).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::runtime::sim_table::stats::canonical_json;
    use serde_json::json;

    #[test]
    fn keys_change_with_their_inputs_only() {
        let a = json!({"task": "UpDown", "episodes": 3, "nested": {"x": 1, "y": [1, 2]}});
        let reordered = json!({"nested": {"y": [1, 2], "x": 1}, "episodes": 3, "task": "UpDown"});
        let k = stage_key("demos", &a, None);
        assert_eq!(k.len(), 64);
        assert_eq!(
            k,
            stage_key("demos", &reordered, None),
            "key order must not matter"
        );
        assert_eq!(k, stage_key("demos", &a.clone(), None));
        assert_ne!(k, stage_key("label", &a, None), "the stage name is hashed");
        assert_ne!(
            k,
            stage_key("demos", &a, Some("abc")),
            "the upstream key is hashed"
        );
        assert_ne!(
            stage_key("demos", &a, Some("abc")),
            stage_key("demos", &a, Some("abd"))
        );
        let mut b = a.clone();
        b["nested"]["y"] = json!([2, 1]);
        assert_ne!(k, stage_key("demos", &b, None), "array order matters");
        let mut c = a.clone();
        c["episodes"] = json!(4);
        assert_ne!(k, stage_key("demos", &c, None));
        assert_eq!(
            canonical_json(&reordered),
            r#"{"episodes":3,"nested":{"x":1,"y":[1,2]},"task":"UpDown"}"#
        );
        // stage folders carry the first 12 hex digits
        let st = Stage::new(
            Path::new("/o"),
            "train",
            "UpDown-full",
            a.clone(),
            Some("u"),
        );
        assert_eq!(st.folder, format!("UpDown-full-{}", &st.key[..12]));
        assert_eq!(st.dir, Path::new("/o/train").join(&st.folder));
    }
}
