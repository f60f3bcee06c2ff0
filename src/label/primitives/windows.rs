//! Sliding-window statistics: the first window where every test passes.

use serde::Deserialize;

use super::runs::check_tests;
use super::test::resolve_all;
use super::{check_count, CheckError, Cx, Kind, Primitive, Refs, Stop, Test, TestUse, Val};
use crate::label::expr::ExprSrc;

/// A statistic over one window of a signal.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Stat {
    Mean,
    /// population standard deviation (numpy's default)
    Std,
    Min,
    Max,
    /// max - min
    Range,
    /// number of frames > 0
    CountPositive,
    /// fraction of frames > 0
    FracPositive,
}

/// `stat` over `sig[start .. min(start+width, n))`; NaN if the window is empty or holds NaN.
pub fn window_stat(sig: &[f64], start: usize, width: usize, stat: Stat) -> f64 {
    let end = (start + width).min(sig.len());
    if start >= end {
        return f64::NAN;
    }
    let w = &sig[start..end];
    let len = w.len() as f64;
    match stat {
        Stat::Mean => w.iter().sum::<f64>() / len,
        Stat::Std => {
            let m = w.iter().sum::<f64>() / len;
            (w.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / len).sqrt()
        }
        Stat::Min => w.iter().copied().fold(f64::INFINITY, |a, b| {
            if b.is_nan() || a.is_nan() {
                f64::NAN
            } else {
                a.min(b)
            }
        }),
        Stat::Max => w.iter().copied().fold(f64::NEG_INFINITY, |a, b| {
            if b.is_nan() || a.is_nan() {
                f64::NAN
            } else {
                a.max(b)
            }
        }),
        Stat::Range => {
            window_stat(sig, start, width, Stat::Max) - window_stat(sig, start, width, Stat::Min)
        }
        Stat::CountPositive | Stat::FracPositive => {
            if w.iter().any(|v| v.is_nan()) {
                return f64::NAN;
            }
            let c = w.iter().filter(|&&v| v > 0.0).count() as f64;
            if stat == Stat::CountPositive {
                c
            } else {
                c / len
            }
        }
    }
}

/// One test of a window: `pred(stat(sig[window]))`.
pub struct WindowTest<'a> {
    pub sig: &'a [f64],
    pub stat: Stat,
    pub pred: &'a dyn Fn(f64) -> bool,
}

/// First window start `i` in `[from, to)` (to clamped to `n`) whose window `[i, i+width)`
/// passes every test. Windows that run past the end are truncated, as Python slicing does.
pub fn sliding_first(
    n: usize,
    from: usize,
    to: usize,
    width: usize,
    tests: &[WindowTest],
) -> Option<usize> {
    (from..to.min(n)).find(|&i| {
        tests
            .iter()
            .all(|t| (t.pred)(window_stat(t.sig, i, width, t.stat)))
    })
}

/// A closed interval test, optionally also accepting the mirrored interval `[-hi, -lo]`
/// ("either sign", for angles near ±180°).
pub fn in_band(v: f64, lo: f64, hi: f64, either_sign: bool) -> bool {
    (v >= lo && v <= hi) || (either_sign && v >= -hi && v <= -lo)
}

impl Stat {
    pub fn as_str(self) -> &'static str {
        match self {
            Stat::Mean => "mean",
            Stat::Std => "std",
            Stat::Min => "min",
            Stat::Max => "max",
            Stat::Range => "range",
            Stat::CountPositive => "count_positive",
            Stat::FracPositive => "frac_positive",
        }
    }
}

/// `sliding_window: {from, to, width, tests}` → the first window start in `[from, to)` where
/// every test holds on its statistic.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SlidingWindow {
    #[serde(default)]
    pub from: Option<ExprSrc>,
    #[serde(default)]
    pub to: Option<ExprSrc>,
    pub width: ExprSrc,
    pub tests: Vec<Test>,
}

impl Primitive for SlidingWindow {
    fn kind(&self) -> Kind {
        Kind::Frame
    }
    fn refs(&self) -> Refs<'_> {
        Refs::default()
            .opt("from", &self.from)
            .opt("to", &self.to)
            .expr("width", &self.width)
            .tests("tests", &self.tests)
    }
    fn check(&self) -> Result<(), CheckError> {
        check_count(&self.width, "width")?;
        if self.tests.is_empty() {
            return Err((
                "tests".into(),
                "a sliding window needs at least one test".into(),
            ));
        }
        check_tests(&self.tests, "tests", TestUse::Window)
    }
    fn eval(&self, cx: &mut Cx<'_>) -> Result<Val, Stop> {
        let (n, width) = (cx.n, cx.count(&self.width, "width")?);
        if n < width {
            return Err(Stop::TooShort {
                needed: width,
                what: format!("the {width}-frame window of step `{}`", cx.step),
            });
        }
        let (a, b) = cx.range(&self.from, &self.to)?;
        let rs = resolve_all(cx, &self.tests)?;
        let preds: Vec<Box<dyn Fn(f64) -> bool + '_>> = rs
            .iter()
            .map(|r| Box::new(move |v: f64| r.holds(v)) as Box<dyn Fn(f64) -> bool>)
            .collect();
        let tests_v: Vec<WindowTest> = rs
            .iter()
            .zip(&preds)
            .map(|(r, p)| WindowTest {
                sig: r.sig,
                stat: r.stat.unwrap_or(Stat::Mean),
                pred: p.as_ref(),
            })
            .collect();
        let found = sliding_first(n, a, b, width, &tests_v);
        if cx.diag.is_some() {
            for (i, (t, r)) in self.tests.iter().zip(&rs).enumerate() {
                let st = r.stat.unwrap_or(Stat::Mean);
                let sig = r.sig;
                cx.diag_series(&format!("tests.{i}.{}({})", st.as_str(), t.signal), || {
                    (0..n)
                        .map(|f| {
                            if f >= a && f < b {
                                window_stat(sig, f, width, st)
                            } else {
                                f64::NAN
                            }
                        })
                        .collect()
                });
            }
        }
        Ok(Val::Frame(found))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stats() {
        let s = [1.0, 3.0, -1.0, 5.0];
        assert_eq!(window_stat(&s, 0, 2, Stat::Mean), 2.0);
        assert_eq!(window_stat(&s, 0, 2, Stat::Std), 1.0);
        assert_eq!(window_stat(&s, 0, 4, Stat::Range), 6.0);
        assert_eq!(window_stat(&s, 0, 4, Stat::CountPositive), 3.0);
        assert_eq!(window_stat(&s, 0, 4, Stat::FracPositive), 0.75);
        assert_eq!(window_stat(&s, 3, 40, Stat::Mean), 5.0); // truncated at the last frame
        assert!(window_stat(&s, 4, 2, Stat::Mean).is_nan()); // empty
        assert!(window_stat(&[1.0, f64::NAN], 0, 2, Stat::Std).is_nan());
        assert!(window_stat(&[1.0, f64::NAN], 0, 2, Stat::Min).is_nan());
        assert!(window_stat(&[f64::NAN, 1.0], 0, 2, Stat::CountPositive).is_nan());
    }

    #[test]
    fn first_passing_window() {
        let s = [0.0, 0.0, 5.0, 5.0, 5.0, 5.0, 0.0];
        let hi = |v: f64| v >= 5.0;
        let t = [WindowTest {
            sig: &s,
            stat: Stat::Min,
            pred: &hi,
        }];
        assert_eq!(sliding_first(7, 0, 7, 3, &t), Some(2));
        assert_eq!(sliding_first(7, 3, 7, 3, &t), Some(3));
        assert_eq!(sliding_first(7, 4, 7, 3, &t), None); // every later window holds the final 0
        assert_eq!(sliding_first(7, 0, 2, 3, &t), None); // to is exclusive
        assert_eq!(sliding_first(7, 9, 12, 3, &t), None); // empty range
                                                          // a window running past the end is truncated, like Python slicing
        let s2 = [0.0, 0.0, 5.0, 5.0];
        let t2 = [WindowTest {
            sig: &s2,
            stat: Stat::Min,
            pred: &hi,
        }];
        assert_eq!(sliding_first(4, 0, 4, 3, &t2), Some(2));
        // NaN in a window fails every test on it
        let s3 = [5.0, f64::NAN, 5.0, 5.0, 5.0];
        let t3 = [WindowTest {
            sig: &s3,
            stat: Stat::Min,
            pred: &hi,
        }];
        assert_eq!(sliding_first(5, 0, 5, 2, &t3), Some(2));
    }

    #[test]
    fn band_either_sign() {
        assert!(in_band(170.0, 160.0, 200.0, true));
        assert!(in_band(-170.0, 160.0, 200.0, true));
        assert!(!in_band(-170.0, 160.0, 200.0, false));
        assert!(!in_band(0.0, 160.0, 200.0, true));
        assert!(!in_band(f64::NAN, 160.0, 200.0, true));
    }
}
