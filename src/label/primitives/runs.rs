//! Consecutive runs, bands from an extremum, and threshold-mask grouping.

use serde::Deserialize;

use super::test::{all_at, resolve_all};
use super::{span, CheckError, Cx, Kind, Primitive, Refs, Stop, Test, TestUse, Val};
use crate::label::expr::ExprSrc;

/// Which way a net displacement must go over a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Net {
    /// `x[i] - x[i+K] >= min`
    Drop,
    /// `x[i+K] - x[i] >= min`
    Rise,
}

/// First `i` in `[from, min(to, n-K))` with `point(i)`, `run(j)` for every `j` in `i+1 ..= i+K`,
/// and (if given) the net displacement of `net.0` over `[i, i+K]` at least `net.2`.
pub fn run_start(
    n: usize,
    from: usize,
    to: usize,
    k: usize,
    point: &dyn Fn(usize) -> bool,
    run: &dyn Fn(usize) -> bool,
    net: Option<(&[f64], Net, f64)>,
) -> Option<usize> {
    let (a, b) = span(n.saturating_sub(k), from, to)?;
    (a..b).find(|&i| {
        point(i)
            && (i + 1..=i + k).all(run)
            && match net {
                None => true,
                Some((x, Net::Drop, d)) => x[i] - x[i + k] >= d,
                Some((x, Net::Rise, d)) => x[i + k] - x[i] >= d,
            }
    })
}

/// Which extremum a band hangs from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Extremum {
    Min,
    Max,
}

/// `min(sig[from..to)) + band` (or `max - band`); NaN skipped; `None` when empty or all NaN.
pub fn extremum_band(sig: &[f64], from: usize, to: usize, ext: Extremum, band: f64) -> Option<f64> {
    let (a, b) = span(sig.len(), from, to)?;
    let vals = sig[a..b].iter().copied().filter(|v| !v.is_nan());
    match ext {
        Extremum::Min => vals.reduce(f64::min).map(|m| m + band),
        Extremum::Max => vals.reduce(f64::max).map(|m| m - band),
    }
}

/// Frames in `[from, to)` with `mask(i)`, grouped while consecutive members are at most `gap`
/// apart, as inclusive `(start, end)` pairs.
pub fn mask_groups(
    n: usize,
    from: usize,
    to: usize,
    mask: &dyn Fn(usize) -> bool,
    gap: usize,
) -> Vec<(usize, usize)> {
    let mut out: Vec<(usize, usize)> = Vec::new();
    let Some((a, b)) = span(n, from, to) else {
        return out;
    };
    let mut cur: Option<(usize, usize)> = None;
    for i in a..b {
        if !mask(i) {
            continue;
        }
        cur = match cur {
            Some((s, e)) if i - e <= gap => Some((s, i)),
            Some(g) => {
                out.push(g);
                Some((i, i))
            }
            None => Some((i, i)),
        };
    }
    out.extend(cur);
    out
}

/// Check a list of `where` tests (`key` is `where`).
pub(super) fn check_tests(ts: &[Test], key: &str, usage: TestUse) -> Result<(), CheckError> {
    for (i, t) in ts.iter().enumerate() {
        t.check(&format!("{key}.{i}"), usage)?;
    }
    Ok(())
}

/// The net displacement a run must make: exactly one of `drop` or `rise`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NetDef {
    pub signal: String,
    #[serde(default)]
    pub drop: Option<ExprSrc>,
    #[serde(default)]
    pub rise: Option<ExprSrc>,
}

/// `run_start: {from, to, where, run: {signal, length, <bounds>}, net}` → see [`run_start`].
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunStart {
    pub from: ExprSrc,
    #[serde(default)]
    pub to: Option<ExprSrc>,
    #[serde(default, rename = "where")]
    pub conds: Vec<Test>,
    pub run: Test,
    #[serde(default)]
    pub net: Option<NetDef>,
}

impl Primitive for RunStart {
    fn kind(&self) -> Kind {
        Kind::Frame
    }
    fn refs(&self) -> Refs<'_> {
        let mut r = Refs::default()
            .expr("from", &self.from)
            .opt("to", &self.to)
            .tests("where", &self.conds);
        self.run.refs("run", &mut r);
        if let Some(nd) = &self.net {
            r = r
                .signal("net.signal", &nd.signal)
                .opt("net.drop", &nd.drop)
                .opt("net.rise", &nd.rise);
        }
        r
    }
    fn check(&self) -> Result<(), CheckError> {
        check_tests(&self.conds, "where", TestUse::Frame)?;
        self.run.check("run", TestUse::Run)?;
        if let Some(nd) = &self.net {
            if nd.drop.is_some() == nd.rise.is_some() {
                return Err((
                    "net".into(),
                    "net needs exactly one of `drop` or `rise`".into(),
                ));
            }
        }
        Ok(())
    }
    fn eval(&self, cx: &mut Cx<'_>) -> Result<Val, Stop> {
        let a = cx.at(cx.num(&self.from)?);
        let b = cx.bound(&self.to, cx.n)?;
        let cs = resolve_all(cx, &self.conds)?;
        let rc = self.run.resolve(cx)?;
        let netv = match &self.net {
            None => None,
            Some(nd) => {
                let x = cx.signal(&nd.signal)?;
                let (dir, e) = match (&nd.drop, &nd.rise) {
                    (Some(d), _) => (Net::Drop, d),
                    (_, Some(r)) => (Net::Rise, r),
                    _ => return Err(Stop::Fail("net has neither drop nor rise".into())),
                };
                Some((x, dir, cx.num(e)?))
            }
        };
        let len = match &self.run.length {
            Some(l) => cx.count(l, "run.length")?,
            None => return Err(Stop::Fail("run has no length".into())),
        };
        Ok(Val::Frame(run_start(
            cx.n,
            a,
            b,
            len,
            &|i| all_at(&cs, i),
            &|j| rc.at(j),
            netv,
        )))
    }
}

/// `extremum_band: {signal, from, to, extremum: min|max, band}` → a number.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExtremumBand {
    pub signal: String,
    #[serde(default)]
    pub from: Option<ExprSrc>,
    #[serde(default)]
    pub to: Option<ExprSrc>,
    pub extremum: Extremum,
    pub band: ExprSrc,
}

impl Primitive for ExtremumBand {
    fn kind(&self) -> Kind {
        Kind::Scalar
    }
    fn refs(&self) -> Refs<'_> {
        Refs::default()
            .signal("signal", &self.signal)
            .opt("from", &self.from)
            .opt("to", &self.to)
            .expr("band", &self.band)
    }
    fn eval(&self, cx: &mut Cx<'_>) -> Result<Val, Stop> {
        let s = cx.signal(&self.signal)?;
        let (a, b) = cx.range(&self.from, &self.to)?;
        let band = cx.num(&self.band)?;
        Ok(Val::Scalar(extremum_band(s, a, b, self.extremum, band)))
    }
}

/// `mask_groups: {from, to, where, gap}` → groups of frames where every test holds.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MaskGroups {
    #[serde(default)]
    pub from: Option<ExprSrc>,
    #[serde(default)]
    pub to: Option<ExprSrc>,
    #[serde(rename = "where")]
    pub conds: Vec<Test>,
    /// frames between members of one group, at most
    pub gap: ExprSrc,
}

impl Primitive for MaskGroups {
    fn kind(&self) -> Kind {
        Kind::Groups
    }
    fn refs(&self) -> Refs<'_> {
        Refs::default()
            .opt("from", &self.from)
            .opt("to", &self.to)
            .expr("gap", &self.gap)
            .tests("where", &self.conds)
    }
    fn check(&self) -> Result<(), CheckError> {
        if self.conds.is_empty() {
            return Err((
                "where".into(),
                "mask_groups needs at least one condition".into(),
            ));
        }
        super::check_non_negative(&self.gap, "gap")?;
        check_tests(&self.conds, "where", TestUse::Frame)
    }
    fn eval(&self, cx: &mut Cx<'_>) -> Result<Val, Stop> {
        let (a, b) = cx.range(&self.from, &self.to)?;
        let gap = cx.non_negative(&self.gap, "gap")?.floor() as usize;
        let cs = resolve_all(cx, &self.conds)?;
        let n = cx.n;
        let m = |i: usize| all_at(&cs, i);
        cx.diag_mask(a, b, &m);
        Ok(Val::Groups(mask_groups(n, a, b, &m, gap)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn run_start_needs_all_conditions() {
        // x falls by 1 per step from frame 3
        let x: Vec<f64> = (0..20)
            .map(|i| if i < 3 { 100.0 } else { 100.0 - (i - 3) as f64 })
            .collect();
        let dx: Vec<f64> = (0..20)
            .map(|i| if i == 0 { 0.0 } else { x[i] - x[i - 1] })
            .collect();
        let run = |j: usize| dx[j] < 0.0;
        let yes = |_: usize| true;
        assert_eq!(
            run_start(20, 0, 20, 5, &yes, &run, Some((&x, Net::Drop, 5.0))),
            Some(3)
        );
        assert_eq!(
            run_start(20, 0, 20, 5, &yes, &run, Some((&x, Net::Drop, 6.0))),
            None
        );
        let point = |i: usize| i >= 5;
        assert_eq!(run_start(20, 0, 20, 5, &point, &run, None), Some(5));
        // last admissible start is n-K-1
        assert_eq!(run_start(20, 14, 20, 5, &yes, &run, None), Some(14));
        assert_eq!(run_start(20, 15, 20, 5, &yes, &run, None), None);
        assert_eq!(run_start(3, 0, 3, 5, &yes, &run, None), None);
        let nan = [f64::NAN; 20];
        assert_eq!(run_start(20, 0, 20, 5, &yes, &|j| nan[j] < 0.0, None), None);
    }

    #[test]
    fn band_from_min_and_max() {
        let y = [5.0, 1.0, 3.0, f64::NAN];
        assert_eq!(extremum_band(&y, 0, 4, Extremum::Min, 70.0), Some(71.0));
        assert_eq!(extremum_band(&y, 2, 4, Extremum::Min, 0.0), Some(3.0));
        assert_eq!(extremum_band(&y, 0, 4, Extremum::Max, 1.0), Some(4.0));
        assert_eq!(extremum_band(&y, 3, 4, Extremum::Min, 1.0), None);
        assert_eq!(extremum_band(&y, 4, 9, Extremum::Min, 1.0), None);
    }

    #[test]
    fn groups_split_on_gap() {
        let m = [1, 1, 0, 0, 1, 0, 0, 0, 0, 1, 1];
        let mask = |i: usize| m[i] == 1;
        assert_eq!(mask_groups(11, 0, 11, &mask, 3), vec![(0, 4), (9, 10)]);
        assert_eq!(
            mask_groups(11, 0, 11, &mask, 1),
            vec![(0, 1), (4, 4), (9, 10)]
        );
        assert_eq!(mask_groups(11, 5, 11, &mask, 1), vec![(9, 10)]);
        assert!(mask_groups(11, 11, 11, &mask, 1).is_empty());
        assert!(mask_groups(11, 0, 11, &|_| false, 1).is_empty());
    }
}
