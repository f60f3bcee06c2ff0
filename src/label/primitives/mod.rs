#![allow(clippy::needless_range_loop)] // index loops mirror the reference's frame-by-frame definitions
//! Detection primitives: pure functions over per-frame slices, one file per family.
//!
//! Conventions shared by every primitive:
//! - frame ranges are half-open `[from, to)`; `to` is clamped to the signal length;
//! - an empty range gives `None`, never a panic;
//! - NaN compares false everywhere, so a NaN frame never satisfies a test and is never chosen
//!   as an extremum (the engine rejects NaN signals before any rule runs);
//! - ties go to the earliest frame, as numpy's argmin/argmax do.

pub mod crossings;
pub mod extrema;
pub mod filters;
pub mod plateaus;
pub mod rises;
pub mod runs;
pub mod selection;
pub mod windows;

/// `[from, to)` clamped to `[0, n]`; `None` when empty.
pub(crate) fn span(n: usize, from: usize, to: usize) -> Option<(usize, usize)> {
    let to = to.min(n);
    if from >= to {
        None
    } else {
        Some((from, to))
    }
}
