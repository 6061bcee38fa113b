//! `device-sim run`: the tokio shell that puts the plant on a real bus.
//!
//! One task owns the [`Plant`] and a [`Transport`]: frames from the bus go to
//! [`Plant::handle_frame`], the plant's 20 ms steps run on the monotonic clock
//! since start, and its frames go out as they are produced. The plant stays
//! sans-I/O; this module owns only the loop.

use crate::Plant;
use std::future::Future;
use std::time::Duration;
use tokio::time::Instant;
use transport::{BusEvent, Transport, TransportError, TransportStats};

/// What a run did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LiveSummary {
    /// Plant frames not sent because the bus was down.
    pub unsent_while_down: u64,
    /// The transport's counters.
    pub bus: TransportStats,
}

/// Run `plant` on `bus` in real time until `shutdown` completes. `ready` is
/// called once the loop is on the bus.
pub async fn run_plant<T: Transport>(
    mut plant: Plant,
    mut bus: T,
    shutdown: impl Future<Output = ()>,
    ready: impl FnOnce(),
) -> Result<LiveSummary, TransportError> {
    let epoch = Instant::now();
    let now = || epoch.elapsed();
    let mut summary = LiveSummary::default();
    tokio::pin!(shutdown);
    ready();
    loop {
        let deadline = epoch + plant.poll_timeout();
        tokio::select! {
            biased;
            () = &mut shutdown => break,
            ev = bus.recv() => match ev {
                Ok(BusEvent::Frame(f, _)) => plant.handle_frame(now(), &f),
                Ok(BusEvent::State(s)) => tracing::warn!(state = s.tag(), "CAN bus state"),
                Err(TransportError::Closed) => return Err(TransportError::Closed),
                Err(e) => {
                    tracing::error!(error = %e, "CAN receive");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                }
            },
            () = tokio::time::sleep_until(deadline) => plant.handle_timeout(now()),
        }
        while let Some(f) = plant.poll_transmit() {
            match bus.send(&f).await {
                Ok(()) => {}
                Err(TransportError::Down) => summary.unsent_while_down += 1,
                Err(e) => tracing::warn!(frame = %f, error = %e, "frame not sent"),
            }
        }
    }
    summary.bus = bus.stats();
    Ok(summary)
}
