//! SocketCAN through the `socketcan` crate: a raw socket on one interface.
//!
//! - Kernel receive filters pass only the frames the user asked for.
//! - Error frames are enabled and decoded into [`BusState`] events.
//! - A full transmit queue (`ENOBUFS`, which raw CAN sockets return instead of
//!   blocking) is retried with backoff up to a bound, then reported.
//! - The interface going down (`ENETDOWN` on the socket) or vanishing
//!   (`ENODEV`) closes the socket and reports [`BusState::Down`]; while down,
//!   `recv` watches `/sys/class/net/IF/flags` and, once the interface is up
//!   and running again, reopens the socket and reports [`BusState::Up`].
//!   A receiver that sends nothing sees the loss at once: the socket waits for
//!   error readiness as well as for frames (the kernel reports a downed
//!   interface as `EPOLLERR` alone, which a wait for readable data never
//!   sees; the loss then showed only at the next send, up to the stations'
//!   1 s command refresh later, by which time every instrument looked silent).

use crate::{
    decode_error_frame, BusEvent, BusState, Filter, Transport, TransportError, TransportStats,
};
use protocol::{CanFrame, CanId};
use socketcan::{EmbeddedFrame, ExtendedId, Frame, Socket as _, SocketOptions, StandardId};
use std::collections::VecDeque;
use std::io;
use std::time::Duration;
use tokio::io::unix::AsyncFd;
use tokio::io::Interest;

/// The raw socket under tokio's reactor, without `socketcan::tokio`'s wrapper:
/// that one waits for readable data only and so never wakes on `EPOLLERR`.
type Socket = AsyncFd<socketcan::CanSocket>;

/// What a receive waits for: a frame, or the socket's error (`ENETDOWN`).
const RECV_READY: Interest = Interest::READABLE.add(Interest::ERROR);

/// `IFF_UP`: administratively up.
const IFF_UP: u32 = 0x1;

/// How hard [`SocketCan::send`] tries when the transmit queue is full.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RetryPolicy {
    /// Attempts in all, the first included.
    pub max_tries: u32,
    /// Wait after the first refusal; doubled after each one.
    pub first_wait: Duration,
    /// Longest single wait.
    pub max_wait: Duration,
}

impl Default for RetryPolicy {
    /// Up to 12 tries over about 100 ms: longer than a 500 kbit/s bus needs
    /// to drain a full queue of a few dozen frames, short against the
    /// stations' 1 s command refresh.
    fn default() -> Self {
        RetryPolicy {
            max_tries: 12,
            first_wait: Duration::from_millis(1),
            max_wait: Duration::from_millis(16),
        }
    }
}

impl RetryPolicy {
    /// Run `attempt` until it succeeds, fails with anything but a full queue,
    /// or the tries run out. Returns the result and how many retries it took.
    pub async fn run(
        &self,
        mut attempt: impl FnMut() -> io::Result<()>,
    ) -> (Result<(), TransportError>, u32) {
        let mut wait = self.first_wait;
        let mut waited = Duration::ZERO;
        for tries in 1..=self.max_tries.max(1) {
            match attempt() {
                Ok(()) => return (Ok(()), tries - 1),
                Err(e) if queue_full(&e) => {
                    if tries == self.max_tries.max(1) {
                        break;
                    }
                    tokio::time::sleep(wait).await;
                    waited += wait;
                    wait = (wait * 2).min(self.max_wait);
                }
                Err(e) if bus_gone(&e) => return (Err(TransportError::Down), tries - 1),
                Err(e) => return (Err(TransportError::Io(e)), tries - 1),
            }
        }
        let tries = self.max_tries.max(1);
        (
            Err(TransportError::QueueFull {
                tries,
                waited_ms: waited.as_millis() as u64,
            }),
            tries - 1,
        )
    }
}

fn queue_full(e: &io::Error) -> bool {
    e.raw_os_error() == Some(libc::ENOBUFS) || e.kind() == io::ErrorKind::WouldBlock
}

fn bus_gone(e: &io::Error) -> bool {
    matches!(
        e.raw_os_error(),
        Some(libc::ENETDOWN) | Some(libc::ENODEV) | Some(libc::ENXIO)
    )
}

/// Whether interface `ifname` is up with carrier, from sysfs (`flags` has
/// IFF_UP and `carrier` is not 0; a CAN controller in bus-off has no
/// carrier). `None` when it does not exist.
pub fn interface_is_up(ifname: &str) -> Option<bool> {
    let dir = format!("/sys/class/net/{ifname}");
    let flags = std::fs::read_to_string(format!("{dir}/flags")).ok()?;
    let flags = u32::from_str_radix(flags.trim().trim_start_matches("0x"), 16).ok()?;
    let carrier = std::fs::read_to_string(format!("{dir}/carrier"));
    let no_carrier = carrier.is_ok_and(|c| c.trim() == "0");
    Some(flags & IFF_UP == IFF_UP && !no_carrier)
}

/// A SocketCAN bus. See the module docs.
pub struct SocketCan {
    ifname: String,
    filters: Vec<Filter>,
    socket: Option<Socket>,
    pending: VecDeque<BusEvent>,
    retry: RetryPolicy,
    poll_down: Duration,
    /// When `recv` next looks at the downed interface. Kept here, not in the
    /// future, so that a `recv` cancelled by a busier `select!` branch (the
    /// sim's 20 ms steps) still gets to look.
    next_look: tokio::time::Instant,
    stats: TransportStats,
}

impl std::fmt::Debug for SocketCan {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SocketCan")
            .field("ifname", &self.ifname)
            .field("open", &self.socket.is_some())
            .field("stats", &self.stats)
            .finish()
    }
}

impl SocketCan {
    /// Open `ifname` with kernel filters `filters` (none: every standard-id
    /// data frame). An interface that exists but is down is not an error: the
    /// first event is then [`BusState::Down`] and the socket opens when the
    /// interface comes up. Must be called inside a tokio runtime.
    pub fn open(ifname: &str, filters: &[Filter]) -> Result<Self, TransportError> {
        let up = interface_is_up(ifname).ok_or_else(|| TransportError::NoInterface {
            interface: ifname.into(),
            source: io::Error::new(io::ErrorKind::NotFound, "not in /sys/class/net"),
        })?;
        let filters = if filters.is_empty() {
            vec![Filter::ALL]
        } else {
            filters.to_vec()
        };
        let mut bus = SocketCan {
            ifname: ifname.into(),
            filters,
            socket: None,
            pending: VecDeque::new(),
            retry: RetryPolicy::default(),
            poll_down: Duration::from_millis(100),
            next_look: tokio::time::Instant::now(),
            stats: TransportStats::default(),
        };
        if up {
            bus.socket = Some(bus.open_socket()?);
        } else {
            bus.stats.losses += 1;
            bus.pending.push_back(BusEvent::State(BusState::Down));
        }
        Ok(bus)
    }

    /// Use `retry` for a full transmit queue.
    pub fn with_retry(mut self, retry: RetryPolicy) -> Self {
        self.retry = retry;
        self
    }

    /// The interface name.
    pub fn interface(&self) -> &str {
        &self.ifname
    }

    fn open_socket(&self) -> Result<Socket, TransportError> {
        let sock = socketcan::CanSocket::open(&self.ifname).map_err(|source| {
            TransportError::NoInterface {
                interface: self.ifname.clone(),
                source,
            }
        })?;
        sock.set_nonblocking(true)?;
        // Standard-id data frames only: the EFF and RTR flags must be clear.
        let flags = libc::CAN_EFF_FLAG | libc::CAN_RTR_FLAG;
        let kernel: Vec<socketcan::CanFilter> = self
            .filters
            .iter()
            .map(|f| socketcan::CanFilter::new(u32::from(f.id), u32::from(f.mask) | flags))
            .collect();
        sock.set_filters(&kernel)?;
        sock.set_error_filter_accept_all()?;
        sock.set_recv_timestamp(true)?;
        // SAFETY: `register` needs the fd valid and the same for the
        // `AsyncFd`'s life. `socketcan::CanSocket` owns its fd (a `socket2::Socket`,
        // closed only on drop) and `as_raw_fd` returns that one; the socket
        // moves into the `AsyncFd` and nothing else holds or closes it.
        Ok(unsafe { AsyncFd::register(sock) }.map_err(io::Error::from)?)
    }

    fn go_down(&mut self, why: &io::Error) {
        if self.socket.take().is_some() {
            self.next_look = tokio::time::Instant::now() + self.poll_down;
            tracing::warn!(interface = %self.ifname, error = %why, "CAN interface lost");
            self.stats.losses += 1;
            self.pending.push_back(BusEvent::State(BusState::Down));
        }
    }

    fn handle_socket_frame(
        &mut self,
        f: socketcan::CanFrame,
        at: std::time::SystemTime,
    ) -> Option<BusEvent> {
        match f {
            socketcan::CanFrame::Error(e) => {
                self.stats.error_frames += 1;
                let states = decode_error_frame(e.error_bits(), e.data());
                tracing::debug!(interface = %self.ifname, bits = e.error_bits(), ?states, "error frame");
                for s in states {
                    if s.is_lost() {
                        self.stats.losses += 1;
                    }
                    self.pending.push_back(BusEvent::State(s));
                }
                None
            }
            other => {
                let frame = from_socketcan(&other)?;
                self.stats.rx_frames += 1;
                Some(BusEvent::Frame(frame, Some(at)))
            }
        }
    }
}

fn from_socketcan(f: &socketcan::CanFrame) -> Option<CanFrame> {
    let id = if f.is_extended() {
        CanId::Extended(f.raw_id())
    } else {
        // An SFF id fits 11 bits: the mask in raw_id guarantees it.
        CanId::Standard(f.raw_id() as u16)
    };
    match f {
        socketcan::CanFrame::Remote(_) => CanFrame::remote(id, f.dlc() as u8).ok(),
        _ => CanFrame::new(id, f.data()).ok(),
    }
}

fn to_socketcan(f: &CanFrame) -> Option<socketcan::CanFrame> {
    let id: socketcan::Id = match f.id() {
        CanId::Standard(raw) => StandardId::new(raw)?.into(),
        CanId::Extended(raw) => ExtendedId::new(raw)?.into(),
    };
    if f.is_remote() {
        socketcan::CanFrame::new_remote(id, f.len())
    } else {
        socketcan::CanFrame::new(id, f.data())
    }
}

impl Transport for SocketCan {
    async fn recv(&mut self) -> Result<BusEvent, TransportError> {
        loop {
            if let Some(ev) = self.pending.pop_front() {
                return Ok(ev);
            }
            match &self.socket {
                None => {
                    tokio::time::sleep_until(self.next_look).await;
                    self.next_look = tokio::time::Instant::now() + self.poll_down;
                    if interface_is_up(&self.ifname) == Some(true) {
                        match self.open_socket() {
                            Ok(s) => {
                                tracing::info!(interface = %self.ifname, "CAN interface back");
                                self.socket = Some(s);
                                return Ok(BusEvent::State(BusState::Up));
                            }
                            Err(e) => tracing::debug!(error = %e, "reopen failed; retrying"),
                        }
                    }
                }
                Some(sock) => match sock
                    .async_io(RECV_READY, |s| s.read_frame_with_timestamp())
                    .await
                {
                    Ok((f, at)) => {
                        if let Some(ev) = self.handle_socket_frame(f, at) {
                            return Ok(ev);
                        }
                    }
                    Err(e) if bus_gone(&e) => self.go_down(&e),
                    Err(e) => return Err(TransportError::Io(e)),
                },
            }
        }
    }

    async fn send(&mut self, frame: &CanFrame) -> Result<(), TransportError> {
        let Some(sock) = &self.socket else {
            self.stats.tx_failed += 1;
            return Err(TransportError::Down);
        };
        let Some(raw) = to_socketcan(frame) else {
            // Our CanFrame guarantees a valid id and length; unreachable in
            // practice, but a refusal is better than a panic.
            self.stats.tx_failed += 1;
            return Err(TransportError::Io(io::Error::new(
                io::ErrorKind::InvalidInput,
                "frame not representable",
            )));
        };
        let (result, retries) = self.retry.run(|| sock.get_ref().write_frame(&raw)).await;
        if retries > 0 {
            self.stats.tx_retried += 1;
        }
        match result {
            Ok(()) => {
                self.stats.tx_frames += 1;
                Ok(())
            }
            Err(TransportError::Down) => {
                self.stats.tx_failed += 1;
                self.go_down(&io::Error::from_raw_os_error(libc::ENETDOWN));
                Err(TransportError::Down)
            }
            Err(e) => {
                self.stats.tx_failed += 1;
                tracing::warn!(interface = %self.ifname, error = %e, "frame not sent");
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

    fn enobufs() -> io::Error {
        io::Error::from_raw_os_error(libc::ENOBUFS)
    }

    #[tokio::test(start_paused = true)]
    async fn a_full_queue_is_retried_until_it_drains() {
        let mut refusals = 3;
        let (r, retries) = RetryPolicy::default()
            .run(|| {
                if refusals > 0 {
                    refusals -= 1;
                    Err(enobufs())
                } else {
                    Ok(())
                }
            })
            .await;
        assert!(r.is_ok());
        assert_eq!(retries, 3);
    }

    #[tokio::test(start_paused = true)]
    async fn a_queue_that_stays_full_is_reported_not_dropped() {
        let mut tries = 0;
        let t0 = tokio::time::Instant::now();
        let (r, _) = RetryPolicy::default()
            .run(|| {
                tries += 1;
                Err(enobufs())
            })
            .await;
        assert_eq!(tries, 12);
        match r {
            Err(TransportError::QueueFull { tries, waited_ms }) => {
                assert_eq!(tries, 12);
                assert!((50..=200).contains(&waited_ms), "{waited_ms}");
            }
            other => panic!("{other:?}"),
        }
        assert!(t0.elapsed() < Duration::from_millis(200));
    }

    #[tokio::test(start_paused = true)]
    async fn a_downed_interface_is_not_retried() {
        let mut tries = 0;
        let (r, _) = RetryPolicy::default()
            .run(|| {
                tries += 1;
                Err(io::Error::from_raw_os_error(libc::ENETDOWN))
            })
            .await;
        assert!(matches!(r, Err(TransportError::Down)));
        assert_eq!(tries, 1);
    }

    #[test]
    fn frames_convert_both_ways() {
        for f in [
            CanFrame::new(CanId::Standard(0x18A), &[1, 2, 3]).unwrap(),
            CanFrame::new(CanId::Extended(0x1234_5678), &[9; 8]).unwrap(),
            CanFrame::remote(CanId::Standard(0x70A), 1).unwrap(),
        ] {
            let s = to_socketcan(&f).unwrap();
            assert_eq!(from_socketcan(&s), Some(f));
        }
    }

    #[test]
    fn loopback_reads_as_up_and_a_missing_interface_as_none() {
        assert_eq!(interface_is_up("lo"), Some(true));
        assert_eq!(interface_is_up("rheo-no-such0"), None);
    }

    #[test]
    fn a_missing_interface_is_a_clear_error() {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        let _g = rt.enter();
        let e = SocketCan::open("rheo-no-such0", &[]).unwrap_err();
        assert!(
            e.to_string().contains("no CAN interface rheo-no-such0"),
            "{e}"
        );
    }
}
