use std::fmt::Write as _;

use anyhow::Result;
use clap::Args;

use super::DatasetArg;
use crate::dataset::Dataset;

#[derive(Args, Debug)]
pub struct InfoArgs {
    #[command(flatten)]
    pub dataset: DatasetArg,
    /// Print JSON instead of text.
    #[arg(long)]
    pub json: bool,
}

macro_rules! outln {
    ($o:expr, $($t:tt)*) => {
        writeln!($o, $($t)*).expect("writing to a String")
    };
}

pub fn run(a: InfoArgs) -> Result<()> {
    let text = render(&a)?;
    // A closed pipe (`unimem info | head`) ends the output quietly: see `cli::main`.
    write!(super::stdout(), "{text}")?;
    Ok(())
}

fn render(a: &InfoArgs) -> Result<String> {
    let mut o = String::new();
    let ds = Dataset::open(&a.dataset.path())?;
    let summary = crate::dataset::reader::summary(&ds);
    if a.json {
        outln!(o, "{}", serde_json::to_string_pretty(&summary)?);
        return Ok(o);
    }
    let m = &ds.meta;
    outln!(o, "dataset   {}", ds.root().display());
    outln!(o, "version   {}", m.info.version);
    outln!(
        o,
        "robot     {}",
        m.info.robot_type.as_deref().unwrap_or("-")
    );
    outln!(o, "fps       {}", m.info.fps);
    outln!(o, "episodes  {}", m.episodes.len());
    outln!(o, "frames    {}", m.total_frames());
    outln!(o, "features");
    for f in &m.info.features {
        let names = f
            .dim_names()
            .map(|n| format!("  [{}]", n.join(", ")))
            .unwrap_or_default();
        outln!(o, "  {:<36} {:<8} {:?}{names}", f.name, f.dtype, f.shape);
    }
    let cams = m.info.camera_keys();
    outln!(
        o,
        "cameras   {}",
        if cams.is_empty() {
            "-".to_string()
        } else {
            cams.join(", ")
        }
    );
    outln!(o, "tasks");
    for (i, t) in m.tasks.iter().enumerate() {
        outln!(o, "  {i:>3}  {t}");
    }
    Ok(o)
}
