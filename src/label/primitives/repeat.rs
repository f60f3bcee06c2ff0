//! `repeat`: the same steps once per iteration (a count, or one per group of a `mask_groups`).
//! The schema and checks live here; the scheduler (`engine.rs`) runs the iterations.

use std::collections::BTreeMap;

use serde::Deserialize;

use super::{CheckError, Refs, StepDef};
use crate::label::expr::ExprSrc;

/// A value carried from one iteration to the next: `init` before the first, then `next`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CarryDef {
    pub init: ExprSrc,
    pub next: ExprSrc,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Repeat {
    /// the number of iterations; with `over`, at most this many groups (the first ones)
    #[serde(default)]
    pub count: Option<ExprSrc>,
    /// one iteration per group of this `mask_groups` step (`item.start`, `item.end`)
    #[serde(default)]
    pub over: Option<String>,
    /// iterations whose events must be found (default: `count`, else every iteration);
    /// outputs are padded with "not found" up to it
    #[serde(default)]
    pub expect: Option<usize>,
    #[serde(default)]
    pub carry: BTreeMap<String, CarryDef>,
    pub steps: BTreeMap<String, StepDef>,
}

impl Repeat {
    pub fn refs(&self) -> Refs<'_> {
        let mut r = Refs::default().opt("count", &self.count);
        if let Some(o) = &self.over {
            r = r.list("over", o);
        }
        r
    }

    pub fn check(&self) -> Result<(), CheckError> {
        if self.count.is_none() && self.over.is_none() {
            return Err((
                String::new(),
                "a repeat needs `count`, `over` or both".into(),
            ));
        }
        if let (Some(ExprSrc::Num(c)), Some(e)) = (&self.count, self.expect) {
            if e as f64 > *c {
                return Err((
                    "expect".into(),
                    format!("`expect` ({e}) exceeds `count` ({c})"),
                ));
            }
        }
        Ok(())
    }

    /// (iterations, required iterations) for `count` (evaluated) and the number of groups.
    pub fn plan(&self, count: Option<usize>, groups: Option<usize>) -> (usize, usize) {
        let iters = match (count, groups) {
            (Some(c), Some(g)) => c.min(g),
            (Some(c), None) => c,
            (None, Some(g)) => g,
            (None, None) => 0,
        };
        let need = self.expect.or(count).unwrap_or(iters);
        (iters, need)
    }
}
