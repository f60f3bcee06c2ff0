//! Feature statistics from parquet alone (no video decoding): min/max/mean/std/count and
//! q01/q10/q50/q90/q99, in lerobot's `stats.json` and openpi's `norm_stats.json` formats.
//!
//! Means and variances are exact (two-pass per episode, merged with the parallel formula).
//! Quantiles are exact over the whole dataset with numpy's default linear interpolation, which is
//! what lerobot's 5000-bin histogram and openpi's running histogram approximate. This keeps every
//! numeric value in memory once (8 bytes a value): 1.2 M frames of 20 values is ~190 MB.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{Context, Result};
use rayon::prelude::*;
use serde_json::{json, Map, Value};

use super::reader::{Dataset, Episode};

pub const QUANTILES: [(&str, f64); 5] = [
    ("q01", 0.01),
    ("q10", 0.10),
    ("q50", 0.50),
    ("q90", 0.90),
    ("q99", 0.99),
];

/// Statistics of one feature, per dimension.
#[derive(Clone, Debug, PartialEq)]
pub struct FeatureStats {
    pub dim: usize,
    pub count: usize,
    pub min: Vec<f64>,
    pub max: Vec<f64>,
    pub mean: Vec<f64>,
    /// Population standard deviation (ddof = 0), as numpy's default and lerobot use.
    pub std: Vec<f64>,
    /// In `QUANTILES` order.
    pub quantiles: Vec<Vec<f64>>,
}

/// Per-dimension moments of one chunk of rows; merged exactly across chunks.
#[derive(Clone, Debug)]
struct Moments {
    count: usize,
    min: Vec<f64>,
    max: Vec<f64>,
    mean: Vec<f64>,
    m2: Vec<f64>,
}

impl Moments {
    fn of(dim: usize, values: &[f64]) -> Moments {
        let n = values.len() / dim.max(1);
        let mut m = Moments {
            count: n,
            min: vec![f64::INFINITY; dim],
            max: vec![f64::NEG_INFINITY; dim],
            mean: vec![0.0; dim],
            m2: vec![0.0; dim],
        };
        for row in values.chunks_exact(dim) {
            for (d, &v) in row.iter().enumerate() {
                m.min[d] = m.min[d].min(v);
                m.max[d] = m.max[d].max(v);
                m.mean[d] += v;
            }
        }
        if n > 0 {
            m.mean.iter_mut().for_each(|s| *s /= n as f64);
        }
        for row in values.chunks_exact(dim) {
            for (d, &v) in row.iter().enumerate() {
                let x = v - m.mean[d];
                m.m2[d] += x * x;
            }
        }
        m
    }

    fn merge(&mut self, o: &Moments) {
        if o.count == 0 {
            return;
        }
        if self.count == 0 {
            *self = o.clone();
            return;
        }
        let (na, nb) = (self.count as f64, o.count as f64);
        let n = na + nb;
        for d in 0..self.mean.len() {
            let delta = o.mean[d] - self.mean[d];
            self.m2[d] += o.m2[d] + delta * delta * na * nb / n;
            self.mean[d] += delta * nb / n;
            self.min[d] = self.min[d].min(o.min[d]);
            self.max[d] = self.max[d].max(o.max[d]);
        }
        self.count += o.count;
    }
}

/// numpy.quantile(x, q) with the default "linear" method, on an already sorted slice.
pub fn quantile_sorted(sorted: &[f64], q: f64) -> f64 {
    match sorted.len() {
        0 => f64::NAN,
        1 => sorted[0],
        n => {
            let pos = q * (n - 1) as f64;
            let lo = pos.floor() as usize;
            let hi = (lo + 1).min(n - 1);
            let frac = pos - lo as f64;
            sorted[lo] + (sorted[hi] - sorted[lo]) * frac
        }
    }
}

/// numpy.quantile (linear) at every `QUANTILES` entry of dimension `d` of row-major `parts`
/// (`dim` values a row), exact: the same values [`quantile_sorted`] gives on the sorted column,
/// bit for bit, without sorting or even copying the column. One pass counts the values in 65,536
/// equal-width buckets over `[lo, hi]` (the column's min and max); a second gathers only the
/// buckets that hold the needed ranks, and a selection inside each finds them. Two linear passes
/// instead of an n·log n sort: stats was ~3× a bare parquet scan with the sort (issue #21).
/// Columns of at most [`SORT_UP_TO`] values are sorted instead.
/// Rounded subtraction and multiplication are monotone, so bucket order never contradicts value
/// order; NaN, which `f64::total_cmp` puts after everything (before, with the sign bit), and a
/// non-finite range get buckets of their own or the whole column in one bucket.
/// Columns up to this length are sorted: cheaper than clearing and scanning 65,536 buckets (one
/// episode's column, as `label` computes per episode, is ~1,000 values).
const SORT_UP_TO: usize = 1 << 14;

pub fn column_quantiles(parts: &[&[f64]], d: usize, dim: usize, lo: f64, hi: f64) -> Vec<f64> {
    let dim = dim.max(1);
    let n: usize = parts.iter().map(|p| p.len() / dim).sum();
    let each = |f: &mut dyn FnMut(f64)| {
        for p in parts {
            let mut i = d;
            while i < p.len() {
                f(p[i]);
                i += dim;
            }
        }
    };
    if n < 2 {
        let mut first = f64::NAN;
        each(&mut |v| first = v);
        return vec![first; QUANTILES.len()];
    }
    let pos: Vec<(usize, f64)> = QUANTILES
        .iter()
        .map(|(_, q)| {
            let p = q * (n - 1) as f64;
            let lo = p.floor() as usize;
            (lo, p - lo as f64)
        })
        .collect();
    if n <= SORT_UP_TO {
        let mut col = Vec::with_capacity(n);
        each(&mut |v| col.push(v));
        col.sort_unstable_by(f64::total_cmp);
        return pos
            .iter()
            .map(|&(lo, frac)| {
                let (a, b) = (col[lo], col[(lo + 1).min(n - 1)]);
                a + (b - a) * frac
            })
            .collect();
    }
    let mut ranks: Vec<usize> = pos
        .iter()
        .flat_map(|&(lo, _)| [lo, (lo + 1).min(n - 1)])
        .collect();
    ranks.sort_unstable();
    ranks.dedup();
    const BUCKETS: usize = 1 << 16;
    // bucket 0: negative NaN, 1..=BUCKETS: [lo, hi], BUCKETS + 1: positive NaN
    let scale = if (hi - lo).is_finite() && hi > lo {
        (BUCKETS - 1) as f64 / (hi - lo)
    } else {
        0.0
    };
    let bucket = |v: f64| -> usize {
        if v.is_nan() {
            if v.is_sign_negative() {
                0
            } else {
                BUCKETS + 1
            }
        } else {
            // clamped: the range may be NaN-free min/max, and v ≥ lo, v ≤ hi otherwise
            1 + (((v - lo) * scale).max(0.0) as usize).min(BUCKETS - 1)
        }
    };
    let mut counts = vec![0usize; BUCKETS + 2];
    each(&mut |v| counts[bucket(v)] += 1);
    // For each rank (ascending): its bucket and its rank inside the bucket.
    let mut want: Vec<(usize, usize)> = Vec::with_capacity(ranks.len());
    let (mut b, mut below) = (0usize, 0usize);
    for &r in &ranks {
        while below + counts[b] <= r {
            below += counts[b];
            b += 1;
        }
        want.push((b, r - below));
    }
    let mut slot = vec![u8::MAX; counts.len()];
    let mut gathered: Vec<Vec<f64>> = Vec::new();
    for &(b, _) in &want {
        if slot[b] == u8::MAX {
            slot[b] = gathered.len() as u8;
            gathered.push(Vec::with_capacity(counts[b]));
        }
    }
    each(&mut |v| {
        let s = slot[bucket(v)];
        if s != u8::MAX {
            gathered[s as usize].push(v);
        }
    });
    let at: Vec<f64> = want
        .iter()
        .map(|&(b, k)| {
            *gathered[slot[b] as usize]
                .select_nth_unstable_by(k, f64::total_cmp)
                .1
        })
        .collect();
    let value = |r: usize| {
        at[ranks
            .binary_search(&r)
            .expect("every needed rank was selected")]
    };
    pos.iter()
        .map(|&(lo, frac)| {
            let (a, b) = (value(lo), value((lo + 1).min(n - 1)));
            a + (b - a) * frac
        })
        .collect()
}

fn finish(dim: usize, m: &Moments, values: &[f64]) -> FeatureStats {
    finish_parts(dim, m, &[values])
}

/// `parts`: row-major chunks of the same feature (e.g. one per episode), read in order as one
/// column per dimension, so the chunks are never concatenated first.
fn finish_parts(dim: usize, m: &Moments, parts: &[&[f64]]) -> FeatureStats {
    let total: usize = parts.iter().map(|p| p.len()).sum();
    let quantiles_of = |d: usize| column_quantiles(parts, d, dim, m.min[d], m.max[d]);
    // Dimensions select independently: in parallel when there is enough to do.
    let per_dim: Vec<Vec<f64>> = if total > 1 << 16 {
        (0..dim).into_par_iter().map(quantiles_of).collect()
    } else {
        (0..dim).map(quantiles_of).collect()
    };
    let mut quantiles = vec![vec![0.0; dim]; QUANTILES.len()];
    for (d, qs) in per_dim.iter().enumerate() {
        for (qi, v) in qs.iter().enumerate() {
            quantiles[qi][d] = *v;
        }
    }
    let std =
        m.m2.iter()
            .map(|s| {
                if m.count > 0 {
                    (s / m.count as f64).sqrt()
                } else {
                    0.0
                }
            })
            .collect();
    FeatureStats {
        dim,
        count: m.count,
        min: m.min.clone(),
        max: m.max.clone(),
        mean: m.mean.clone(),
        std,
        quantiles,
    }
}

/// Stats of row-major values with `dim` values a row (the one path for in-memory columns).
pub fn of_values(dim: usize, values: &[f64]) -> FeatureStats {
    finish(dim, &Moments::of(dim, values), values)
}

/// Per-channel stats of 8-bit pixels from their value counts (`counts[c][v]` = pixels of channel
/// `c` with value `v`), every value divided by `scale` (255 for lerobot's camera stats). Equal to
/// [`of_values`] on the pixel values (exact quantiles), without sorting millions of values;
/// `count` is set to `samples` (lerobot counts sampled frames, not pixels).
pub fn u8_counts_stats(counts: &[[u64; 256]], samples: usize, scale: f64) -> FeatureStats {
    let dim = counts.len();
    let mut s = FeatureStats {
        dim,
        count: samples,
        min: vec![0.0; dim],
        max: vec![0.0; dim],
        mean: vec![0.0; dim],
        std: vec![0.0; dim],
        quantiles: vec![vec![0.0; dim]; QUANTILES.len()],
    };
    for (c, h) in counts.iter().enumerate() {
        let n: u64 = h.iter().sum();
        if n == 0 {
            continue;
        }
        // value at sorted rank k
        let at = |k: u64| -> f64 {
            let mut seen = 0u64;
            for (v, &cnt) in h.iter().enumerate() {
                seen += cnt;
                if k < seen {
                    return v as f64;
                }
            }
            255.0
        };
        let sum: u64 = h.iter().enumerate().map(|(v, &cnt)| v as u64 * cnt).sum();
        let mean = sum as f64 / n as f64;
        let m2: f64 = h
            .iter()
            .enumerate()
            .map(|(v, &cnt)| cnt as f64 * (v as f64 - mean) * (v as f64 - mean))
            .sum();
        s.min[c] = at(0) / scale;
        s.max[c] = at(n - 1) / scale;
        s.mean[c] = mean / scale;
        s.std[c] = (m2 / n as f64).sqrt() / scale;
        for (qi, (_, q)) in QUANTILES.iter().enumerate() {
            // quantile_sorted's arithmetic on the implicit sorted array
            let pos = q * (n - 1) as f64;
            let lo = pos.floor() as u64;
            let hi = (lo + 1).min(n - 1);
            let (a, b) = (at(lo), at(hi));
            s.quantiles[qi][c] = (a + (b - a) * (pos - lo as f64)) / scale;
        }
    }
    s
}

/// Stats of the given numeric columns of one episode.
pub fn episode_stats(ep: &Episode, features: &[String]) -> Result<BTreeMap<String, FeatureStats>> {
    let mut out = BTreeMap::new();
    for f in features {
        let (dim, values) = ep.numeric(f)?;
        out.insert(f.clone(), finish(dim, &Moments::of(dim, &values), &values));
    }
    Ok(out)
}

/// Stats of a whole dataset, episodes read in parallel; `progress` is called once per episode.
pub fn dataset_stats(
    ds: &Dataset,
    features: &[String],
    progress: &(dyn Fn() + Sync),
) -> Result<BTreeMap<String, FeatureStats>> {
    let cols: Vec<&str> = features.iter().map(String::as_str).collect();
    let per_episode: Vec<Vec<(usize, Moments, Vec<f64>)>> = (0..ds.num_episodes())
        .into_par_iter()
        .map(|i| {
            let ep = ds.read_episode_columns(i, Some(&cols))?;
            let r = features
                .iter()
                .map(|f| {
                    let (dim, v) = ep.numeric(f)?;
                    Ok((dim, Moments::of(dim, &v), v))
                })
                .collect::<Result<Vec<_>>>();
            progress();
            r
        })
        .collect::<Vec<_>>()
        .into_iter()
        .collect::<Result<_>>()?; // the first failing episode in order, whatever the thread timing
    let finished: Vec<Result<(String, FeatureStats)>> = features
        .par_iter()
        .enumerate()
        .map(|(fi, f)| {
            let dim = per_episode.first().map(|e| e[fi].0).unwrap_or(1);
            let mut total = Moments::of(dim, &[]);
            let mut parts = Vec::with_capacity(per_episode.len());
            for e in &per_episode {
                if e[fi].0 != dim {
                    anyhow::bail!(
                        "feature {f:?} has width {} in one episode and {dim} in another",
                        e[fi].0
                    );
                }
                total.merge(&e[fi].1);
                parts.push(e[fi].2.as_slice());
            }
            Ok((f.clone(), finish_parts(dim, &total, &parts)))
        })
        .collect();
    finished.into_iter().collect()
}

impl FeatureStats {
    /// lerobot's per-feature dict. `with_quantiles` is false for v2.1 files.
    pub fn to_lerobot(&self, integer: bool, with_quantiles: bool) -> Value {
        let num = |v: &[f64]| -> Value {
            if integer {
                Value::Array(v.iter().map(|x| json!(*x as i64)).collect())
            } else {
                Value::Array(v.iter().map(|x| json!(x)).collect())
            }
        };
        let mut m = Map::new();
        m.insert("min".into(), num(&self.min));
        m.insert("max".into(), num(&self.max));
        m.insert("mean".into(), json!(self.mean));
        m.insert("std".into(), json!(self.std));
        m.insert("count".into(), json!([self.count]));
        if with_quantiles {
            for (qi, (name, _)) in QUANTILES.iter().enumerate() {
                m.insert((*name).into(), json!(self.quantiles[qi]));
            }
        }
        Value::Object(m)
    }

    /// lerobot's per-feature dict for a camera: per-channel values shaped (C, 1, 1).
    pub fn to_lerobot_camera(&self, with_quantiles: bool) -> Value {
        let nest = |v: &[f64]| -> Value { Value::Array(v.iter().map(|x| json!([[x]])).collect()) };
        let mut m = Map::new();
        m.insert("min".into(), nest(&self.min));
        m.insert("max".into(), nest(&self.max));
        m.insert("mean".into(), nest(&self.mean));
        m.insert("std".into(), nest(&self.std));
        m.insert("count".into(), json!([self.count]));
        if with_quantiles {
            for (qi, (name, _)) in QUANTILES.iter().enumerate() {
                m.insert((*name).into(), nest(&self.quantiles[qi]));
            }
        }
        Value::Object(m)
    }

    /// openpi's NormStats: mean, std, q01, q99.
    pub fn to_openpi(&self) -> Value {
        json!({"mean": self.mean, "std": self.std, "q01": self.quantiles[0], "q99": self.quantiles[4]})
    }
}

/// `meta/stats.json` in lerobot's v3.0 format (floats for every feature, integer ones included).
pub fn lerobot_stats_json(stats: &BTreeMap<String, FeatureStats>) -> Value {
    Value::Object(
        stats
            .iter()
            .map(|(name, s)| (name.clone(), s.to_lerobot(false, true)))
            .collect(),
    )
}

/// openpi's `norm_stats.json`: `{"norm_stats": {"state": …, "actions": …}}`.
pub fn openpi_norm_stats_json(
    stats: &BTreeMap<String, FeatureStats>,
    state_key: &str,
    action_key: &str,
) -> Result<Value> {
    let get = |k: &str| {
        stats.get(k).with_context(|| {
            format!(
                "no numeric feature {k:?} for openpi norm stats (available: {})",
                stats.keys().cloned().collect::<Vec<_>>().join(", ")
            )
        })
    };
    Ok(
        json!({"norm_stats": {"state": get(state_key)?.to_openpi(), "actions": get(action_key)?.to_openpi()}}),
    )
}

/// Writes JSON the way Python's `json.dump(indent=4)` lays it out, atomically.
pub fn write_json_pretty(path: &Path, v: &Value) -> Result<()> {
    let mut buf = Vec::new();
    let fmt = serde_json::ser::PrettyFormatter::with_indent(b"    ");
    let mut ser = serde_json::Serializer::with_formatter(&mut buf, fmt);
    serde::Serialize::serialize(v, &mut ser)?;
    crate::util::atomic::write_file(path, &buf)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn column_quantiles_equal_the_sorted_ones_bit_for_bit() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        for n in [
            0usize,
            1,
            2,
            3,
            7,
            100,
            101,
            1000,
            4099,
            SORT_UP_TO + 1,
            70_001,
        ] {
            for ties in [false, true] {
                let mut col: Vec<f64> = (0..n)
                    .map(|_| {
                        let x: f64 = rng.random_range(-5.0..5.0);
                        if ties {
                            x.round()
                        } else {
                            x
                        }
                    })
                    .collect();
                if n > 10 {
                    col[3] = f64::NAN; // total_cmp puts it last, as the sort does
                    col[5] = -0.0;
                    col[7] = -f64::NAN; // and this one first
                }
                if n > 1000 && ties {
                    col[9] = f64::INFINITY; // a range that is not finite: one bucket
                }
                let mut sorted = col.clone();
                sorted.sort_unstable_by(f64::total_cmp);
                let want: Vec<u64> = QUANTILES
                    .iter()
                    .map(|(_, q)| quantile_sorted(&sorted, *q).to_bits())
                    .collect();
                let (lo, hi) = col
                    .iter()
                    .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
                        (a.min(v), b.max(v))
                    });
                let got: Vec<u64> = column_quantiles(&[&col], 0, 1, lo, hi)
                    .iter()
                    .map(|v| v.to_bits())
                    .collect();
                assert_eq!(got, want, "n {n}, ties {ties}");
                // the same column as dimension 1 of 2, split over three parts
                let rows: Vec<f64> = col.iter().flat_map(|&v| [0.0, v]).collect();
                let k = rows.len() / 3 / 2 * 2;
                let parts = [&rows[..k], &rows[k..2 * k], &rows[2 * k..]];
                let got: Vec<u64> = column_quantiles(&parts, 1, 2, lo, hi)
                    .iter()
                    .map(|v| v.to_bits())
                    .collect();
                assert_eq!(got, want, "n {n}, ties {ties}");
            }
        }
    }

    #[test]
    fn u8_counts_stats_equal_the_value_path() {
        let mut counts = vec![[0u64; 256]; 3];
        let mut values = Vec::new();
        let mut x = 7u64;
        for _ in 0..5000 {
            for (c, h) in counts.iter_mut().enumerate() {
                x = x
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                let v = ((x >> 33) % (60 + 90 * c as u64)) as usize;
                h[v] += 1;
                values.push(v as f64);
            }
        }
        let a = u8_counts_stats(&counts, 12, 255.0);
        let b = of_values(3, &values);
        assert_eq!(a.count, 12);
        for c in 0..3 {
            assert_eq!(a.min[c], b.min[c] / 255.0);
            assert_eq!(a.max[c], b.max[c] / 255.0);
            assert_eq!(a.mean[c], b.mean[c] / 255.0);
            assert!((a.std[c] - b.std[c] / 255.0).abs() < 1e-12);
            for q in 0..QUANTILES.len() {
                assert_eq!(a.quantiles[q][c], b.quantiles[q][c] / 255.0, "q{q} c{c}");
            }
        }
    }
}
