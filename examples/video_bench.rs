//! Sequential decode (`frames_at`) against one seek per frame (`frame_at`).
//! Usage: cargo run --release --example video_bench [-- FILE.mp4 ...]
//! Without files it makes test clips with the ffmpeg CLI in a temp folder.
// A measuring program: its report is its stdout (the lint guards the commands' closed-pipe handling).
#![allow(clippy::print_stdout)]

use std::path::PathBuf;
use std::process::Command;

use unimem::dataset::video::{bench_decode, VideoReader};

fn make_clips(dir: &std::path::Path) -> anyhow::Result<Vec<PathBuf>> {
    let specs: [(&str, &str, &[&str]); 4] = [
        (
            "av1_224_g2.mp4",
            "testsrc2=size=224x224:rate=30",
            &["-c:v", "libsvtav1", "-g", "2", "-crf", "30", "-preset", "8"],
        ),
        (
            "av1_640x480_g2.mp4",
            "testsrc2=size=640x480:rate=30",
            &["-c:v", "libsvtav1", "-g", "2", "-crf", "30", "-preset", "8"],
        ),
        (
            "h264_224_g250.mp4",
            "testsrc2=size=224x224:rate=30",
            &["-c:v", "libx264", "-preset", "veryfast"],
        ),
        (
            "h264_640x480_g30.mp4",
            "testsrc2=size=640x480:rate=30",
            &["-c:v", "libx264", "-preset", "veryfast", "-g", "30"],
        ),
    ];
    let mut out = Vec::new();
    for (name, src, codec) in specs {
        let p = dir.join(name);
        let st = Command::new("ffmpeg")
            .env("SVT_LOG", "1")
            .args([
                "-hide_banner",
                "-loglevel",
                "error",
                "-y",
                "-f",
                "lavfi",
                "-i",
                src,
                "-t",
                "10",
            ])
            .args(codec)
            .args(["-pix_fmt", "yuv420p"])
            .arg(&p)
            .status()
            .map_err(|e| {
                anyhow::anyhow!(
                    "ffmpeg CLI not runnable ({e}); run the set-up (apt-get install ffmpeg)"
                )
            })?;
        anyhow::ensure!(st.success(), "ffmpeg failed making {name}");
        out.push(p);
    }
    Ok(out)
}

fn main() -> anyhow::Result<()> {
    let args: Vec<PathBuf> = std::env::args().skip(1).map(PathBuf::from).collect();
    let tmp = std::env::temp_dir().join(format!("unimem-video-bench-{}", std::process::id()));
    let files = if args.is_empty() {
        std::fs::create_dir_all(&tmp)?;
        make_clips(&tmp)?
    } else {
        args
    };
    println!("| file | codec | size | frames | out | sequential fps (seeks) | per-frame seek fps (seeks) | speed-up |");
    println!("|---|---|---|---|---|---|---|---|");
    for f in &files {
        let info = VideoReader::open(f)?.info().clone();
        for size in [None, Some((224u32, 224u32))] {
            let b = bench_decode(f, size, 300)?;
            println!(
                "| {} | {} | {}x{} | {} | {} | {:.0} ({}) | {:.0} ({}) | {:.1}x |",
                f.file_name().unwrap().to_string_lossy(),
                info.codec,
                info.width,
                info.height,
                b.frames,
                size.map(|(w, h)| format!("{w}x{h}"))
                    .unwrap_or("native".into()),
                b.sequential_fps(),
                b.sequential_seeks,
                b.per_frame_seek_fps(),
                b.per_frame_seeks,
                b.per_frame_seek_s / b.sequential_s
            );
        }
    }
    let _ = std::fs::remove_dir_all(&tmp);
    Ok(())
}
