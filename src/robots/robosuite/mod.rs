//! The robosuite sim (Python `unimem_sim serve-env`) as a robot: protocol `unimem-sim-env/1`.

pub mod client;

pub use client::{Image, Obs, Reset, Score, SimEnvClient, SimEvent, StepReply, PROTOCOL};
