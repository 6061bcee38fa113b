//! The calibration files of the data directory,
//! `<data_dir>/calibration/<station>.json`: where they are, reading one
//! (every failure a typed error naming the path) and writing one
//! atomically (a temporary file, fsync, rename, fsync of the directory).
//! The values and the fit are `calibration`'s.

use rheo_core::calibration::Calibration;
use std::path::{Path, PathBuf};

/// Why a calibration file cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum CalibrationFileError {
    /// It could not be read (other than not existing).
    #[error("{path}: cannot read the calibration: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The error.
        source: std::io::Error,
    },
    /// It is not a calibration (bad JSON, missing or unknown keys).
    #[error("{path}: not a calibration file: {reason}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// What the parser said.
        reason: String,
    },
    /// It parses but its values cannot be run on.
    #[error("{path}: unusable calibration: {reason}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// It is another station's, or for another tube length.
    #[error("{path}: {reason}")]
    Mismatch {
        /// The file.
        path: PathBuf,
        /// What does not match.
        reason: String,
    },
    /// It could not be written.
    #[error("{path}: cannot write the calibration: {source}")]
    Write {
        /// The file.
        path: PathBuf,
        /// The error.
        source: std::io::Error,
    },
}

/// The calibration file of `station` under `data_dir`.
pub fn path(data_dir: &Path, station: &str) -> PathBuf {
    data_dir.join("calibration").join(format!("{station}.json"))
}

/// Load `station`'s calibration for a tube of length `tube_length_m`:
/// `Ok(None)` when it has none (the station runs on nominal values).
pub fn load(
    data_dir: &Path,
    station: &str,
    tube_length_m: f64,
) -> Result<Option<Calibration>, CalibrationFileError> {
    let path = path(data_dir, station);
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(source) => return Err(CalibrationFileError::Read { path, source }),
    };
    let cal: Calibration =
        serde_json::from_str(&text).map_err(|e| CalibrationFileError::Parse {
            path: path.clone(),
            reason: e.to_string(),
        })?;
    if let Some(reason) = cal.problem() {
        return Err(CalibrationFileError::Invalid { path, reason });
    }
    if cal.station != station {
        return Err(CalibrationFileError::Mismatch {
            reason: format!(
                "the calibration of station {:?}, not {station:?}",
                cal.station
            ),
            path,
        });
    }
    if !cal.length_matches(tube_length_m) {
        return Err(CalibrationFileError::Mismatch {
            reason: format!(
                "fitted for a tube of {} m, the station's is {tube_length_m} m: calibrate again",
                cal.tube_length_m
            ),
            path,
        });
    }
    Ok(Some(cal))
}

/// Write `cal` as its station's file under `data_dir`, atomically.
pub fn store(data_dir: &Path, cal: &Calibration) -> Result<PathBuf, CalibrationFileError> {
    use std::io::Write;
    let path = path(data_dir, &cal.station);
    let err = |source| CalibrationFileError::Write {
        path: path.clone(),
        source,
    };
    let dir = data_dir.join("calibration");
    std::fs::create_dir_all(&dir).map_err(err)?;
    let text =
        serde_json::to_string_pretty(cal).map_err(|e| err(std::io::Error::other(e.to_string())))?;
    let tmp = dir.join(format!(".{}.json.tmp", cal.station));
    let mut f = std::fs::File::create(&tmp).map_err(err)?;
    f.write_all(text.as_bytes()).map_err(err)?;
    f.write_all(b"\n").map_err(err)?;
    f.sync_all().map_err(err)?;
    drop(f);
    std::fs::rename(&tmp, &path).map_err(err)?;
    // The rename is durable once the directory is.
    if let Ok(d) = std::fs::File::open(&dir) {
        let _ = d.sync_all();
    }
    Ok(path)
}

/// Load `cfg`'s calibration from `data_dir` into `station`: the calibrated
/// values when there is a usable file, else the nominal ones, with the
/// error logged naming the file (never a panic). Returns the error, if any.
pub fn load_into(
    station: &mut rheo_core::station::Station,
    data_dir: &Path,
) -> Option<CalibrationFileError> {
    let cfg = station.config();
    match load(data_dir, &cfg.name, cfg.tube_length_m) {
        Ok(Some(cal)) => {
            tracing::info!(station = %cal.station, d_eff_m = cal.d_eff_m, k_entrance = cal.k_entrance, at = %cal.at, "calibration in use");
            station.set_calibration(Some(&cal));
            None
        }
        Ok(None) => {
            tracing::info!(station = %cfg.name, "no calibration file: nominal tube values");
            None
        }
        Err(e) => {
            tracing::error!(error = %e, "calibration not used: the station runs on its nominal tube values");
            station.set_calibration_problem(e.to_string());
            Some(e)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rheo_core::calibration::ReferenceFluid;

    fn cal(station: &str) -> Calibration {
        Calibration {
            station: station.into(),
            at: "2026-12-17T06:00:00Z".into(),
            fluid: ReferenceFluid::Water,
            temperature_c: 20.0,
            temperature_std_c: 0.5,
            temperature_source: "configured".into(),
            reference_viscosity_pa_s: 1.0016e-3,
            tube_length_m: 2.0,
            nominal_diameter_m: 0.004,
            d_eff_m: 0.00402,
            d_eff_std_m: 2e-6,
            k_entrance: 0.35,
            k_entrance_std: 0.05,
            correlation: 0.9,
            cycles: 3,
            steps: 12,
            residuals_pa: vec![1.0; 12],
            chi2_per_dof: Some(1.1),
        }
    }

    #[test]
    fn a_stored_calibration_loads_back_and_bad_files_name_the_path() {
        let dir = std::env::temp_dir().join(format!("rheod-calfile-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        assert!(load(&dir, "marsh-1", 2.0).unwrap().is_none());
        let c = cal("marsh-1");
        let p = store(&dir, &c).unwrap();
        assert_eq!(p, path(&dir, "marsh-1"));
        assert_eq!(load(&dir, "marsh-1", 2.0).unwrap(), Some(c.clone()));
        let e = load(&dir, "marsh-1", 2.5).unwrap_err();
        assert!(matches!(e, CalibrationFileError::Mismatch { .. }), "{e}");
        std::fs::write(&p, "{ not json").unwrap();
        let e = load(&dir, "marsh-1", 2.0).unwrap_err();
        assert!(e.to_string().contains(&p.display().to_string()), "{e}");
        assert!(matches!(e, CalibrationFileError::Parse { .. }));
        let mut bad = c;
        bad.d_eff_m = -1.0;
        std::fs::write(&p, serde_json::to_string(&bad).unwrap()).unwrap();
        assert!(matches!(
            load(&dir, "marsh-1", 2.0),
            Err(CalibrationFileError::Invalid { .. })
        ));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
