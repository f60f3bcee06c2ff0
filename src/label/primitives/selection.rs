//! Picking one frame: from a list, where activity stops, or from an expression.

use serde::Deserialize;

use super::{CheckError, Cx, Kind, Primitive, Refs, Stop, Val};
use crate::label::expr::ExprSrc;

/// The first frame of `list` in `[from, to)`.
pub fn first_in(list: &[usize], from: usize, to: usize) -> Option<usize> {
    list.iter().copied().find(|&i| i >= from && i < to)
}

/// Activity stop before an anchor: the last `i` in `[max(after, anchor - width), anchor)` with
/// `‖(s_0[i], s_1[i], …)‖ > thr`, plus one; the anchor itself when none is active.
pub fn activity_stop(
    sigs: &[&[f64]],
    anchor: usize,
    after: usize,
    width: usize,
    thr: f64,
) -> usize {
    let lo = after.max(anchor.saturating_sub(width));
    (lo..anchor)
        .rev()
        .find(|&i| {
            sigs.iter()
                .map(|s| s.get(i).copied().unwrap_or(0.0).powi(2))
                .sum::<f64>()
                .sqrt()
                > thr
        })
        .map(|i| i + 1)
        .unwrap_or(anchor)
}

/// `first_of: {list, from, to}` → the first frame of a list in `[from, to)`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FirstOf {
    pub list: String,
    #[serde(default)]
    pub from: Option<ExprSrc>,
    #[serde(default)]
    pub to: Option<ExprSrc>,
}

impl Primitive for FirstOf {
    fn kind(&self) -> Kind {
        Kind::Frame
    }
    fn refs(&self) -> Refs<'_> {
        Refs::default()
            .list("list", &self.list)
            .opt("from", &self.from)
            .opt("to", &self.to)
    }
    fn eval(&self, cx: &mut Cx<'_>) -> Result<Val, Stop> {
        let l = cx.inputs.frames(&self.list);
        let (a, b) = cx.range(&self.from, &self.to)?;
        Ok(Val::Frame(first_in(&l, a, b)))
    }
}

/// `activity_stop: {signals, from, to, width, threshold}` → see [`activity_stop`] (`to` is the
/// anchor the search runs back from).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActivityStop {
    pub signals: Vec<String>,
    pub from: ExprSrc,
    pub to: ExprSrc,
    pub width: usize,
    pub threshold: f64,
}

impl Primitive for ActivityStop {
    fn kind(&self) -> Kind {
        Kind::Frame
    }
    fn refs(&self) -> Refs<'_> {
        let mut r = Refs::default()
            .expr("from", &self.from)
            .expr("to", &self.to);
        for (i, s) in self.signals.iter().enumerate() {
            r.signals.push((format!("signals.{i}"), s));
        }
        r
    }
    fn check(&self) -> Result<(), CheckError> {
        if self.signals.is_empty() {
            return Err(("signals".into(), "needs at least one signal".into()));
        }
        Ok(())
    }
    fn eval(&self, cx: &mut Cx<'_>) -> Result<Val, Stop> {
        let mut ss = Vec::new();
        let mut absent = Vec::new();
        for s in &self.signals {
            match cx.signal(s) {
                Ok(x) => ss.push(x),
                Err(_) => absent.push(s.clone()),
            }
        }
        if !absent.is_empty() {
            return Err(Stop::Absent(absent));
        }
        let to = cx.at(cx.num(&self.to)?);
        let from = cx.at(cx.num(&self.from)?);
        let n = cx.n;
        Ok(Val::Frame(
            Some(activity_stop(&ss, to, from, self.width, self.threshold)).filter(|&v| v < n),
        ))
    }
}

/// `frame: EXPR` → a frame computed by an expression (`closes[0]`, `max(n - 20, 0)`).
#[derive(Debug, Clone, Deserialize)]
#[serde(transparent)]
pub struct FrameExpr(pub ExprSrc);

impl Primitive for FrameExpr {
    fn kind(&self) -> Kind {
        Kind::Frame
    }
    fn refs(&self) -> Refs<'_> {
        Refs::default().expr("", &self.0)
    }
    fn eval(&self, cx: &mut Cx<'_>) -> Result<Val, Stop> {
        Ok(Val::Frame(cx.frame_out(cx.inputs.num(&self.0))?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_in_range() {
        let l = [3, 7, 9];
        assert_eq!(first_in(&l, 4, usize::MAX), Some(7));
        assert_eq!(first_in(&l, 3, usize::MAX), Some(3)); // from is inclusive
        assert_eq!(first_in(&l, 0, 3), None); // to is exclusive
        assert_eq!(first_in(&l, 10, usize::MAX), None);
        assert_eq!(first_in(&[], 0, usize::MAX), None);
    }

    #[test]
    fn activity_stop_cases() {
        let a = [0.0, 0.5, 0.5, 0.0, 0.0, 0.0];
        let b = [0.0; 6];
        assert_eq!(activity_stop(&[&a, &b], 5, 0, 40, 0.01), 3);
        assert_eq!(activity_stop(&[&a, &b], 5, 3, 40, 0.01), 5); // nothing active after ref
        assert_eq!(activity_stop(&[&a, &b], 5, 0, 2, 0.01), 5); // window [3,5) inactive
        assert_eq!(activity_stop(&[&a], 0, 0, 40, 0.01), 0); // empty window
        assert_eq!(activity_stop(&[&[f64::NAN, 0.0]], 2, 0, 40, 0.01), 2); // NaN is not active
    }
}
