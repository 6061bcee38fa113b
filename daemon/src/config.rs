//! The run configuration as rheod reads it: the types, the parse and the
//! pure validator are [`rheo_core::config`]'s (re-exported here); this
//! module adds the two things that look outside the process, reading the
//! file ([`RunConfigExt::load`]) and systemd's `$STATE_DIRECTORY`
//! ([`RunConfigExt::data_dir`]).
//!
//! The loop ([`crate::run`]) and the service ([`crate::service`]) both
//! import this; it imports neither.

pub use rheo_core::config::check::Problem;
pub use rheo_core::config::{HttpConfig, RunConfig, RunConfigError, StoreConfig, WitsConfig};
use std::path::{Path, PathBuf};

/// What rheod adds to [`RunConfig`]: the file and the environment.
pub trait RunConfigExt: Sized {
    /// Read and check `path`: every problem, one per line with its key
    /// path, prefixed by the file's name.
    fn load(path: &Path) -> Result<Self, RunConfigError>;

    /// The data directory: the config's, else `$STATE_DIRECTORY`, else
    /// `/var/lib/rheod`.
    fn data_dir(&self) -> PathBuf;
}

impl RunConfigExt for RunConfig {
    fn load(path: &Path) -> Result<Self, RunConfigError> {
        let p = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| RunConfigError::Read {
            path: p.clone(),
            source,
        })?;
        RunConfig::parse(&text).map_err(|e| match e {
            RunConfigError::Invalid(message) => RunConfigError::Parse { path: p, message },
            other => other,
        })
    }

    fn data_dir(&self) -> PathBuf {
        self.data_dir_or(std::env::var_os("STATE_DIRECTORY").map(Into::into))
    }
}
