//! The mud engineer's units: moved to [`rheo_core::export::units`] (pure
//! arithmetic, shared with the fuzz targets); re-exported at the old path.

pub use rheo_core::export::units::*;
