//! systemd's notify protocol (sd_notify(3)), without libsystemd: datagrams
//! to `$NOTIFY_SOCKET` — `READY=1` once the bus and the store are open,
//! `WATCHDOG=1` at half of `$WATCHDOG_USEC`, `STATUS=` with the stations'
//! phases, `STOPPING=1` on the way out. Outside systemd (no socket) every
//! call does nothing.

use std::os::unix::net::UnixDatagram;
use std::time::{Duration, Instant};

/// The service's line to systemd.
#[derive(Debug)]
pub struct Notifier {
    socket: Option<(UnixDatagram, std::os::unix::net::SocketAddr)>,
    watchdog_every: Option<Duration>,
    last_watchdog: Option<Instant>,
    last_status: String,
}

impl Notifier {
    /// From the environment systemd gives a `Type=notify` service.
    pub fn from_env() -> Notifier {
        let socket = std::env::var_os("NOTIFY_SOCKET").and_then(|p| {
            let p = p.to_string_lossy().into_owned();
            let addr = if let Some(name) = p.strip_prefix('@') {
                use std::os::linux::net::SocketAddrExt;
                std::os::unix::net::SocketAddr::from_abstract_name(name.as_bytes()).ok()?
            } else {
                std::os::unix::net::SocketAddr::from_pathname(&p).ok()?
            };
            let s = UnixDatagram::unbound().ok()?;
            s.set_nonblocking(true).ok()?;
            Some((s, addr))
        });
        // Only for us: WATCHDOG_PID, when set, names the process to ping.
        let for_us = std::env::var("WATCHDOG_PID")
            .ok()
            .and_then(|p| p.parse::<u32>().ok())
            .is_none_or(|pid| pid == std::process::id());
        let watchdog_every = std::env::var("WATCHDOG_USEC")
            .ok()
            .and_then(|u| u.parse::<u64>().ok())
            .filter(|&u| u > 0 && for_us)
            .map(|u| Duration::from_micros(u / 2));
        Notifier {
            socket,
            watchdog_every,
            last_watchdog: None,
            last_status: String::new(),
        }
    }

    /// Whether systemd is listening.
    pub fn active(&self) -> bool {
        self.socket.is_some()
    }

    /// The watchdog period we ping at (half of systemd's), if any.
    pub fn watchdog_every(&self) -> Option<Duration> {
        self.watchdog_every
    }

    fn send(&self, msg: &str) {
        if let Some((s, addr)) = &self.socket {
            if let Err(e) = s.send_to_addr(msg.as_bytes(), addr) {
                tracing::warn!(error = %e, "sd_notify");
            }
        }
    }

    /// `READY=1` and a first status.
    pub fn ready(&mut self, status: &str) {
        self.send(&format!("READY=1\nSTATUS={status}"));
        self.last_status = status.to_string();
    }

    /// From the main loop (every [`crate::run::TICK`]): `WATCHDOG=1` so
    /// that no two pings are further apart than half of systemd's period
    /// (a ping up to 1.5 ticks early rather than one tick late), and `STATUS=`
    /// when it changed.
    pub fn tick(&mut self, now: Instant, status: &str) {
        if let Some(every) = self.watchdog_every {
            // Ticks are a TICK apart give or take scheduling: half a tick
            // of slack so that a tick a hair early still pings.
            let due = every.saturating_sub(crate::run::TICK * 3 / 2);
            if self
                .last_watchdog
                .is_none_or(|t| now.duration_since(t) >= due)
            {
                self.send("WATCHDOG=1");
                self.last_watchdog = Some(now);
            }
        }
        if status != self.last_status {
            self.send(&format!("STATUS={status}"));
            self.last_status = status.to_string();
        }
    }

    /// `STOPPING=1`.
    pub fn stopping(&self) {
        self.send("STOPPING=1\nSTATUS=stopping: stations to their safe state");
    }
}
