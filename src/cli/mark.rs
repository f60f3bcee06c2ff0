use std::path::PathBuf;

use anyhow::Result;
use clap::Args;

use super::DatasetArg;
use crate::label::mark::{self, MarkOptions, MarkServer, Session};

#[derive(Args, Debug)]
#[command(
    long_about = "Serve a local web page (127.0.0.1 only) where you mark the frames where a task's events \
really happen, episode by episode, so the rules can be fitted to your marks.\n\n\
The page shows, for the episode you pick: its camera videos with a frame scrubber; the labeler's \
signals (the ones the task reads) as line plots; the current rules' detections (a live run of \
tasks/<TASK>.yaml, dashed lines and ○ with their label windows); and your marks per event type \
(solid lines and ◆).",
    after_help = "Keys on the page:\n  \
←/→  one frame back/on (Shift: 10)     Home/End  first/last frame     Space  play/pause\n  \
1..9 pick the event type               m  mark it at this frame (a selected mark moves here)\n  \
click a mark to select it, drag it to move it;  Delete/Backspace  delete the selected mark;  Esc  deselect\n  \
[/]  previous/next mark or detection   PgUp/PgDn  previous/next episode\n\n\
Where marks go: <DATASET>/meta/unimem_marks.json, or --marks FILE. Existing marks load on start and every \
change is saved at once (a temporary file, then a rename), so closing the page or Ctrl-C loses nothing. \
The file is the truth layout `unimem label --truth` reads:\n  \
{\"task\": \"TapScoopPour\", \"episodes\": [{\"episode_index\": 1, \"events\": [{\"event\": \"grab\", \"frame\": 118}]}]}\n\
An episode without marks is left out (not marked), so it counts in no score or fit; mark every event of \
an episode you mark, since a detection without a mark scores as a false positive.\n\n\
Next: score the rules against your marks, then fit them:\n  \
unimem label --task TapScoopPour --truth data-samples/xarm_tapscooppour_v21/meta/unimem_marks.json\n  \
unimem label --task TapScoopPour --fit data-samples/xarm_tapscooppour_v21/meta/unimem_marks.json\n\n\
Examples:\n  \
unimem mark --task TapScoopPour                  # bundled xArm sample: open http://127.0.0.1:8765/\n  \
unimem mark --task UpDown --dataset data-samples/panda_sim_v30 --marks out/marks/updown.json --port 0\n\n\
Over ssh, forward the port first: ssh -L 8765:127.0.0.1:8765 HOST. See docs/labeling.md."
)]
pub struct MarkArgs {
    #[command(flatten)]
    pub dataset: DatasetArg,
    /// Task whose events you mark (tasks/<TASK>.yaml); its rules give the detections shown.
    #[arg(long)]
    pub task: String,
    /// Marks file to load and save. Default: <DATASET>/meta/unimem_marks.json.
    #[arg(long, value_name = "FILE")]
    pub marks: Option<PathBuf>,
    /// Port on 127.0.0.1 (0: any free port; the address is printed).
    #[arg(long, default_value_t = mark::DEFAULT_PORT)]
    pub port: u16,
    /// Robot signal map (labelers/<NAME>.yaml). Default: the one whose columns match the dataset.
    #[arg(long)]
    pub labeler: Option<String>,
    /// A named profile of the task file, for the detections shown, e.g. `paper`.
    #[arg(long)]
    pub profile: Option<String>,
    /// Override a task parameter for the detections shown, e.g. --set tf=40 (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// Folder of task files.
    #[arg(long, value_name = "DIR")]
    pub tasks_dir: Option<PathBuf>,
    /// Folder of labeler files.
    #[arg(long, value_name = "DIR")]
    pub labelers_dir: Option<PathBuf>,
}

pub fn run(a: MarkArgs) -> Result<()> {
    let mut o = super::stdout();
    let mut opts = MarkOptions::new(&a.dataset.path(), &a.task);
    opts.labeler = a.labeler.clone();
    opts.profile = a.profile.clone();
    opts.marks = a.marks.clone();
    opts.sets = super::parse_sets(&a.sets)?;
    if let Some(d) = &a.tasks_dir {
        opts.tasks_dir = d.clone();
    }
    if let Some(d) = &a.labelers_dir {
        opts.labelers_dir = d.clone();
    }
    let session = Session::open(&opts)?;
    let server = MarkServer::bind(session, a.port)?;
    let s = server.session();
    let marks = s.marks();
    writeln!(
        o,
        "marking task {} (labeler {}) on {}: {} episodes; {} marks in {} episode(s) loaded from {}",
        s.task.name,
        s.labeler.name,
        s.ds.root().display(),
        s.ds.num_episodes(),
        marks.episodes.iter().map(|e| e.events.len()).sum::<usize>(),
        marks.episodes.len(),
        s.marks_path.display()
    )?;
    writeln!(o, "open {}    (Ctrl-C to stop)", server.url())?;
    std::io::Write::flush(&mut std::io::stdout())?;
    server.run(crate::util::interrupt_flag())?;
    let marks = server.session().marks();
    writeln!(
        o,
        "stopped: {} marks in {} episode(s) are in {}",
        marks.episodes.iter().map(|e| e.events.len()).sum::<usize>(),
        marks.episodes.len(),
        server.session().marks_path.display()
    )?;
    Ok(())
}
