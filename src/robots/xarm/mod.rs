//! UFACTORY xArm6 driver over the controller's private TCP protocol (port 502 + report ports),
//! a protocol-faithful loopback simulator, driver-side safety and episode replay.
//!
//! - [`protocol`]: framing and the command encoder (golden-tested against SDK 1.18.4 bytes);
//! - [`client`]: the threaded client ([`client::XArmClient`]) with typed errors;
//! - [`arm`]: [`arm::SafeArm`], the client behind [`safety`] limits and a watchdog;
//! - [`sim`]: the simulator ([`sim::start`], [`sim::run_simulator`]);
//! - [`replay`]: streaming a recorded episode in servo mode.

pub mod arm;
pub mod bench;
pub mod client;
pub mod gripper;
pub mod kinematics;
pub mod protocol;
pub mod replay;
pub mod report;
pub mod rt;
pub mod safety;
pub mod sim;

pub use arm::{EStop, SafeArm, Trip};
pub use client::{ClientConfig, XArmClient, XArmError};
pub use protocol::{ArmState, Mode};
pub use safety::{Clamp, Safety, SafetyConfig};
pub use sim::{run_simulator, SimConfig, SimHandle};
