//! pi0.5 (PaliGemma + Gemma action expert, flow matching) in Burn, backend chosen by `Device`.
//! See docs/model.md.

pub mod checkpoint;
pub mod device;
pub mod expert;
pub mod flow;
pub mod flow_time;
pub mod gemma;
pub mod layers;
pub mod normalize;
pub mod pi05;
pub mod prompt;
pub mod siglip;
pub mod weights;

pub use checkpoint::{load_pi05, save_pi05, KeyLayout, KeyMapError, LoadOptions, StoreDtype};
pub use flow::{flow_loss, sample_actions, sample_actions_uncached};
pub use flow_time::FlowConfig;
pub use pi05::{Pi05, Pi05Config, Pi05Inputs};
pub mod infer;
pub mod tokenizer;

// UniMem additions (issue 7)
pub mod cache;
pub mod event_head;
pub mod lora;
pub mod memory_prompt;
pub mod unimem;
pub mod video;
