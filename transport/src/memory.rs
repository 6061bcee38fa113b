//! The in-process bus: endpoints that see each other's frames, like nodes on
//! one wire, with the bus's down/up events injectable. For tests of the
//! shells without a kernel bus; the deterministic harness in `rheod` steps
//! cores and plant directly and needs no bus at all.

use crate::{BusEvent, BusState, Filter, Transport, TransportError, TransportStats};
use protocol::CanFrame;
use std::sync::{Arc, Mutex, MutexGuard};
use tokio::sync::mpsc;

#[derive(Debug, Default)]
struct Inner {
    endpoints: Vec<Peer>,
    next_id: u64,
    down: bool,
}

#[derive(Debug)]
struct Peer {
    id: u64,
    filters: Vec<Filter>,
    tx: mpsc::UnboundedSender<BusEvent>,
}

/// An in-process CAN bus. Clones share the bus.
#[derive(Debug, Clone, Default)]
pub struct MemoryBus {
    inner: Arc<Mutex<Inner>>,
}

/// One node's connection to a [`MemoryBus`].
#[derive(Debug)]
pub struct MemoryEndpoint {
    id: u64,
    bus: MemoryBus,
    rx: mpsc::UnboundedReceiver<BusEvent>,
    stats: TransportStats,
}

impl MemoryBus {
    /// An empty bus, up.
    pub fn new() -> Self {
        Self::default()
    }

    fn lock(&self) -> MutexGuard<'_, Inner> {
        // A panic while holding the lock leaves plain data behind; go on with it.
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// A new endpoint that receives the frames of others passing `filters`
    /// (none: every standard-id data frame).
    pub fn endpoint(&self, filters: &[Filter]) -> MemoryEndpoint {
        let (tx, rx) = mpsc::unbounded_channel();
        let mut inner = self.lock();
        let id = inner.next_id;
        inner.next_id += 1;
        let filters = if filters.is_empty() {
            vec![Filter::ALL]
        } else {
            filters.to_vec()
        };
        inner.endpoints.push(Peer { id, filters, tx });
        MemoryEndpoint {
            id,
            bus: self.clone(),
            rx,
            stats: TransportStats::default(),
        }
    }

    /// Take the bus down (`up == false`) or bring it back; every endpoint
    /// gets the [`BusState`] event, as after `ip link set … down|up`.
    pub fn set_up(&self, up: bool) {
        let mut inner = self.lock();
        if inner.down != up {
            return;
        }
        inner.down = !up;
        let state = if up { BusState::Up } else { BusState::Down };
        inner
            .endpoints
            .retain(|p| p.tx.send(BusEvent::State(state)).is_ok());
    }

    /// Deliver a bus state to every endpoint without changing whether frames
    /// flow (error-passive, bus-off reports of a controller).
    pub fn report(&self, state: BusState) {
        self.lock()
            .endpoints
            .retain(|p| p.tx.send(BusEvent::State(state)).is_ok());
    }

    fn deliver(&self, from: u64, frame: &CanFrame) -> Result<(), TransportError> {
        let mut inner = self.lock();
        if inner.down {
            return Err(TransportError::Down);
        }
        inner.endpoints.retain(|p| {
            if p.id == from || !p.filters.iter().any(|f| f.matches(frame)) {
                return true;
            }
            p.tx.send(BusEvent::Frame(*frame, None)).is_ok()
        });
        Ok(())
    }
}

impl Drop for MemoryEndpoint {
    fn drop(&mut self) {
        let id = self.id;
        self.bus.lock().endpoints.retain(|p| p.id != id);
    }
}

impl Transport for MemoryEndpoint {
    async fn recv(&mut self) -> Result<BusEvent, TransportError> {
        let ev = self.rx.recv().await.ok_or(TransportError::Closed)?;
        if let BusEvent::Frame(..) = ev {
            self.stats.rx_frames += 1;
        }
        if let BusEvent::State(s) = ev {
            if s.is_lost() {
                self.stats.losses += 1;
            }
        }
        Ok(ev)
    }

    async fn send(&mut self, frame: &CanFrame) -> Result<(), TransportError> {
        match self.bus.deliver(self.id, frame) {
            Ok(()) => {
                self.stats.tx_frames += 1;
                Ok(())
            }
            Err(e) => {
                self.stats.tx_failed += 1;
                Err(e)
            }
        }
    }

    fn stats(&self) -> TransportStats {
        self.stats
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use protocol::{CanId, StationSlot};

    fn frame(id: u16) -> CanFrame {
        CanFrame::new(CanId::Standard(id), &[7]).unwrap()
    }

    #[tokio::test]
    async fn endpoints_see_each_others_frames_through_their_filters() {
        let bus = MemoryBus::new();
        let mut a = bus.endpoint(&[]);
        let mut b = bus.endpoint(&[Filter::slot(StationSlot::new(1).unwrap())]);
        a.send(&frame(0x180 + 8)).await.unwrap(); // slot 0: b filters it out
        a.send(&frame(0x180 + 40)).await.unwrap(); // slot 1
        b.send(&frame(0x200 + 41)).await.unwrap();
        assert_eq!(
            b.recv().await.unwrap(),
            BusEvent::Frame(frame(0x180 + 40), None)
        );
        assert_eq!(
            a.recv().await.unwrap(),
            BusEvent::Frame(frame(0x200 + 41), None)
        );
        assert_eq!(a.stats().tx_frames, 2);
    }

    #[tokio::test]
    async fn a_downed_bus_refuses_frames_and_says_so() {
        let bus = MemoryBus::new();
        let mut a = bus.endpoint(&[]);
        let mut b = bus.endpoint(&[]);
        bus.set_up(false);
        assert!(matches!(a.send(&frame(1)).await, Err(TransportError::Down)));
        assert_eq!(b.recv().await.unwrap(), BusEvent::State(BusState::Down));
        bus.set_up(true);
        assert_eq!(b.recv().await.unwrap(), BusEvent::State(BusState::Up));
        a.send(&frame(1)).await.unwrap();
        assert_eq!(b.recv().await.unwrap(), BusEvent::Frame(frame(1), None));
        assert_eq!(a.stats().tx_failed, 1);
        assert_eq!(b.stats().losses, 1);
    }
}
