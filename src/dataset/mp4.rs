//! A cheap structural check of an mp4 (top-level boxes only, no decoding), so a missing or
//! truncated video is reported when a dataset is opened rather than deep inside a training run.

use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::Path;

use anyhow::{bail, Context, Result};

pub fn check_structure(path: &Path) -> Result<()> {
    let mut f =
        File::open(path).with_context(|| format!("{}: video file is missing", path.display()))?;
    let len = f.metadata()?.len();
    let mut pos = 0u64;
    let (mut moov, mut mdat, mut ftyp) = (false, false, false);
    while pos < len {
        let mut head = [0u8; 8];
        if len - pos < 8 {
            bail!(
                "{}: truncated mp4 (partial box header at byte {pos} of {len})",
                path.display()
            );
        }
        f.seek(SeekFrom::Start(pos))?;
        f.read_exact(&mut head)?;
        let mut size = u32::from_be_bytes(head[..4].try_into().unwrap()) as u64;
        let kind = &head[4..8];
        if size == 1 {
            let mut big = [0u8; 8];
            f.read_exact(&mut big)
                .with_context(|| format!("{}: truncated mp4", path.display()))?;
            size = u64::from_be_bytes(big);
        } else if size == 0 {
            size = len - pos;
        }
        if size < 8 {
            bail!(
                "{}: corrupt mp4 (box of size {size} at byte {pos})",
                path.display()
            );
        }
        if pos + size > len {
            bail!(
                "{}: truncated mp4: box {:?} at byte {pos} needs {size} bytes, the file ends after {}",
                path.display(),
                String::from_utf8_lossy(kind),
                len - pos
            );
        }
        match kind {
            b"moov" => moov = true,
            b"mdat" => mdat = true,
            b"ftyp" => ftyp = true,
            _ => {}
        }
        pos += size;
    }
    if !(ftyp && moov && mdat) {
        bail!(
            "{}: not a complete mp4 (ftyp {ftyp}, moov {moov}, mdat {mdat})",
            path.display()
        );
    }
    Ok(())
}
