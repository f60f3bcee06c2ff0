//! Shared helpers for the video tests: the fixtures' frame pattern, and ffmpeg-CLI test videos.
#![allow(dead_code)]

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

pub const CAMERA_COLORS: [[u8; 3]; 2] = [[255, 255, 0], [0, 255, 255]];

/// The lerobot-written datasets (`tests/fixtures/lerobot`); `UNIMEM_FIXTURES` overrides the parent.
pub fn fixtures_root() -> PathBuf {
    let root = std::env::var_os("UNIMEM_FIXTURES")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures"))
        .join("lerobot");
    assert!(
        root.join("README.md").is_file(),
        "LeRobot fixtures not found at {}",
        root.display()
    );
    root
}

/// Pattern frame as in the fixtures' the lerobot fixtures' generator (tests/fixtures/lerobot/README.md): H = 64, W a multiple of 16.
pub fn make_pattern(w: usize, frame_index: u32, episode_index: u32, cam: usize) -> Vec<u8> {
    let h = 64;
    let mut img = vec![0u8; h * w * 3];
    let cw = w / 8;
    let fill = |img: &mut Vec<u8>, y0: usize, y1: usize, x0: usize, x1: usize, rgb: [u8; 3]| {
        for y in y0..y1 {
            for x in x0..x1 {
                img[(y * w + x) * 3..(y * w + x) * 3 + 3].copy_from_slice(&rgb);
            }
        }
    };
    for c in 0..8 {
        let bit = 7 - c;
        if (frame_index >> bit) & 1 == 1 {
            fill(&mut img, 0, 16, c * cw, (c + 1) * cw, [255; 3]);
        }
        if (episode_index >> bit) & 1 == 1 {
            fill(&mut img, 16, 32, c * cw, (c + 1) * cw, [255; 3]);
        }
    }
    let cols = w / 16;
    let k = frame_index as usize % (2 * cols);
    let (r, c) = (k / cols, k % cols);
    fill(
        &mut img,
        32 + 16 * r,
        32 + 16 * (r + 1),
        16 * c,
        16 * (c + 1),
        CAMERA_COLORS[cam],
    );
    img
}

#[derive(Debug, PartialEq, Eq, Clone, Copy)]
pub struct Decoded {
    pub frame_index: u32,
    pub episode_index: u32,
    pub square_cell: usize,
    pub cam: usize,
}

/// Reads the pattern back (same thresholds as the lerobot fixtures' generator (tests/fixtures/lerobot/README.md) `decode_frame`).
pub fn decode_pattern(data: &[u8], w: usize, h: usize) -> Decoded {
    assert_eq!(h, 64, "pattern frames are 64 rows");
    assert_eq!(data.len(), w * h * 3);
    let px = |y: usize, x: usize| &data[(y * w + x) * 3..(y * w + x) * 3 + 3];
    let cw = w / 8;
    let bits = |r0: usize| {
        let mut v = 0u32;
        for c in 0..8 {
            let (mut sum, mut n) = (0.0f64, 0.0f64);
            for y in r0 + 3..r0 + 13 {
                for x in c * cw + 2..(c + 1) * cw - 2 {
                    let p = px(y, x);
                    sum += (p[0] as f64 + p[1] as f64 + p[2] as f64) / 3.0;
                    n += 1.0;
                }
            }
            v = (v << 1) | u32::from(sum / n > 127.5);
        }
        v
    };
    let cols = w / 16;
    let (mut best, mut best_k, mut best_cam) = (-1.0f64, 0usize, 0usize);
    for k in 0..2 * cols {
        let (r, c) = (k / cols, k % cols);
        let (mut s, mut rs, mut bs, mut n) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
        for y in 32 + 16 * r + 3..32 + 16 * (r + 1) - 3 {
            for x in 16 * c + 3..16 * (c + 1) - 3 {
                let p = px(y, x);
                s += *p.iter().max().unwrap() as f64;
                rs += p[0] as f64;
                bs += p[2] as f64;
                n += 1.0;
            }
        }
        if s / n > best {
            best = s / n;
            best_k = k;
            best_cam = if rs > bs { 0 } else { 1 };
        }
    }
    Decoded {
        frame_index: bits(0),
        episode_index: bits(16),
        square_cell: best_k,
        cam: best_cam,
    }
}

pub fn expected_pattern(w: usize, frame_index: u32, episode_index: u32, cam: usize) -> Decoded {
    Decoded {
        frame_index,
        episode_index,
        square_cell: frame_index as usize % (2 * (w / 16)),
        cam,
    }
}

/// A fresh temp folder for one test (removed by `Drop`).
pub struct TempDir(pub PathBuf);
impl TempDir {
    pub fn new(name: &str) -> Self {
        let p = std::env::temp_dir().join(format!("unimem-video-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(&p).unwrap();
        TempDir(p)
    }
}
impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

pub fn ffmpeg_bin() -> String {
    let bin = std::env::var("FFMPEG").unwrap_or_else(|_| "ffmpeg".into());
    match Command::new(&bin).arg("-version").stdout(Stdio::null()).stderr(Stdio::null()).status() {
        Ok(s) if s.success() => bin,
        _ => panic!(
            "the ffmpeg CLI ('{bin}') is missing; the video tests need it to make test videos. \
             Run the project set-up (it installs Debian's `ffmpeg` package: apt-get install -y ffmpeg)"
        ),
    }
}

/// Encodes pattern frames (episode `ep`, camera `cam`, `n` frames, W = `w`) with the ffmpeg CLI.
/// `codec_args` are the encoder options, e.g. `["-c:v", "libx264"]`.
pub fn encode_pattern(
    out: &Path,
    w: usize,
    n: u32,
    ep: u32,
    cam: usize,
    fps: u32,
    codec_args: &[&str],
) {
    let bin = ffmpeg_bin();
    let mut child = Command::new(&bin)
        .env("SVT_LOG", "1") // SVT-AV1 prints its banner to stderr otherwise
        .args([
            "-hide_banner",
            "-loglevel",
            "error",
            "-y",
            "-f",
            "rawvideo",
            "-pix_fmt",
            "rgb24",
        ])
        .args(["-s", &format!("{w}x64"), "-r", &fps.to_string(), "-i", "-"])
        .args(codec_args)
        .args(["-pix_fmt", "yuv420p"])
        .arg(out)
        .stdin(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn ffmpeg");
    {
        let mut stdin = child.stdin.take().unwrap();
        for f in 0..n {
            stdin.write_all(&make_pattern(w, f, ep, cam)).unwrap();
        }
    }
    let o = child.wait_with_output().unwrap();
    assert!(
        o.status.success(),
        "ffmpeg failed for {}: {}",
        out.display(),
        String::from_utf8_lossy(&o.stderr)
    );
}

/// RGB24 frame `index` of `path` as the ffmpeg CLI decodes it (bilinear swscale), at `size`.
pub fn ffmpeg_cli_frame(path: &Path, index: u32, size: (u32, u32)) -> Vec<u8> {
    let bin = ffmpeg_bin();
    let o = Command::new(&bin)
        .args(["-hide_banner", "-loglevel", "error", "-i"])
        .arg(path)
        .args([
            "-vf",
            &format!("select=eq(n\\,{index})"),
            "-frames:v",
            "1",
            "-sws_flags",
            "bilinear",
        ])
        .args([
            "-s",
            &format!("{}x{}", size.0, size.1),
            "-pix_fmt",
            "rgb24",
            "-f",
            "rawvideo",
            "-",
        ])
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "ffmpeg decode failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    o.stdout
}
