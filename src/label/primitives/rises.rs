//! First rise peak and large-rise onset (HammerMeasure's retract).

use serde::Deserialize;

use super::{span, Cx, Kind, Primitive, Refs, Stop, Val};
use crate::label::expr::ExprSrc;

/// Running max from `start` over `[start, end)`. Once `max - series[start] >= min_rise` the
/// search is armed, and the argmax so far is returned as soon as a value drops to
/// `max - drop_tol` or below. Otherwise the final running-max index.
pub fn first_rise_peak(
    s: &[f64],
    start: usize,
    end: usize,
    min_rise: f64,
    drop_tol: f64,
) -> Option<usize> {
    let (a, b) = span(s.len(), start, end)?;
    let base = s[a];
    let (mut best, mut best_i, mut armed) = (base, a, false);
    for i in a..b {
        if s[i] > best {
            best = s[i];
            best_i = i;
        }
        if best - base >= min_rise {
            armed = true;
        }
        if armed && s[i] <= best - drop_tol {
            return Some(best_i);
        }
    }
    Some(best_i)
}

/// Onset of the large rise: apex = [`first_rise_peak`], `valley = min(s[start..=apex])`, and the
/// last index in that span with `s <= valley + base_band`.
pub fn large_rise_onset(
    s: &[f64],
    start: usize,
    end: usize,
    min_rise: f64,
    base_band: f64,
    drop_tol: f64,
) -> Option<usize> {
    let apex = first_rise_peak(s, start, end, min_rise, drop_tol)?;
    let valley = s[start..=apex]
        .iter()
        .copied()
        .filter(|v| !v.is_nan())
        .fold(f64::INFINITY, f64::min);
    (start..=apex).rev().find(|&i| s[i] <= valley + base_band)
}

/// `rise_peak: {signal, from, to, min_rise, drop_tol}` → see [`first_rise_peak`].
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RisePeak {
    pub signal: String,
    pub from: ExprSrc,
    #[serde(default)]
    pub to: Option<ExprSrc>,
    pub min_rise: f64,
    pub drop_tol: f64,
}

impl Primitive for RisePeak {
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
        Ok(Val::Frame(first_rise_peak(
            s,
            a,
            b,
            self.min_rise,
            self.drop_tol,
        )))
    }
}

/// `rise_onset: {signal, from, to, min_rise, base_band, drop_tol}` → see [`large_rise_onset`].
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RiseOnset {
    pub signal: String,
    pub from: ExprSrc,
    #[serde(default)]
    pub to: Option<ExprSrc>,
    pub min_rise: f64,
    pub base_band: f64,
    pub drop_tol: f64,
}

impl Primitive for RiseOnset {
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
        Ok(Val::Frame(large_rise_onset(
            s,
            a,
            b,
            self.min_rise,
            self.base_band,
            self.drop_tol,
        )))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rise_peak_returns_peak_after_drop() {
        let z = [0.0, 5.0, 25.0, 30.0, 29.0, 20.0, 40.0];
        assert_eq!(first_rise_peak(&z, 0, 7, 20.0, 8.0), Some(3));
        // never drops enough: final running max
        assert_eq!(first_rise_peak(&z, 0, 5, 20.0, 8.0), Some(3));
        // end is exclusive; a drop before arming does not stop it
        let z2 = [10.0, 0.0, 11.0, 35.0, 20.0];
        assert_eq!(first_rise_peak(&z2, 0, 5, 20.0, 8.0), Some(3));
    }

    #[test]
    fn rise_peak_edges() {
        assert_eq!(first_rise_peak(&[1.0, 2.0], 2, 9, 1.0, 1.0), None);
        assert_eq!(first_rise_peak(&[3.0], 0, 1, 1.0, 1.0), Some(0));
        // ties keep the first maximum
        assert_eq!(
            first_rise_peak(&[0.0, 30.0, 30.0, 0.0], 0, 4, 20.0, 8.0),
            Some(1)
        );
        assert_eq!(
            first_rise_peak(&[0.0, f64::NAN, 30.0, 0.0], 0, 4, 20.0, 8.0),
            Some(2)
        );
    }

    #[test]
    fn onset_is_last_low_frame_before_rise() {
        let z = [5.0, 0.0, 2.0, 8.0, 30.0, 60.0, 50.0];
        // apex 5, valley 0, band 10: last index <= 10 is 3
        assert_eq!(large_rise_onset(&z, 0, 7, 20.0, 10.0, 8.0), Some(3));
        assert_eq!(large_rise_onset(&z, 7, 7, 20.0, 10.0, 8.0), None);
        assert_eq!(large_rise_onset(&z, 6, 7, 20.0, 10.0, 8.0), Some(6));
    }
}
