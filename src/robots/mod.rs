//! Robot drivers. Nothing here knows about models or datasets.

pub mod robosuite;
pub mod xarm;
