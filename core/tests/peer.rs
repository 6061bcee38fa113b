//! The tests of the peer method in `benches/peer/mod.rs`: a bench binary
//! without the test harness compiles them but never runs them.

#[path = "../benches/peer/mod.rs"]
mod peer;
