//! Whether the CAN bus is there, for both station cores. Pure: the shell
//! reports the bus's loss and return (from the transport's events); this
//! remembers whether the station was cycling, so it can resume once the bus is
//! back, and says which interlock a loss is.

use crate::record::Interlock;

/// The station's view of its bus.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct BusLink {
    lost: bool,
    resume: bool,
}

impl BusLink {
    /// Whether the bus is gone now. While it is, silent instruments and
    /// unconfirmed actuators are not judged: the cause is known.
    pub(crate) fn is_lost(&self) -> bool {
        self.lost
    }

    /// The bus went away (`state`: `down`, `bus_off`). Returns the interlock
    /// to trip on a new loss; `running` is whether the station was cycling
    /// (or about to), so that it resumes when the bus returns.
    pub(crate) fn lose(
        &mut self,
        state: &'static str,
        running: bool,
    ) -> Option<(Interlock, String)> {
        if self.lost {
            return None;
        }
        self.lost = true;
        self.resume = running;
        Some((
            Interlock::BusLost { state },
            format!("CAN bus lost ({state}): the rig's nodes fall back to their safe state"),
        ))
    }

    /// The bus is back. `None` if it was not lost; else whether to resume.
    pub(crate) fn restore(&mut self) -> Option<bool> {
        if !self.lost {
            return None;
        }
        self.lost = false;
        Some(std::mem::take(&mut self.resume))
    }
}
