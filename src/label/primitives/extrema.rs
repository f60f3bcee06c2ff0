//! Bounded argmin / argmax with an optional mask, and the first frame where tests hold.

use serde::Deserialize;

use super::runs::{check_tests, Extremum};
use super::test::{all_at, resolve_all};
use super::{span, CheckError, Cx, Kind, Primitive, Refs, Stop, Test, TestUse, Val};
use crate::label::expr::ExprSrc;

/// Index of the min (or max) of `sig` over `[from, to)` among frames where `mask` holds.
/// NaN is skipped; ties give the earliest frame; `None` when nothing qualifies.
pub fn arg_extremum(
    sig: &[f64],
    from: usize,
    to: usize,
    ext: Extremum,
    mask: Option<&dyn Fn(usize) -> bool>,
) -> Option<usize> {
    let (a, b) = span(sig.len(), from, to)?;
    let mut best: Option<(usize, f64)> = None;
    for i in a..b {
        let v = sig[i];
        if v.is_nan() || mask.is_some_and(|m| !m(i)) {
            continue;
        }
        let better = match best {
            None => true,
            Some((_, bv)) => match ext {
                Extremum::Min => v < bv,
                Extremum::Max => v > bv,
            },
        };
        if better {
            best = Some((i, v));
        }
    }
    best.map(|(i, _)| i)
}

/// `first_where: {from, to, where, default}` → the first frame in `[from, to)` where every test
/// holds, else `default` (an expression) or not found.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FirstWhere {
    #[serde(default)]
    pub from: Option<ExprSrc>,
    #[serde(default)]
    pub to: Option<ExprSrc>,
    #[serde(rename = "where")]
    pub conds: Vec<Test>,
    #[serde(default)]
    pub default: Option<ExprSrc>,
}

impl Primitive for FirstWhere {
    fn kind(&self) -> Kind {
        Kind::Frame
    }
    fn refs(&self) -> Refs<'_> {
        Refs::default()
            .opt("from", &self.from)
            .opt("to", &self.to)
            .opt("default", &self.default)
            .tests("where", &self.conds)
    }
    fn check(&self) -> Result<(), CheckError> {
        if self.conds.is_empty() {
            return Err((
                "where".into(),
                "first_where needs at least one condition".into(),
            ));
        }
        check_tests(&self.conds, "where", TestUse::Frame)
    }
    fn eval(&self, cx: &mut Cx<'_>) -> Result<Val, Stop> {
        let (a, b) = cx.range(&self.from, &self.to)?;
        let cs = resolve_all(cx, &self.conds)?;
        let m = |i: usize| all_at(&cs, i);
        cx.diag_mask(a, b, &m);
        match (a..b).find(|&i| m(i)) {
            Some(i) => Ok(Val::Frame(Some(i))),
            None => match &self.default {
                None => Ok(Val::Frame(None)),
                Some(e) => Ok(Val::Frame(cx.frame_out(cx.inputs.num(e))?)),
            },
        }
    }
}

/// The body of `argmin` / `argmax`: `{signal, from, to, where}`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Search {
    pub signal: String,
    #[serde(default)]
    pub from: Option<ExprSrc>,
    #[serde(default)]
    pub to: Option<ExprSrc>,
    #[serde(default, rename = "where")]
    pub conds: Vec<Test>,
}

impl Search {
    fn refs(&self) -> Refs<'_> {
        Refs::default()
            .signal("signal", &self.signal)
            .opt("from", &self.from)
            .opt("to", &self.to)
            .tests("where", &self.conds)
    }
    fn eval(&self, cx: &mut Cx<'_>, ext: Extremum) -> Result<Val, Stop> {
        let s = cx.signal(&self.signal)?;
        let (a, b) = cx.range(&self.from, &self.to)?;
        let cs = resolve_all(cx, &self.conds)?;
        let m = |i: usize| all_at(&cs, i);
        let mask: Option<&dyn Fn(usize) -> bool> = if cs.is_empty() { None } else { Some(&m) };
        Ok(Val::Frame(arg_extremum(s, a, b, ext, mask)))
    }
}

/// `argmin: {signal, from, to, where}` → the frame of the minimum.
#[derive(Debug, Clone, Deserialize)]
#[serde(transparent)]
pub struct Argmin(pub Search);

/// `argmax: {signal, from, to, where}` → the frame of the maximum.
#[derive(Debug, Clone, Deserialize)]
#[serde(transparent)]
pub struct Argmax(pub Search);

/// Argmin and argmax differ only in the extremum they search for.
macro_rules! arg_extremum_primitive {
    ($ty:ident, $ext:expr) => {
        impl Primitive for $ty {
            fn kind(&self) -> Kind {
                Kind::Frame
            }
            fn refs(&self) -> Refs<'_> {
                self.0.refs()
            }
            fn check(&self) -> Result<(), CheckError> {
                check_tests(&self.0.conds, "where", TestUse::Frame)
            }
            fn eval(&self, cx: &mut Cx<'_>) -> Result<Val, Stop> {
                self.0.eval(cx, $ext)
            }
        }
    };
}

arg_extremum_primitive!(Argmin, Extremum::Min);
arg_extremum_primitive!(Argmax, Extremum::Max);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn argmin_argmax_ties_and_ranges() {
        let s = [3.0, 1.0, 1.0, 5.0, 5.0];
        assert_eq!(arg_extremum(&s, 0, 5, Extremum::Min, None), Some(1));
        assert_eq!(arg_extremum(&s, 0, 5, Extremum::Max, None), Some(3));
        assert_eq!(arg_extremum(&s, 2, 3, Extremum::Min, None), Some(2));
        assert_eq!(arg_extremum(&s, 4, 99, Extremum::Min, None), Some(4)); // last frame, to clamped
        assert_eq!(arg_extremum(&s, 0, 1, Extremum::Min, None), Some(0)); // first frame
        assert_eq!(arg_extremum(&s, 3, 3, Extremum::Min, None), None);
        assert_eq!(arg_extremum(&s, 6, 9, Extremum::Min, None), None);
    }

    #[test]
    fn argmin_mask_and_nan() {
        let s = [f64::NAN, 2.0, 0.0, 1.0];
        assert_eq!(arg_extremum(&s, 0, 4, Extremum::Min, None), Some(2));
        let m = |i: usize| i != 2;
        assert_eq!(arg_extremum(&s, 0, 4, Extremum::Min, Some(&m)), Some(3));
        assert_eq!(
            arg_extremum(&s, 0, 4, Extremum::Min, Some(&|_| false)),
            None
        );
        assert_eq!(arg_extremum(&[f64::NAN], 0, 1, Extremum::Max, None), None);
    }
}
