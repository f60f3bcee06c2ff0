//! Threshold crossings of a continuous gripper signal, sign flips of a discrete ±1 command, and
//! flag columns.

use serde::Deserialize;

use super::{Cx, Kind, Primitive, Refs, Stop, Val};
use crate::label::expr::ExprSrc;

/// Which edge of the "closed" state to report.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Edge {
    /// not closed → closed
    Close,
    /// closed → not closed
    Open,
}

/// All frames `i >= 1` where the closed state changes along `edge`. Closed means
/// `sig >= thr` (or `sig <= thr` when `closed_is_high` is false). NaN is never closed.
pub fn threshold_crossings(sig: &[f64], thr: f64, closed_is_high: bool, edge: Edge) -> Vec<usize> {
    let closed = |v: f64| if closed_is_high { v >= thr } else { v <= thr };
    let mut out = Vec::new();
    for i in 1..sig.len() {
        let (a, b) = (closed(sig[i - 1]), closed(sig[i]));
        let hit = match edge {
            Edge::Close => !a && b,
            Edge::Open => a && !b,
        };
        if hit {
            out.push(i);
        }
    }
    out
}

/// Direction of a discrete sign flip.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Flip {
    /// `prev < 0 && cur > 0`
    NegToPos,
    /// `prev > 0 && cur < 0`
    PosToNeg,
}

/// All frames `i >= 1` where the sign flips strictly (zero is neither sign).
pub fn sign_flips(sig: &[f64], flip: Flip) -> Vec<usize> {
    let mut out = Vec::new();
    for i in 1..sig.len() {
        let (p, c) = (sig[i - 1], sig[i]);
        let hit = match flip {
            Flip::NegToPos => p < 0.0 && c > 0.0,
            Flip::PosToNeg => p > 0.0 && c < 0.0,
        };
        if hit {
            out.push(i);
        }
    }
    out
}

/// First frame equal to `value`, and how many frames are equal to it.
pub fn flag_first(sig: &[f64], value: f64) -> (Option<usize>, usize) {
    let mut first = None;
    let mut count = 0;
    for (i, &v) in sig.iter().enumerate() {
        if v == value {
            count += 1;
            if first.is_none() {
                first = Some(i);
            }
        }
    }
    (first, count)
}

fn t_true() -> bool {
    true
}
fn d_flag() -> f64 {
    1.0
}

/// `threshold_crossings: {signal, threshold, edge: close|open, closed_is_high}` → frames.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ThresholdCrossings {
    pub signal: String,
    pub threshold: ExprSrc,
    #[serde(default = "t_true")]
    pub closed_is_high: bool,
    pub edge: Edge,
}

impl Primitive for ThresholdCrossings {
    fn kind(&self) -> Kind {
        Kind::Frames
    }
    fn refs(&self) -> Refs<'_> {
        Refs::default()
            .signal("signal", &self.signal)
            .expr("threshold", &self.threshold)
    }
    fn eval(&self, cx: &mut Cx<'_>) -> Result<Val, Stop> {
        let s = cx.signal(&self.signal)?;
        let t = cx.num(&self.threshold)?;
        Ok(Val::Frames(threshold_crossings(
            s,
            t,
            self.closed_is_high,
            self.edge,
        )))
    }
}

/// `sign_flips: {signal, edge: neg_to_pos|pos_to_neg}` → frames.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SignFlips {
    pub signal: String,
    pub edge: Flip,
}

impl Primitive for SignFlips {
    fn kind(&self) -> Kind {
        Kind::Frames
    }
    fn refs(&self) -> Refs<'_> {
        Refs::default().signal("signal", &self.signal)
    }
    fn eval(&self, cx: &mut Cx<'_>) -> Result<Val, Stop> {
        Ok(Val::Frames(sign_flips(cx.signal(&self.signal)?, self.edge)))
    }
}

/// `flag: {signal, value}` → the first frame equal to `value` (a warning when there are more).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Flag {
    pub signal: String,
    #[serde(default = "d_flag")]
    pub value: f64,
}

impl Primitive for Flag {
    fn kind(&self) -> Kind {
        Kind::Frame
    }
    fn refs(&self) -> Refs<'_> {
        Refs::default().signal("signal", &self.signal)
    }
    fn eval(&self, cx: &mut Cx<'_>) -> Result<Val, Stop> {
        let s = cx.signal(&self.signal)?;
        let (first, count) = flag_first(s, self.value);
        if count > 1 {
            let frames: Vec<String> = s
                .iter()
                .enumerate()
                .filter(|(_, &v)| v == self.value)
                .map(|(i, _)| i.to_string())
                .take(10)
                .collect();
            let msg = format!(
                "episode {}: {count} `{}` markers (frames {}); {} expects 1, using the first (frame {})",
                cx.episode,
                self.signal,
                frames.join(", "),
                cx.task,
                first.unwrap_or(0)
            );
            cx.warn(msg);
        }
        Ok(Val::Frame(first))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crossings_close_and_open() {
        let g = [0.0, 0.3, 0.3, 0.1, 0.25, 0.0];
        assert_eq!(threshold_crossings(&g, 0.25, true, Edge::Close), vec![1, 4]);
        assert_eq!(threshold_crossings(&g, 0.25, true, Edge::Open), vec![3, 5]);
        // closed_is_high = false flips the sense
        assert_eq!(threshold_crossings(&g, 0.25, false, Edge::Close), vec![3]);
        assert_eq!(threshold_crossings(&g, 0.25, false, Edge::Open), vec![1]);
    }

    #[test]
    fn crossings_ignore_frame_zero_and_handle_edges() {
        // already closed at frame 0: no close crossing at 0
        assert!(threshold_crossings(&[0.5, 0.5], 0.25, true, Edge::Close).is_empty());
        // crossing on the last frame is found
        assert_eq!(
            threshold_crossings(&[0.0, 0.0, 0.9], 0.25, true, Edge::Close),
            vec![2]
        );
        assert!(threshold_crossings(&[], 0.25, true, Edge::Close).is_empty());
        assert!(threshold_crossings(&[0.9], 0.25, true, Edge::Close).is_empty());
    }

    #[test]
    fn crossings_nan_is_open() {
        let g = [0.5, f64::NAN, 0.5];
        assert_eq!(threshold_crossings(&g, 0.25, true, Edge::Open), vec![1]);
        assert_eq!(threshold_crossings(&g, 0.25, true, Edge::Close), vec![2]);
    }

    #[test]
    fn sign_flips_need_strict_signs() {
        let c = [-1.0, 1.0, 1.0, -1.0, 0.0, 1.0, -1.0];
        assert_eq!(sign_flips(&c, Flip::NegToPos), vec![1]); // 0 -> 1 is not a flip
        assert_eq!(sign_flips(&c, Flip::PosToNeg), vec![3, 6]);
        assert!(sign_flips(&[f64::NAN, 1.0], Flip::NegToPos).is_empty());
        assert!(sign_flips(&[], Flip::NegToPos).is_empty());
    }

    #[test]
    fn flag_takes_first_and_counts() {
        assert_eq!(flag_first(&[0.0, 1.0, 0.0, 1.0], 1.0), (Some(1), 2));
        assert_eq!(flag_first(&[1.0], 1.0), (Some(0), 1));
        assert_eq!(flag_first(&[0.0, 0.0, 1.0], 1.0), (Some(2), 1));
        assert_eq!(flag_first(&[0.0, f64::NAN], 1.0), (None, 0));
        assert_eq!(flag_first(&[], 1.0), (None, 0));
    }
}
