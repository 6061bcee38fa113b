//! The WITS0 serial writer: blocks (built by [`rheo_core::export::wits`],
//! pure, re-exported here) out on the rig's serial port. This module owns the
//! port and nothing else: the block format, the items and the `[wits]`
//! table live in the core, where the fuzz targets reach them without tokio.

pub use rheo_core::export::wits::*;
use std::time::Duration;
use tokio::io::AsyncWriteExt;

/// How many blocks may wait for a slow or absent port; older ones are
/// dropped (and counted) beyond this — the store has every measurement.
pub const QUEUE: usize = 64;

/// Start the writer task on the current runtime: blocks sent on the returned
/// channel go out on `cfg.port` at `cfg.baud`, 8N1. A port that cannot be
/// opened or fails is logged and retried every 5 s; the station never waits
/// for it.
pub fn spawn_writer(cfg: &WitsConfig) -> tokio::sync::mpsc::Sender<String> {
    let (tx, mut rx) = tokio::sync::mpsc::channel::<String>(QUEUE);
    let (port, baud) = (cfg.port.clone(), cfg.baud);
    tokio::spawn(async move {
        let mut stream: Option<tokio_serial::SerialStream> = None;
        while let Some(block) = rx.recv().await {
            if stream.is_none() {
                match tokio_serial::SerialStream::open(&tokio_serial::new(&port, baud)) {
                    Ok(s) => {
                        tracing::info!(port = %port, baud, "WITS0 port open");
                        stream = Some(s);
                    }
                    Err(e) => {
                        tracing::error!(port = %port, error = %e, "WITS0 port; block not sent");
                        tokio::time::sleep(Duration::from_secs(5)).await;
                        continue;
                    }
                }
            }
            if let Some(s) = &mut stream {
                let r = async {
                    s.write_all(block.as_bytes()).await?;
                    s.flush().await
                };
                if let Err(e) = tokio::time::timeout(Duration::from_secs(10), r)
                    .await
                    .unwrap_or_else(|_| Err(std::io::Error::other("write timed out")))
                {
                    tracing::error!(port = %port, error = %e, "WITS0 write; port reopened on the next block");
                    stream = None;
                }
            }
        }
    });
    tx
}
