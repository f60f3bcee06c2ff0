//! Loss curves from `metrics.jsonl` as a PNG (`RUN/curves.png`).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

use super::plot::{write_png, Chart, Panel, Series};

/// Reads the train lines of `RUN/metrics.jsonl` and writes `RUN/curves.png`.
pub fn write_curves(run: &Path) -> Result<PathBuf> {
    let path = run.join("metrics.jsonl");
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("{}: no metrics (is this a run folder?)", path.display()))?;
    let names = ["loss", "flow", "event", "event_acc", "lr"];
    let mut cols: Vec<Vec<(f64, f64)>> = vec![Vec::new(); names.len()];
    let mut evals: Vec<(String, Vec<(f64, f64)>)> = Vec::new();
    let mut action_r2: Vec<(String, Vec<(f64, f64)>)> = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let v: serde_json::Value = serde_json::from_str(line)
            .with_context(|| format!("{}:{}: not JSON", path.display(), i + 1))?;
        let Some(step) = v["step"].as_f64() else {
            continue;
        };
        match v["kind"].as_str() {
            Some("train") => {
                for (k, n) in names.iter().enumerate() {
                    if let Some(x) = v[*n].as_f64() {
                        cols[k].push((step, x));
                    }
                }
            }
            Some("eval") => {
                let split = v["eval"]["split"].as_str().unwrap_or("eval").to_string();
                let add = |to: &mut Vec<(String, Vec<(f64, f64)>)>, name: String, x| match to
                    .iter_mut()
                    .find(|(n, _)| *n == name)
                {
                    Some((_, pts)) => pts.push((step, x)),
                    None => to.push((name, vec![(step, x)])),
                };
                if let Some(x) = v["eval"]["balanced_accuracy"].as_f64() {
                    add(&mut evals, format!("balanced acc ({split})"), x);
                }
                // older runs have no action scores
                if let Some(x) = v["eval"]["actions"]["r2"].as_f64() {
                    add(&mut action_r2, format!("action R² ({split})"), x);
                }
            }
            _ => {}
        }
    }
    let series = |k: usize, name: &str| Series {
        name: name.to_string(),
        points: cols[k].clone(),
    };
    let mut acc = vec![series(3, "event acc (train batch)")];
    acc.extend(
        evals
            .into_iter()
            .map(|(name, points)| Series { name, points }),
    );
    let chart = Chart {
        title: format!("training curves: {}", run.display()),
        x_label: "step".into(),
        panels: vec![
            Panel {
                title: "loss".into(),
                y_label: "loss".into(),
                log_y: true,
                series: vec![
                    series(0, "total"),
                    series(1, "flow"),
                    series(2, "event (x lambda)"),
                ],
            },
            Panel {
                title: "event head".into(),
                y_label: "accuracy".into(),
                log_y: false,
                series: acc,
            },
            Panel {
                title: "action head (sampled chunk vs. demonstration; 0 = the mean chunk)".into(),
                y_label: "R²".into(),
                log_y: false,
                series: action_r2
                    .into_iter()
                    .map(|(name, points)| Series { name, points })
                    .collect(),
            },
            Panel {
                title: "learning rate".into(),
                y_label: "lr".into(),
                log_y: false,
                series: vec![series(4, "lr")],
            },
        ],
        width: 900,
        height_per_panel: 260,
    };
    let out = run.join("curves.png");
    write_png(&chart, &out)?;
    Ok(out)
}
