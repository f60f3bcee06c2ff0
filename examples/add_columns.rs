//! Writes a copy of a dataset with two demo label columns (`labels` int64, `phase_history` string),
//! for checking by hand that lerobot loads what unimem writes.
//!
//!   cargo run --example add_columns -- SRC OUT
// A measuring program: its report is its stdout (the lint guards the commands' closed-pipe handling).
#![allow(clippy::print_stdout)]

use unimem::dataset::{write_dataset, ColumnData, Dataset, NewColumn, WriteOptions};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    anyhow::ensure!(args.len() == 3, "usage: add_columns SRC OUT");
    let src = Dataset::open(args[1].as_ref())?;
    let opts = WriteOptions {
        overwrite: true,
        ..Default::default()
    };
    let s = write_dataset(
        &src,
        args[2].as_ref(),
        &opts,
        |ep| {
            let n = ep.len();
            let ids: Vec<i64> = (0..n as i64)
                .map(|f| if f % 10 < 7 { -1 } else { f % 3 })
                .collect();
            let hist: Vec<String> = (0..n)
                .map(|f| {
                    if f < 10 {
                        "History: none".into()
                    } else {
                        format!("History: step {}", f / 10)
                    }
                })
                .collect();
            Ok(vec![
                NewColumn::new("labels", ColumnData::I64(ids)),
                NewColumn::new("phase_history", ColumnData::Str(hist)),
            ])
        },
        &|| {},
    )?;
    println!(
        "{} episodes, {} frames, new {:?}",
        s.episodes, s.frames, s.new_features
    );
    Ok(())
}
