//! Atomic outputs: a file or a whole folder appears complete or not at all.

use std::ffi::CString;
use std::fs;
use std::io::Write;
use std::os::unix::ffi::OsStrExt;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};

/// A sibling path of `dest` for staging: same folder, so the final rename stays on one filesystem.
pub fn staging_path(dest: &Path, tag: &str) -> PathBuf {
    let name = dest
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "out".into());
    dest.with_file_name(format!(".{name}.{tag}-{}", std::process::id()))
}

/// Writes `bytes` to a temporary file beside `path`, then renames it into place.
pub fn write_file(path: &Path, bytes: &[u8]) -> Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        fs::create_dir_all(dir)
            .with_context(|| format!("{}: cannot create folder", dir.display()))?;
    }
    let tmp = staging_path(path, "tmp");
    let res = (|| -> Result<()> {
        let mut f = fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        fs::rename(&tmp, path)?;
        Ok(())
    })();
    if res.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    res.with_context(|| format!("{}: cannot write", path.display()))
}

/// Checks that `out` may be written: it must not exist unless `overwrite`.
pub fn check_output(out: &Path, overwrite: bool) -> Result<()> {
    if out.exists() && !overwrite {
        bail!(
            "{}: output already exists (pass --overwrite to replace it)",
            out.display()
        );
    }
    Ok(())
}

/// Moves the finished folder `staged` to `dest`. An existing `dest` is swapped out atomically
/// (renameat2 RENAME_EXCHANGE) and then removed, so a crash leaves the old or the new folder.
pub fn commit_dir(staged: &Path, dest: &Path, overwrite: bool) -> Result<()> {
    if !dest.exists() {
        fs::rename(staged, dest)
            .with_context(|| format!("{}: cannot move output into place", dest.display()))?;
        return Ok(());
    }
    if !overwrite {
        bail!(
            "{}: output already exists (pass --overwrite to replace it)",
            dest.display()
        );
    }
    if exchange(staged, dest).is_ok() {
        // `staged` now holds the old dataset.
        fs::remove_dir_all(staged)
            .with_context(|| format!("{}: cannot remove the replaced dataset", staged.display()))?;
        return Ok(());
    }
    let old = staging_path(dest, "old");
    fs::rename(dest, &old)
        .with_context(|| format!("{}: cannot move the old output aside", dest.display()))?;
    fs::rename(staged, dest)
        .with_context(|| format!("{}: cannot move output into place", dest.display()))?;
    fs::remove_dir_all(&old)
        .with_context(|| format!("{}: cannot remove the replaced dataset", old.display()))?;
    Ok(())
}

fn exchange(a: &Path, b: &Path) -> std::io::Result<()> {
    let ca = CString::new(a.as_os_str().as_bytes())?;
    let cb = CString::new(b.as_os_str().as_bytes())?;
    // SAFETY: both are valid NUL-terminated paths; renameat2 only reads them.
    let r = unsafe {
        libc::renameat2(
            libc::AT_FDCWD,
            ca.as_ptr(),
            libc::AT_FDCWD,
            cb.as_ptr(),
            libc::RENAME_EXCHANGE,
        )
    };
    if r == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error())
    }
}

/// Hard-links `src` to `dst`, copying when linking is impossible (another filesystem).
pub fn link_or_copy(src: &Path, dst: &Path) -> Result<()> {
    if let Some(dir) = dst.parent() {
        fs::create_dir_all(dir)?;
    }
    if fs::hard_link(src, dst).is_err() {
        fs::copy(src, dst)
            .with_context(|| format!("cannot copy {} to {}", src.display(), dst.display()))?;
    }
    Ok(())
}

/// Removes a staging folder when dropped, unless it was committed.
pub struct StagingDir {
    pub path: PathBuf,
    keep: bool,
}

impl StagingDir {
    pub fn new(dest: &Path) -> Result<StagingDir> {
        let path = staging_path(dest, "partial");
        if path.exists() {
            fs::remove_dir_all(&path)?;
        }
        fs::create_dir_all(&path)
            .with_context(|| format!("{}: cannot create staging folder", path.display()))?;
        Ok(StagingDir { path, keep: false })
    }
    pub fn commit(mut self, dest: &Path, overwrite: bool) -> Result<()> {
        commit_dir(&self.path, dest, overwrite)?;
        self.keep = true;
        Ok(())
    }
}

impl Drop for StagingDir {
    fn drop(&mut self) {
        if !self.keep {
            let _ = fs::remove_dir_all(&self.path);
        }
    }
}
