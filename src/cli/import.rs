use std::path::PathBuf;

use std::io::Write;

use anyhow::Result;
use clap::Args;

use crate::dataset::import;

#[derive(Args, Debug)]
#[command(
    after_help = "Reads a raw episode folder (manifest.json + episode_NNNNNN.safetensors, see docs/import.md) \
and writes a LeRobot dataset (v3.0 or v2.1, as the manifest says) through unimem's dataset writer: \
parquet, ffmpeg-encoded videos, episode metadata and stats. The output appears complete or not at all.\n\n\
With --follow the producer streams: it writes manifest.json, then each episode file, announcing it on stdin; \
the raw folder then holds only the episodes not yet written (the sim recorder works this way).\n\n\
Example:\n  unimem import --raw /tmp/demos.raw --out data/updown_v30\n  unimem import --raw /tmp/demos.raw --out data/updown_v30 --overwrite\n  \
producer | unimem import --raw /tmp/demos.raw --out data/updown_v30 --follow"
)]
pub struct ImportArgs {
    /// Raw episode folder (manifest.json, episode_000000.safetensors, …, optional extra/).
    #[arg(long, value_name = "DIR")]
    pub raw: PathBuf,
    /// Dataset folder to create.
    #[arg(long, value_name = "DATASET")]
    pub out: PathBuf,
    /// Stream: print `ready` once the manifest is accepted, then read episode announcements from
    /// stdin (`episode_NNNNNN.safetensors` lines, then `done`), deleting each raw episode once
    /// written; stdin ending without `done` writes nothing.
    #[arg(long)]
    pub follow: bool,
    /// Replace an existing output folder.
    #[arg(long)]
    pub overwrite: bool,
    /// No progress bar.
    #[arg(long, short)]
    pub quiet: bool,
}

pub fn run(a: ImportArgs) -> Result<()> {
    let s = if a.follow {
        let pb = crate::util::progress(0, "import", a.quiet);
        let stdin = std::io::stdin().lock();
        let s = import::import_follow(&a.raw, &a.out, a.overwrite, stdin, &|n| {
            if n == 0 {
                // the producer waits for this line before it records anything
                // a producer that went away shows as the end of stdin, not as a panic here
                let mut out = std::io::stdout();
                let _ = writeln!(out, "ready").and_then(|()| out.flush());
            }
            pb.set_length(n as u64);
            pb.set_position(n as u64)
        });
        pb.finish_and_clear();
        s
    } else {
        let total = import::raw_episode_files(&a.raw)?.len();
        let pb = crate::util::progress(total as u64, "import", a.quiet);
        let s = import::import_raw(&a.raw, &a.out, a.overwrite, &|done, _| {
            pb.set_position(done as u64)
        });
        pb.finish_and_clear();
        s
    };
    let s = s?;
    // the dataset is in place; a closed stdout must not turn that into a failure
    let _ = writeln!(
        std::io::stdout(),
        "{} episodes, {} frames, {} data files, {} video files -> {}",
        s.episodes,
        s.frames,
        s.data_files,
        s.video_files,
        s.root.display()
    );
    Ok(())
}
