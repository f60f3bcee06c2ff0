//! Plateaus and lift apexes: where a motion stops.

use serde::Deserialize;

use super::{
    check_count, check_non_negative, span, CheckError, Cx, Kind, Primitive, Refs, Stop, Val,
};
use crate::label::expr::ExprSrc;

/// Fully-closed plateau after a close crossing `c`: `p = max(sig[c .. c+len))`, then the first
/// `i >= c` with `sig[i] >= p - tol`. Falls back to `c` when the window holds only NaN.
/// `None` when `c` is past the end.
pub fn plateau(sig: &[f64], c: usize, len: usize, tol: f64) -> Option<usize> {
    let n = sig.len();
    if c >= n {
        return None;
    }
    let end = (c + len.max(1)).min(n);
    let p = sig[c..end]
        .iter()
        .copied()
        .filter(|v| !v.is_nan())
        .fold(f64::NEG_INFINITY, f64::max);
    if p == f64::NEG_INFINITY {
        return Some(c);
    }
    (c..n).find(|&i| sig[i] >= p - tol).or(Some(c))
}

/// First `i` in `[from, to)` where `v` is negative after having been positive in that range:
/// the apex of a lift read from a dz command. `None` when the range is empty or never turns.
pub fn lift_apex(v: &[f64], from: usize, to: usize) -> Option<usize> {
    let (a, b) = span(v.len(), from, to)?;
    let mut rising = false;
    for i in a..b {
        if rising && v[i] < 0.0 {
            return Some(i);
        }
        if v[i] > 0.0 {
            rising = true;
        }
    }
    None
}

/// `plateau: {signal, from, length, tol}` → the fully-closed frame after a close at `from`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Plateau {
    pub signal: String,
    pub from: ExprSrc,
    pub length: ExprSrc,
    pub tol: ExprSrc,
}

impl Primitive for Plateau {
    fn kind(&self) -> Kind {
        Kind::Frame
    }
    fn refs(&self) -> Refs<'_> {
        Refs::default()
            .signal("signal", &self.signal)
            .expr("from", &self.from)
            .expr("length", &self.length)
            .expr("tol", &self.tol)
    }
    fn check(&self) -> Result<(), CheckError> {
        check_count(&self.length, "length")?;
        check_non_negative(&self.tol, "tol")
    }
    fn eval(&self, cx: &mut Cx<'_>) -> Result<Val, Stop> {
        let s = cx.signal(&self.signal)?;
        let c = cx.at(cx.num(&self.from)?);
        let len = cx.count(&self.length, "length")?;
        let tol = cx.non_negative(&self.tol, "tol")?;
        Ok(Val::Frame(plateau(s, c, len, tol)))
    }
}

/// `lift_apex: {signal, from, to}` → see [`lift_apex`].
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LiftApex {
    pub signal: String,
    pub from: ExprSrc,
    #[serde(default)]
    pub to: Option<ExprSrc>,
}

impl Primitive for LiftApex {
    fn kind(&self) -> Kind {
        Kind::Frame
    }
    fn refs(&self) -> Refs<'_> {
        Refs::default()
            .signal("signal", &self.signal)
            .expr("from", &self.from)
            .opt("to", &self.to)
    }
    fn eval(&self, cx: &mut Cx<'_>) -> Result<Val, Stop> {
        let s = cx.signal(&self.signal)?;
        let a = cx.at(cx.num(&self.from)?);
        let b = cx.bound(&self.to, cx.n)?;
        Ok(Val::Frame(lift_apex(s, a, b)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plateau_finds_first_near_max() {
        let g = [0.0, 0.3, 0.5, 0.795, 0.8, 0.8];
        assert_eq!(plateau(&g, 1, 60, 0.01), Some(3));
        assert_eq!(plateau(&g, 1, 2, 0.01), Some(2)); // window [1,3): max 0.5
        assert_eq!(plateau(&[0.0, 0.8, 0.8], 1, 60, 0.0), Some(1));
    }

    #[test]
    fn plateau_edges() {
        let g = [0.0, 0.1, 0.9];
        assert_eq!(plateau(&g, 2, 60, 0.01), Some(2)); // last frame
        assert_eq!(plateau(&g, 0, 60, 0.01), Some(2)); // first frame as crossing
        assert_eq!(plateau(&g, 3, 60, 0.01), None); // past the end
        assert_eq!(plateau(&[f64::NAN, f64::NAN], 0, 60, 0.01), Some(0)); // fallback
        assert_eq!(plateau(&[0.2, f64::NAN, 0.5], 0, 60, 0.01), Some(2));
    }

    #[test]
    fn apex_after_rise() {
        let v = [0.0, 1.0, 1.0, 0.0, -1.0, -1.0];
        assert_eq!(lift_apex(&v, 1, 6), Some(4));
        assert_eq!(lift_apex(&v, 1, 4), None); // to is exclusive
        assert_eq!(lift_apex(&v, 2, 6), Some(4)); // from is inclusive: the rise at 2 counts
        assert_eq!(lift_apex(&v, 3, 6), None); // no rise inside [3, 6)
        assert_eq!(lift_apex(&[0.0, -1.0, 1.0, -1.0], 1, 4), Some(3));
        assert_eq!(lift_apex(&v, 6, 6), None); // empty range
        assert_eq!(lift_apex(&v, 9, 3), None);
        assert_eq!(lift_apex(&[0.0, 1.0, f64::NAN, -1.0], 1, 4), Some(3));
    }
}
