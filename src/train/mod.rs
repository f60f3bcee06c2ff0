//! `unimem train` and `unimem export`: LoRA fine-tuning of pi0.5 with the event head and the
//! keyframe encoder on `L = L_flow + λ·L_event`, resumable checkpoints, metrics, evaluation of the
//! event head, and the export bundle the runtime loads. See docs/training.md.
//!
//! Depends on `dataset`, `label` (task vocabularies), `samples`, `model` and `policy` (the network,
//! the processor and the bundle format).

pub mod checkpoint;
pub mod config;
pub mod data;
pub mod eval;
pub mod export;
pub mod optim;
pub mod plot;
pub mod report;
pub mod run;

pub use config::{Resolved, TrainConfig};
pub use export::export;
pub use run::{train, Summary, TrainOptions};
