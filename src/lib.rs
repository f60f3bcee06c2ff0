//! unimem: the UniMem pipeline (memory for vision-language-action policies) in one crate.
//!
//! Stages, each depending only on those before it:
//! `dataset → label → samples → model → policy → train → runtime`; `robots` stands apart.

pub mod cli;
pub mod dataset;
pub mod label;
pub mod model;
pub mod policy;
pub mod robots;
pub mod runtime;
pub mod samples;
pub mod train;
pub mod util;
pub mod verify;
pub mod wire;
