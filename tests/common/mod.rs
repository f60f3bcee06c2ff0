//! Shared test helpers: fixture locations and temp copies.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

/// The project's own test fixtures (`tests/fixtures`): lerobot-written datasets, the SDK wire log,
/// a SentencePiece tokenizer, model goldens. `$UNIMEM_FIXTURES` points elsewhere.
pub fn fixtures() -> PathBuf {
    let p = std::env::var_os("UNIMEM_FIXTURES")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures"));
    assert!(
        p.join("lerobot").is_dir(),
        "fixtures not found at {} (UNIMEM_FIXTURES must name a folder laid out like tests/fixtures)",
        p.display()
    );
    p
}

pub fn lerobot_fixture(name: &str) -> PathBuf {
    fixtures().join("lerobot").join(name)
}

/// Copies a folder tree (fixtures are read-only) into `dst`, with write permission.
pub fn copy_tree(src: &Path, dst: &Path) {
    std::fs::create_dir_all(dst).unwrap();
    for e in std::fs::read_dir(src).unwrap() {
        let e = e.unwrap();
        let to = dst.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_tree(&e.path(), &to);
        } else {
            std::fs::copy(e.path(), &to).unwrap();
            let mut perm = std::fs::metadata(&to).unwrap().permissions();
            #[allow(clippy::permissions_set_readonly_false)]
            perm.set_readonly(false);
            std::fs::set_permissions(&to, perm).unwrap();
        }
    }
}

pub fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// The Python interpreter for peer checks: `$UNIMEM_PYTHON`, else the repo's `.venv`.
pub fn python() -> PathBuf {
    if let Some(p) = std::env::var_os("UNIMEM_PYTHON") {
        return PathBuf::from(p);
    }
    let venv = Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python");
    assert!(
        venv.exists(),
        "{} missing: run ./setup.sh first (it creates the test venv)",
        venv.display()
    );
    venv
}
