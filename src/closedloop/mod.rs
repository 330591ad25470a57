//! The closed-loop pieces every runner shares, one floor below the simulator
//! ([`crate::sim`]), the daemons ([`crate::daemon`]) and the CANopen modes, one
//! above the math ([`crate::control`]), the network models ([`crate::net`])
//! and the configuration ([`crate::config`]). A bus run and a simulation of
//! the same config use the same code here, so they cannot drift apart.
//!
//! * [`design`]: [`Design`], plant, ZOH model, Cs and the reference's steady state.
//! * [`signals`]: the disturbance and reference generators.
//! * [`trace`]: the per-period trace row, its CSV writer and reader.
//! * [`tracking`]: [`TrackingLaw`], error state → law → feed-forward.
//! * [`physics`]: [`PlantPhysics`], exact propagation of the plant between events.
//! * [`delay`]: [`check_measured_delay`], the rule for a measured τsc / τca.
//! * [`multirate`]: the output instants of the multirate law (ch.5) and the
//!   stacks of output samples the controller daemon collects.
//! * [`ppc`]: [`ppc::PacketizedLaw`], the horizon of packetized predictive control.

pub mod delay;
pub mod design;
pub mod multirate;
pub mod parts;
pub mod physics;
pub mod ppc;
pub mod signals;
pub mod trace;
pub mod tracking;

pub use delay::{MeasuredDelay, check_measured_delay};
pub use design::{Design, plant_models};
pub use parts::LoopParts;
pub use physics::{PlantPhysics, PropagationError, SineHandling};
pub use signals::{DisturbanceGen, ReferenceGen};
pub use trace::{FineRow, TraceRow, TraceWriter, read_trace};
pub use tracking::TrackingLaw;
