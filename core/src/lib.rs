//! `rheo-core`: the stations and their maths, without I/O.
//!
//! What this crate owns:
//!
//! - [`shared`]: what both station cores share (outputs, operator
//!   commands, the bus link, liveness watches, the latch, trip handling,
//!   the [`shared::StationCore`] trait);
//! - [`station`]: the Marsh-funnel station core (Fig. 2.1), a sans-I/O state
//!   machine: readings in through `handle_*`, frames, records and the next
//!   deadline out through `poll_*`; time is an argument, never read;
//! - [`helical`]: the helical-channel station core (Fig. 2.9);
//! - [`concentric`]: the concentric-cylinder station core (Fig. 2.2/2.3);
//! - [`multi`]: several stations on one bus or several, routed by (bus,
//!   slot);
//! - [`rheology`], [`tube_fit`], [`step_plan`], [`steady`], [`stats`],
//!   [`temperature`], [`calibration`]: the maths, pure functions;
//! - [`duct`], [`duct_hb`], [`duct_surface`], [`helical_fit`]: the
//!   duct-flow solvers, their tables, the shipped surfaces the stations'
//!   tables come from (no solve at start-up), and the helical fit;
//! - [`profile_fit`]: velocity-profile rheometry (a profile and its driving
//!   gradient in, the flow curve out);
//! - [`config`], [`record`]: what goes in and what comes out ([`config`]:
//!   the station configs and the `rheod run` file, parsed once into types
//!   and checked by one pure validator with every problem's key path);
//! - [`export`]: what a record becomes for the rig: the mud engineer's units
//!   and the WITS0 block;
//! - [`harness`] (feature `harness`): the stations and the simulated rig on
//!   an in-process bus with simulated time that jumps to the next deadline.
//!
//! What it must not do: open a socket or a file, read the clock, spawn a
//! thread or a task. Its dependency list (no tokio, axum or rusqlite) is the
//! proof; the shells that do I/O are in `rheod` and `rheo-transport`.

pub mod calibration;
pub mod concentric;
pub mod config;
pub mod couette;
pub mod couette_fit;
pub mod duct;
pub(crate) mod duct_grid;
pub mod duct_hb;
pub mod duct_surface;
pub mod export;
#[cfg(feature = "harness")]
pub mod harness;
pub mod helical;
pub mod helical_fit;
pub(crate) mod levmar;
pub mod multi;
pub mod profile_fit;
pub mod record;
pub mod rheology;
pub mod shared;
pub mod station;
pub mod stats;
pub mod steady;
pub mod step_plan;
pub mod temperature;
pub mod tube_fit;

pub use config::StationConfig;
pub use multi::StationSet;
pub use shared::StationCore;
pub use station::{OperatorCommand, Output, Station};
