//! Small shared helpers of every stage: progress bars, locating the bundled data, atomic writes,
//! PNG, SHA-256 and tensor files. Imports nothing of the stages.

pub mod atomic;
pub mod font;
pub mod hash;
pub mod png;
pub mod tensor_io;

use std::path::PathBuf;

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

/// A progress bar on stderr; hidden when stderr is not a terminal or `quiet` is set.
pub fn progress(len: u64, what: &str, quiet: bool) -> ProgressBar {
    let pb = ProgressBar::new(len);
    if quiet {
        pb.set_draw_target(ProgressDrawTarget::hidden());
    }
    pb.set_style(
        ProgressStyle::with_template("{msg:>10} [{bar:30}] {pos}/{len} {per_sec} eta {eta}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    pb.set_message(what.to_string());
    pb
}

/// Lets glibc's malloc keep the memory a file-by-file pass frees instead of handing it back to
/// the kernel after each file and faulting it in again for the next (`M_TRIM_THRESHOLD`, which
/// also stops the threshold's adjustment). `unimem label` on 300 episodes took ~22,600 page
/// faults with glibc's defaults and ~6,500 with this, ~15 % of its wall time; `unimem samples`
/// was not helped (it reuses its batch buffers instead), so only `label` asks for it.
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets malloc's parameters; no allocation is in flight in this call.
    unsafe {
        libc::mallopt(libc::M_TRIM_THRESHOLD, 512 << 20);
    }
}

/// The repository's `data-samples/` folder: `$UNIMEM_DATA_SAMPLES`, else `./data-samples`.
pub fn data_samples_dir() -> PathBuf {
    repo_dir("data-samples")
}

/// A folder of the repository that users edit (`tasks`, `labelers`, `configs`): `$UNIMEM_<NAME>`
/// (`-` as `_`), else `./<name>` in the working directory. Never the folder the binary was built
/// from: a binary built in one clone must not silently read another clone's rule files.
pub fn repo_dir(name: &str) -> PathBuf {
    let var = format!("UNIMEM_{}", name.to_uppercase().replace('-', "_"));
    std::env::var_os(var)
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(name))
}

/// The default dataset of every command: the bundled xArm TapScoopPour sample.
pub fn default_dataset() -> PathBuf {
    data_samples_dir().join("xarm_tapscooppour_v21")
}

static INTERRUPTED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

extern "C" fn on_sigint(_: libc::c_int) {
    INTERRUPTED.store(true, std::sync::atomic::Ordering::SeqCst);
}

/// A flag that Ctrl-C (SIGINT) and SIGTERM set, for loops that must stop a robot cleanly.
pub fn interrupt_flag() -> &'static std::sync::atomic::AtomicBool {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let h = on_sigint as extern "C" fn(libc::c_int) as libc::sighandler_t;
        // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
        unsafe {
            libc::signal(libc::SIGINT, h);
            libc::signal(libc::SIGTERM, h);
        }
    });
    &INTERRUPTED
}

/// Index of the largest value (the first one on ties); `None` for an empty slice.
pub fn argmax(v: &[f32]) -> Option<usize> {
    (0..v.len()).max_by(|&a, &b| v[a].total_cmp(&v[b]).then(b.cmp(&a)))
}
