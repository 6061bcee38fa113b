//! `rheod`: the shell and the service around the `rheo-core` stations.
//!
//! - [`cli`]: the command line's definition (clap), shared by the binary,
//!   its completions and its man page;
//! - [`config`]: the run configuration (the types, the parse and the pure
//!   validator are `rheo_core::config`'s; this reads the file and
//!   `$STATE_DIRECTORY`), which [`run`] and [`service`] both import and
//!   which imports neither;
//! - [`run`]: `rheod run`, the tokio loop: one `select!` over the buses (one
//!   per CAN interface), the stations' deadline, operator commands and
//!   shutdown;
//! - [`service`]: what runs beside the loop: the record store, HTTP and the
//!   status page, WITS0, sd_notify, metrics, the config check;
//! - [`calibration_file`], [`calibrate`]: the tube calibration's files and
//!   `rheod calibrate --scene`'s run (feature `sim`);
//! - [`demo`] (feature `sim`): the service against the in-process simulated
//!   rig; [`analyze`]: the offline analysis of a step table.
//!
//! What it must not do: hold a station's logic (that is `rheo-core`'s) or
//! block the loop that drives valves on disk or network I/O.

pub mod analyze;
#[cfg(feature = "sim")]
pub mod calibrate;
pub mod calibration_file;
pub mod cli;
pub mod config;
#[cfg(feature = "sim")]
pub mod demo;
pub mod run;
pub mod service;
