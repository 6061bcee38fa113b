//! The `rheod` binary as a user runs it.

use std::process::Command;

fn rheod(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_rheod"))
        .args(args)
        .output()
        .expect("rheod runs")
}

#[test]
fn demo_prints_one_json_line_per_cycle_with_truth() {
    let out = rheod(&["demo", "--scene", "oil", "--cycles", "2", "--speed", "0"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).unwrap();
    let lines: Vec<serde_json::Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 2);
    for (k, v) in lines.iter().enumerate() {
        assert_eq!(v["record"], "cycle");
        assert_eq!(v["cycle"], k as u64 + 1);
        assert_eq!(v["station"], "marsh-1");
        for field in [
            "viscosity_pa_s",
            "viscosity_std_pa_s",
            "density_kg_m3",
            "density_std_kg_m3",
            "flow_behaviour_n",
            "consistency_k_pa_sn",
        ] {
            assert!(v[field].as_f64().is_some(), "{field} in {v}");
            assert!(
                v["truth"][field].as_f64().is_some()
                    || field.ends_with("_std_pa_s")
                    || field.ends_with("_std_kg_m3"),
                "truth.{field}"
            );
        }
        assert!(v["flags"].is_array());
        let err = v["viscosity_pa_s"].as_f64().unwrap()
            / v["truth"]["viscosity_pa_s"].as_f64().unwrap()
            - 1.0;
        assert!(err.abs() < 0.01);
    }
}

#[test]
fn demo_runs_several_staggered_stations() {
    let out = rheod(&[
        "demo",
        "--scene",
        "water",
        "--cycles",
        "1",
        "--stations",
        "2",
        "--stagger",
        "20",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(text.contains("\"marsh-1\"") && text.contains("\"marsh-2\""));
}

#[test]
fn demo_keeps_two_stations_in_one_rhythm_and_refuses_a_bad_period() {
    let out = rheod(&[
        "demo",
        "--scene",
        "oil",
        "--cycles",
        "3",
        "--stations",
        "2",
        "--period",
        "150",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).unwrap();
    let mut fills = 0;
    for line in text.lines() {
        let v: serde_json::Value = serde_json::from_str(line).unwrap();
        if v["record"] != "cycle" {
            continue;
        }
        // marsh-2 starts 75 s after marsh-1; each fills in a slot of 150 s,
        // open for a quarter of it.
        let delay_s = if v["station"] == "marsh-2" { 75.0 } else { 0.0 };
        let fill_s = v["fill_started_s"].as_f64().unwrap();
        let into_slot_s = (fill_s - delay_s).rem_euclid(150.0);
        assert!(into_slot_s <= 37.5 + 0.5, "{line}");
        fills += 1;
    }
    assert_eq!(fills, 6, "{text}");
    for bad in ["0", "-5", "nan", "1e9"] {
        let out = rheod(&["demo", "--scene", "oil", "--period", bad]);
        assert!(!out.status.success(), "--period {bad}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("--period"), "--period {bad}: {err}");
    }
}

#[test]
fn demo_reports_a_fault_scene_and_exits_nonzero() {
    let dir = std::env::temp_dir().join(format!("rheod-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("stuck.toml");
    std::fs::write(
        &path,
        "name = \"stuck\"\n[fluid]\nmodel = \"newtonian\"\nviscosity_pa_s = 0.02\ndensity_kg_m3 = 870.0\n\
         [station]\nfill_steps_pa = [10000.0, 20000.0]\n[[faults]]\nkind = \"valve_stuck\"\ncomponent = \"EV21\"\n",
    )
    .unwrap();
    let out = rheod(&["demo", "--scene", path.to_str().unwrap(), "--cycles", "3"]);
    assert_eq!(out.status.code(), Some(2));
    let stdout = String::from_utf8(out.stdout).unwrap();
    assert!(
        stdout.contains("\"interlock\":\"actuator_mismatch\""),
        "{stdout}"
    );
    assert!(String::from_utf8_lossy(&out.stderr).contains("EV21"));
}

#[test]
fn bad_arguments_give_a_clear_error() {
    for (args, needle) in [
        (&["demo"][..], "needs --scene"),
        (&["demo", "--scene", "nope"][..], "built-in scenes"),
        (
            &["demo", "--scene", "oil", "--cycles", "x"][..],
            "not a valid number",
        ),
        (&["demo", "--scene", "oil", "--speed", "-1"][..], "--speed"),
        // clap's wording (issue 16): the unknown subcommand is named.
        (&["frobnicate"][..], "unrecognized subcommand 'frobnicate'"),
        (&["demo", "--scene=oil", "--cylces=2"][..], "--cylces"),
        (
            &["demo", "--http", "127.0.0.1:0", "--cycles", "2"][..],
            "--cycles",
        ),
        (
            &[
                "analyze",
                "poiseuille",
                "--diameter",
                "0.004",
                "--length",
                "2",
            ][..],
            // clap's wording (issue 16): the missing option is named.
            "required arguments were not provided:\n  --input <FILE.csv>",
        ),
    ] {
        let out = rheod(args);
        assert_eq!(out.status.code(), Some(2), "{args:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(needle), "{args:?}: {err}");
    }
}

#[test]
fn analyze_poiseuille_reads_csv_and_reports_line_numbers() {
    let dir = std::env::temp_dir().join(format!("rheod-analyze-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    // Newtonian 0.02 Pa·s in a 4 mm × 2 m tube.
    let q = |dp: f64| std::f64::consts::PI * 0.004f64.powi(4) * dp / (128.0 * 0.02 * 2.0);
    let good = dir.join("steps.csv");
    std::fs::write(
        &good,
        format!(
            "flow_m3_s,dp_pa\n{},10000\n{},20000\n{},40000\n",
            q(1e4),
            q(2e4),
            q(4e4)
        ),
    )
    .unwrap();
    let out = rheod(&[
        "analyze",
        "poiseuille",
        "--diameter",
        "0.004",
        "--length",
        "2",
        "--input",
        good.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!((v["viscosity_pa_s"].as_f64().unwrap() - 0.02).abs() < 1e-9);
    assert!((v["flow_behaviour_n"].as_f64().unwrap() - 1.0).abs() < 1e-6);
    assert_eq!(v["steps"].as_array().unwrap().len(), 3);
    let bad = dir.join("bad.csv");
    std::fs::write(&bad, "flow_m3_s,dp_pa\n1e-6,1000\n1e-6,oops\n").unwrap();
    let out = rheod(&[
        "analyze",
        "poiseuille",
        "--diameter",
        "0.004",
        "--length",
        "2",
        "--input",
        bad.to_str().unwrap(),
    ]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("line 3"));
}

#[test]
fn demo_speed_paces_simulated_time_against_the_wall_clock() {
    // One oil cycle is about 80 s of rig time: at 200x it cannot take less
    // than 0.35 s, while --speed 0 finishes it far faster.
    let t0 = std::time::Instant::now();
    let out = rheod(&["demo", "--scene", "oil", "--cycles", "1", "--speed", "200"]);
    assert!(out.status.success());
    assert!(t0.elapsed().as_secs_f64() >= 0.35, "{:?}", t0.elapsed());
}

#[test]
fn model_helical_is_the_newtonian_series_for_n_1() {
    let out = rheod(&[
        "model",
        "helical",
        "--height",
        "0.002",
        "--width",
        "0.004",
        "--n",
        "1",
        "--consistency",
        "0.01",
        "--gradient",
        "1000",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let f = rheo_core::duct::newtonian_flux(0.5);
    let expect = 0.002f64.powi(3) * (1000.0 * 0.002 / 0.01) * f;
    let q = v["flow_m3_s"].as_f64().unwrap();
    assert!((q / expect - 1.0).abs() < 1e-4, "{q} vs {expect}");
    assert!(v["flow_rel_error"].as_f64().unwrap() < 1e-4);
    let bad = rheod(&[
        "model",
        "helical",
        "--height",
        "0.002",
        "--width",
        "0.08",
        "--n",
        "1",
        "--consistency",
        "0.01",
        "--gradient",
        "1000",
    ]);
    assert_eq!(
        bad.status.code(),
        Some(2),
        "aspect ratio 0.025 is outside the verified range"
    );
    assert!(String::from_utf8_lossy(&bad.stderr).contains("alpha"));
}

#[test]
fn model_helical_with_a_yield_stress_uses_the_herschel_bulkley_duct() {
    let args = |g: &str, tau: &str| {
        rheod(&[
            "model",
            "helical",
            "--height",
            "0.002",
            "--width",
            "0.004",
            "--n",
            "0.6",
            "--consistency",
            "0.3",
            "--gradient",
            g,
            "--yield-stress",
            tau,
        ])
    };
    let out = args("20000", "5");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    // Against the sim's independent solver (3e-4 at this Y/Y_c ≈ 0.36).
    let sim = device_sim::duct_hb::flow_m3_s(0.002, 0.004, 20000.0, 5.0, 0.3, 0.6);
    let q = v["flow_m3_s"].as_f64().unwrap();
    assert!((q / sim - 1.0).abs() < 2e-3, "{q} vs {sim}");
    assert_eq!(v["yield_number"].as_f64(), Some(0.125));
    assert_eq!(v["no_flow"], false);
    // τy = 0 is the power law.
    let v0: serde_json::Value = serde_json::from_slice(&args("20000", "0").stdout).unwrap();
    assert!(v0["flow_m3_s"].as_f64().unwrap() > q);
    // Below the critical gradient nothing flows.
    let v: serde_json::Value = serde_json::from_slice(&args("3000", "5").stdout).unwrap();
    assert_eq!(v["no_flow"], true);
    assert_eq!(v["flow_m3_s"].as_f64(), Some(0.0));
    // Just below the critical yield number the solver cannot meet its
    // tolerance: an error, not a number.
    let bad = args("7200", "5");
    assert_eq!(bad.status.code(), Some(2));
    assert!(
        String::from_utf8_lossy(&bad.stderr).contains("yield number"),
        "{}",
        String::from_utf8_lossy(&bad.stderr)
    );
    let neg = args("20000", "-1");
    assert_eq!(neg.status.code(), Some(2));
}

#[test]
fn analyze_helical_fits_points_and_reports_failures() {
    let dir = std::env::temp_dir().join(format!("rheod-helical-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let table = rheo_core::duct::table(0.25).unwrap();
    let h: f64 = 0.002;
    let mut text = String::from("flow_m3_s,dp_pa\n");
    for i in 0..10 {
        let q = 1e-6 * 1.15f64.powi(i);
        let g = (0.5 / h) * (q / (h.powi(3) * table.flux(0.5).unwrap())).powf(0.5);
        text += &format!("{q},{}\n", g * 4.0);
    }
    let good = dir.join("points.csv");
    std::fs::write(&good, &text).unwrap();
    let out = rheod(&[
        "analyze",
        "helical",
        "--height",
        "0.002",
        "--width",
        "0.008",
        "--length",
        "4",
        "--input",
        good.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["model"], "power_law");
    assert!((v["n"].as_f64().unwrap() - 0.5).abs() < 1e-6);
    assert!((v["consistency_m_pa_sn"].as_f64().unwrap() - 0.5).abs() < 1e-5);
    for field in ["n_std", "consistency_m_std", "converged", "flags"] {
        assert!(!v[field].is_null(), "{field}");
    }
    let two = dir.join("two.csv");
    std::fs::write(&two, "flow_m3_s,dp_pa\n1e-6,5000\n2e-6,7000\n").unwrap();
    let out = rheod(&[
        "analyze",
        "helical",
        "--height",
        "0.002",
        "--width",
        "0.008",
        "--length",
        "4",
        "--input",
        two.to_str().unwrap(),
    ]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("at least 3"));
}

#[test]
fn demo_runs_the_helical_station() {
    let out = rheod(&["demo", "--scene", "helical-mud", "--cycles", "1"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value =
        serde_json::from_slice(out.stdout.split(|b| *b == b'\n').next().unwrap()).unwrap();
    assert_eq!(v["record"], "interval");
    assert!(
        (v["flow_behaviour_n"].as_f64().unwrap()
            - v["truth"]["flow_behaviour_n"].as_f64().unwrap())
        .abs()
            < 0.02
    );
}

/// `rheod demo --scene helical-hb-mud` as fast as it runs: the yield-stress
/// table is built before the rig starts, so the first interval already tests
/// the yield stress and the second sweeps the yield plan. (Built in the
/// background, the table came after every interval of a short demo.)
#[test]
fn an_unpaced_helical_demo_tests_the_yield_stress_from_the_first_interval() {
    let out = rheod(&["demo", "--scene", "helical-hb-mud", "--cycles", "2"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).unwrap();
    let intervals: Vec<serde_json::Value> = text
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|v| v["record"] == "interval")
        .collect();
    assert_eq!(intervals.len(), 2, "{text}");
    for v in &intervals {
        assert_eq!(v["model"], "herschel_bulkley", "{v}");
        assert!(
            !v["flags"]
                .as_array()
                .unwrap()
                .iter()
                .any(|f| f == "yield_stress_not_tested"),
            "{v}"
        );
        // Within 3 σ of the truth (the first interval's σ is wide).
        let tau = v["yield_stress_pa"].as_f64().unwrap();
        let u = v["yield_stress_std_pa"].as_f64().unwrap();
        assert!((tau - 5.0).abs() <= 3.0 * u, "τy {tau} ± {u}");
    }
    assert_eq!(intervals[0]["sweep_plan"], "default");
    assert_eq!(intervals[1]["sweep_plan"], "yield_stress");
    // The yield plan's interval within the 5 % target.
    let tau = intervals[1]["yield_stress_pa"].as_f64().unwrap();
    assert!((tau / 5.0 - 1.0).abs() < 0.05, "τy {tau}");
}

/// A scratch directory of this test process.
fn scratch(tag: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("rheod-cli-{tag}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

#[test]
fn check_config_rejects_a_duration_that_would_panic_the_daemon_naming_the_key() {
    let dir = scratch("huge");
    let path = dir.join("huge.toml");
    std::fs::write(
        &path,
        format!(
            "interface = \"vcan0\"\ndata_dir = {:?}\n[[marsh]]\nname = \"m\"\nslot = 0\nfill_timeout_s = 1e30\n",
            dir.display().to_string()
        ),
    )
    .unwrap();
    let out = rheod(&["check-config", path.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("marsh[0].fill_timeout_s"), "{err}");
    assert!(err.contains("86400"), "the bound is stated: {err}");
    // `rheod run` refuses it with the same message, before any bus.
    let out = rheod(&["run", "--config", path.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("marsh[0].fill_timeout_s"), "{err}");
}

#[test]
fn demo_with_a_tiny_speed_is_a_clear_error_not_a_panic() {
    for speed in ["1e-300", "1e300", "NaN"] {
        let out = rheod(&["demo", "--scene", "oil", "--cycles", "1", "--speed", speed]);
        assert_eq!(out.status.code(), Some(2), "--speed {speed}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("--speed must be"), "{speed}: {err}");
        assert!(!err.contains("panicked"), "{speed}: {err}");
    }
}

#[test]
fn check_config_rejects_bad_names_data_dirs_and_token_files() {
    let dir = scratch("content");
    let short = dir.join("short-token");
    std::fs::write(&short, "abc\n").unwrap();
    let missing = dir.join("no-token-here");
    for (body, key, needle) in [
        (
            "data_dir = \"/tmp\"\n[[marsh]]\nname = \"\"\n".to_string(),
            "marsh[0].name",
            "must not be empty",
        ),
        (
            "data_dir = \"/tmp\"\n[[marsh]]\nname = \"a\\nb\"\n".to_string(),
            "marsh[0].name",
            "'\\n'",
        ),
        (
            "data_dir = \"/tmp\"\n[[helical]]\nname = \"a/b\"\n".to_string(),
            "helical[0].name",
            "'/'",
        ),
        (
            "data_dir = \"/proc\"\n[[marsh]]\nname = \"m\"\n".to_string(),
            "data_dir",
            "/proc is not a writable directory",
        ),
        (
            "data_dir = \"\"\n[[marsh]]\nname = \"m\"\n".to_string(),
            "data_dir",
            "must not be empty",
        ),
        (
            format!(
                "data_dir = \"/tmp\"\n[http]\ntoken_file = {:?}\n[[marsh]]\nname = \"m\"\n",
                short.display().to_string()
            ),
            "http.token_file",
            "at least 16 characters",
        ),
        (
            format!(
                "data_dir = \"/tmp\"\n[http]\ntoken_file = {:?}\n[[marsh]]\nname = \"m\"\n",
                missing.display().to_string()
            ),
            "http.token_file",
            "No such file",
        ),
    ] {
        let path = dir.join("c.toml");
        std::fs::write(&path, format!("interface = \"vcan0\"\n{body}")).unwrap();
        let out = rheod(&["check-config", path.to_str().unwrap()]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{body}: {err}");
        assert!(
            err.contains(&format!("{}: {key}: ", path.display())) && err.contains(needle),
            "{body}: wanted {key} … {needle}: {err}"
        );
    }
}

#[test]
fn an_empty_config_names_the_missing_key_and_the_file() {
    let dir = scratch("empty");
    for (text, what) in [("", "empty"), ("# nothing\n", "missing field")] {
        let path = dir.join("empty.toml");
        std::fs::write(&path, text).unwrap();
        let out = rheod(&["check-config", path.to_str().unwrap()]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{err}");
        assert!(
            err.contains(&format!("{}: interface: ", path.display())) && err.contains(what),
            "{err}"
        );
        assert!(!err.contains("line 0"), "{err}");
    }
}

#[test]
fn a_scene_file_that_exists_but_cannot_be_read_says_why() {
    // A directory: unreadable as a file even for root (who reads a mode-000 file).
    let dir = scratch("scene");
    let out = rheod(&["demo", "--scene", dir.to_str().unwrap(), "--cycles", "1"]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains(dir.to_str().unwrap()), "{err}");
    assert!(!err.contains("no such file"), "{err}");
    assert!(
        err.contains(&std::io::Error::from_raw_os_error(21).to_string()),
        "{err}"
    );
}

#[test]
fn decode_reports_a_cut_line_by_number_and_decodes_the_rest() {
    let log = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../tests/data/oil-cycle.log"
    ))
    .unwrap();
    let lines: Vec<&str> = log.lines().take(60).collect();
    let whole = scratch("decode").join("whole.log");
    std::fs::write(&whole, lines.join("\n") + "\n").unwrap();
    let good = rheod(&["decode", "--input", whole.to_str().unwrap()]);
    assert!(
        good.status.success(),
        "{}",
        String::from_utf8_lossy(&good.stderr)
    );
    let good_out = String::from_utf8(good.stdout).unwrap();
    // Line 29 (an RPDO of slot 0's gauge, decoded whole) cut in the middle.
    let cut_at = 28;
    assert!(lines[cut_at].contains('#'), "{}", lines[cut_at]);
    let mut cut_lines = lines.clone();
    let half = &lines[cut_at][..lines[cut_at].len() / 2];
    cut_lines[cut_at] = half;
    let cut = scratch("decode").join("cut.log");
    std::fs::write(&cut, cut_lines.join("\n") + "\n").unwrap();
    let out = rheod(&["decode", "--input", cut.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(1), "a bad line: exit 1");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains(&format!("{} line 29:", cut.display())),
        "{err}"
    );
    // Every other line's output is there, in order: the good log's output
    // less what line 29 decoded to (if it was of slot 0).
    let one = std::fs::write(
        scratch("decode").join("one.log"),
        lines[cut_at].to_string() + "\n",
    );
    one.unwrap();
    let only = rheod(&[
        "decode",
        "--input",
        scratch("decode").join("one.log").to_str().unwrap(),
    ]);
    let only_out = String::from_utf8(only.stdout).unwrap();
    let expected: Vec<&str> = good_out
        .lines()
        .filter(|l| only_out.lines().next() != Some(*l))
        .collect();
    let got: Vec<&str> = std::str::from_utf8(&out.stdout).unwrap().lines().collect();
    assert!(!got.is_empty());
    assert_eq!(got, expected);
}

#[test]
fn decode_streams_from_stdin() {
    use std::io::Write;
    let mut child = Command::new(env!("CARGO_BIN_EXE_rheod"))
        .args(["decode", "--input", "-"])
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut stdin = child.stdin.take().unwrap();
    stdin
        .write_all(b"(1765497600.000000) vcan0 185#C0C62D000000\n")
        .unwrap();
    stdin.flush().unwrap();
    drop(stdin);
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success());
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["id"], 0x185);
}

#[test]
fn a_scene_with_a_fault_at_1e30_s_is_refused_not_a_panic() {
    let path = scratch("late").join("late.toml");
    std::fs::write(
        &path,
        "name = \"late\"\n[fluid]\nmodel = \"newtonian\"\nviscosity_pa_s = 0.02\ndensity_kg_m3 = 870.0\n\
         [[faults]]\nkind = \"valve_stuck\"\ncomponent = \"EV21\"\nat_s = 1e30\n",
    )
    .unwrap();
    let out = rheod(&["demo", "--scene", path.to_str().unwrap(), "--cycles", "1"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("at_s"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
}

/// Issue 14: `demo --http --scene helical-mud` gave the Marsh station a
/// helical rig, whose simulator then panicked; each station kind now needs
/// a scene of its own kind, said before anything starts.
#[test]
fn demo_http_refuses_a_scene_of_the_other_station_kind() {
    let dir = scratch("scene-kind");
    for (flag, scene, needle) in [
        ("--scene", "helical-mud", "needs a Marsh-funnel scene"),
        ("--helical-scene", "oil", "needs a helical-channel scene"),
    ] {
        let out = rheod(&[
            "demo",
            "--http",
            "127.0.0.1:0",
            "--data-dir",
            dir.to_str().unwrap(),
            flag,
            scene,
        ]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{flag} {scene}: {err}");
        assert!(err.contains(needle), "{flag} {scene}: {err}");
        assert!(!err.contains("panicked"), "{err}");
    }
}

/// `rheod calibrate --scene` writes the station's calibration file and
/// prints it; a following `rheod demo --data-dir` cites it in its records;
/// a bad file is named, and the demo runs on nominal values saying so.
#[test]
fn calibrate_with_a_scene_writes_the_file_and_the_demo_cites_it() {
    let dir = std::env::temp_dir().join(format!("rheod-cli-calibrate-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let d = dir.to_str().unwrap();
    let out = rheod(&[
        "calibrate",
        "--scene",
        "water",
        "--data-dir",
        d,
        "--cycles",
        "2",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let line: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(line["event"], "calibrated");
    let cal = &line["calibration"];
    assert_eq!(cal["station"], "marsh-1");
    assert_eq!(cal["fluid"], "water");
    assert_eq!(cal["cycles"], 2);
    // TT26 reads the water's temperature (the scene's 20 °C).
    assert_eq!(cal["temperature_source"], "measured");
    assert!(
        (cal["temperature_c"].as_f64().unwrap() - 20.0).abs() < 0.5,
        "{cal}"
    );
    let d_eff = cal["d_eff_m"].as_f64().unwrap();
    // The water scene's tube is the nominal 4 mm.
    assert!((d_eff / 0.004 - 1.0).abs() < 2e-3, "{cal}");
    let file = dir.join("calibration").join("marsh-1.json");
    let stored: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&file).unwrap()).unwrap();
    assert_eq!(&stored, cal);

    let demo = rheod(&["demo", "--scene", "water", "--cycles", "1", "--data-dir", d]);
    assert!(
        demo.status.success(),
        "{}",
        String::from_utf8_lossy(&demo.stderr)
    );
    let rec: serde_json::Value = serde_json::from_str(
        String::from_utf8_lossy(&demo.stdout)
            .lines()
            .next()
            .unwrap(),
    )
    .unwrap();
    assert_eq!(rec["calibration"]["source"], "calibrated", "{rec}");
    assert_eq!(rec["calibration"]["at"], cal["at"]);
    assert_eq!(rec["calibration"]["d_eff_m"], cal["d_eff_m"]);

    std::fs::write(&file, "{ not a calibration").unwrap();
    let demo = rheod(&["demo", "--scene", "water", "--cycles", "1", "--data-dir", d]);
    assert!(demo.status.success());
    let err = String::from_utf8_lossy(&demo.stderr);
    assert!(err.contains(file.to_str().unwrap()), "{err}");
    let rec: serde_json::Value = serde_json::from_str(
        String::from_utf8_lossy(&demo.stdout)
            .lines()
            .next()
            .unwrap(),
    )
    .unwrap();
    assert_eq!(rec["calibration"]["source"], "nominal", "{rec}");
    assert!(rec["calibration"]["problem"]
        .as_str()
        .unwrap()
        .contains("marsh-1.json"));

    // Bad arguments: a clear error and a non-zero exit.
    for (args, says) in [
        (vec!["calibrate", "--scene", "water"], "--data-dir"),
        (
            vec![
                "calibrate",
                "--scene",
                "water",
                "--data-dir",
                d,
                "--fluid",
                "honey",
            ],
            "water or oil",
        ),
        (
            vec![
                "calibrate",
                "--scene",
                "water",
                "--data-dir",
                d,
                "--fluid",
                "oil",
            ],
            "oil_viscosity_pa_s",
        ),
        (
            vec![
                "calibrate",
                "--scene",
                "water",
                "--data-dir",
                d,
                "--cycles",
                "0",
            ],
            "cycles",
        ),
        (
            vec!["calibrate", "--scene", "helical-oil", "--data-dir", d],
            "helical",
        ),
        (vec!["calibrate", "--data-dir", d], "--scene or --config"),
    ] {
        let out = rheod(&args);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success() && err.contains(says),
            "{args:?}: {err}"
        );
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Issue 16: `--help` and `--version` on stdout with exit 0, help for each
/// subcommand both ways, `--key=value`, completions and a man page.
#[test]
fn help_version_and_the_generated_completions_and_man_page() {
    let out = rheod(&["--help"]);
    assert_eq!(out.status.code(), Some(0));
    let help = String::from_utf8(out.stdout).unwrap();
    for sub in [
        "run",
        "check-config",
        "demo",
        "decode",
        "calibrate",
        "analyze",
        "model",
        "completions",
        "man",
    ] {
        assert!(help.contains(&format!("  {sub} ")), "{sub} in {help}");
    }
    assert!(out.stderr.is_empty());
    let out = rheod(&["--version"]);
    assert_eq!(out.status.code(), Some(0));
    assert_eq!(
        String::from_utf8(out.stdout).unwrap().trim(),
        format!("rheod {}", env!("CARGO_PKG_VERSION"))
    );
    for args in [&["help", "demo"][..], &["demo", "--help"]] {
        let out = rheod(args);
        assert_eq!(out.status.code(), Some(0), "{args:?}");
        let text = String::from_utf8(out.stdout).unwrap();
        assert!(
            text.contains("--speed <X>") && text.contains("--http <ADDR>"),
            "{text}"
        );
    }
    let out = rheod(&["analyze", "helical", "--help"]);
    assert!(String::from_utf8(out.stdout)
        .unwrap()
        .contains("--second-length <M>"));
    // --key=value and --key value alike.
    let a = rheod(&[
        "model",
        "helical",
        "--height=0.002",
        "--width",
        "0.008",
        "--n=1",
        "--consistency",
        "0.02",
        "--gradient=16000",
    ]);
    let b = rheod(&[
        "model",
        "helical",
        "--height",
        "0.002",
        "--width=0.008",
        "--n",
        "1",
        "--consistency=0.02",
        "--gradient",
        "16000",
    ]);
    assert!(a.status.success(), "{}", String::from_utf8_lossy(&a.stderr));
    assert_eq!(a.stdout, b.stdout);
    for shell in ["bash", "zsh", "fish"] {
        let out = rheod(&["completions", shell]);
        assert_eq!(out.status.code(), Some(0), "{shell}");
        let text = String::from_utf8(out.stdout).unwrap();
        assert!(
            text.contains("check-config") && text.contains("oil-viscosity"),
            "{shell}"
        );
    }
    let out = rheod(&["man"]);
    assert_eq!(out.status.code(), Some(0));
    let page = String::from_utf8(out.stdout).unwrap();
    assert!(
        page.starts_with(".ie") || page.contains(".TH rheod"),
        "{page}"
    );
    assert!(rheod(&["completions", "tcsh"]).status.code() == Some(2));
}

/// `rheod demo ARGS --data-dir DIR`, its JSON lines on a pipe.
fn spawn_demo(args: &[&str], dir: &std::path::Path) -> std::process::Child {
    Command::new(env!("CARGO_BIN_EXE_rheod"))
        .arg("demo")
        .args(args)
        .arg("--data-dir")
        .arg(dir)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap()
}

/// Issue 16: `demo --http --speed X` runs the loop, the simulated rigs and
/// the service at X times real time (tokio's clock, paced): the stations'
/// clock in the records runs ahead of the wall clock by about X, far more
/// than real time could, and the paced clock never looks like a stalled
/// loop. The ratio, not a duration, is checked: the pacer moves the clock
/// by `speed` × the wall time that passed, however busy the machine.
#[test]
fn demo_http_speed_runs_the_service_faster_than_real_time() {
    use std::io::BufRead;
    let dir = scratch("http-speed");
    let mut child = spawn_demo(&["--http=127.0.0.1:0", "--speed=50"], &dir);
    let stdout = child.stdout.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(stdout).lines() {
            let Ok(line) = line else { break };
            if tx.send((std::time::Instant::now(), line)).is_err() {
                break;
            }
        }
    });
    let mut ready_at = None;
    let mut seen = Vec::new();
    let found = loop {
        let Ok((at, line)) = rx.recv_timeout(std::time::Duration::from_secs(120)) else {
            break None;
        };
        let v: serde_json::Value = serde_json::from_str(&line).unwrap();
        if v["event"] == "ready" {
            ready_at = Some(at);
        }
        let t_s = v["t_s"].as_f64().unwrap_or(0.0);
        seen.push(line);
        if let Some(r) = ready_at {
            if v["event"] == "phase" && t_s >= 20.0 {
                break Some((t_s, at.duration_since(r).as_secs_f64()));
            }
        }
    };
    let _ = child.kill();
    let _ = child.wait();
    let (t_s, wall_s) = found.unwrap_or_else(|| panic!("no phase at 20 s: {seen:#?}"));
    assert!(
        t_s / wall_s.max(1e-3) > 5.0,
        "{t_s} s of station time in {wall_s} s"
    );
    assert!(
        !seen.iter().any(|l| l.contains("loop_stalled")),
        "{seen:#?}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// `demo --http --scene S` configures the Marsh station for S's rig, as the
/// demo without --http does: the built-in config is quick-oil's small rig
/// (level 14's high-high at 90 mm), and with it the reference rig's
/// `mud-power-law` (LS17 at 120 mm) filled past high-high in its first
/// fill and faulted, at any speed. Its first cycle must finish without a
/// fault.
#[test]
fn demo_http_with_a_scene_configures_the_station_for_its_rig() {
    use std::io::BufRead;
    let dir = scratch("http-scene");
    let mut child = spawn_demo(
        &["--http=127.0.0.1:0", "--scene=mud-power-law", "--speed=100"],
        &dir,
    );
    let stdout = child.stdout.take().unwrap();
    let mut seen = Vec::new();
    let mut cycle = None;
    for line in std::io::BufReader::new(stdout).lines() {
        let Ok(line) = line else { break };
        let v: serde_json::Value = serde_json::from_str(&line).unwrap();
        seen.push(line);
        if v["station"] == "marsh-1" && (v["event"] == "fault" || v["record"] == "cycle") {
            cycle = Some(v);
            break;
        }
    }
    let _ = child.kill();
    let _ = child.wait();
    let v = cycle.unwrap_or_else(|| panic!("no cycle and no fault: {seen:#?}"));
    assert_eq!(v["record"], "cycle", "{v}");
    assert!(v["viscosity_pa_s"].as_f64().is_some(), "{v}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `analyze profile` end to end: a Bingham fluid's profile across a slot
/// (τy 1.5 Pa, plastic viscosity 0.03 Pa·s, G 1000 Pa/m, 10 mm wide),
/// written with its origin 0.4 mm off the centre and one outlier. The law,
/// τy and the plug width come out with their σ; a bad row is named by its
/// line; a missing file and a bad geometry are clear errors.
#[test]
fn analyze_profile_fits_a_plug_and_names_bad_input() {
    let dir = scratch("analyze-profile");
    let (ty, mu, g, h) = (1.5_f64, 0.03_f64, 1000.0_f64, 0.005_f64);
    let s0 = ty / g;
    // v(s) for the Bingham slot, written out from the momentum balance.
    let v = |s: f64| {
        let s = s.max(s0);
        g / (2.0 * mu) * ((h - s0).powi(2) - (s - s0).powi(2))
    };
    let mut text = String::from("# a profile\nposition_m,velocity_m_s,velocity_std_m_s\n");
    for i in 0..80 {
        let y = -h + (i as f64 + 0.5) * 2.0 * h / 80.0;
        // A deterministic wobble at 0.2 % of the centre velocity.
        let wobble = 0.002 * v(0.0) * ((i * 7919 % 13) as f64 / 6.0 - 1.0);
        let vel = if i == 37 {
            0.2 * v(y.abs())
        } else {
            v(y.abs()) + wobble
        };
        text += &format!("{},{vel},{}\n", y + 4e-4, 0.002 * v(0.0));
    }
    let good = dir.join("profile.csv");
    std::fs::write(&good, &text).unwrap();
    let args = |input: &str| {
        vec![
            "analyze".to_string(),
            "profile".into(),
            "--geometry".into(),
            "slot".into(),
            "--width".into(),
            "0.01".into(),
            "--dp-per-m".into(),
            "1000".into(),
            "--input".into(),
            input.into(),
        ]
    };
    let run = |a: &[String]| rheod(&a.iter().map(String::as_str).collect::<Vec<_>>());
    let out = run(&args(good.to_str().unwrap()));
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(r["model"], "bingham", "{r}");
    assert_eq!(r["geometry"], "slot");
    let (est, sd) = (
        r["yield_stress_pa"].as_f64().unwrap(),
        r["yield_stress_std_pa"].as_f64().unwrap(),
    );
    assert!((est - ty).abs() < 4.0 * sd && sd < 0.1, "τy {est} ± {sd}");
    assert!((r["centre_m"].as_f64().unwrap() - 4e-4).abs() < 1e-5, "{r}");
    assert!(
        (r["plug_width_m"].as_f64().unwrap() - 2.0 * s0).abs() < 2e-4,
        "{r}"
    );
    assert_eq!(r["points"]["outliers"], 1, "{r}");
    assert!(r["eq_3_8"]["velocity_ratio"].as_f64().unwrap() > 1.0);
    for key in [
        "flow_behaviour_n",
        "consistency_k_pa_sn",
        "consistency_k_std_pa_sn",
    ] {
        assert!(r[key].is_number(), "{key}: {r}");
    }

    let bad = dir.join("bad.csv");
    std::fs::write(&bad, "position_m,velocity_m_s\n0.001,0.1\n0.002,fast\n").unwrap();
    let out = run(&args(bad.to_str().unwrap()));
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("bad.csv line 3") && err.contains("velocity_m_s"),
        "{err}"
    );

    let few = dir.join("few.csv");
    std::fs::write(&few, "position_m,velocity_m_s\n0.001,0.1\n0.002,0.09\n").unwrap();
    let out = run(&args(few.to_str().unwrap()));
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("few.csv") && err.contains("at least"), "{err}");

    let mut pipe_with_width = args(good.to_str().unwrap());
    pipe_with_width[3] = "pipe".into();
    let out = run(&pipe_with_width);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--diameter"));

    let out = run(&args(dir.join("missing.csv").to_str().unwrap()));
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("missing.csv"));
}
