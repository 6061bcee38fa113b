//! The simulated rigs (report Fig. 2.1, 2.9 and 2.2/2.3) for tests, CI and `rheod demo`.
//!
//! This crate owns the plant physics ([`fluid`], [`plant`]), the scenes that
//! describe a simulated situation ([`scene`]) and the faults injected into it
//! ([`fault`]), and the flowline temperature with the fluids' temperature
//! laws ([`thermal`]). The plant is sans-I/O like the station cores: it reads no
//! clock and opens no socket; a shell moves its frames — the in-process
//! harness in `rheod`, or [`live`], the tokio loop behind `device-sim run`
//! that puts it on SocketCAN. It must not depend on the daemon: the plant
//! knows only the wire protocol, as a real rig does.

pub mod concentric;
pub mod concentric_rig;
pub mod duct;
pub mod duct_hb;
pub mod duct_seed;
pub mod fault;
pub mod fluid;
pub mod helical;
pub mod live;
pub mod plant;
pub mod rng;
pub mod scene;
pub mod thermal;

pub use plant::{Plant, RigSnapshot};
pub use scene::{Scene, SceneError};
