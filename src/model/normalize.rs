//! Quantile normalisation of state and actions (openpi): `q01/q99 -> [-1, 1]`, eps 1e-6.

use anyhow::{ensure, Result};

pub const QUANTILE_EPS: f32 = 1e-6;

/// `(x - q01) / (q99 - q01 + eps) * 2 - 1` on the first `q01.len()` dims; the rest pass through.
pub fn quantile_normalize(x: &[f32], q01: &[f32], q99: &[f32]) -> Result<Vec<f32>> {
    ensure!(
        q01.len() == q99.len(),
        "q01 has {} dims, q99 {}",
        q01.len(),
        q99.len()
    );
    ensure!(
        x.len() >= q01.len(),
        "value has {} dims, stats {}",
        x.len(),
        q01.len()
    );
    Ok(x.iter()
        .enumerate()
        .map(|(i, &v)| {
            if i < q01.len() {
                (v - q01[i]) / (q99[i] - q01[i] + QUANTILE_EPS) * 2.0 - 1.0
            } else {
                v
            }
        })
        .collect())
}

/// Inverse: `(x + 1) / 2 * (q99 - q01 + eps) + q01` on the first `q01.len()` dims.
pub fn quantile_unnormalize(x: &[f32], q01: &[f32], q99: &[f32]) -> Result<Vec<f32>> {
    ensure!(
        q01.len() == q99.len(),
        "q01 has {} dims, q99 {}",
        q01.len(),
        q99.len()
    );
    ensure!(
        x.len() >= q01.len(),
        "value has {} dims, stats {}",
        x.len(),
        q01.len()
    );
    Ok(x.iter()
        .enumerate()
        .map(|(i, &v)| {
            if i < q01.len() {
                (v + 1.0) / 2.0 * (q99[i] - q01[i] + QUANTILE_EPS) + q01[i]
            } else {
                v
            }
        })
        .collect())
}

/// Zero-pads (or errors if longer) to the model dim.
pub fn pad_to(x: &[f32], dim: usize) -> Result<Vec<f32>> {
    ensure!(
        x.len() <= dim,
        "{} dims do not fit the model's {dim}",
        x.len()
    );
    let mut v = x.to_vec();
    v.resize(dim, 0.0);
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_endpoints() {
        let (q01, q99) = ([0.0f32, -2.0], [10.0f32, 2.0]);
        let n = quantile_normalize(&[0.0, 2.0, 7.0], &q01, &q99).unwrap();
        assert!((n[0] + 1.0).abs() < 1e-6 && (n[1] - 1.0).abs() < 1e-5 && n[2] == 7.0);
        let back = quantile_unnormalize(&n, &q01, &q99).unwrap();
        assert!((back[0] - 0.0).abs() < 1e-5 && (back[1] - 2.0).abs() < 1e-5 && back[2] == 7.0);
        assert!(quantile_normalize(&[1.0], &q01, &q99).is_err());
        assert_eq!(pad_to(&[1.0], 3).unwrap(), vec![1.0, 0.0, 0.0]);
        assert!(pad_to(&[1.0; 4], 3).is_err());
    }
}

/// q01/q99 of one feature.
#[derive(Clone, Debug, PartialEq, serde::Deserialize, serde::Serialize)]
pub struct Quantiles {
    pub q01: Vec<f32>,
    pub q99: Vec<f32>,
}

/// openpi `norm_stats.json`: `{"norm_stats": {"state": {q01, q99, ...}, "actions": {...}}}`.
#[derive(Clone, Debug, PartialEq)]
pub struct NormStats {
    pub state: Option<Quantiles>,
    pub actions: Option<Quantiles>,
}

impl NormStats {
    pub fn from_openpi_json(path: &std::path::Path) -> Result<Self> {
        use anyhow::Context;
        #[derive(serde::Deserialize)]
        struct File {
            norm_stats: std::collections::BTreeMap<String, Quantiles>,
        }
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let f: File = serde_json::from_str(&text)
            .with_context(|| format!("parsing {} (openpi norm_stats.json)", path.display()))?;
        Ok(Self {
            state: f.norm_stats.get("state").cloned(),
            actions: f.norm_stats.get("actions").cloned(),
        })
    }
}

#[cfg(test)]
mod stats_tests {
    use super::*;

    #[test]
    fn reads_openpi_norm_stats() {
        let p = std::env::temp_dir().join(format!("unimem_norm_stats_{}.json", std::process::id()));
        std::fs::write(&p, r#"{"norm_stats": {"state": {"mean": [0], "std": [1], "q01": [-1.0, 0.0], "q99": [1.0, 2.0]},
            "actions": {"mean": [0], "std": [1], "q01": [0.5], "q99": [1.5]}}}"#).unwrap();
        let s = NormStats::from_openpi_json(&p).unwrap();
        assert_eq!(s.state.as_ref().unwrap().q99, vec![1.0, 2.0]);
        assert_eq!(s.actions.as_ref().unwrap().q01, vec![0.5]);
        std::fs::write(&p, "{}").unwrap();
        assert!(NormStats::from_openpi_json(&p)
            .unwrap_err()
            .to_string()
            .contains("norm_stats"));
    }
}
