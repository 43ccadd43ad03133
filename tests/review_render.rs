//! The review report renders in headless Chromium (Debian's `chromium`, installed here when
//! missing and running as root) without console errors, and the screenshot is not blank: it
//! holds the report's white page, its blue trajectory and PDoP line, and its red p^m line.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

fn chromium() -> Option<PathBuf> {
    for c in ["/usr/bin/chromium", "/usr/bin/chromium-browser"] {
        if Path::new(c).exists() {
            return Some(PathBuf::from(c));
        }
    }
    None
}

fn ensure_chromium() -> PathBuf {
    if let Some(c) = chromium() {
        return c;
    }
    common::debian::install_if_root("chromium");
    chromium().expect("chromium is missing: apt-get install chromium")
}

#[test]
fn the_report_renders_in_headless_chromium() {
    let browser = ensure_chromium();
    let dir = std::env::temp_dir().join(format!("ganpd-render-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    // A flight record from the kinematic-free path: the SITL corridor at 20x.
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let scen = root.join("sitl/scenarios/corridor-60m.toml");
    let r = ganpd::sitl::run::run_sitl(&ganpd::sitl::run::SitlOptions {
        seed: 4,
        ..ganpd::sitl::run::SitlOptions::new(
            ganpd::mission::scenario::Scenario::load(&scen).unwrap(),
            Some(scen),
            dir.join("logs"),
        )
    })
    .unwrap();
    let rev = ganpd::tools::review::review(Path::new(&r.daemon.flight_log)).unwrap();
    ganpd::tools::review::write(&rev, &dir.join("review")).unwrap();
    let html = dir.join("review/report.html");
    let png = dir.join("shot.png");
    let out = Command::new(&browser)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--hide-scrollbars",
            "--enable-logging=stderr",
            "--v=0",
            "--window-size=1000,2600",
        ])
        .arg(format!("--user-data-dir={}", dir.join("profile").display()))
        .arg(format!("--screenshot={}", png.display()))
        .arg(format!("file://{}", html.display()))
        .output()
        .unwrap();
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(png.exists(), "no screenshot: {log}");
    for bad in ["Uncaught", "SyntaxError", "ReferenceError"] {
        assert!(!log.contains(bad), "{bad} in the console: {log}");
    }
    let img = resvg::tiny_skia::Pixmap::load_png(&png).unwrap();
    let px: Vec<[u8; 4]> = img
        .pixels()
        .iter()
        .map(|p| [p.red(), p.green(), p.blue(), p.alpha()])
        .collect();
    let n = px.len() as f64;
    let white = px
        .iter()
        .filter(|p| p[0] > 245 && p[1] > 245 && p[2] > 245)
        .count() as f64;
    let blue = px
        .iter()
        .filter(|p| p[2] > 150 && p[0] < 120 && p[1] < 170)
        .count();
    let count = |f: &dyn Fn(&[u8; 4]) -> bool| px.iter().filter(|p| f(p)).count();
    let red = count(&|p| p[0] > 170 && p[1] < 110 && p[2] < 110);
    let green = count(&|p| p[1] > 150 && p[0] < 150 && p[2] < 150);
    eprintln!(
        "screenshot {}x{}: {:.0} % white, {blue} blue, {red} red, {green} green pixels",
        img.width(),
        img.height(),
        100.0 * white / n
    );
    assert!(
        white / n > 0.3 && white / n < 0.995,
        "blank or unreadable page"
    );
    assert!(
        blue > 2000,
        "the trajectory and PDoP lines are missing ({blue} blue pixels)"
    );
    assert!(red > 20, "the p^m line is missing ({red} red pixels)");
    assert!(
        green > 2000,
        "the PDoP map is missing ({green} green pixels)"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
