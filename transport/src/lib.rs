//! The CAN bus behind one small trait, for the shells of `rheod` and
//! `device-sim`.
//!
//! This crate owns the I/O of the bus and nothing else: it moves
//! [`protocol::CanFrame`]s and reports the bus's own state (down, up, bus-off,
//! error-passive, controller restarted) as [`BusEvent`]s. It knows no station
//! and no plant, reads no measurement, and keeps no clock of its own beyond
//! the short sleeps of its retry and reconnect loops.
//!
//! Two implementations:
//!
//! - [`SocketCan`]: a raw SocketCAN socket (`can0`, `vcan0`) with kernel
//!   receive filters, error frames turned into events, a bounded retry of a
//!   full transmit queue (`ENOBUFS`), and the interface going down and coming
//!   back handled by reopening, without a restart of the process.
//! - [`MemoryBus`]: an in-process bus whose endpoints see each other's frames,
//!   with the same down/up events injectable, for tests without a kernel bus.

mod error_frame;
mod memory;
mod socket;

pub use error_frame::decode_error_frame;
pub use memory::{MemoryBus, MemoryEndpoint};
pub use socket::{interface_is_up, RetryPolicy, SocketCan};

use protocol::{CanFrame, StationSlot};
use std::future::Future;

/// What the bus can tell its user.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BusEvent {
    /// A data or remote frame from another node, with the kernel's receive
    /// timestamp (wall clock) when the transport has one. The timestamp is
    /// the same for every socket that received the frame (candump's too),
    /// and free of the receiver's scheduling delay.
    Frame(CanFrame, Option<std::time::SystemTime>),
    /// The bus or its controller changed state.
    State(BusState),
}

/// States of the bus and its controller, as the kernel reports them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum BusState {
    /// The interface went down (or vanished): nothing can be sent or received.
    Down,
    /// The interface is up again; the socket was reopened.
    Up,
    /// The controller went bus-off (too many transmit errors); it sends nothing
    /// until restarted.
    BusOff,
    /// The controller was restarted after bus-off.
    Restarted,
    /// The controller's error counters passed the error-passive threshold (127).
    ErrorPassive,
    /// The controller's error counters passed the warning threshold (96).
    ErrorWarning,
    /// The controller is error-active again.
    ErrorActive,
}

impl BusState {
    /// Whether the station can no longer reach its instruments in this state.
    pub fn is_lost(self) -> bool {
        matches!(self, BusState::Down | BusState::BusOff)
    }

    /// Whether this state ends a loss ([`BusState::is_lost`]).
    pub fn is_restored(self) -> bool {
        matches!(self, BusState::Up | BusState::Restarted)
    }

    /// A short name for logs and records.
    pub fn tag(self) -> &'static str {
        match self {
            BusState::Down => "down",
            BusState::Up => "up",
            BusState::BusOff => "bus_off",
            BusState::Restarted => "restarted",
            BusState::ErrorPassive => "error_passive",
            BusState::ErrorWarning => "error_warning",
            BusState::ErrorActive => "error_active",
        }
    }
}

/// A receive filter: a frame passes when `frame_id & mask == id & mask`.
/// Only standard-id data frames pass any filter (extended and remote frames
/// are foreign traffic here).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Filter {
    /// Identifier bits to match.
    pub id: u16,
    /// Which bits must match.
    pub mask: u16,
}

impl Filter {
    /// Every frame of a station slot's nodes (node ids `32·slot .. 32·slot+31`
    /// in the low seven bits of the CANopen-style COB-ID).
    pub fn slot(slot: StationSlot) -> Filter {
        Filter {
            id: u16::from(slot.get()) << 5,
            mask: 0x060,
        }
    }

    /// NMT commands (COB-ID 0), which address nodes in their payload.
    pub const NMT: Filter = Filter {
        id: 0x000,
        mask: 0x7FF,
    };

    /// Everything with a standard id.
    pub const ALL: Filter = Filter { id: 0, mask: 0 };

    /// Whether `frame` passes this filter.
    pub fn matches(&self, frame: &CanFrame) -> bool {
        match frame.id() {
            protocol::CanId::Standard(raw) => {
                !frame.is_remote() && raw & self.mask == self.id & self.mask
            }
            protocol::CanId::Extended(_) => false,
        }
    }
}

/// Why the bus could not do what was asked.
#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    /// The named interface does not exist (a typo in the config, or the
    /// driver is not loaded).
    #[error("no CAN interface {interface}: {source}")]
    NoInterface {
        /// Interface name.
        interface: String,
        /// What the kernel said.
        source: std::io::Error,
    },
    /// The bus is down; the frame was not sent.
    #[error("CAN bus down; frame not sent")]
    Down,
    /// The transmit queue stayed full (`ENOBUFS`) through every retry.
    #[error("CAN transmit queue full after {tries} tries over {waited_ms} ms; frame not sent")]
    QueueFull {
        /// Attempts made.
        tries: u32,
        /// Time spent waiting between them.
        waited_ms: u64,
    },
    /// The in-process bus was dropped.
    #[error("in-process bus closed")]
    Closed,
    /// Any other socket error.
    #[error("CAN socket: {0}")]
    Io(#[from] std::io::Error),
}

/// Counters every transport keeps.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TransportStats {
    /// Frames received (after filtering).
    pub rx_frames: u64,
    /// Frames sent.
    pub tx_frames: u64,
    /// Sends that needed at least one retry because the queue was full.
    pub tx_retried: u64,
    /// Frames not sent: bus down or queue full through every retry.
    pub tx_failed: u64,
    /// Error frames received from the controller.
    pub error_frames: u64,
    /// Times the bus was lost (down or bus-off).
    pub losses: u64,
}

/// One CAN bus as the shells see it.
///
/// `recv` must be cancel-safe (it is used in `tokio::select!`): dropping its
/// future loses no frame and no state change, and a `recv` dropped again and
/// again (a loop with a 20 ms timer beside it) still makes progress. `send` delivers the frame or
/// returns an error saying why not; it never drops a frame silently.
pub trait Transport {
    /// The next frame or state change.
    fn recv(&mut self) -> impl Future<Output = Result<BusEvent, TransportError>> + Send;
    /// Put `frame` on the bus.
    fn send(&mut self, frame: &CanFrame)
        -> impl Future<Output = Result<(), TransportError>> + Send;
    /// Counters so far.
    fn stats(&self) -> TransportStats;
}

/// The shells' logging: `tracing` lines on stderr, one line per event
/// (journald takes them as they are; no colour codes unless stderr is a
/// terminal), filtered by `RUST_LOG`: a level (`error` … `trace`), or
/// `target=level` pairs with an optional default level, comma-separated
/// (`warn,rheod=debug`). Default `warn`. A `RUST_LOG` that does not parse
/// is reported on stderr and the default used.
pub fn init_logging() {
    use std::io::IsTerminal;
    use tracing_subscriber::prelude::*;
    let default = || tracing_subscriber::filter::Targets::new().with_default(tracing::Level::WARN);
    let (filter, bad) = match std::env::var("RUST_LOG") {
        Ok(v) if !v.trim().is_empty() => match v.parse::<tracing_subscriber::filter::Targets>() {
            Ok(f) => (f, None),
            Err(e) => (
                default(),
                Some(format!("RUST_LOG={v:?} ignored ({e}); using warn")),
            ),
        },
        _ => (default(), None),
    };
    let layer = tracing_subscriber::fmt::layer()
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal());
    tracing_subscriber::registry()
        .with(layer.with_filter(filter))
        .init();
    if let Some(msg) = bad {
        tracing::warn!("{msg}");
    }
}

/// The shells' stop condition: SIGTERM (systemd, `kill`) or SIGINT (Ctrl-C).
/// Completes once either arrives.
pub async fn shutdown_signal() {
    use tokio::signal::unix::{signal, SignalKind};
    match signal(SignalKind::terminate()) {
        Ok(mut term) => {
            tokio::select! {
                _ = term.recv() => {}
                _ = tokio::signal::ctrl_c() => {}
            }
        }
        Err(e) => {
            tracing::warn!(error = %e, "no SIGTERM handler; stopping on Ctrl-C only");
            let _ = tokio::signal::ctrl_c().await;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use protocol::CanId;

    fn frame(id: u16) -> CanFrame {
        CanFrame::new(CanId::Standard(id), &[1, 2]).unwrap()
    }

    #[test]
    fn slot_filter_passes_only_that_slots_nodes() {
        let f = Filter::slot(StationSlot::new(1).unwrap());
        // Node 32+8 = 40: TPDO1 0x180 + 40, heartbeat 0x700 + 40.
        assert!(f.matches(&frame(0x180 + 40)));
        assert!(f.matches(&frame(0x700 + 40)));
        assert!(!f.matches(&frame(0x180 + 8)));
        assert!(!f.matches(&frame(0x180 + 72)));
        assert!(!Filter::NMT.matches(&frame(0x180 + 40)));
        assert!(Filter::NMT.matches(&frame(0)));
        let ext = CanFrame::new(CanId::Extended(0x180 + 40), &[]).unwrap();
        assert!(!f.matches(&ext));
        assert!(!Filter::ALL.matches(&ext));
    }
}
