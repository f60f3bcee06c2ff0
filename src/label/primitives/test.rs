//! The one comparator of the rule language: `{signal, lt/le/gt/ge/eq/within, ...}`, used by a
//! step's `where` (per frame), a run's `run` (per frame of the run), a window's `tests` (on a
//! window statistic) and an emit's `when` (at the trigger frame).

use serde::Deserialize;

use super::windows::{in_band, Stat};
use super::{CheckError, Cx, Refs, Stop};
use crate::label::expr::ExprSrc;

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Test {
    pub signal: String,
    /// the window statistic tested (`tests` only)
    #[serde(default)]
    pub stat: Option<Stat>,
    /// frames the run lasts (`run` only)
    #[serde(default)]
    pub length: Option<ExprSrc>,
    /// test `|value|`
    #[serde(default)]
    pub abs: bool,
    /// test `signal[i] - signal[relative_to]` (a frame)
    #[serde(default)]
    pub relative_to: Option<ExprSrc>,
    #[serde(default)]
    pub lt: Option<ExprSrc>,
    #[serde(default)]
    pub le: Option<ExprSrc>,
    #[serde(default)]
    pub gt: Option<ExprSrc>,
    #[serde(default)]
    pub ge: Option<ExprSrc>,
    #[serde(default)]
    pub eq: Option<ExprSrc>,
    /// closed interval `[lo, hi]`
    #[serde(default)]
    pub within: Option<[ExprSrc; 2]>,
    /// also accept `[-hi, -lo]` (angles near ±180°)
    #[serde(default)]
    pub either_sign: bool,
}

/// Where a test is used: which optional keys it needs or may not have.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TestUse {
    /// `where` / `when`: per frame
    Frame,
    /// `run`: per frame, with `length`
    Run,
    /// `tests`: on a window statistic, with `stat`
    Window,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Op {
    Lt,
    Le,
    Gt,
    Ge,
    Eq,
}

impl Test {
    fn bounds(&self) -> Vec<(Op, &ExprSrc)> {
        [
            (Op::Lt, &self.lt),
            (Op::Le, &self.le),
            (Op::Gt, &self.gt),
            (Op::Ge, &self.ge),
            (Op::Eq, &self.eq),
        ]
        .into_iter()
        .filter_map(|(o, e)| e.as_ref().map(|e| (o, e)))
        .collect()
    }

    pub fn refs<'a>(&'a self, key: &str, r: &mut Refs<'a>) {
        r.signals.push((format!("{key}.signal"), &self.signal));
        if let Some(e) = &self.relative_to {
            r.exprs.push((format!("{key}.relative_to"), e));
        }
        if let Some(e) = &self.length {
            r.exprs.push((format!("{key}.length"), e));
        }
        for (k, e) in [
            ("lt", &self.lt),
            ("le", &self.le),
            ("gt", &self.gt),
            ("ge", &self.ge),
            ("eq", &self.eq),
        ] {
            if let Some(e) = e {
                r.exprs.push((format!("{key}.{k}"), e));
            }
        }
        if let Some([lo, hi]) = &self.within {
            r.exprs.push((format!("{key}.within"), lo));
            r.exprs.push((format!("{key}.within"), hi));
        }
    }

    /// Load-time checks; `key` is the test's key path below the primitive (`where.0`).
    pub fn check(&self, key: &str, usage: TestUse) -> Result<(), CheckError> {
        let bad = |m: String| Err((key.to_string(), m));
        let what = format!("the test on `{}`", self.signal);
        if self.bounds().is_empty() && self.within.is_none() {
            return bad(format!(
                "{what} has no bound (lt, le, gt, ge, eq or within)"
            ));
        }
        if let Some([ExprSrc::Num(lo), ExprSrc::Num(hi)]) = &self.within {
            if lo > hi {
                return bad(format!("{what}: `within` [{lo}, {hi}] is empty"));
            }
        }
        if self.either_sign && self.within.is_none() {
            return bad(format!("{what}: `either_sign` needs `within`"));
        }
        match (usage, self.stat.is_some()) {
            (TestUse::Window, false) => {
                return bad(format!(
                    "{what} needs `stat` (the window statistic it tests)"
                ))
            }
            (TestUse::Frame | TestUse::Run, true) => {
                return bad(format!(
                    "{what}: `stat` belongs to a sliding window's `tests` only"
                ))
            }
            _ => {}
        }
        match (usage, &self.length) {
            (TestUse::Run, None) => return bad(format!("{what} needs `length` (frames)")),
            (TestUse::Run, Some(l)) => {
                if let Some(v) = super::literal(l) {
                    if v.fract() != 0.0 || v < 1.0 {
                        return bad(format!(
                            "run length must be a whole number of frames, at least 1 (got {v})"
                        ));
                    }
                }
            }
            (TestUse::Frame | TestUse::Window, Some(_)) => {
                return bad(format!("{what}: `length` belongs to a run only"))
            }
            _ => {}
        }
        if usage == TestUse::Window && (self.abs || self.relative_to.is_some()) {
            return bad(format!(
                "{what}: `abs` and `relative_to` apply to frames, not to a window statistic"
            ));
        }
        Ok(())
    }

    /// Resolve the test's numbers for one evaluation. An absent signal stops the step; a bound
    /// that is not found makes the test false everywhere.
    pub fn resolve<'a>(&self, cx: &Cx<'a>) -> Result<Resolved<'a>, Stop> {
        let sig = cx.signal(&self.signal)?;
        let mut ok = true;
        let rel = match &self.relative_to {
            None => 0.0,
            Some(e) => match cx.inputs.num(e) {
                Some(f) if f >= 0.0 && (f as usize) < sig.len() => sig[f as usize],
                _ => {
                    ok = false;
                    0.0
                }
            },
        };
        let mut bounds = Vec::new();
        for (op, e) in self.bounds() {
            match cx.inputs.num(e) {
                Some(v) => bounds.push((op, v)),
                None => ok = false,
            }
        }
        let within = match &self.within {
            None => None,
            Some([lo, hi]) => match (cx.inputs.num(lo), cx.inputs.num(hi)) {
                (Some(a), Some(b)) => Some((a, b)),
                _ => {
                    ok = false;
                    None
                }
            },
        };
        Ok(Resolved {
            sig,
            rel,
            abs: self.abs,
            bounds,
            within,
            either_sign: self.either_sign,
            stat: self.stat,
            ok,
        })
    }
}

/// Resolve every test; every absent signal is reported, not only the first.
pub fn resolve_all<'a>(cx: &Cx<'a>, ts: &[Test]) -> Result<Vec<Resolved<'a>>, Stop> {
    let mut out = Vec::new();
    let mut absent = Vec::new();
    for t in ts {
        match t.resolve(cx) {
            Ok(r) => out.push(r),
            Err(Stop::Absent(s)) => absent.extend(s),
            Err(e) => return Err(e),
        }
    }
    if absent.is_empty() {
        Ok(out)
    } else {
        Err(Stop::Absent(absent))
    }
}

/// A test with its numbers.
pub struct Resolved<'a> {
    pub sig: &'a [f64],
    rel: f64,
    abs: bool,
    bounds: Vec<(Op, f64)>,
    within: Option<(f64, f64)>,
    either_sign: bool,
    pub stat: Option<Stat>,
    ok: bool,
}

impl Resolved<'_> {
    /// The test on a value (a window statistic).
    pub fn holds(&self, v: f64) -> bool {
        self.ok
            && self.bounds.iter().all(|&(op, b)| match op {
                Op::Lt => v < b,
                Op::Le => v <= b,
                Op::Gt => v > b,
                Op::Ge => v >= b,
                Op::Eq => v == b,
            })
            && self
                .within
                .is_none_or(|(lo, hi)| in_band(v, lo, hi, self.either_sign))
    }

    /// The test at frame `i`.
    pub fn at(&self, i: usize) -> bool {
        let Some(&x) = self.sig.get(i) else {
            return false;
        };
        let mut v = x - self.rel;
        if self.abs {
            v = v.abs();
        }
        self.holds(v)
    }
}

/// Every test holds at frame `i`.
pub fn all_at(ts: &[Resolved<'_>], i: usize) -> bool {
    ts.iter().all(|t| t.at(i))
}
