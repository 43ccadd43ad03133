//! The `ganpd` binary end to end: flags in, files and exit codes out.

use std::fmt::Write as _;
use std::path::PathBuf;
use std::process::Command;

fn ganpd() -> Command {
    Command::new(env!("CARGO_BIN_EXE_ganpd"))
}

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("ganpd-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

#[test]
fn montecarlo_writes_the_json_contract() {
    let json = tmp("mc.json");
    let out = ganpd()
        .args([
            "montecarlo",
            "--trials",
            "20000",
            "--deployments",
            "20",
            "--seed",
            "5",
            "--json",
        ])
        .arg(&json)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains("(a) drop error as zero-mean noise"),
        "{stdout}"
    );
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(v["trials"], 20000);
    assert_eq!(v["seed"], 5);
    for key in [
        "bias_uncorrected_m",
        "bias_corrected_lm_m",
        "bias_corrected_ls_m",
    ] {
        let b = v[key].as_array().unwrap_or_else(|| panic!("{key} missing"));
        assert_eq!(b.len(), 2);
        assert!(b.iter().all(|x| x.as_f64().unwrap() >= 0.0));
    }
    for key in ["lm_rmse_m", "ls_rmse_m", "lm_over_ls_time"] {
        assert!(v[key].as_f64().unwrap() > 0.0, "{key}");
    }
    // Same seed, same figures.
    let json2 = tmp("mc2.json");
    let out = ganpd()
        .args([
            "montecarlo",
            "--trials",
            "20000",
            "--deployments",
            "20",
            "--seed",
            "5",
            "--json",
        ])
        .arg(&json2)
        .output()
        .unwrap();
    assert!(out.status.success());
    let w: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json2).unwrap()).unwrap();
    assert_eq!(v["bias_uncorrected_m"], w["bias_uncorrected_m"]);
    assert_eq!(v["lm_rmse_m"], w["lm_rmse_m"]);
}

#[test]
fn montecarlo_rejects_bad_flags() {
    let out = ganpd()
        .args(["montecarlo", "--trials", "10", "--deployments", "20"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("trials >= deployments"));
    let out = ganpd().args(["montecarlo", "--sigma=-1"]).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--sigma"));
}

#[test]
fn calibrate_fits_and_reports_errors_by_line() {
    // Samples from bias 0.04 + 0.02 d with a deterministic +-2 cm pattern.
    let mut csv = String::from("true_distance_m,measured_m,anchor\n");
    for (k, d) in [1.0f64, 3.0, 7.0].iter().enumerate() {
        for i in 0..50 {
            let e = if i % 2 == 0 { 0.02 } else { -0.02 };
            let _ = writeln!(
                csv,
                "{d},{:.4},{}",
                d + 0.04 + 0.02 * d + e,
                ["1151", "0CA8"][k % 2]
            );
        }
    }
    let path = tmp("cal.csv");
    std::fs::write(&path, &csv).unwrap();
    let out = ganpd()
        .args(["calibrate", "--samples"])
        .arg(&path)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("anchor 1151"), "{stdout}");
    assert!(
        stdout.contains("[ranging.anchor_calibration.\"0CA8\"]"),
        "{stdout}"
    );
    // Anchor 1151 has samples at 1 m and 7 m: a = 0.04, b = 0.02.
    assert!(stdout.contains("bias = 0.0400 + 0.0200 * d"), "{stdout}");

    let bad = tmp("bad.csv");
    std::fs::write(&bad, "1.0,1.06\n3.0,x\n").unwrap();
    let out = ganpd()
        .args(["calibrate", "--samples"])
        .arg(&bad)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains(&format!("{}:2: column 2", bad.display())),
        "{err}"
    );
}
