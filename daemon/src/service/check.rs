//! `rheod check-config FILE`: the environment half of the validator. The
//! pure half, every problem of the file's text with its key path, is
//! [`rheo_core::config::check`] (re-exported here: [`check`], [`problems`],
//! [`Problem`]); this module adds what only the file system shows: the data
//! directory ([`data_dir_problem`]), the token file, and `[mqtt]`'s password
//! and TLS files ([`environment_problems`]).

use crate::config::{RunConfig, RunConfigExt as _};
pub use rheo_core::config::check::{check, data_dir_path_problem, problems, Problem};
use std::path::Path;

/// Why the data directory `dir` cannot hold the store, looking at the file
/// system: it exists and is not a directory, or a file cannot be created in
/// it (a probe file, removed at once); or it does not exist and its nearest
/// existing ancestor is not a directory (the store creates the rest).
pub fn data_dir_problem(dir: &Path) -> Option<String> {
    if let Some(reason) = data_dir_path_problem(dir) {
        return Some(reason);
    }
    match std::fs::metadata(dir) {
        Ok(m) if !m.is_dir() => Some(format!("{} is not a directory", dir.display())),
        Ok(_) => {
            let probe = dir.join(format!(".rheod-check-{}", std::process::id()));
            match std::fs::OpenOptions::new()
                .write(true)
                .create_new(true)
                .open(&probe)
            {
                Ok(_) => {
                    let _ = std::fs::remove_file(&probe);
                    None
                }
                Err(e) => Some(format!(
                    "{} is not a writable directory: {e}",
                    dir.display()
                )),
            }
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            let ancestor = dir.ancestors().skip(1).find(|a| a.exists())?;
            (!ancestor.is_dir()).then(|| {
                format!(
                    "{} cannot be created: {} is not a directory",
                    dir.display(),
                    ancestor.display()
                )
            })
        }
        Err(e) => Some(format!("{}: {e}", dir.display())),
    }
}

/// The problems of a config that only the file system shows: the data
/// directory ([`data_dir_problem`]) and the token file (it must be readable
/// and its first line a token of at least 16 characters, as the service
/// reads it: [`super::load_token`]).
pub fn environment_problems(cfg: &RunConfig) -> Vec<Problem> {
    let mut out = Vec::new();
    if let Some(reason) = data_dir_problem(&cfg.data_dir()) {
        out.push(Problem {
            key: "data_dir".into(),
            reason,
        });
    }
    if cfg.http.token_file.is_some() {
        if let Err(e) = super::load_token(&cfg.http) {
            out.push(Problem {
                key: "http.token_file".into(),
                reason: e.strip_prefix("http.token_file ").unwrap_or(&e).to_string(),
            });
        }
    }
    if let Some(m) = &cfg.mqtt {
        if let Err(problems) = super::fleet::load_credentials(m) {
            out.extend(
                problems
                    .into_iter()
                    .map(|(key, reason)| Problem { key, reason }),
            );
        }
    }
    out
}
