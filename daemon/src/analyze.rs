//! `rheod analyze poiseuille`: offline re-analysis of recorded steps.
//!
//! Input CSV with a header naming at least `flow_m3_s` and `dp_pa` (`dp_pa`
//! already zero- and kinetic-energy-uncorrected, i.e. as `p8 − p11`), and
//! optionally `flow_sem_m3_s` and `dp_sem_pa`, the standard errors of each
//! step's means. The fit and model choice are the station's
//! ([`rheo_core::tube_fit`]): with the standard errors, the nested tests and the
//! misfit test use them; without, the residual scatter of the fit stands in
//! for the noise (an uncertainty needs a degree of freedom left), and a
//! scatter over 1 % of the rate is a misfit. A row with `flow_m3_s = 0` is a
//! pressure at which the mud did not flow: a lower bound on its yield stress.

use rheo_core::config::StationConfig;
use rheo_core::record::Flag;
use rheo_core::rheology::{self, FlowCurveSetup, StepMeans, TubeGeometry};
use rheo_core::tube_fit::Model;
use serde::Serialize;

/// Why an analysis could not be made.
#[derive(Debug, thiserror::Error)]
pub enum AnalyzeError {
    /// The input file could not be read.
    #[error("reading {path}: {source}")]
    Io {
        /// Path.
        path: String,
        /// Cause.
        source: std::io::Error,
    },
    /// A line of the CSV is bad.
    #[error("{path} line {line}: {message}")]
    Csv {
        /// Path.
        path: String,
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        message: String,
    },
    /// Geometry or density not positive.
    #[error("{0}")]
    Argument(String),
    /// No usable step.
    #[error("no step with positive flow and pressure drop")]
    NoSteps,
    /// A file with a header and no data row.
    #[error("{path}: no data rows after the header")]
    NoRows {
        /// Path.
        path: String,
    },
    /// A row that did not flow has a higher wall stress than one that did:
    /// no yield stress can explain both.
    #[error("a row with no flow at Δp = {no_flow_dp_pa} Pa is above a flowing row at Δp = {flowing_dp_pa} Pa: no yield stress explains both")]
    NoFlowAboveFlow {
        /// Δp of the row that did not flow.
        no_flow_dp_pa: f64,
        /// Δp of the lowest flowing row.
        flowing_dp_pa: f64,
    },
}

/// One CSV row: its 1-based line number and its values.
pub type Row = (usize, Vec<Option<f64>>);

/// Rows of a numeric CSV (RFC 4180, read by the `csv` crate: quoted fields
/// with commas, doubled quotes and line breaks inside, CRLF or LF, as the
/// daemon's own `/measurements.csv` writes them): the `required` columns
/// must be in the header, the `optional` ones may be, other columns are
/// ignored; each row gives `required.len() + optional.len()` values in that
/// order (`None` for an absent optional column or an empty field of one).
/// Blank lines and `#` comments are skipped; errors name the 1-based line.
pub fn parse_table(
    path: &str,
    text: &str,
    required: &[&str],
    optional: &[&str],
) -> Result<Vec<Row>, AnalyzeError> {
    let csv_err = |line: usize, message: String| AnalyzeError::Csv {
        path: path.to_string(),
        line,
        message,
    };
    // The physical line a record (or an error) starts on: the csv crate's
    // own count does not count line breaks inside quoted fields, and after
    // a CRLF its byte offset is at the LF, so line ends there are skipped.
    // Records come in order: the count goes on from the last one.
    let bytes = text.as_bytes();
    let counted = std::cell::Cell::new((0usize, 1usize));
    let line_at = |p: Option<&csv::Position>| {
        let Some(mut b) = p.and_then(|p| usize::try_from(p.byte()).ok()) else {
            return counted.get().1;
        };
        while matches!(bytes.get(b), Some(b'\r' | b'\n')) {
            b += 1;
        }
        let b = b.min(bytes.len());
        let (from, line) = counted.get();
        if b < from {
            return line;
        }
        let line = line + bytes[from..b].iter().filter(|&&c| c == b'\n').count();
        counted.set((b, line));
        line
    };
    let line_of = |r: &csv::StringRecord| line_at(r.position());
    let mut reader = csv::ReaderBuilder::new()
        .has_headers(false)
        .flexible(true)
        .trim(csv::Trim::All)
        .comment(Some(b'#'))
        .from_reader(text.as_bytes());
    // Whitespace-only lines are blank too (the csv crate skips empty ones).
    let mut records = reader
        .records()
        .filter(|r| !matches!(r, Ok(r) if r.iter().all(str::is_empty)));
    let header = match records.next() {
        Some(Ok(h)) => h,
        Some(Err(e)) => return Err(csv_err(line_at(e.position()), e.to_string())),
        None => {
            return Err(csv_err(
                1,
                format!("empty file; expected a header `{}`", required.join(",")),
            ))
        }
    };
    let hline = line_of(&header);
    let cols: Vec<&str> = header.iter().collect();
    let find = |name: &str| cols.iter().position(|c| *c == name);
    let mut idx = Vec::new();
    for name in required {
        idx.push(Some(find(name).ok_or_else(|| {
            csv_err(
                hline,
                format!(
                    "header {:?} lacks {}",
                    cols.join(","),
                    required.join(" and ")
                ),
            )
        })?));
    }
    idx.extend(optional.iter().map(|n| find(n)));
    let mut rows = Vec::new();
    for record in records {
        let fields = record.map_err(|e| csv_err(line_at(e.position()), e.to_string()))?;
        let line = line_of(&fields);
        if fields.len() != cols.len() {
            return Err(csv_err(
                line,
                format!("{} fields, header has {}", fields.len(), cols.len()),
            ));
        }
        let mut row = Vec::with_capacity(idx.len());
        for (j, k) in idx.iter().enumerate() {
            let Some(k) = *k else {
                row.push(None);
                continue;
            };
            let field = &fields[k];
            if field.is_empty() && j >= required.len() {
                // An optional column's empty field: absent (the export's null).
                row.push(None);
                continue;
            }
            row.push(Some(
                field
                    .parse::<f64>()
                    .ok()
                    .filter(|v| v.is_finite())
                    .ok_or_else(|| {
                        csv_err(
                            line,
                            format!("{field:?} in column {} is not a number", cols[k]),
                        )
                    })?,
            ));
        }
        rows.push((line, row));
    }
    Ok(rows)
}

/// Parse the CSV text of `analyze poiseuille`.
pub fn parse_csv(path: &str, text: &str) -> Result<Vec<StepMeans>, AnalyzeError> {
    let csv_err = |line: usize, message: String| AnalyzeError::Csv {
        path: path.to_string(),
        line,
        message,
    };
    let rows = parse_table(
        path,
        text,
        &["flow_m3_s", "dp_pa"],
        &["flow_sem_m3_s", "dp_sem_pa"],
    )?;
    let mut steps = Vec::new();
    for (line, r) in rows {
        let (flow, dp) = (r[0].unwrap_or(0.0), r[1].unwrap_or(0.0));
        if flow < 0.0 || dp <= 0.0 {
            return Err(csv_err(
                line,
                "dp_pa must be positive and flow_m3_s not negative (0: the mud did not flow)"
                    .into(),
            ));
        }
        let (flow_sem, dp_sem) = (r[2].unwrap_or(0.0), r[3].unwrap_or(0.0));
        if flow_sem < 0.0 || dp_sem < 0.0 {
            return Err(csv_err(line, "standard errors must not be negative".into()));
        }
        steps.push(StepMeans {
            flow_m3_s: flow,
            flow_sem_m3_s: flow_sem,
            dp_pa: dp,
            dp_sem_pa: dp_sem,
        });
    }
    if steps.is_empty() {
        return Err(AnalyzeError::NoSteps);
    }
    Ok(steps)
}

/// Parse the CSV of `analyze helical`: `flow_m3_s,dp_pa[,dp2_pa]` and,
/// optionally, the standard errors `flow_sem_m3_s,dp_sem_pa`, with two
/// channels also `dp2_sem_pa` and, if known, the drops' covariance
/// `dp_dp2_cov_pa2` (0 when absent), as a station record's points carry
/// them. With them the fit weights each point by its errors.
pub fn parse_helical_csv(
    path: &str,
    text: &str,
) -> Result<Vec<rheo_core::helical_fit::Point>, AnalyzeError> {
    let rows = parse_table(
        path,
        text,
        &["flow_m3_s", "dp_pa"],
        &[
            "dp2_pa",
            "flow_sem_m3_s",
            "dp_sem_pa",
            "dp2_sem_pa",
            "dp_dp2_cov_pa2",
        ],
    )?;
    let mut pts = Vec::with_capacity(rows.len());
    for (line, r) in rows {
        let csv_err = |message: String| AnalyzeError::Csv {
            path: path.to_string(),
            line,
            message,
        };
        let sems = match (r[3], r[4]) {
            (None, None) => None,
            (Some(q), Some(p)) => {
                let p2 = match (r[2], r[5]) {
                    (Some(_), Some(p2)) => p2,
                    (Some(_), None) => {
                        return Err(csv_err(
                            "dp2_pa with standard errors needs dp2_sem_pa too".into(),
                        ))
                    }
                    (None, _) => 0.0,
                };
                if q < 0.0 || p < 0.0 || p2 < 0.0 {
                    return Err(csv_err("standard errors must not be negative".into()));
                }
                let cov = r[6].unwrap_or(0.0);
                if cov.abs() > p * p2 {
                    return Err(csv_err(
                        "|dp_dp2_cov_pa2| must not exceed dp_sem_pa · dp2_sem_pa".into(),
                    ));
                }
                Some(rheo_core::helical_fit::PointSems {
                    flow_m3_s: q,
                    dp_pa: p,
                    dp2_pa: p2,
                    dp_dp2_cov_pa2: cov,
                })
            }
            _ => {
                return Err(csv_err(
                    "give both flow_sem_m3_s and dp_sem_pa, or neither".into(),
                ))
            }
        };
        pts.push(rheo_core::helical_fit::Point {
            flow_m3_s: r[0].unwrap_or(0.0),
            dp_pa: r[1].unwrap_or(0.0),
            dp2_pa: r[2],
            sems,
        });
    }
    if pts.is_empty() {
        return Err(AnalyzeError::NoSteps);
    }
    Ok(pts)
}

/// Parse the CSV of `analyze profile`: `position_m,velocity_m_s` and,
/// optionally, `velocity_std_m_s` (for every row or none: an empty field
/// where others have one is refused by the analysis).
pub fn parse_profile_csv(
    path: &str,
    text: &str,
) -> Result<Vec<rheo_core::profile_fit::ProfilePoint>, AnalyzeError> {
    let rows = parse_table(
        path,
        text,
        &["position_m", "velocity_m_s"],
        &["velocity_std_m_s"],
    )?;
    let mut pts = Vec::with_capacity(rows.len());
    for (line, r) in rows {
        if let Some(s) = r[2] {
            if s <= 0.0 {
                return Err(AnalyzeError::Csv {
                    path: path.to_string(),
                    line,
                    message: format!("velocity_std_m_s must be positive, got {s}"),
                });
            }
        }
        pts.push(rheo_core::profile_fit::ProfilePoint {
            position_m: r[0].unwrap_or(0.0),
            velocity_m_s: r[1].unwrap_or(0.0),
            velocity_std_m_s: r[2],
        });
    }
    if pts.is_empty() {
        return Err(AnalyzeError::NoRows {
            path: path.to_string(),
        });
    }
    Ok(pts)
}

/// The output of an offline analysis.
#[derive(Debug, Serialize)]
pub struct Analysis {
    /// The model the points support (`newtonian`, `power_law`, `bingham`,
    /// `herschel_bulkley`); none when they cannot tell `n`.
    pub model: Option<Model>,
    /// Apparent viscosity of the model at `reference_shear_rate_1_s` (or,
    /// with no model, the mean Poiseuille viscosity).
    pub viscosity_pa_s: f64,
    /// Its standard uncertainty (null when it cannot be estimated).
    pub viscosity_std_pa_s: Option<f64>,
    /// The shear rate of `viscosity_pa_s`: 511 s⁻¹ when the points span it,
    /// else where they were measured.
    pub reference_shear_rate_1_s: f64,
    /// Yield stress of the model (0 for models without one).
    pub yield_stress_pa: Option<f64>,
    /// Its standard uncertainty.
    pub yield_stress_std_pa: Option<f64>,
    /// Its 95 % interval.
    pub yield_stress_ci95: Option<(f64, f64)>,
    /// Lower bound on the yield stress from the rows that did not flow.
    pub yield_stress_floor_pa: Option<f64>,
    /// Flow behaviour index n.
    pub flow_behaviour_n: Option<f64>,
    /// Its standard uncertainty.
    pub flow_behaviour_n_std: Option<f64>,
    /// Its 95 % interval.
    pub flow_behaviour_n_ci95: Option<(f64, f64)>,
    /// Consistency K.
    pub consistency_k_pa_sn: Option<f64>,
    /// Its standard uncertainty.
    pub consistency_k_std_pa_sn: Option<f64>,
    /// Its 95 % interval.
    pub consistency_k_ci95: Option<(f64, f64)>,
    /// K' of the flow curve.
    pub consistency_k_prime_pa_sn: Option<f64>,
    /// True wall shear rates the points span under the model.
    pub shear_rate_range_1_s: Option<(f64, f64)>,
    /// Largest Newtonian Re of the points (with the given density).
    pub reynolds_max: Option<f64>,
    /// Metzner–Reed Re of the fastest point.
    pub reynolds_metzner_reed_max: Option<f64>,
    /// Flags.
    pub flags: Vec<Flag>,
    /// Per point: (flow, dp, viscosity, wall stress, apparent rate).
    pub steps: Vec<AnalysisStep>,
}

/// One point of the offline analysis.
#[derive(Debug, Serialize)]
pub struct AnalysisStep {
    /// Flow.
    pub flow_m3_s: f64,
    /// Pressure drop.
    pub dp_pa: f64,
    /// Poiseuille viscosity.
    pub viscosity_pa_s: f64,
    /// Wall shear stress.
    pub wall_shear_stress_pa: f64,
    /// Apparent wall shear rate.
    pub apparent_shear_rate_1_s: f64,
    /// True wall shear rate under the model.
    pub true_shear_rate_1_s: Option<f64>,
}

/// Analyse steps measured on a tube `diameter_m × length_m`. With a density,
/// the kinetic-energy correction (station default `k`) and Reynolds numbers
/// are applied; without one, neither. Rows with zero flow bound the yield
/// stress from below.
pub fn poiseuille(
    rows: &[StepMeans],
    diameter_m: f64,
    length_m: f64,
    density_kg_m3: Option<f64>,
) -> Result<Analysis, AnalyzeError> {
    for (name, v) in [
        ("--diameter", diameter_m),
        ("--length", length_m),
        ("--density", density_kg_m3.unwrap_or(1.0)),
    ] {
        if !(v.is_finite() && v > 0.0) {
            return Err(AnalyzeError::Argument(format!(
                "{name} must be a positive number, got {v}"
            )));
        }
    }
    let cfg = StationConfig::default();
    let tube = TubeGeometry {
        diameter_m,
        length_m,
    };
    let (steps, stopped): (Vec<StepMeans>, Vec<StepMeans>) =
        rows.iter().partition(|s| s.flow_m3_s > 0.0);
    if steps.is_empty() {
        return Err(AnalyzeError::NoSteps);
    }
    let floor_dp = stopped.iter().map(|s| s.dp_pa).fold(0.0, f64::max);
    let lowest_flowing = steps.iter().map(|s| s.dp_pa).fold(f64::INFINITY, f64::min);
    if floor_dp >= lowest_flowing {
        return Err(AnalyzeError::NoFlowAboveFlow {
            no_flow_dp_pa: floor_dp,
            flowing_dp_pa: lowest_flowing,
        });
    }
    let has_sem = steps
        .iter()
        .any(|s| s.flow_sem_m3_s > 0.0 || s.dp_sem_pa > 0.0);
    let setup = FlowCurveSetup {
        tube,
        density_kg_m3: density_kg_m3.unwrap_or(0.0),
        density_std_kg_m3: 0.0,
        entrance_loss_k: 0.0,
        entrance_loss_k_std: 0.0,
        tube_constant_rel_std: 0.0,
        dp_gain_rel_std: 0.0,
        dp_zero_std_pa: 0.0,
        flow_gain_rel_std: 0.0,
        flow_zero_std_m3_s: 0.0,
        reference_shear_rate_1_s: cfg.reference_shear_rate_1_s,
        max_n_std: cfg.max_n_std,
        yield_floor_pa: tube.wall_shear_stress_pa(floor_dp),
        noise_known: has_sem,
    };
    // The station's end loss, `α(n′) + k_entrance` at its default
    // `k_entrance` (whose σ is the station's, not the analysis's: the
    // analysis reports the steps' uncertainties), with a density; none
    // without one.
    let end_loss = match (density_kg_m3, cfg.end_loss()) {
        (None, _) => rheology::EndLoss::Total { k: 0.0, k_std: 0.0 },
        (Some(_), rheology::EndLoss::Developed { k_entrance, .. }) => {
            rheology::EndLoss::Developed {
                k_entrance,
                k_entrance_std: 0.0,
            }
        }
        (Some(_), rheology::EndLoss::Total { k, .. }) => rheology::EndLoss::Total { k, k_std: 0.0 },
    };
    let c = rheology::flow_curve_with_end_loss(&steps, &setup, end_loss)
        .ok_or(AnalyzeError::NoSteps)?;
    let mut flags = Vec::new();
    if steps.len() < 2 {
        flags.push(Flag::TooFewSteps);
    } else if c.n_unresolved {
        flags.push(Flag::NUnresolved);
    }
    let reynolds_max =
        density_kg_m3.map(|_| c.steps.iter().map(|s| s.reynolds).fold(0.0, f64::max));
    let mr = density_kg_m3.and(c.reynolds_metzner_reed_max);
    let re = reynolds_max.unwrap_or(0.0).max(mr.unwrap_or(0.0));
    if rheology::turbulence_suspected(re, c.n_prime_estimate, cfg.laminar_reynolds_max) {
        flags.push(Flag::Turbulent);
    }
    if c.steps
        .iter()
        .zip(&steps)
        .any(|(d, s)| d.kinetic_energy_pa > cfg.kinetic_energy_flag_fraction * s.dp_pa)
    {
        flags.push(Flag::KineticEnergyLarge);
    }
    if c.model_misfit {
        flags.push(Flag::ModelMisfit);
    }
    let finite = |v: Option<f64>| v.filter(|x| x.is_finite());
    let finite2 = |v: Option<(f64, f64)>| v.filter(|(a, b)| a.is_finite() && b.is_finite());
    Ok(Analysis {
        model: c.model,
        viscosity_pa_s: c.viscosity_pa_s,
        viscosity_std_pa_s: finite(Some(c.viscosity_std_pa_s)),
        reference_shear_rate_1_s: c.viscosity_shear_rate_1_s,
        yield_stress_pa: c.yield_stress_pa,
        yield_stress_std_pa: finite(c.yield_stress_std_pa),
        yield_stress_ci95: finite2(c.yield_stress_ci95),
        yield_stress_floor_pa: (floor_dp > 0.0).then(|| tube.wall_shear_stress_pa(floor_dp)),
        flow_behaviour_n: c.flow_behaviour_n,
        flow_behaviour_n_std: finite(c.flow_behaviour_n_std),
        flow_behaviour_n_ci95: finite2(c.flow_behaviour_n_ci95),
        consistency_k_pa_sn: c.consistency_k_pa_sn,
        consistency_k_std_pa_sn: finite(c.consistency_k_std_pa_sn),
        consistency_k_ci95: finite2(c.consistency_k_ci95),
        consistency_k_prime_pa_sn: c.consistency_k_prime_pa_sn,
        shear_rate_range_1_s: c.shear_rate_range_1_s,
        reynolds_max,
        reynolds_metzner_reed_max: mr,
        flags,
        steps: steps
            .iter()
            .zip(&c.steps)
            .map(|(s, d)| AnalysisStep {
                flow_m3_s: s.flow_m3_s,
                dp_pa: s.dp_pa,
                viscosity_pa_s: d.viscosity_pa_s,
                wall_shear_stress_pa: d.wall_shear_stress_pa,
                apparent_shear_rate_1_s: d.apparent_shear_rate_1_s,
                true_shear_rate_1_s: d.true_shear_rate_1_s,
            })
            .collect(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The daemon's export format (`/measurements.csv`: RFC 4180, CRLF,
    /// quoted fields, empty for null) with step columns beside its own:
    /// the quoted commas, quotes and line break stay inside their fields,
    /// the other columns are ignored, an empty optional field is absent,
    /// and a bad row is named by the line it starts on.
    #[test]
    fn reads_quoted_fields_in_the_daemons_export_format() {
        let text = "id,time_utc,station,flags,flow_m3_s,dp_pa,flow_sem_m3_s,dp_sem_pa\r\n\
             7,1970-01-01T00:00:00.500Z,\"marsh,1\",gas_separated step_not_steady,1e-6,10000,1e-9,5\r\n\
             8,1970-01-01T00:00:01.500Z,\"say \"\"hi\"\", 2\",\"a\r\nb\",2e-6,20000,,\r\n\
             9,1970-01-01T00:00:02.500Z,m,,4e-6,40000,2e-9,7\r\n";
        let steps = parse_csv("export.csv", text).unwrap();
        assert_eq!(steps.len(), 3);
        assert_eq!((steps[0].flow_m3_s, steps[0].dp_pa), (1e-6, 10000.0));
        assert_eq!((steps[0].flow_sem_m3_s, steps[0].dp_sem_pa), (1e-9, 5.0));
        assert_eq!((steps[1].flow_m3_s, steps[1].dp_pa), (2e-6, 20000.0));
        assert_eq!((steps[1].flow_sem_m3_s, steps[1].dp_sem_pa), (0.0, 0.0));
        assert_eq!(steps[2].dp_sem_pa, 7.0);
        // Row 9 starts on line 5 (row 8's quoted field holds a line break).
        let bad = text.replace("40000", "4O000");
        let e = parse_csv("export.csv", &bad).unwrap_err().to_string();
        assert!(
            e.contains("export.csv line 5") && e.contains("dp_pa"),
            "{e}"
        );
        let rows = parse_table("t", "a,\"b\"\n\"1,5\",2\n", &["b"], &["a"]).unwrap_err();
        assert!(rows.to_string().contains("\"1,5\" in column a"), "{rows}");
    }

    #[test]
    fn helical_csv_takes_standard_errors_or_none() {
        let pts = parse_helical_csv("h.csv", "flow_m3_s,dp_pa,dp2_pa\n1e-6,1000,500\n").unwrap();
        assert_eq!(pts[0].sems, None);
        let text =
            "flow_m3_s,dp_pa,dp2_pa,flow_sem_m3_s,dp_sem_pa,dp2_sem_pa\n1e-6,1000,500,1e-9,3,2\n";
        let s = parse_helical_csv("h.csv", text).unwrap()[0].sems.unwrap();
        assert_eq!(
            (s.flow_m3_s, s.dp_pa, s.dp2_pa, s.dp_dp2_cov_pa2),
            (1e-9, 3.0, 2.0, 0.0)
        );
        let e = parse_helical_csv("h.csv", "flow_m3_s,dp_pa,dp_sem_pa\n1e-6,1000,3\n").unwrap_err();
        assert!(matches!(e, AnalyzeError::Csv { line: 2, .. }), "{e}");
        assert!(e.to_string().contains("flow_sem_m3_s"), "{e}");
        let e = parse_helical_csv(
            "h.csv",
            "flow_m3_s,dp_pa,flow_sem_m3_s,dp_sem_pa\n1e-6,1000,1e-9,-3\n",
        )
        .unwrap_err();
        assert!(e.to_string().contains("negative"), "{e}");
        let head = "flow_m3_s,dp_pa,dp2_pa,flow_sem_m3_s,dp_sem_pa";
        let e = parse_helical_csv("h.csv", &format!("{head}\n1e-6,1000,500,1e-9,3\n")).unwrap_err();
        assert!(e.to_string().contains("dp2_sem_pa"), "{e}");
        let head = format!("{head},dp2_sem_pa,dp_dp2_cov_pa2");
        let row = |cov: &str| format!("{head}\n1e-6,1000,500,1e-9,3,2,{cov}\n");
        let s = parse_helical_csv("h.csv", &row("-4")).unwrap()[0]
            .sems
            .unwrap();
        assert_eq!(s.dp_dp2_cov_pa2, -4.0);
        let e = parse_helical_csv("h.csv", &row("-7")).unwrap_err();
        assert!(e.to_string().contains("must not exceed"), "{e}");
    }

    #[test]
    fn csv_errors_name_the_line() {
        let e = parse_csv("x.csv", "flow_m3_s,dp_pa\n1e-6,1000\n2e-6,abc\n").unwrap_err();
        assert!(matches!(e, AnalyzeError::Csv { line: 3, .. }), "{e}");
        let e = parse_csv("x.csv", "q,p\n1,2\n").unwrap_err();
        assert!(matches!(e, AnalyzeError::Csv { line: 1, .. }));
        let e = parse_csv("x.csv", "flow_m3_s,dp_pa\n1e-6\n").unwrap_err();
        assert!(matches!(e, AnalyzeError::Csv { line: 2, .. }));
        assert!(matches!(
            parse_csv("x.csv", "flow_m3_s,dp_pa\n"),
            Err(AnalyzeError::NoSteps)
        ));
        assert!(matches!(
            parse_csv("x.csv", "flow_m3_s,dp_pa\n1e-6,0\n"),
            Err(AnalyzeError::Csv { line: 2, .. })
        ));
        assert!(matches!(
            parse_csv("x.csv", "flow_m3_s,dp_pa\n-1,5\n"),
            Err(AnalyzeError::Csv { line: 2, .. })
        ));
    }

    #[test]
    fn power_law_points_give_n_and_k() {
        let tube = TubeGeometry {
            diameter_m: 0.004,
            length_m: 2.0,
        };
        let (k, n) = (0.5, 0.5);
        let r: f64 = 0.002;
        let mut text = String::from("flow_m3_s,dp_pa\n");
        for dp in [15e3, 30e3, 45e3, 60e3] {
            let tw = tube.wall_shear_stress_pa(dp);
            let q = std::f64::consts::PI * n / (3.0 * n + 1.0) * (tw / k).powf(1.0 / n) * r.powi(3);
            text += &format!("{q},{dp}\n");
        }
        let steps = parse_csv("t", &text).unwrap();
        let a = poiseuille(&steps, 0.004, 2.0, None).unwrap();
        assert!((a.flow_behaviour_n.unwrap() - 0.5).abs() < 1e-6);
        assert!((a.consistency_k_pa_sn.unwrap() - 0.5).abs() < 1e-5);
        assert!(a.viscosity_std_pa_s.unwrap() < 1e-6 * a.viscosity_pa_s.max(1.0) + 1e-9);
        assert!(poiseuille(&steps, 0.0, 2.0, None).is_err());
    }
}

/// `analyze poiseuille` is linear in rows: 200 000 rows with standard
/// errors finish well inside a timeout that the quadratic propagation (30 000
/// rows: 49–262 s in a release build, so 200 000: hours) misses by orders of
/// magnitude. Not a timing test: the bound is minutes for seconds of work.
#[cfg(test)]
mod scaling {
    use super::*;

    #[test]
    fn two_hundred_thousand_rows_with_standard_errors_are_analysed() {
        let n = 200_000;
        let mut text = String::from("flow_m3_s,dp_pa,flow_sem_m3_s,dp_sem_pa\n");
        let tube = TubeGeometry {
            diameter_m: 0.004,
            length_m: 2.0,
        };
        for i in 0..n {
            let dp = 10e3 + 30e3 * i as f64 / n as f64;
            // A slight wobble so that the rows are not all on the line.
            let q = tube.poiseuille_flow_m3_s(0.02, dp) * (1.0 + 1e-4 * ((i % 7) as f64 - 3.0));
            text += &format!("{q:e},{dp},{:e},{:e}\n", q * 1e-3, dp * 1e-3);
        }
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let steps = parse_csv("rows.csv", &text).unwrap();
            let _ = tx.send(poiseuille(&steps, 0.004, 2.0, None));
        });
        let a = rx
            .recv_timeout(std::time::Duration::from_secs(600))
            .expect("200 000 rows analysed within 10 minutes (linear: seconds)")
            .unwrap();
        assert_eq!(a.steps.len(), n);
        assert!(
            (a.viscosity_pa_s - 0.02).abs() < 1e-4,
            "{}",
            a.viscosity_pa_s
        );
        assert!(a.viscosity_std_pa_s.is_some_and(|u| u > 0.0 && u < 1e-4));
    }
}
