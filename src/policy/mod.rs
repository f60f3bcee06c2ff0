//! The policy: what training and serving share. The bundle format and its verified loader, the
//! network (pi0.5 with LoRA and the event head) and its forward passes over host batches, and the
//! processor (normalisation, the prompt with the History, image preparation) that is the one host
//! path to model inputs. Training writes bundles through it; the runtime loads them.
//!
//! Depends on `dataset`, `label`, `samples` and `model`; knows nothing of training.

pub mod bundle;
pub mod net;
pub mod preprocess;

pub use bundle::Bundle;
pub use net::Net;
