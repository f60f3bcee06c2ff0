//! A cheap structural check of an mp4 (top-level boxes only, no decoding), so a missing or
//! truncated video is reported when a dataset is opened rather than deep inside a training run.

use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::Path;

use anyhow::{bail, Context, Result};

pub fn check_structure(path: &Path) -> Result<()> {
    let mut f =
        File::open(path).with_context(|| format!("{}: video file is missing", path.display()))?;
    let len = f
        .metadata()
        .with_context(|| format!("{}: cannot read the file size", path.display()))?
        .len();
    check_boxes(&mut f, len, &path.display().to_string())
}

/// Walks the top-level boxes of `len` bytes of `r`; `name` is what errors call the file.
///
/// Every size comes from the file, so all offset arithmetic is checked: a 64-bit largesize near
/// `u64::MAX` must not wrap `pos + size` back into the file (that made the walk loop forever). Each
/// accepted box is at least 8 bytes, so the walk ends after at most `len / 8` boxes.
fn check_boxes<R: Read + Seek>(r: &mut R, len: u64, name: &str) -> Result<()> {
    let mut pos = 0u64;
    let (mut moov, mut mdat, mut ftyp) = (false, false, false);
    while pos < len {
        let left = len - pos;
        if left < 8 {
            bail!("{name}: truncated mp4 (partial box header at byte {pos} of {len})");
        }
        let mut head = [0u8; 8];
        r.seek(SeekFrom::Start(pos))
            .and_then(|_| r.read_exact(&mut head))
            .with_context(|| format!("{name}: cannot read the box header at byte {pos}"))?;
        let kind = String::from_utf8_lossy(&head[4..8]).into_owned();
        let size = match u32::from_be_bytes([head[0], head[1], head[2], head[3]]) {
            0 => left,
            1 => {
                if left < 16 {
                    bail!(
                        "{name}: truncated mp4 (box {kind:?} at byte {pos} declares a 64-bit size \
                         but only {left} bytes remain)"
                    );
                }
                let mut big = [0u8; 8];
                r.read_exact(&mut big).with_context(|| {
                    format!("{name}: cannot read the 64-bit size of box {kind:?} at byte {pos}")
                })?;
                let size = u64::from_be_bytes(big);
                if size < 16 {
                    bail!(
                        "{name}: corrupt mp4 (box {kind:?} at byte {pos} has 64-bit size {size}, \
                         less than its 16-byte header)"
                    );
                }
                size
            }
            s => u64::from(s),
        };
        if size < 8 {
            bail!("{name}: corrupt mp4 (box {kind:?} of size {size} at byte {pos})");
        }
        let end = match pos.checked_add(size) {
            Some(end) if end <= len => end,
            _ => bail!(
                "{name}: truncated mp4: box {kind:?} at byte {pos} needs {size} bytes, the file \
                 ends after {left}"
            ),
        };
        match &head[4..8] {
            b"moov" => moov = true,
            b"mdat" => mdat = true,
            b"ftyp" => ftyp = true,
            _ => {}
        }
        pos = end;
    }
    if !(ftyp && moov && mdat) {
        bail!("{name}: not a complete mp4 (ftyp {ftyp}, moov {moov}, mdat {mdat})");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Cursor;
    use std::sync::mpsc;
    use std::time::Duration;

    /// Runs `f` on its own thread so that a walk that never ends fails the test instead of
    /// hanging it, and a panic is reported as a failure with its message.
    fn within(secs: u64, f: impl FnOnce() + Send + 'static) {
        let (tx, rx) = mpsc::channel();
        let h = std::thread::spawn(move || {
            f();
            let _ = tx.send(());
        });
        match rx.recv_timeout(Duration::from_secs(secs)) {
            Ok(()) => h.join().unwrap(),
            Err(mpsc::RecvTimeoutError::Disconnected) => match h.join() {
                Err(p) => std::panic::resume_unwind(p),
                Ok(()) => unreachable!(),
            },
            Err(mpsc::RecvTimeoutError::Timeout) => {
                panic!("the mp4 box walk did not end in {secs} s")
            }
        }
    }

    /// splitmix64: a fixed seed gives the same cases on every run and platform.
    struct Rng(u64);
    impl Rng {
        fn next(&mut self) -> u64 {
            self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            z ^ (z >> 31)
        }
        fn below(&mut self, n: u64) -> u64 {
            self.next() % n
        }
    }

    fn push_box(
        buf: &mut Vec<u8>,
        size32: u32,
        kind: &[u8; 4],
        large: Option<u64>,
        payload: usize,
    ) {
        buf.extend_from_slice(&size32.to_be_bytes());
        buf.extend_from_slice(kind);
        if let Some(l) = large {
            buf.extend_from_slice(&l.to_be_bytes());
        }
        buf.extend(std::iter::repeat_n(0xab, payload));
    }

    fn check_bytes(bytes: &[u8], name: &str) -> Result<()> {
        check_boxes(&mut Cursor::new(bytes), bytes.len() as u64, name)
    }

    /// A box header whose size field is chosen from the cases the walk must survive.
    fn random_box(rng: &mut Rng, buf: &mut Vec<u8>) {
        const KINDS: [&[u8; 4]; 5] = [b"ftyp", b"moov", b"mdat", b"free", b"\xff\x00zz"];
        let kind = KINDS[rng.below(KINDS.len() as u64) as usize];
        let payload = rng.below(24) as usize;
        let exact = 8 + payload as u32;
        match rng.below(9) {
            0 => push_box(buf, exact, kind, None, payload),
            1 => push_box(buf, 0, kind, None, payload),
            2 => push_box(buf, 1, kind, Some(16 + payload as u64), payload),
            3 => push_box(buf, 1, kind, Some(u64::MAX - rng.below(64)), payload),
            4 => push_box(buf, 1, kind, Some(rng.next()), payload),
            5 => push_box(buf, 1, kind, Some(rng.below(16)), payload),
            6 => push_box(buf, rng.below(8) as u32, kind, None, payload),
            7 => push_box(buf, rng.next() as u32, kind, None, payload),
            // A largesize of 2^64 - pos (+0..3): a wrapping `pos + size` lands back at the start.
            _ => {
                let back = buf.len() as u64;
                let large = 0u64.wrapping_sub(back).wrapping_add(rng.below(4));
                push_box(buf, 1, kind, Some(large), payload)
            }
        }
    }

    #[test]
    fn well_formed_boxes_pass_including_size_zero_and_largesize() {
        let mut b = Vec::new();
        push_box(&mut b, 16, b"ftyp", None, 8);
        push_box(&mut b, 1, b"moov", Some(20), 4);
        push_box(&mut b, 0, b"mdat", None, 100);
        check_bytes(&b, "ok.mp4").unwrap();
    }

    /// The 32-byte file that made a release build loop forever: a largesize of 2^64 - 16 at byte
    /// 16 wrapped `pos + size` to 0, so the walk restarted at the first box.
    #[test]
    fn largesize_that_wraps_to_the_start_is_an_error_not_a_hang() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("wrap.mp4");
        let mut b = Vec::new();
        push_box(&mut b, 16, b"ftyp", None, 8);
        push_box(&mut b, 1, b"mdat", Some(u64::MAX - 15), 0);
        assert_eq!(b.len(), 32);
        std::fs::write(&p, &b).unwrap();
        let shown = p.display().to_string();
        within(20, move || {
            let e = format!("{:#}", check_structure(&p).unwrap_err());
            assert!(e.contains(&shown) && e.contains("at byte 16"), "{e}");
        });
    }

    #[test]
    fn random_and_truncated_box_headers_never_hang_or_panic() {
        within(60, || {
            let mut rng = Rng(0x5eed_b0c5);
            let mut oks = 0;
            for case in 0..20_000u32 {
                let mut buf = Vec::new();
                if case % 5 == 0 {
                    let n = rng.below(64) as usize;
                    buf.extend((0..n).map(|_| rng.next() as u8));
                } else {
                    for _ in 0..1 + rng.below(6) {
                        random_box(&mut rng, &mut buf);
                    }
                    if rng.below(2) == 0 {
                        buf.truncate(rng.below(buf.len() as u64 + 1) as usize);
                    }
                }
                let name = format!("fuzz-{case}.mp4");
                match check_bytes(&buf, &name) {
                    Ok(()) => oks += 1,
                    Err(e) => {
                        let msg = format!("{e:#}");
                        assert!(msg.starts_with(&name), "case {case}: {msg}");
                        assert!(
                            msg.contains(" at byte ") || msg.contains("not a complete mp4"),
                            "case {case}: the error names no offset: {msg}"
                        );
                    }
                }
            }
            // The generator must also produce whole files, or it only exercises the first check.
            assert!(oks > 0);
        });
    }
}
