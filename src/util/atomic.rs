//! Atomic outputs: a file or a whole folder appears complete or not at all.

use std::ffi::CString;
use std::fs;
use std::io::{self, Write};
use std::os::unix::ffi::OsStrExt;
use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use anyhow::{bail, Context, Result};

/// A sibling path of `dest` for staging a folder: same folder, so the final rename stays on one
/// filesystem. The process id and a per-process counter keep stagings of the same `dest` by
/// other calls, threads or processes apart.
pub fn staging_path(dest: &Path, tag: &str) -> PathBuf {
    static NEXT: AtomicU64 = AtomicU64::new(0);
    let n = NEXT.fetch_add(1, Ordering::Relaxed);
    let name = dest
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "out".into());
    dest.with_file_name(format!(".{name}.{tag}-{}-{n}", std::process::id()))
}

fn parent_dir(path: &Path) -> &Path {
    match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    }
}

/// A file that replaces `dest` only when [`AtomicFile::commit`] succeeds. The bytes go to a
/// uniquely named temporary file beside `dest` (so concurrent writers of one path never share
/// it), which is removed if the `AtomicFile` is dropped uncommitted.
pub struct AtomicFile {
    tmp: tempfile::NamedTempFile,
    dest: PathBuf,
}

impl AtomicFile {
    /// Creates the temporary file, and `dest`'s folder when missing.
    pub fn create(dest: &Path) -> Result<AtomicFile> {
        let name = dest
            .file_name()
            .with_context(|| format!("{}: not a file path", dest.display()))?;
        let dir = parent_dir(dest);
        fs::create_dir_all(dir)
            .with_context(|| format!("{}: cannot create folder", dir.display()))?;
        let prefix = format!(".{}.", name.to_string_lossy());
        let tmp = tempfile::Builder::new()
            .prefix(&prefix)
            .suffix(".partial")
            // tempfile's default is 0600; outputs get the mode File::create gives (umask applies).
            .permissions(fs::Permissions::from_mode(0o666))
            .tempfile_in(dir)
            .with_context(|| format!("{}: cannot create a temporary file", dest.display()))?;
        Ok(AtomicFile {
            tmp,
            dest: dest.to_path_buf(),
        })
    }

    /// Where the bytes go until the commit (for messages).
    pub fn temp_path(&self) -> &Path {
        self.tmp.path()
    }

    /// Syncs the file, renames it over `dest`, then syncs the folder so the rename itself
    /// survives a crash.
    pub fn commit(self) -> Result<()> {
        let AtomicFile { tmp, dest } = self;
        let what = || format!("{}: cannot write", dest.display());
        tmp.as_file().sync_all().with_context(what)?;
        // On failure the PersistError (and with it the temporary file) is dropped, which removes it.
        tmp.persist(&dest).map_err(|e| e.error).with_context(what)?;
        let dir = parent_dir(&dest);
        fs::File::open(dir)
            .and_then(|d| d.sync_all())
            .with_context(|| format!("{}: cannot sync the folder", dir.display()))
    }
}

impl Write for AtomicFile {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        self.tmp.write(buf)
    }
    fn flush(&mut self) -> io::Result<()> {
        self.tmp.flush()
    }
}

/// Writes `bytes` to `path` atomically (see [`AtomicFile`]), creating its folder when missing.
pub fn write_file(path: &Path, bytes: &[u8]) -> Result<()> {
    let mut f = AtomicFile::create(path)?;
    f.write_all(bytes)
        .with_context(|| format!("{}: cannot write", path.display()))?;
    f.commit()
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

#[cfg(test)]
mod tests {
    use super::*;

    fn entries(d: &Path) -> Vec<String> {
        let mut v: Vec<String> = fs::read_dir(d)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    }

    #[test]
    fn concurrent_writers_of_one_path_both_succeed_with_whole_contents() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("out.bin");
        // Large enough that a shared temporary name would interleave or lose a rename.
        let contents = &[vec![b'a'; 256 * 1024], vec![b'b'; 300 * 1024]];
        let start = std::sync::Barrier::new(2);
        std::thread::scope(|s| {
            let handles: Vec<_> = contents
                .iter()
                .map(|c| {
                    let (path, start) = (&path, &start);
                    s.spawn(move || {
                        start.wait();
                        for _ in 0..40 {
                            write_file(path, c)?;
                            let now = fs::read(path).unwrap();
                            assert!(contents.contains(&now), "torn file of {} bytes", now.len());
                        }
                        anyhow::Ok(())
                    })
                })
                .collect();
            for h in handles {
                h.join().unwrap().unwrap();
            }
        });
        let last = fs::read(&path).unwrap();
        assert!(contents.contains(&last));
        assert_eq!(entries(dir.path()), vec!["out.bin"]);
    }

    #[test]
    fn failed_writes_leave_no_temporary_file() {
        let dir = tempfile::tempdir().unwrap();
        // A folder in the way: the rename onto it fails after the bytes were written.
        let blocked = dir.path().join("taken");
        fs::create_dir(&blocked).unwrap();
        fs::write(blocked.join("inside"), b"x").unwrap();
        let err = write_file(&blocked, b"new bytes").unwrap_err();
        assert!(format!("{err:#}").contains("taken"), "{err:#}");
        assert_eq!(entries(dir.path()), vec!["taken"]);

        // Dropped before the commit: nothing appears, not even the temporary file.
        let path = dir.path().join("never.txt");
        let mut f = AtomicFile::create(&path).unwrap();
        f.write_all(b"half").unwrap();
        assert!(f.temp_path().exists());
        drop(f);
        assert_eq!(entries(dir.path()), vec!["taken"]);
    }

    #[test]
    fn replaces_the_old_file_and_keeps_the_usual_mode() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("sub/dir/f.json");
        write_file(&path, b"one").unwrap();
        write_file(&path, b"two").unwrap();
        assert_eq!(fs::read(&path).unwrap(), b"two");
        assert_eq!(entries(&dir.path().join("sub/dir")), vec!["f.json"]);
        let plain = dir.path().join("plain");
        fs::File::create(&plain).unwrap();
        let mode = |p: &Path| fs::metadata(p).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode(&path), mode(&plain));
    }

    #[test]
    fn staging_paths_are_unique_per_call() {
        let dest = Path::new("/data/out");
        let (a, b) = (staging_path(dest, "partial"), staging_path(dest, "partial"));
        assert_ne!(a, b);
        assert_eq!(a.parent(), dest.parent());
        assert!(a
            .file_name()
            .unwrap()
            .to_string_lossy()
            .starts_with(".out.partial-"));
    }
}
