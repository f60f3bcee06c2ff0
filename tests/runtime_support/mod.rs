//! A tiny-cpu bundle trained on the labeled xArm sample, shared by the runtime tests.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

#[path = "../common/mod.rs"]
mod common;
#[path = "../samples_support/mod.rs"]
mod samples_support;

pub use samples_support::xarm;

struct Trained {
    _dir: tempfile::TempDir,
    bundle: PathBuf,
}

/// Trains `configs/<config>` on `dataset` for `steps` steps in `dir` and exports the bundle.
pub fn train_bundle(config: &str, dataset: &Path, dir: &Path, steps: u64) -> PathBuf {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let text = std::fs::read_to_string(root.join("configs").join(config)).unwrap();
    let mut v: serde_norway::Value = serde_norway::from_str(&text).unwrap();
    let run = dir.join(format!("run_{config}"));
    v["run_dir"] = run.display().to_string().into();
    v["datasets"][0]["path"] = dataset.display().to_string().into();
    v["model"]["tokenizer"] = common::fixtures()
        .join("tokenizers/sentencepiece-bpe-32k.tokenizer.json")
        .display()
        .to_string()
        .into();
    v["steps"] = steps.into();
    v["optim"]["decay_steps"] = steps.into();
    v["eval"]["interval"] = 0.into();
    v["eval"]["train_episodes"] = 0.into();
    let text = serde_norway::to_string(&v).unwrap();
    let p = dir.join(config);
    std::fs::write(&p, &text).unwrap();
    let res = unimem::train::TrainConfig::parse(&text, &p).unwrap();
    unimem::train::train(
        res,
        &unimem::train::TrainOptions {
            quiet: true,
            ..Default::default()
        },
    )
    .unwrap();
    let bundle = dir.join(format!("bundle_{config}"));
    unimem::train::export(&run, &bundle, false).unwrap();
    bundle
}

/// configs/tiny-cpu.yaml trained 400 steps on the labeled xArm sample (once per test binary).
pub fn bundle() -> &'static Path {
    static B: OnceLock<Trained> = OnceLock::new();
    &B.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let bundle = train_bundle("tiny-cpu.yaml", xarm(), dir.path(), 400);
        Trained { _dir: dir, bundle }
    })
    .bundle
}

/// Frames and states of episode `ep` of the labeled xArm sample, through the replay source.
pub fn replay(ep: usize) -> unimem::runtime::source::ReplaySource {
    unimem::runtime::source::ReplaySource::open(xarm(), ep, None).unwrap()
}

/// `python -m unimem_sim serve-env` on a free port, killed on drop.
pub struct SimEnvServer {
    child: std::process::Child,
    pub addr: String,
}

impl Drop for SimEnvServer {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl SimEnvServer {
    pub fn start() -> SimEnvServer {
        use std::io::BufRead;
        let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
        let py = std::env::var_os("UNIMEM_SIM_PYTHON")
            .map(PathBuf::from)
            .unwrap_or_else(|| root.join("sim/.venv/bin/python"));
        assert!(
            py.exists(),
            "{} missing: run ./setup.sh (it creates sim/.venv), or set UNIMEM_SIM_PYTHON",
            py.display()
        );
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let gl = std::env::var("MUJOCO_GL").unwrap_or_else(|_| "egl".into());
        let mut child = std::process::Command::new(&py)
            .args([
                "-m",
                "unimem_sim",
                "serve-env",
                "--host",
                "127.0.0.1",
                "--port",
                &port.to_string(),
            ])
            .current_dir(root.join("sim"))
            .env("MUJOCO_GL", &gl)
            .env("PYOPENGL_PLATFORM", &gl)
            .stdout(std::process::Stdio::piped())
            .spawn()
            .expect("starting python -m unimem_sim serve-env");
        let out = child.stdout.take().unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for l in std::io::BufReader::new(out).lines().map_while(Result::ok) {
                let _ = tx.send(l);
            }
        });
        let mut s = SimEnvServer {
            child,
            addr: format!("127.0.0.1:{port}"),
        };
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(90);
        loop {
            match rx.recv_timeout(std::time::Duration::from_millis(200)) {
                Ok(l) if l.contains("listening on") => return s,
                Ok(_) => {}
                Err(_) => {
                    if let Ok(Some(st)) = s.child.try_wait() {
                        panic!("serve-env exited early with {st}");
                    }
                    assert!(
                        std::time::Instant::now() < deadline,
                        "serve-env did not start within 90 s"
                    );
                }
            }
        }
    }
}

/// configs/tiny-cpu-updown.yaml for `steps` steps on the labeled Panda sample, exported.
pub fn updown_bundle(dir: &Path, steps: u64) -> PathBuf {
    train_bundle("tiny-cpu-updown.yaml", samples_support::panda(), dir, steps)
}
