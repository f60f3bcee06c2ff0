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

pub fn run(a: InfoArgs) -> Result<()> {
    let ds = Dataset::open(&a.dataset.path())?;
    let summary = crate::dataset::reader::summary(&ds);
    if a.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
        return Ok(());
    }
    let m = &ds.meta;
    println!("dataset   {}", ds.root().display());
    println!("version   {}", m.info.version);
    println!("robot     {}", m.info.robot_type.as_deref().unwrap_or("-"));
    println!("fps       {}", m.info.fps);
    println!("episodes  {}", m.episodes.len());
    println!("frames    {}", m.total_frames());
    println!("features");
    for f in &m.info.features {
        let names = f
            .dim_names()
            .map(|n| format!("  [{}]", n.join(", ")))
            .unwrap_or_default();
        println!("  {:<36} {:<8} {:?}{names}", f.name, f.dtype, f.shape);
    }
    let cams = m.info.camera_keys();
    println!(
        "cameras   {}",
        if cams.is_empty() {
            "-".to_string()
        } else {
            cams.join(", ")
        }
    );
    println!("tasks");
    for (i, t) in m.tasks.iter().enumerate() {
        println!("  {i:>3}  {t}");
    }
    Ok(())
}
