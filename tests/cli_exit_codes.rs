//! The binary's exit statuses (README "Exit codes"): 0 success, also when the reader of stdout
//! goes away early (`unimem samples | head`); 1 error; 2 usage.

mod samples_support;

use std::process::{Command, Output, Stdio};

use samples_support::{root, xarm};

/// Runs `unimem args` with its stdout a pipe whose read end is closed before anything is
/// written, as `| head` does once it has its lines.
fn into_closed_pipe(args: &[&str]) -> Output {
    let mut child = Command::new(env!("CARGO_BIN_EXE_unimem"))
        .args(args)
        .current_dir(root())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    child.wait_with_output().unwrap()
}

fn assert_quiet_success(what: &str, o: &Output) {
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        o.status.code() == Some(0) && !err.contains("panicked") && !err.contains("error:"),
        "{what}: {:?}, stderr: {err}",
        o.status
    );
}

/// Each used to panic in `println!` ("failed printing to stdout: Broken pipe", exit 101).
#[test]
fn printers_into_a_closed_pipe_exit_0_quietly() {
    let ds = xarm().to_str().unwrap();
    let tmp = tempfile::tempdir().unwrap();
    // Three tries each: every one must find the pipe already closed and exit 0.
    for i in 0..3 {
        let samples = ["samples", "--task", "TapScoopPour", "--dataset", ds];
        assert_quiet_success("samples", &into_closed_pipe(&samples));
        assert_quiet_success("label --list", &into_closed_pipe(&["label", "--list"]));
        let out = tmp.path().join(format!("stats{i}"));
        let stats = ["stats", "--dataset", ds, "--out", out.to_str().unwrap()];
        assert_quiet_success("stats", &into_closed_pipe(&stats));
        // The work before the summary line was done.
        assert!(out.join("stats.json").is_file());
    }
}

#[test]
fn errors_exit_1_and_usage_errors_exit_2() {
    let run = |args: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_unimem"))
            .args(args)
            .current_dir(root())
            .output()
            .unwrap()
    };
    let o = run(&["info", "--dataset", "/nonexistent/ds"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.starts_with("error: ") && err.contains("/nonexistent/ds"),
        "{err}"
    );
    for bad in [
        &["info", "--no-such-flag"][..],
        &["no-such-command"],
        &["label"],
    ] {
        let o = run(bad);
        assert_eq!(
            o.status.code(),
            Some(2),
            "{bad:?}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
    }
    assert_eq!(run(&["--version"]).status.code(), Some(0));
}
