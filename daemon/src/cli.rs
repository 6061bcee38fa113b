//! `rheod`'s command line: every subcommand and option, defined once with
//! clap's derive, so that the parser, `--help`, the shell completions
//! (`rheod completions SHELL`) and the man page (`rheod man`) are one
//! definition and cannot disagree.
//!
//! What it owns: the names, value syntax and help of the options, and the
//! checks that need nothing but the command line (a number is a number, a
//! fluid is water or oil, which options go together). What it must not do:
//! run anything, read a file or know a station: `bin/rheod.rs` does that
//! with the parsed values; range checks that a config file's values share
//! stay with the config's validator.
//!
//! Usage errors exit 2 with a message naming the option (clap's
//! `Error::exit`); `--help` and `--version` print to stdout and exit 0.

use clap::{Args, Parser, Subcommand};
use std::path::PathBuf;

/// The config `rheod run` and `rheod check-config` read when given none.
pub const DEFAULT_CONFIG: &str = "/etc/rheod/rheod.toml";

/// The on-line measurement station daemon for drilling-fluid rheology:
/// Marsh-funnel and helical-channel stations over CAN, with the record
/// store, HTTP status service and WITS0 output.
#[derive(Debug, Parser)]
#[command(name = "rheod", version, propagate_version = true)]
#[command(after_help = "`rheod help SUBCOMMAND` or `rheod SUBCOMMAND --help` says more.")]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// `rheod`'s subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run the stations of a config on its CAN interfaces.
    ///
    /// Runs until SIGINT or SIGTERM, which put every station in its safe
    /// state. One JSON line per measurement, fault, phase change and bus
    /// state. deploy/rheod-sim.toml runs against device-sim on vcan0.
    Run(RunArgs),
    /// Check a config: every problem with its key path.
    CheckConfig(CheckConfigArgs),
    /// The simulated rig in-process: a station per cycle, or the service.
    ///
    /// Without --http: Marsh-funnel (or helical, by the scene) stations
    /// against the simulated rig on an in-process bus with jumping time; one
    /// JSON line per finished cycle, with the fluid's true values under
    /// `truth`. With --http ADDR: the service (the same loop, store and
    /// endpoints as `rheod run`) against the simulated rig, no CAN needed.
    #[cfg(feature = "sim")]
    Demo(DemoArgs),
    /// Decode a candump log with the DBC's names.
    ///
    /// One JSON line per frame of slot 0 with every signal's physical
    /// value, line by line. A bad line is reported on stderr by its number
    /// and skipped; exit status 0 when every line decoded, 1 when some line
    /// was bad (the others decoded), 2 when LOG cannot be read.
    Decode(DecodeArgs),
    /// Calibrate a Marsh tube on a reference fluid.
    ///
    /// Runs one Marsh station on water (at its measured or configured
    /// temperature) or a certified oil (calibration.oil_viscosity_pa_s or
    /// --oil-viscosity) until N calibration cycles are in (default
    /// calibration.cycles), fits the tube's effective diameter and entrance
    /// coefficient, writes DIR/calibration/NAME.json (DIR: --data-dir, else
    /// the config's data_dir) and prints the result; exit 0, else an error
    /// and 2. --scene runs against the simulated rig in-process (the station
    /// is marsh-1); --config on the station's CAN interface in FILE (not
    /// while `rheod run` drives that station: use POST
    /// /stations/NAME/calibrate there).
    Calibrate(CalibrateArgs),
    /// Re-analyse recorded points offline (CSV in, one JSON line out).
    #[command(subcommand)]
    Analyze(Analyze),
    /// Flow through a geometry for given fluid parameters (a sizing tool).
    #[command(subcommand)]
    Model(Model),
    /// Print a shell completion script to stdout.
    ///
    /// bash: `rheod completions bash > /etc/bash_completion.d/rheod`;
    /// zsh: into a directory of $fpath as `_rheod`; fish:
    /// `~/.config/fish/completions/rheod.fish`.
    Completions(CompletionsArgs),
    /// Print the man page (roff) to stdout: `rheod man | man -l -`.
    Man,
}

/// `rheod run`.
#[derive(Debug, Args)]
pub struct RunArgs {
    /// The config file.
    #[arg(long, value_name = "FILE", default_value = DEFAULT_CONFIG)]
    pub config: PathBuf,
    /// Start the stations' clock at the first frame on the bus, for a
    /// recording replayed with canplayer (cut at the original run's first
    /// frame). A replay's records go to stdout only (not into the store,
    /// HTTP or WITS0).
    #[arg(long)]
    pub replay: bool,
    /// With --replay: how long after the original's clock zero (its ready
    /// line's epoch_unix_s) the first frame was recorded, 0 to 10 s.
    #[arg(long, value_name = "SECONDS", default_value_t = 0.0, value_parser = number::<f64>, allow_negative_numbers = true, requires = "replay")]
    pub replay_lead: f64,
}

/// `rheod check-config`.
#[derive(Debug, Args)]
pub struct CheckConfigArgs {
    /// The config file.
    #[arg(value_name = "FILE", default_value = DEFAULT_CONFIG)]
    pub file: PathBuf,
}

/// `rheod demo`: the options of the cycle demo and of `--http` (the
/// service); those of one only are refused with the other.
#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Serve the status, the records and the page on ADDR (host:port; port
    /// 0 picks one; `off`: no HTTP) and run as `rheod run` does.
    #[arg(long, value_name = "ADDR")]
    pub http: Option<String>,
    /// A built-in scene's name or a scene file (with --http: the Marsh
    /// station's, default quick-oil; without --config, another scene's
    /// station is configured for that scene's rig).
    #[arg(long, value_name = "NAME|FILE")]
    pub scene: Option<String>,
    /// With --http: the helical station's scene (default quick-helical;
    /// without --config, another scene's station is configured for that
    /// scene's channel).
    #[arg(long, value_name = "NAME|FILE", requires = "http")]
    pub helical_scene: Option<String>,
    /// With --http: the config (default: deploy/rheod-sim.toml, built in).
    #[arg(long, value_name = "FILE", requires = "http")]
    pub config: Option<PathBuf>,
    /// Where the stations' calibration files are (`rheod calibrate`); with
    /// --http also the store (default $TMPDIR/rheod-demo).
    #[arg(long, value_name = "DIR")]
    pub data_dir: Option<PathBuf>,
    /// Cycles to report per station.
    #[arg(long, value_name = "N", default_value_t = 3, value_parser = number::<u64>, conflicts_with = "http")]
    pub cycles: u64,
    /// Simulated time per wall time: 1 real time; without --http 0 runs as
    /// fast as possible (default 0; 0.001 to 1e6), with --http 0.001 to 100
    /// (default 1).
    #[arg(long, value_name = "X", value_parser = number::<f64>, allow_negative_numbers = true)]
    pub speed: Option<f64>,
    /// Override the scene's seed.
    #[arg(long, value_name = "S", value_parser = number::<u64>, conflicts_with = "http")]
    pub seed: Option<u64>,
    /// Stations on the bus, 1 to 4.
    #[arg(long, value_name = "N", default_value_t = 1, value_parser = number::<u8>, conflicts_with = "http")]
    pub stations: u8,
    /// Start delay between stations.
    #[arg(long, value_name = "SECONDS", default_value_t = 30.0, value_parser = number::<f64>, allow_negative_numbers = true, conflicts_with = "http")]
    pub stagger: f64,
    /// Keep the Marsh stations in one rhythm: each starts a cycle every
    /// this many seconds, station k of N k·SECONDS/N after the start
    /// (instead of --stagger); a cycle that overruns waits for its next slot.
    #[arg(long, value_name = "SECONDS", value_parser = number::<f64>, allow_negative_numbers = true, conflicts_with = "http")]
    pub period: Option<f64>,
}

/// `rheod decode`.
#[derive(Debug, Args)]
pub struct DecodeArgs {
    /// The candump log (candump -l format); - reads stdin.
    #[arg(long, value_name = "LOG|-")]
    pub input: String,
}

/// `rheod calibrate`: `--scene` (the simulated rig) or `--config` (a
/// station on the CAN bus).
#[derive(Debug, Args)]
pub struct CalibrateArgs {
    /// Calibrate against the simulated rig of this scene (needs --data-dir,
    /// or --config for its data_dir; the binary's feature `sim`).
    #[arg(long, value_name = "NAME|FILE", conflicts_with = "station")]
    pub scene: Option<String>,
    /// Calibrate a station of this config on the station's CAN interface.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// With --config: the Marsh station's name.
    #[arg(long, value_name = "NAME", requires = "config")]
    pub station: Option<String>,
    /// The reference fluid (default: the config's calibration.fluid).
    #[arg(long, value_name = "water|oil", value_parser = reference_fluid)]
    pub fluid: Option<rheo_core::calibration::ReferenceFluid>,
    /// Calibration cycles (default: calibration.cycles).
    #[arg(long, value_name = "N", value_parser = number::<u32>)]
    pub cycles: Option<u32>,
    /// With --scene: override the scene's seed.
    #[arg(long, value_name = "S", value_parser = number::<u64>, requires = "scene")]
    pub seed: Option<u64>,
    /// Where DIR/calibration/NAME.json goes (with --config: default its
    /// data_dir).
    #[arg(long, value_name = "DIR")]
    pub data_dir: Option<PathBuf>,
    /// The certified oil's viscosity, Pa·s (else calibration.oil_viscosity_pa_s).
    #[arg(long, value_name = "PA_S", value_parser = number::<f64>, allow_negative_numbers = true)]
    pub oil_viscosity: Option<f64>,
}

/// `rheod analyze METHOD`.
#[derive(Debug, Subcommand)]
pub enum Analyze {
    /// Re-analyse recorded Marsh steps in a tube.
    ///
    /// CSV columns flow_m3_s,dp_pa[,flow_sem_m3_s,dp_sem_pa] by their header
    /// names, in any order, other columns ignored (the daemon's own quoted
    /// /measurements.csv export reads too).
    Poiseuille(PoiseuilleArgs),
    /// Fit the flow curve to helical-channel points.
    ///
    /// CSV columns flow_m3_s,dp_pa[,dp2_pa], optionally with standard errors
    /// flow_sem_m3_s,dp_sem_pa[,dp2_sem_pa,dp_dp2_cov_pa2].
    Helical(AnalyzeHelicalArgs),
    /// Fit the flow curve to a velocity profile across a slot or a pipe.
    ///
    /// CSV columns position_m,velocity_m_s[,velocity_std_m_s] (positions
    /// from any origin: the centre is found). Under a known driving
    /// gradient (--dp-per-m, or --body-force for a flow driven by gravity)
    /// the whole profile is fitted with the stations' laws and model choice;
    /// points next to the walls (--wall-band) and outliers (--outlier-z) are
    /// left out, a lopsided or undeveloped profile is flagged, and the
    /// report's eq 3.8 estimate (v_max/v_av) is given beside the fit.
    Profile(AnalyzeProfileArgs),
}

/// The channel of `rheod analyze profile`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ProfileGeometry {
    /// Parallel plates (a narrow slot): give --width.
    Slot,
    /// A round pipe, the profile along a diameter: give --diameter.
    Pipe,
}

/// `rheod analyze profile`.
#[derive(Debug, Args)]
#[command(group(clap::ArgGroup::new("size").required(true).args(["width", "diameter"])))]
#[command(group(clap::ArgGroup::new("drive").required(true).args(["dp_per_m", "body_force"])))]
pub struct AnalyzeProfileArgs {
    /// The channel.
    #[arg(long, value_enum)]
    pub geometry: ProfileGeometry,
    /// Slot width wall to wall, m (--geometry slot).
    #[arg(long, value_name = "M", value_parser = number::<f64>, allow_negative_numbers = true)]
    pub width: Option<f64>,
    /// Pipe inner diameter, m (--geometry pipe).
    #[arg(long, value_name = "M", value_parser = number::<f64>, allow_negative_numbers = true)]
    pub diameter: Option<f64>,
    /// Pressure gradient driving the flow, −dp/dx, Pa/m.
    #[arg(long, value_name = "PA_M", value_parser = number::<f64>, allow_negative_numbers = true)]
    pub dp_per_m: Option<f64>,
    /// Body force driving the flow, ρg, N/m³ (Pa/m).
    #[arg(long, value_name = "RHO_G", value_parser = number::<f64>, allow_negative_numbers = true)]
    pub body_force: Option<f64>,
    /// The band next to each wall left out, as a fraction of the half-width.
    #[arg(long, value_name = "FRACTION", default_value_t = rheo_core::profile_fit::WALL_BAND_FRACTION, value_parser = number::<f64>, allow_negative_numbers = true)]
    pub wall_band: f64,
    /// Residual beyond which a point is an outlier, in robust standard deviations.
    #[arg(long, value_name = "Z", default_value_t = rheo_core::profile_fit::OUTLIER_Z, value_parser = number::<f64>, allow_negative_numbers = true)]
    pub outlier_z: f64,
    /// The profile.
    #[arg(long, value_name = "FILE.csv")]
    pub input: PathBuf,
}

/// `rheod analyze poiseuille`.
#[derive(Debug, Args)]
pub struct PoiseuilleArgs {
    /// Tube diameter, m.
    #[arg(long, value_name = "M", value_parser = number::<f64>, allow_negative_numbers = true)]
    pub diameter: f64,
    /// Tube length, m.
    #[arg(long, value_name = "M", value_parser = number::<f64>, allow_negative_numbers = true)]
    pub length: f64,
    /// Fluid density, kg/m³ (for the Reynolds number).
    #[arg(long, value_name = "KG_M3", value_parser = number::<f64>, allow_negative_numbers = true)]
    pub density: Option<f64>,
    /// The step table.
    #[arg(long, value_name = "FILE.csv")]
    pub input: PathBuf,
}

/// `rheod analyze helical`.
#[derive(Debug, Args)]
pub struct AnalyzeHelicalArgs {
    /// Channel height, m.
    #[arg(long, value_name = "M", value_parser = number::<f64>, allow_negative_numbers = true)]
    pub height: f64,
    /// Channel width, m.
    #[arg(long, value_name = "M", value_parser = number::<f64>, allow_negative_numbers = true)]
    pub width: f64,
    /// Channel length to the first pressure tap, m.
    #[arg(long, value_name = "M", value_parser = number::<f64>, allow_negative_numbers = true)]
    pub length: f64,
    /// Length to the second tap, m (points with dp2_pa).
    #[arg(long, value_name = "M", value_parser = number::<f64>, allow_negative_numbers = true)]
    pub second_length: Option<f64>,
    /// Fluid density, kg/m³.
    #[arg(long, value_name = "KG_M3", value_parser = number::<f64>, allow_negative_numbers = true)]
    pub density: Option<f64>,
    /// The points.
    #[arg(long, value_name = "FILE.csv")]
    pub input: PathBuf,
}

/// `rheod model GEOMETRY`.
#[derive(Debug, Subcommand)]
pub enum Model {
    /// Flow of a power-law (or, with --yield-stress, Herschel–Bulkley) fluid
    /// through a rectangular channel.
    Helical(ModelHelicalArgs),
}

/// `rheod model helical`.
#[derive(Debug, Args)]
pub struct ModelHelicalArgs {
    /// Channel height, m.
    #[arg(long, value_name = "M", value_parser = number::<f64>, allow_negative_numbers = true)]
    pub height: f64,
    /// Channel width, m.
    #[arg(long, value_name = "M", value_parser = number::<f64>, allow_negative_numbers = true)]
    pub width: f64,
    /// Flow behaviour index n.
    #[arg(long, value_name = "N", value_parser = number::<f64>, allow_negative_numbers = true)]
    pub n: f64,
    /// Consistency, Pa·sⁿ.
    #[arg(long, value_name = "PA_SN", value_parser = number::<f64>, allow_negative_numbers = true)]
    pub consistency: f64,
    /// Pressure gradient, Pa/m.
    #[arg(long, value_name = "PA_M", value_parser = number::<f64>, allow_negative_numbers = true)]
    pub gradient: f64,
    /// Yield stress, Pa (Herschel–Bulkley).
    #[arg(long, value_name = "PA", value_parser = number::<f64>, allow_negative_numbers = true)]
    pub yield_stress: Option<f64>,
}

/// `rheod completions`.
#[derive(Debug, Args)]
pub struct CompletionsArgs {
    /// The shell.
    #[arg(value_enum)]
    pub shell: clap_complete::Shell,
}

/// A number of type `T`, refused as `"x" is not a valid number` (clap adds
/// the option's name).
fn number<T: std::str::FromStr>(s: &str) -> Result<T, String> {
    s.parse::<T>()
        .map_err(|_| format!("{s:?} is not a valid number"))
}

/// `water` or `oil`.
fn reference_fluid(s: &str) -> Result<rheo_core::calibration::ReferenceFluid, String> {
    rheo_core::calibration::ReferenceFluid::parse(s)
        .ok_or_else(|| format!("must be water or oil, got {s:?}"))
}

/// The command definition (for the completions and the man page).
pub fn command() -> clap::Command {
    <Cli as clap::CommandFactory>::command()
}

/// Write `shell`'s completion script for `rheod` to `out`.
pub fn completions(shell: clap_complete::Shell, out: &mut dyn std::io::Write) {
    clap_complete::generate(shell, &mut command(), "rheod", out);
}

/// Write the man page (roff) to `out`.
pub fn man(out: &mut dyn std::io::Write) -> std::io::Result<()> {
    clap_mangen::Man::new(command()).render(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::error::ErrorKind;

    fn parse(args: &[&str]) -> Result<Cli, clap::Error> {
        Cli::try_parse_from(std::iter::once("rheod").chain(args.iter().copied()))
    }

    #[test]
    fn the_definition_is_consistent() {
        command().debug_assert();
    }

    #[test]
    fn key_equals_value_and_key_space_value_parse_alike() {
        for args in [
            &[
                "analyze",
                "poiseuille",
                "--diameter=0.004",
                "--length",
                "2",
                "--input=a.csv",
            ][..],
            &[
                "analyze",
                "poiseuille",
                "--diameter",
                "0.004",
                "--length=2",
                "--input",
                "a.csv",
            ][..],
        ] {
            let Command::Analyze(Analyze::Poiseuille(a)) = parse(args).unwrap().command else {
                panic!("{args:?}: not analyze poiseuille");
            };
            assert_eq!((a.diameter, a.length), (0.004, 2.0));
            assert_eq!(a.input, PathBuf::from("a.csv"));
        }
    }

    #[test]
    fn analyze_profile_needs_a_size_and_a_drive() {
        let ok = parse(&[
            "analyze",
            "profile",
            "--geometry",
            "pipe",
            "--diameter",
            "0.02",
            "--body-force",
            "9810",
            "--input",
            "p.csv",
        ])
        .unwrap();
        let Command::Analyze(Analyze::Profile(a)) = ok.command else {
            panic!("not analyze profile");
        };
        assert_eq!(a.geometry, ProfileGeometry::Pipe);
        assert_eq!(
            (a.diameter, a.body_force, a.dp_per_m),
            (Some(0.02), Some(9810.0), None)
        );
        assert_eq!(a.wall_band, rheo_core::profile_fit::WALL_BAND_FRACTION);
        let e = parse(&[
            "analyze",
            "profile",
            "--geometry",
            "slot",
            "--dp-per-m",
            "100",
            "--input",
            "p.csv",
        ])
        .unwrap_err();
        assert!(e.to_string().contains("--width"), "{e}");
        let e = parse(&[
            "analyze",
            "profile",
            "--geometry",
            "slot",
            "--width",
            "0.01",
            "--dp-per-m",
            "1",
            "--body-force",
            "2",
            "--input",
            "p.csv",
        ])
        .unwrap_err();
        assert_eq!(e.kind(), ErrorKind::ArgumentConflict, "{e}");
        let e = parse(&[
            "analyze",
            "profile",
            "--geometry",
            "duct",
            "--width",
            "1",
            "--dp-per-m",
            "1",
            "--input",
            "p",
        ])
        .unwrap_err();
        assert!(
            e.to_string().contains("slot") && e.to_string().contains("pipe"),
            "{e}"
        );
    }

    #[test]
    fn a_bad_number_names_the_option() {
        let e = parse(&["calibrate", "--config", "c.toml", "--cycles", "x"]).unwrap_err();
        assert_eq!(e.kind(), ErrorKind::ValueValidation);
        let msg = e.to_string();
        assert!(
            msg.contains("--cycles") && msg.contains("not a valid number"),
            "{msg}"
        );
        let e = parse(&["calibrate", "--config", "c", "--fluid", "honey"]).unwrap_err();
        assert!(e.to_string().contains("water or oil"), "{e}");
    }

    #[test]
    fn run_defaults_and_replay_lead_needs_replay() {
        let Command::Run(r) = parse(&["run"]).unwrap().command else {
            panic!("not run");
        };
        assert_eq!(r.config, PathBuf::from(DEFAULT_CONFIG));
        assert!(!r.replay && r.replay_lead == 0.0);
        let e = parse(&["run", "--replay-lead", "1"]).unwrap_err();
        assert!(e.to_string().contains("--replay"), "{e}");
    }

    #[cfg(feature = "sim")]
    #[test]
    fn demo_options_of_one_mode_are_refused_with_the_other() {
        let e = parse(&["demo", "--http", "127.0.0.1:0", "--cycles", "2"]).unwrap_err();
        assert_eq!(e.kind(), ErrorKind::ArgumentConflict);
        assert!(e.to_string().contains("--cycles"), "{e}");
        let e = parse(&["demo", "--scene", "oil", "--helical-scene", "quick-helical"]).unwrap_err();
        assert!(e.to_string().contains("--http"), "{e}");
        let Command::Demo(d) = parse(&["demo", "--http=127.0.0.1:0", "--speed=20"])
            .unwrap()
            .command
        else {
            panic!("not demo");
        };
        assert_eq!(d.speed, Some(20.0));
    }

    #[test]
    fn help_and_version_are_not_errors_of_usage() {
        for args in [
            &["--help"][..],
            &["help", "calibrate"],
            &["analyze", "helical", "--help"],
        ] {
            let e = parse(args).unwrap_err();
            assert_eq!(e.kind(), ErrorKind::DisplayHelp, "{args:?}");
            assert_eq!(e.exit_code(), 0, "{args:?}");
        }
        let e = parse(&["--version"]).unwrap_err();
        assert_eq!(e.kind(), ErrorKind::DisplayVersion);
        assert_eq!(e.exit_code(), 0);
        assert_eq!(parse(&["frobnicate"]).unwrap_err().exit_code(), 2);
    }

    #[test]
    fn completions_and_the_man_page_name_every_subcommand() {
        let mut bash = Vec::new();
        completions(clap_complete::Shell::Bash, &mut bash);
        let bash = String::from_utf8(bash).unwrap();
        let mut page = Vec::new();
        man(&mut page).unwrap();
        let page = String::from_utf8(page).unwrap();
        for sub in command().get_subcommands() {
            let name = sub.get_name();
            assert!(bash.contains(name), "{name} in the bash completions");
            // roff escapes the hyphen.
            let roff = name.replace('-', "\\-");
            assert!(page.contains(&roff), "{name} in the man page");
        }
        assert!(bash.contains("--replay-lead") && bash.contains("--oil-viscosity"));
    }
}
