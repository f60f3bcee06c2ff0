//! The official Python SDK (xarm-python-sdk 1.18.4) drives our simulator through
//! tests/py/sdk_drive_sim.py and every call returns 0.
//!
//! Needs the SDK in a venv: `python3 -m venv .venv && .venv/bin/pip install xarm-python-sdk==1.18.4`
//! (or set UNIMEM_XARM_PYTHON to an interpreter that has it). The SDK always uses port 502 and
//! the fixed report ports, so the simulator binds them on 127.0.0.9 (root needed for 502).
//! The script also parses our 30000 frames with the SDK's own `ReportDataStructure`.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use unimem::robots::xarm::sim::{self, SimConfig};

const HOST: &str = "127.0.0.9";

fn python() -> PathBuf {
    let p = std::env::var_os("UNIMEM_XARM_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python"));
    let ok = Command::new(&p)
        .args([
            "-c",
            "import xarm.version as v; assert v.__version__ == '1.18.4', v.__version__",
        ])
        .stdout(Stdio::null())
        .status()
        .map(|s| s.success())
        .unwrap_or(false);
    assert!(
        ok,
        "{} cannot import xarm-python-sdk 1.18.4. Install it with: python3 -m venv .venv && \
         .venv/bin/pip install xarm-python-sdk==1.18.4 (or set UNIMEM_XARM_PYTHON)",
        p.display()
    );
    p
}

fn run_script(py: &Path, report_type: &str) -> String {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/py/sdk_drive_sim.py");
    let mut child = Command::new(py)
        .arg(&script)
        .args([HOST, report_type])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("python starts");
    let until = Instant::now() + Duration::from_secs(120);
    loop {
        if child.try_wait().unwrap().is_some() {
            break;
        }
        if Instant::now() > until {
            let _ = child.kill();
            panic!("the SDK script ran past 120 s");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let out = child.wait_with_output().unwrap();
    let text = format!(
        "{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        out.status.success(),
        "SDK script ({report_type}) failed:\n{text}"
    );
    text
}

#[test]
fn official_sdk_drives_the_simulator() {
    let py = python();
    for report_type in ["rich", "real"] {
        // A fresh controller per run: the script checks the power-on pose.
        let h = sim::start(SimConfig {
            host: HOST.into(),
            ..SimConfig::default()
        })
        .expect("binding 127.0.0.9:502 and 30000-30003 (needs root and free ports)");
        let text = run_script(&py, report_type);
        let ok = text
            .lines()
            .find(|l| l.starts_with("OK "))
            .unwrap_or_else(|| panic!("no OK line:\n{text}"));
        let steps: usize = ok.split_whitespace().nth(1).unwrap().parse().unwrap();
        assert!(steps >= 80, "only {steps} steps ran ({report_type})");
        let reqs = h.requests();
        assert_eq!(
            (reqs[0].register, reqs[0].protocol),
            (1, 2),
            "the SDK starts with get_version on protocol 2"
        );
        assert!(
            reqs.iter().any(|r| r.protocol == 3),
            "the SDK switched to protocol 3"
        );
        assert_eq!(
            h.unhandled_registers(),
            Vec::<u8>::new(),
            "registers the SDK used that the simulator lacks"
        );
    }
}
