//! `ganpd run` refuses bad configuration with exit code 78 and a message naming the key and
//! the layer (file or environment variable) it came from; a corrupt state file stops it with
//! 65 and is kept.

use std::path::{Path, PathBuf};
use std::process::Command;

fn dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("ganpd-runcfg-{}-{tag}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn scenario_path() -> String {
    format!(
        "{}/sitl/scenarios/corridor-60m.toml",
        env!("CARGO_MANIFEST_DIR")
    )
}

/// Run `ganpd run --config <file>` in `d` with extra environment; (exit code, stderr).
fn run(d: &Path, toml: &str, env: &[(&str, &str)]) -> (i32, String) {
    let cfg = d.join("ganpd.toml");
    std::fs::write(&cfg, toml).unwrap();
    let mut c = Command::new(env!("CARGO_BIN_EXE_ganpd"));
    c.args(["run", "--config"]).arg(&cfg).current_dir(d);
    // Only this test's GANPD_* variables.
    for (k, _) in std::env::vars().filter(|(k, _)| k.starts_with("GANPD_")) {
        c.env_remove(k);
    }
    for (k, v) in env {
        c.env(k, v);
    }
    let out = c.output().unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn base(d: &Path) -> String {
    format!(
        "[mission]\nscenario = \"{}\"\n[state]\ndir = \"{}\"\n[log]\ndir = \"{}\"\n",
        scenario_path(),
        d.join("state").display(),
        d.join("log").display()
    )
}

/// A config text, extra environment, and what the error must mention.
type Case = (String, Vec<(&'static str, &'static str)>, Vec<String>);

#[test]
fn each_kind_of_bad_value_is_named_with_exit_78() {
    let d = dir("bad");
    let cfg_name = d.join("ganpd.toml").display().to_string();
    let cases: Vec<Case> = vec![
        // Unknown key in the file.
        (
            format!("{}[mavlink]\nsetpoint_hz = 20\n", base(&d)),
            vec![],
            vec![cfg_name.clone(), "setpoint_hz".into()],
        ),
        // Wrong type.
        (
            format!("{}[mavlink]\nsetpoint_rate_hz = \"fast\"\n", base(&d)),
            vec![],
            vec![cfg_name.clone(), "setpoint_rate_hz".into()],
        ),
        // Out of range.
        (
            format!("{}[mavlink]\nsetpoint_rate_hz = 500.0\n", base(&d)),
            vec![],
            vec!["mavlink.setpoint_rate_hz".into(), "500".into()],
        ),
        // Bad enum value.
        (
            format!("{}[mavlink]\nautopilot = \"inav\"\n", base(&d)),
            vec![],
            vec![cfg_name.clone(), "inav".into()],
        ),
        // Environment variable of the wrong type, blamed on the environment.
        (
            base(&d),
            vec![("GANPD_MAVLINK__SYSTEM_ID", "one")],
            vec!["environment".into(), "system_id".into()],
        ),
        // A bad address.
        (
            format!("{}[mavlink]\naddress = \"udp:1.2.3.4\"\n", base(&d)),
            vec![],
            vec!["mavlink.address".into()],
        ),
        // The mission scenario has fewer than 4 anchors.
        (
            "SCENARIO3".into(),
            vec![],
            vec!["anchor".into(), "mission.scenario".into()],
        ),
        // Missing file.
        (
            format!("[mission]\nscenario = \"{}/nope.toml\"\n", d.display()),
            vec![],
            vec!["nope.toml".into()],
        ),
    ];
    for (toml, env, needles) in cases {
        let toml = if toml == "SCENARIO3" {
            let s = d.join("three.toml");
            let text = std::fs::read_to_string(scenario_path()).unwrap();
            // Drop the last surveyed anchor.
            let cut = text.rfind("[[anchor]]").unwrap();
            let rest = &text[cut..];
            let end = rest.find("\n\n").map_or(text.len(), |k| cut + k);
            std::fs::write(&s, format!("{}{}", &text[..cut], &text[end..])).unwrap();
            base(&d).replace(&scenario_path(), &s.display().to_string())
        } else {
            toml
        };
        let (code, err) = run(&d, &toml, &env);
        assert_eq!(code, 78, "{toml}\n{err}");
        for n in needles {
            assert!(err.contains(&n), "`{n}` not in: {err}");
        }
    }
    // Environment overrides really reach the config (the prefix separator is `_`): a valid
    // value passes the config stage and fails later only on the serial-free run... so check
    // through a range error that only the env layer can cause.
    let (code, err) = run(
        &d,
        &base(&d),
        &[("GANPD_MAVLINK__SETPOINT_RATE_HZ", "1000")],
    );
    assert_eq!(code, 78);
    assert!(err.contains("mavlink.setpoint_rate_hz"), "{err}");
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn a_corrupt_state_file_is_kept_and_start_up_refused() {
    let d = dir("corrupt");
    std::fs::create_dir_all(d.join("state")).unwrap();
    std::fs::write(d.join("state/state.json"), b"{\"version\": 1, \"drop").unwrap();
    let (code, err) = run(&d, &base(&d), &[]);
    assert_eq!(code, 65, "{err}");
    assert!(err.contains("corrupt") && err.contains("--fresh"), "{err}");
    // The original is still there, and a copy beside it.
    assert_eq!(
        std::fs::read(d.join("state/state.json")).unwrap(),
        b"{\"version\": 1, \"drop"
    );
    let copies = std::fs::read_dir(d.join("state"))
        .unwrap()
        .filter(|e| {
            e.as_ref()
                .unwrap()
                .file_name()
                .to_string_lossy()
                .contains("corrupt-")
        })
        .count();
    assert_eq!(copies, 1);
    // Under systemd (JOURNAL_STREAM set) every stderr line carries a syslog priority for the
    // journal: the refusal is an error, "<3>".
    let (code, err) = run(&d, &base(&d), &[("JOURNAL_STREAM", "8:12345")]);
    assert_eq!(code, 65, "{err}");
    assert!(
        err.lines()
            .any(|l| l.starts_with("<3>error: ") && l.contains("corrupt")),
        "{err}"
    );
    assert!(
        err.lines()
            .all(|l| l.starts_with('<') && !l.contains('\x1b')),
        "{err}"
    );
    std::fs::remove_dir_all(&d).unwrap();
}

/// A valid state file of mission `scenario` at format `version`.
fn state_text(scenario: &str, version: u32) -> String {
    use ganpd::daemon::state::Snapshot;
    use ganpd::math::geometry::Vec2;
    use ganpd::mission::{Progress, State};
    use ganpd::nav::anchors::AnchorMap;
    let mut map = AnchorMap::surveyed([(0x1001, Vec2::new(0.0, 0.0), 0.0)]);
    map.add_dropped(
        0xD001,
        12.5,
        Vec2::new(20.0, 1.0),
        nalgebra::Matrix2::identity() * 0.01,
        0.0,
    );
    let progress = Progress {
        path: vec![[0.0, 0.0], [30.0, 0.0]].into(),
        last_reached: 1,
        spares: vec![0xD002],
        state: State::Mission,
        continued: false,
        failure: None,
        unsettled: vec![],
    };
    let mut s = Snapshot::of(scenario, &map, progress, &[], &[]);
    s.version = version;
    serde_json::to_string_pretty(&s).unwrap()
}

fn kept_copies(d: &Path, tag: &str) -> Vec<PathBuf> {
    std::fs::read_dir(d.join("state"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.to_string_lossy().contains(tag))
        .collect()
}

#[test]
fn a_state_file_of_another_version_or_mission_is_refused_by_name() {
    let d = dir("foreign-state");
    std::fs::create_dir_all(d.join("state")).unwrap();
    let future = state_text("corridor-60m", ganpd::daemon::state::STATE_VERSION + 1);
    std::fs::write(d.join("state/state.json"), &future).unwrap();
    let (code, err) = run(&d, &base(&d), &[]);
    assert_eq!(code, 65, "{err}");
    assert!(
        err.contains(&format!(
            "state version {}",
            ganpd::daemon::state::STATE_VERSION + 1
        )) && err.contains("--fresh"),
        "{err}"
    );
    assert_eq!(kept_copies(&d, "corrupt-").len(), 1);
    assert_eq!(
        std::fs::read_to_string(d.join("state/state.json")).unwrap(),
        future
    );
    let other = state_text("hangar-loop", ganpd::daemon::state::STATE_VERSION);
    std::fs::write(d.join("state/state.json"), &other).unwrap();
    let (code, err) = run(&d, &base(&d), &[]);
    assert_eq!(code, 65, "{err}");
    assert!(
        err.contains("`hangar-loop`") && err.contains("`corridor-60m`") && err.contains("--fresh"),
        "{err}"
    );
    assert_eq!(
        std::fs::read_to_string(d.join("state/state.json")).unwrap(),
        other,
        "the refused state was touched"
    );
    std::fs::remove_dir_all(&d).unwrap();
}

/// `--fresh` over a state of another mission: a new mission starts (it gets as far as the
/// endpoints), and the old state is kept as a copy.
#[test]
fn fresh_starts_a_new_mission_over_any_state_and_keeps_a_copy() {
    let d = dir("fresh");
    std::fs::create_dir_all(d.join("state")).unwrap();
    let other = state_text("hangar-loop", ganpd::daemon::state::STATE_VERSION);
    std::fs::write(d.join("state/state.json"), &other).unwrap();
    // Endpoints that are not there: the daemon keeps retrying the serial port.
    let cfg = format!(
        "{}[serial]\nport = \"{}\"\n[mavlink]\naddress = \"udpout:127.0.0.1:9\"\n",
        base(&d),
        d.join("no-such-tty").display()
    );
    std::fs::write(d.join("ganpd.toml"), cfg).unwrap();
    let stderr = std::fs::File::create(d.join("stderr")).unwrap();
    let mut c = Command::new(env!("CARGO_BIN_EXE_ganpd"));
    c.args(["run", "--fresh", "--config"])
        .arg(d.join("ganpd.toml"))
        .current_dir(&d)
        .stdout(std::process::Stdio::null())
        .stderr(stderr);
    for (k, _) in std::env::vars().filter(|(k, _)| k.starts_with("GANPD_")) {
        c.env_remove(k);
    }
    let mut child = c.spawn().unwrap();
    let t0 = std::time::Instant::now();
    let text = loop {
        let text = std::fs::read_to_string(d.join("stderr")).unwrap_or_default();
        // The core was built and its record opened: past the state file.
        if text.contains("flight record started") || child.try_wait().unwrap().is_some() {
            break text;
        }
        assert!(t0.elapsed() < std::time::Duration::from_secs(30), "{text}");
        std::thread::sleep(std::time::Duration::from_millis(100));
    };
    let still_running = child.try_wait().unwrap().is_none();
    let _ = child.kill();
    let _ = child.wait();
    assert!(still_running, "exited: {text}");
    assert!(text.contains("--fresh: a new mission"), "{text}");
    let kept = kept_copies(&d, "replaced-");
    assert_eq!(kept.len(), 1, "{kept:?}");
    assert_eq!(std::fs::read_to_string(&kept[0]).unwrap(), other);
    std::fs::remove_dir_all(&d).unwrap();
}
