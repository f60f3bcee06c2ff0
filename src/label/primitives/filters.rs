//! Centred moving average and per-step velocity.

use serde::Deserialize;

use super::{check_count, CheckError, Cx, Kind, Primitive, Refs, Stop, Val};
use crate::label::expr::ExprSrc;

/// Centred box filter of width `w` (>= 1): the signal is edge-replicated by `w/2` on each
/// side, filtered "valid", and truncated to the input length. Matches
/// `np.convolve(np.pad(x, w//2, mode="edge"), np.ones(w)/w, "valid")[:n]`.
pub fn smooth(sig: &[f64], w: usize) -> Vec<f64> {
    let n = sig.len();
    if n == 0 || w <= 1 {
        return sig.to_vec();
    }
    let h = w / 2;
    let at = |j: usize| -> f64 {
        // padded index j maps to sig[clamp(j - h)]
        let k = j as i64 - h as i64;
        sig[k.clamp(0, n as i64 - 1) as usize]
    };
    let mut out = Vec::with_capacity(n);
    for i in 0..n {
        let mut s = 0.0;
        for j in i..i + w {
            s += at(j);
        }
        out.push(s / w as f64);
    }
    out
}

/// `diff(sig, prepend=sig[0])`: `v[0] = 0`, `v[i] = sig[i] - sig[i-1]`.
pub fn velocity(sig: &[f64]) -> Vec<f64> {
    let mut out = Vec::with_capacity(sig.len());
    for i in 0..sig.len() {
        out.push(if i == 0 { 0.0 } else { sig[i] - sig[i - 1] });
    }
    if let Some(f) = out.first_mut() {
        // NaN at frame 0 still gives NaN - NaN = NaN in numpy
        if sig[0].is_nan() {
            *f = f64::NAN;
        }
    }
    out
}

/// `smooth: {signal, width}` → a series.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Smooth {
    pub signal: String,
    pub width: ExprSrc,
}

impl Primitive for Smooth {
    fn kind(&self) -> Kind {
        Kind::Series
    }
    fn refs(&self) -> Refs<'_> {
        Refs::default()
            .signal("signal", &self.signal)
            .expr("width", &self.width)
    }
    fn check(&self) -> Result<(), CheckError> {
        check_count(&self.width, "width")
    }
    fn eval(&self, cx: &mut Cx<'_>) -> Result<Val, Stop> {
        let w = cx.count(&self.width, "width")?;
        Ok(Val::Series(smooth(cx.signal(&self.signal)?, w)))
    }
}

/// `velocity: {signal}` → a series.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Velocity {
    pub signal: String,
}

impl Primitive for Velocity {
    fn kind(&self) -> Kind {
        Kind::Series
    }
    fn refs(&self) -> Refs<'_> {
        Refs::default().signal("signal", &self.signal)
    }
    fn eval(&self, cx: &mut Cx<'_>) -> Result<Val, Stop> {
        Ok(Val::Series(velocity(cx.signal(&self.signal)?)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn smooth_replicates_edges() {
        let s = smooth(&[0.0, 0.0, 10.0, 0.0, 0.0], 5);
        assert_eq!(s, vec![2.0, 2.0, 2.0, 2.0, 2.0]);
        let s = smooth(&[1.0, 2.0, 3.0], 3);
        // first: (1+1+2)/3, last: (2+3+3)/3
        assert!((s[0] - 4.0 / 3.0).abs() < 1e-12);
        assert!((s[1] - 2.0).abs() < 1e-12);
        assert!((s[2] - 8.0 / 3.0).abs() < 1e-12);
    }

    #[test]
    fn smooth_even_width_truncates_like_numpy() {
        // w=4: pad 2, valid length n+1, truncated to n; out[i] = mean(padded[i..i+4])
        let s = smooth(&[0.0, 4.0, 8.0], 4);
        assert_eq!(s.len(), 3);
        assert!((s[0] - (0.0 + 0.0 + 0.0 + 4.0) / 4.0).abs() < 1e-12);
        assert!((s[2] - (0.0 + 4.0 + 8.0 + 8.0) / 4.0).abs() < 1e-12);
    }

    #[test]
    fn smooth_short_empty_and_nan() {
        assert!(smooth(&[], 5).is_empty());
        assert_eq!(smooth(&[7.0], 5), vec![7.0]);
        assert_eq!(smooth(&[1.0, 2.0], 1), vec![1.0, 2.0]);
        let s = smooth(&[0.0, f64::NAN, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], 3);
        assert!(s[0].is_nan() && s[2].is_nan() && !s[3].is_nan());
    }

    #[test]
    fn velocity_first_is_zero() {
        assert_eq!(velocity(&[1.0, 3.0, 2.0]), vec![0.0, 2.0, -1.0]);
        assert!(velocity(&[]).is_empty());
        assert_eq!(velocity(&[5.0]), vec![0.0]);
        let v = velocity(&[1.0, f64::NAN, 2.0]);
        assert!(v[1].is_nan() && v[2].is_nan() && v[0] == 0.0);
    }
}
