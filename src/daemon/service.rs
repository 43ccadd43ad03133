//! `ganpd run`: load and check everything, then hand the core to the drivers.
//!
//! Start-up order: configuration (exit 78 on any error, naming key and layer), logging, the
//! mission scenario (exit 78, naming file and key), the persisted state (a corrupt file is
//! copied aside and start-up refused with exit 65 unless `--fresh`, as is a state of another
//! mission; `--fresh` over any state keeps a copy), then the endpoints.

use super::core::Core;
use super::run::{self, DriverSettings, Sinks};
use super::state::{self, Loaded};
use crate::config::{self, DaemonConfig, EX_CONFIG, EndChoice, LogFormat, PathSource};
use crate::mav::signing;
use crate::mission::scenario::Scenario;
use std::path::{Path, PathBuf};

/// `sysexits.h` EX_DATAERR: the state file is corrupt.
pub const EX_DATAERR: u8 = 65;
/// `sysexits.h` EX_UNAVAILABLE: the autopilot gave no mission to fly.
pub const EX_UNAVAILABLE: u8 = 69;
/// How long start-up waits for the autopilot's mission (`mission.path_source = "autopilot"`),
/// seconds: under systemd's 90 s start timeout, so a failure is an exit that names it.
pub const DOWNLOAD_WITHIN_S: f64 = 60.0;
/// `sysexits.h` EX_IOERR: an endpoint could not be opened or written.
pub const EX_IOERR: u8 = 74;

/// Why the service stopped.
#[derive(Debug)]
pub struct Stop {
    /// Process exit code.
    pub code: u8,
    /// What to tell the operator.
    pub message: String,
}

fn stop(code: u8, message: impl Into<String>) -> Stop {
    Stop {
        code,
        message: message.into(),
    }
}

/// Install the tracing subscriber the configuration asks for.
pub fn init_logging(format: LogFormat, level: &str) {
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new(level));
    // Under systemd stdout/stderr go to the journal, which stamps its own time.
    let format = if format == LogFormat::Pretty && std::env::var_os("JOURNAL_STREAM").is_some() {
        LogFormat::Journald
    } else {
        format
    };
    let b = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    let _ = match format {
        LogFormat::Pretty => b.try_init(),
        LogFormat::Json => b.json().flatten_event(true).try_init(),
        LogFormat::Journald => b.with_ansi(false).event_format(JournalLine).try_init(),
    };
}

/// True when stderr goes to the journal (systemd sets JOURNAL_STREAM for the unit's streams).
pub fn under_journald() -> bool {
    std::env::var_os("JOURNAL_STREAM").is_some()
}

/// A log line for journald's stream reader: the syslog priority prefix it parses into the
/// entry's PRIORITY (`<3>` error, `<4>` warning, `<6>` info, `<7>` debug and trace), then the
/// target and fields; no timestamp and no colour (the journal stamps and colours itself), so
/// `journalctl -u ganpd -p warning` shows the warnings and errors only.
pub struct JournalLine;

impl<S, N> tracing_subscriber::fmt::FormatEvent<S, N> for JournalLine
where
    S: tracing::Subscriber + for<'a> tracing_subscriber::registry::LookupSpan<'a>,
    N: for<'a> tracing_subscriber::fmt::FormatFields<'a> + 'static,
{
    fn format_event(
        &self,
        ctx: &tracing_subscriber::fmt::FmtContext<'_, S, N>,
        mut writer: tracing_subscriber::fmt::format::Writer<'_>,
        event: &tracing::Event<'_>,
    ) -> std::fmt::Result {
        write!(writer, "<{}>", syslog_priority(*event.metadata().level()))?;
        tracing_subscriber::fmt::format()
            .without_time()
            .with_ansi(false)
            .with_level(false)
            .format_event(ctx, writer, event)
    }
}

/// The syslog priority of a tracing level.
pub fn syslog_priority(l: tracing::Level) -> u8 {
    match l {
        tracing::Level::ERROR => 3,
        tracing::Level::WARN => 4,
        tracing::Level::INFO => 6,
        _ => 7,
    }
}

/// The waypoints of a `continue` path file: `waypoints = [[x, y], ...]` (map frame, metres).
pub fn load_next_path(path: &Path) -> Result<Vec<[f64; 2]>, String> {
    #[derive(serde::Deserialize)]
    #[serde(deny_unknown_fields)]
    struct NextPath {
        waypoints: Vec<[f64; 2]>,
    }
    let name = path.display();
    let text = std::fs::read_to_string(path).map_err(|e| format!("{name}: {e}"))?;
    let p: NextPath = toml::from_str(&text).map_err(|e| format!("{name}: {e}"))?;
    if p.waypoints.is_empty() || p.waypoints.iter().flatten().any(|v| !v.is_finite()) {
        return Err(format!(
            "{name}: key `waypoints`: needs at least one finite point"
        ));
    }
    Ok(p.waypoints)
}

/// What start-up loaded: the configuration, the mission scenario and the `continue` path.
pub type Prepared = (DaemonConfig, Scenario, Option<Vec<[f64; 2]>>);

/// Load the configuration and everything it names; errors carry their exit code.
pub fn prepare(config_file: Option<&Path>) -> Result<Prepared, Stop> {
    let cfg = config::load(&config::Sources::standard(config_file))
        .map_err(|e| stop(EX_CONFIG, e.to_string()))?;
    let scenario = match cfg.mission.path_source {
        PathSource::Scenario => Scenario::load(&cfg.mission.scenario),
        PathSource::Autopilot => Scenario::load_without_path(&cfg.mission.scenario),
    }
    .map_err(|e| stop(EX_CONFIG, format!("mission.scenario: {e}")))?;
    let next = match (&cfg.mission.end_action, &cfg.mission.next_path) {
        (EndChoice::Continue, Some(p)) => Some(
            load_next_path(p).map_err(|e| stop(EX_CONFIG, format!("mission.next_path: {e}")))?,
        ),
        _ => None,
    };
    Ok((cfg, scenario, next))
}

/// The signing `mavlink.signing_key_file` asks for (`None` without a key), starting at the
/// wall clock's timestamp and never below `floor`; with that start.
pub fn signing_from_config(
    cfg: &DaemonConfig,
    floor: Option<u64>,
) -> Result<Option<(signing::Signing, u64)>, String> {
    let now_us = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_micros())
        .unwrap_or(0);
    signing_at(cfg, floor, now_us)
}

/// [`signing_from_config`] with the wall clock at `now_us` (Unix microseconds): a companion
/// without a real-time clock may boot in the past.
pub fn signing_at(
    cfg: &DaemonConfig,
    floor: Option<u64>,
    now_us: u128,
) -> Result<Option<(signing::Signing, u64)>, String> {
    let Some(path) = &cfg.mavlink.signing_key_file else {
        return Ok(None);
    };
    let key = signing::key_from_file(path)?;
    let base = signing::timestamp_from_unix_us(now_us).max(floor.unwrap_or(0));
    let s = signing::Signing::new(
        key,
        cfg.mavlink.signing_link_id,
        base,
        cfg.mavlink.accept_unsigned,
    );
    Ok(Some((s, base)))
}

/// Run the service until SIGINT/SIGTERM.
pub fn main(config_file: Option<PathBuf>, fresh: bool) -> Result<(), Stop> {
    let (cfg, scenario, next) = prepare(config_file.as_deref())?;
    init_logging(cfg.log.format, &cfg.log.level);
    tracing::info!(
        scenario = %scenario.name,
        seed = cfg.mission.seed,
        autopilot = ?cfg.mavlink.autopilot,
        mavlink = %cfg.mavlink.address,
        serial = %cfg.serial.port,
        interface = ?cfg.serial.interface,
        "ganpd run starting"
    );
    let state_file = state::state_path(&cfg.state.dir);
    let restored = match state::load(&state_file) {
        Ok(Loaded::Fresh) => None,
        Ok(Loaded::State(s)) if fresh => {
            let kept = state::keep_aside(&state_file, "replaced")
                .map_err(|e| stop(EX_IOERR, format!("{}: {e}", state_file.display())))?;
            tracing::warn!(
                scenario = %s.scenario,
                dropped = s.dropped.len(),
                "--fresh: a new mission; the previous state is kept at {}",
                kept.display()
            );
            None
        }
        Ok(Loaded::State(s)) => {
            tracing::info!(
                dropped = s.dropped.len(),
                last_reached = s.progress.last_reached,
                "resuming from {}",
                state_file.display()
            );
            Some(*s)
        }
        Ok(Loaded::Corrupt { reason, kept_as }) => {
            let msg = format!(
                "{} is corrupt ({reason}); a copy is kept at {}. It may list anchors already in \
                 the field: repair it, or start afresh with `ganpd run --fresh`",
                state_file.display(),
                kept_as.display()
            );
            if !fresh {
                return Err(stop(EX_DATAERR, msg));
            }
            tracing::error!("{msg}; --fresh given: starting a new mission");
            None
        }
        Err(e) => return Err(stop(EX_IOERR, format!("{}: {e}", state_file.display()))),
    };
    // Signing first: the path download signs its frames too, and the core's timestamps carry
    // on from the download's.
    // A companion without a real-time clock can boot in the past: never go below the
    // persisted timestamp.
    let floor = restored.as_ref().and_then(|s| s.signing_timestamp);
    let mut signing = signing_from_config(&cfg, floor)
        .map_err(|e| stop(EX_CONFIG, format!("key `mavlink.signing_key_file`: {e}")))?;
    if let Some(path) = &cfg.mavlink.signing_key_file {
        tracing::info!(
            link_id = cfg.mavlink.signing_link_id,
            accept_unsigned = cfg.mavlink.accept_unsigned,
            "MAVLink 2 signing on (key from {})",
            path.display()
        );
    }
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| stop(EX_IOERR, format!("tokio runtime: {e}")))?;
    let mut scenario = scenario;
    let clock = crate::daemon::clock::Clock::wall();
    let downloaded = rt
        .block_on(super::download::prepare_path(
            &cfg,
            &mut scenario,
            restored.as_ref(),
            &clock,
            DOWNLOAD_WITHIN_S,
            signing.as_mut().map(|(s, _)| s),
        ))
        .map_err(|e| stop(EX_UNAVAILABLE, e))?;
    let mut core = Core::new(cfg.clone(), &scenario, next, restored.as_ref())
        .map_err(|e| stop(EX_DATAERR, format!("{}: {e}", state_file.display())))?;
    if let Some(d) = &downloaded {
        core.path_downloaded(0.0, d.for_core());
    }
    if let Some((sig, base)) = signing {
        core.enable_signing(sig, base);
    }
    let mavlink = cfg.mavlink.address.clone();
    let unix = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    let flight_log = crate::record::new_flight_log(&cfg.log.dir, unix);
    let sinks = Sinks {
        state_file,
        tlog: Some(flight_log.with_extension("tlog")),
        mcap: Some(flight_log.with_extension("mcap")),
        flight_log: Some(flight_log),
        notify_systemd: std::env::var_os("NOTIFY_SOCKET").is_some(),
    };
    let drivers = DriverSettings {
        mavlink,
        reconnect_initial_s: cfg.serial.reconnect_initial_s,
        reconnect_max_s: cfg.serial.reconnect_max_s,
        clock: std::sync::Arc::new(crate::daemon::clock::Clock::wall()),
    };
    let serial = run::serial_port_opener(cfg.serial.port.clone(), cfg.serial.baud);
    let result = rt.block_on(async move {
        let shutdown = async {
            let mut term =
                tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
                    .expect("SIGTERM handler");
            tokio::select! {
                _ = tokio::signal::ctrl_c() => {}
                _ = term.recv() => {}
            }
            tracing::info!("shutting down");
        };
        run::run(core, serial, drivers, sinks, shutdown).await
    });
    match result {
        Ok(_) => Ok(()),
        Err(e) => Err(stop(EX_IOERR, e.to_string())),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::{Arc, Mutex};

    #[derive(Clone, Default)]
    struct Buf(Arc<Mutex<Vec<u8>>>);

    impl std::io::Write for Buf {
        fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
            self.0.lock().unwrap().extend_from_slice(b);
            Ok(b.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    #[test]
    fn journal_lines_carry_the_syslog_priority_and_no_time_or_colour() {
        let buf = Buf::default();
        let w = buf.clone();
        let sub = tracing_subscriber::fmt()
            .with_ansi(false)
            .event_format(JournalLine)
            .with_writer(move || w.clone())
            .with_max_level(tracing::Level::DEBUG)
            .finish();
        tracing::subscriber::with_default(sub, || {
            tracing::error!(code = 78, "bad key");
            tracing::warn!("serial port lost");
            tracing::info!(seed = 7, "flight record started");
            tracing::debug!("detail");
        });
        let text = String::from_utf8(buf.0.lock().unwrap().clone()).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), 4, "{text}");
        for (l, p) in lines.iter().zip(["<3>", "<4>", "<6>", "<7>"]) {
            assert!(l.starts_with(p), "{l}");
        }
        assert!(lines[2].contains("flight record started") && lines[2].contains("seed=7"));
        assert!(!text.contains('\x1b') && !text.contains("INFO") && !text.contains('Z'));
    }
}
