#![allow(clippy::needless_range_loop)] // index loops mirror the reference's frame-by-frame definitions
//! Detection primitives. Each primitive is one type that owns its schema (the serde struct a
//! rule file's `{name: {...}}` step deserialises into), its load-time checks and its evaluation
//! ([`Primitive`]); the pure per-frame functions it calls sit beside it, one file per family.
//! Adding a primitive is a new type in one of these files plus its line in [`registry!`].
//!
//! Conventions shared by every primitive:
//! - frame ranges are `from`/`to`, half-open `[from, to)`; `to` is clamped to the signal length;
//! - an empty range gives "not found", never a panic;
//! - NaN compares false everywhere, so a NaN frame never satisfies a test and is never chosen
//!   as an extremum (the engine rejects NaN signals before any rule runs);
//! - ties go to the earliest frame, as numpy's argmin/argmax do.

use std::collections::BTreeMap;

use super::expr::ExprSrc;

pub mod crossings;
pub mod extrema;
pub mod filters;
pub mod plateaus;
pub mod repeat;
pub mod rises;
pub mod runs;
pub mod selection;
pub mod test;
pub mod windows;

pub use test::{Test, TestUse};

/// `[from, to)` clamped to `[0, n]`; `None` when empty.
pub(crate) fn span(n: usize, from: usize, to: usize) -> Option<(usize, usize)> {
    let to = to.min(n);
    if from >= to {
        None
    } else {
        Some((from, to))
    }
}

/// What a step produces.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    Series,
    Frame,
    Scalar,
    Frames,
    Groups,
    Repeat,
    /// a repeat's per-iteration frames (`cycles.scoop`)
    OptFrames,
}

/// A step's value for one episode.
#[derive(Debug, Clone)]
pub enum Val {
    Series(Vec<f64>),
    Frame(Option<usize>),
    Scalar(Option<f64>),
    Frames(Vec<usize>),
    Groups(Vec<(usize, usize)>),
    /// per inner step, one entry per iteration; the second field = required iterations
    Repeat(BTreeMap<String, Vec<Option<f64>>>, usize),
    /// derived from an absent optional signal
    Absent,
}

impl Val {
    /// "Not found" for a step of this kind.
    pub fn none_of(k: Kind) -> Val {
        match k {
            Kind::Frame => Val::Frame(None),
            Kind::Scalar => Val::Scalar(None),
            Kind::Frames => Val::Frames(vec![]),
            Kind::Groups => Val::Groups(vec![]),
            _ => Val::Absent,
        }
    }
}

/// Why a primitive stopped without a value.
#[derive(Debug, Clone, PartialEq)]
pub enum Stop {
    /// an input (a frame, a number) was not found: the step is not found either
    NotFound,
    /// these optional signals are absent from the episode
    Absent(Vec<String>),
    /// an error in the episode (the engine names the episode and the step)
    Fail(String),
    /// the episode is shorter than the step needs
    TooShort { needed: usize, what: String },
}

/// What a primitive reads: numbers from expressions, signals and series, lists of frames.
pub trait Inputs {
    fn num(&self, e: &ExprSrc) -> Option<f64>;
    fn series(&self, name: &str) -> Option<&[f64]>;
    fn frames(&self, list: &str) -> Vec<usize>;
}

/// One step's evaluation context.
pub struct Cx<'a> {
    pub inputs: &'a dyn Inputs,
    /// episode length
    pub n: usize,
    /// the step's full name (`cycles[1].scoop`), for messages and diagnostics
    pub step: &'a str,
    pub episode: i64,
    pub task: &'a str,
    pub warnings: &'a mut Vec<String>,
    /// extra per-frame series for the verify viewer, when diagnostics are on
    pub diag: Option<&'a mut BTreeMap<String, Vec<f64>>>,
}

impl<'a> Cx<'a> {
    pub fn signal(&self, name: &str) -> Result<&'a [f64], Stop> {
        self.inputs
            .series(name)
            .ok_or_else(|| Stop::Absent(vec![name.to_string()]))
    }

    pub fn num(&self, e: &ExprSrc) -> Result<f64, Stop> {
        self.inputs.num(e).ok_or(Stop::NotFound)
    }

    /// A frame from a number: rounded down, clamped to `[0, n]`.
    pub fn at(&self, v: f64) -> usize {
        v.floor().clamp(0.0, self.n as f64) as usize
    }

    /// A range bound (`from`, `to`): `default` when not given.
    pub fn bound(&self, e: &Option<ExprSrc>, default: usize) -> Result<usize, Stop> {
        match e {
            None => Ok(default),
            Some(x) => Ok(self.at(self.num(x)?)),
        }
    }

    /// The `[from, to)` of a step, defaulting to the whole episode.
    pub fn range(
        &self,
        from: &Option<ExprSrc>,
        to: &Option<ExprSrc>,
    ) -> Result<(usize, usize), Stop> {
        Ok((self.bound(from, 0)?, self.bound(to, self.n)?))
    }

    /// An expression that must be a frame of the episode (`frame:`, `default:`).
    pub fn frame_out(&self, v: Option<f64>) -> Result<Option<usize>, Stop> {
        match v {
            None => Ok(None),
            Some(x) if x.fract() != 0.0 || x < 0.0 || x >= self.n as f64 => {
                Err(Stop::Fail(format!(
                    "frame {x} is outside the episode (frames 0..={})",
                    self.n as i64 - 1
                )))
            }
            Some(x) => Ok(Some(x as usize)),
        }
    }

    /// A whole number of frames, at least 1 (a width, a length, a gap of 1 or more).
    pub fn count(&self, e: &ExprSrc, key: &str) -> Result<usize, Stop> {
        let v = self.num(e)?;
        if v.fract() != 0.0 || v < 1.0 {
            return Err(Stop::Fail(format!(
                "`{key}` is {v}: it must be a whole number of frames, at least 1"
            )));
        }
        Ok(v as usize)
    }

    /// A number that must not be negative (a tolerance, a gap).
    pub fn non_negative(&self, e: &ExprSrc, key: &str) -> Result<f64, Stop> {
        let v = self.num(e)?;
        if v < 0.0 {
            return Err(Stop::Fail(format!("`{key}` is {v}: it must be >= 0")));
        }
        Ok(v)
    }

    /// Record `<step>.mask`: 1 where `m` holds inside `[a, b)`, else 0 (the viewer's mask lane).
    pub fn diag_mask(&mut self, a: usize, b: usize, m: &dyn Fn(usize) -> bool) {
        let n = self.n;
        self.diag_series("mask", || {
            (0..n)
                .map(|i| if i >= a && i < b && m(i) { 1.0 } else { 0.0 })
                .collect()
        });
    }

    pub fn warn(&mut self, msg: String) {
        self.warnings.push(msg);
    }

    /// Record an extra series `<step>.<suffix>` for the viewer; `make` runs only when
    /// diagnostics are on.
    pub fn diag_series(&mut self, suffix: &str, make: impl FnOnce() -> Vec<f64>) {
        if let Some(d) = self.diag.as_mut() {
            d.insert(format!("{}.{suffix}", self.step), make());
        }
    }
}

/// What a step reads, each with its key path below the primitive (`where.0.signal`), so
/// load-time errors point at the right line.
#[derive(Debug, Default)]
pub struct Refs<'a> {
    pub exprs: Vec<(String, &'a ExprSrc)>,
    pub signals: Vec<(String, &'a str)>,
    pub lists: Vec<(String, &'a str)>,
}

impl<'a> Refs<'a> {
    pub fn expr(mut self, key: &str, e: &'a ExprSrc) -> Self {
        self.exprs.push((key.into(), e));
        self
    }
    pub fn opt(mut self, key: &str, e: &'a Option<ExprSrc>) -> Self {
        if let Some(x) = e {
            self.exprs.push((key.into(), x));
        }
        self
    }
    pub fn signal(mut self, key: &str, s: &'a str) -> Self {
        self.signals.push((key.into(), s));
        self
    }
    pub fn list(mut self, key: &str, l: &'a str) -> Self {
        self.lists.push((key.into(), l));
        self
    }
    pub fn tests(mut self, key: &str, ts: &'a [Test]) -> Self {
        for (i, t) in ts.iter().enumerate() {
            t.refs(&format!("{key}.{i}"), &mut self);
        }
        self
    }
}

/// A literal number (not an expression), for load-time range checks; expressions are checked
/// when they are evaluated.
pub fn literal(e: &ExprSrc) -> Option<f64> {
    match e {
        ExprSrc::Num(v) => Some(*v),
        ExprSrc::Text(t) => t.trim().parse().ok(),
    }
}

/// Load-time check of a literal count (width, length): a whole number, at least 1.
pub fn check_count(e: &ExprSrc, key: &str) -> Result<(), CheckError> {
    match literal(e) {
        Some(v) if v.fract() != 0.0 || v < 1.0 => Err((
            key.to_string(),
            format!("{key} must be a whole number of frames, at least 1 (got {v})"),
        )),
        _ => Ok(()),
    }
}

/// Load-time check of a literal number that must not be negative.
pub fn check_non_negative(e: &ExprSrc, key: &str) -> Result<(), CheckError> {
    match literal(e) {
        Some(v) if v < 0.0 => Err((key.to_string(), format!("{key} must be >= 0"))),
        _ => Ok(()),
    }
}

/// A load-time problem found by a primitive's own checks: the key below the primitive, and
/// the message.
pub type CheckError = (String, String);

pub trait Primitive {
    fn kind(&self) -> Kind;
    fn refs(&self) -> Refs<'_>;
    fn check(&self) -> Result<(), CheckError> {
        Ok(())
    }
    fn eval(&self, cx: &mut Cx<'_>) -> Result<Val, Stop>;
}

macro_rules! registry {
    ($($variant:ident($ty:ty) = $name:literal,)*) => {
        /// One step of a rule: exactly one primitive, written as a single-key mapping.
        #[derive(Debug, Clone, serde::Deserialize)]
        #[serde(deny_unknown_fields)]
        // a task holds a few dozen steps, parsed once: boxing would only add noise
        #[allow(clippy::large_enum_variant)]
        pub enum StepDef {
            $(#[serde(rename = $name)] $variant($ty),)*
            #[serde(rename = "repeat")]
            Repeat(repeat::Repeat),
        }

        impl StepDef {
            pub fn primitive(&self) -> &'static str {
                match self {
                    $(StepDef::$variant(_) => $name,)*
                    StepDef::Repeat(_) => "repeat",
                }
            }

            /// The primitive; `None` for `repeat`, which the scheduler runs itself.
            pub fn as_primitive(&self) -> Option<&dyn Primitive> {
                match self {
                    $(StepDef::$variant(p) => Some(p),)*
                    StepDef::Repeat(_) => None,
                }
            }
        }

        /// Every primitive name, `repeat` last.
        pub const NAMES: &[&str] = &[$($name,)* "repeat"];
    };
}

registry! {
    ThresholdCrossings(crossings::ThresholdCrossings) = "threshold_crossings",
    SignFlips(crossings::SignFlips) = "sign_flips",
    Flag(crossings::Flag) = "flag",
    Plateau(plateaus::Plateau) = "plateau",
    LiftApex(plateaus::LiftApex) = "lift_apex",
    Smooth(filters::Smooth) = "smooth",
    Velocity(filters::Velocity) = "velocity",
    RisePeak(rises::RisePeak) = "rise_peak",
    RiseOnset(rises::RiseOnset) = "rise_onset",
    RunStart(runs::RunStart) = "run_start",
    ExtremumBand(runs::ExtremumBand) = "extremum_band",
    MaskGroups(runs::MaskGroups) = "mask_groups",
    FirstWhere(extrema::FirstWhere) = "first_where",
    Argmin(extrema::Argmin) = "argmin",
    Argmax(extrema::Argmax) = "argmax",
    SlidingWindow(windows::SlidingWindow) = "sliding_window",
    FirstOf(selection::FirstOf) = "first_of",
    ActivityStop(selection::ActivityStop) = "activity_stop",
    Frame(selection::FrameExpr) = "frame",
}

impl StepDef {
    pub fn kind(&self) -> Kind {
        self.as_primitive().map_or(Kind::Repeat, |p| p.kind())
    }

    pub fn refs(&self) -> Refs<'_> {
        match self {
            StepDef::Repeat(r) => r.refs(),
            _ => self.as_primitive().map(|p| p.refs()).unwrap_or_default(),
        }
    }
}

/// Primitives that were removed, with what to write instead.
pub const RETIRED: &[(&str, &str)] = &[
    ("nth", "`nth` was removed: use `frame: \"LIST[K]\"`, e.g. `frame: \"closes[0]\"`"),
    ("from_end", "`from_end` was removed: use `frame: max(n - K, 0)`"),
    ("offset", "`offset` was removed: use `frame: clamp(AT + ADD, MIN, MAX)`"),
    ("value", "`value` was removed: write the expression where it is used, or make it a parameter"),
    (
        "settle",
        "`settle` was removed: use `first_where: {from: AFTER + 1, where: [{signal: S, abs: true, le: TOL}]}`",
    ),
    (
        "return_to_start",
        "`return_to_start` was removed: use `first_where: {from: AFTER + 1, where: [{signal: S, relative_to: 0, abs: true, le: TOL}]}`",
    ),
    (
        "first_after",
        "`first_after` was renamed `first_of`, and `after: X` became `from: X + 1` (ranges are `from`/`to`, half-open)",
    ),
];

/// Keys of a primitive that were removed or renamed: (primitive, key, what to write instead).
pub const RETIRED_KEYS: &[(&str, &str, &str)] = &[
    ("lift_apex", "after", "`after: X` became `from: X + 1` (ranges are `from`/`to`, half-open)"),
    ("lift_apex", "before", "`before` became `to` (exclusive)"),
    ("rise_peak", "start", "`start` became `from`"),
    ("rise_peak", "end", "`end` became `to` (exclusive)"),
    ("rise_onset", "start", "`start` became `from`"),
    ("rise_onset", "end", "`end` became `to` (exclusive)"),
    ("plateau", "at", "`at` became `from`"),
    ("activity_stop", "anchor", "`anchor` became `to` (exclusive)"),
    ("activity_stop", "after", "`after` became `from`"),
    (
        "mask_groups",
        "max_groups",
        "`max_groups` was removed: the repeat over the groups takes the first `count`",
    ),
    (
        "repeat",
        "max",
        "`max` was removed: `count` is the number of iterations (with `over`, the first `count` items)",
    ),
];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn retired_names_are_not_primitives() {
        for (r, m) in RETIRED {
            assert!(!NAMES.contains(r), "{r} is both retired and a primitive");
            assert!(m.contains(&format!("`{r}`")));
        }
        for (p, _, _) in RETIRED_KEYS {
            assert!(NAMES.contains(p), "{p} is not a primitive");
        }
    }
}
