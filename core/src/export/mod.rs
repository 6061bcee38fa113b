//! What a measurement becomes for the world outside the station: the units
//! mud engineers read ([`units`]) and the WITS level 0 block for the rig's
//! data system ([`wits`]).
//!
//! Pure functions of a record: no port, no socket, no clock. The serial
//! writer and the HTTP endpoints that send these are rheod's service. This
//! module imports the records, never the config (the config imports
//! [`wits::WitsConfig`] from here).

pub mod units;
pub mod wits;
