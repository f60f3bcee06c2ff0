//! `unimem sim` runs the robosuite package through its venv and passes its exit status on.

use std::process::Command;

fn unimem() -> Command {
    Command::new(env!("CARGO_BIN_EXE_unimem"))
}

#[test]
fn sim_check_runs_a_scored_demo() {
    let out = unimem()
        .args(["sim", "check", "--task", "UpDown", "--episodes", "1"])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_str(text.lines().last().unwrap()).unwrap();
    assert_eq!(v["task"], "UpDown");
    assert_eq!(v["successes"], 1);
}

#[test]
fn sim_errors_are_clear() {
    let out = unimem()
        .args(["sim", "--python", "/nonexistent/python", "check"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("setup.sh"));
    let out = unimem()
        .args(["sim", "check", "--task", "NoSuchTask", "--episodes", "1"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("exited"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}
