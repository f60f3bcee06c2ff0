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
    // a missing interpreter: refused before anything runs, with the fix
    let out = unimem()
        .args(["sim", "--python", "/nonexistent/python", "check"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert_eq!(
        String::from_utf8_lossy(&out.stderr),
        "error: /nonexistent/python missing: run ./setup.sh (it creates sim/.venv with robosuite \
         1.5.2 and mujoco 3.3.7), or pass --python\n"
    );
    assert!(out.stdout.is_empty());
    // the package refuses an unknown task (argparse, exit 2): its message reaches the caller's
    // stderr, and unimem names the subcommand and the status it passed on
    let out = unimem()
        .args(["sim", "check", "--task", "NoSuchTask", "--episodes", "1"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains(
            "python -m unimem_sim check: error: argument --task: invalid choice: 'NoSuchTask'"
        ),
        "{err}"
    );
    assert!(
        err.ends_with("\nerror: unimem_sim check exited with exit status: 2\n"),
        "{err}"
    );
}
