//! The `ganpd` command line: validates flags once, then hands typed arguments to the library.

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use ganpd::math::pdop::Selection;
use ganpd::math::ranging::RangeCalibration;
use ganpd::mission::EndAction;
use ganpd::mission::scenario::Scenario;
use ganpd::mission::setup::PlannerChoice;
use ganpd::sim::{self, SimOptions};
use ganpd::tools::{calibration, experiments, montecarlo};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "ganpd",
    version,
    about = "UWB anchor-dropping autonomy daemon (GANP)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// The Monte Carlo study of the drop error (paper Figs. MonteBias and CompLM_LS).
    Montecarlo {
        /// Total trials.
        #[arg(long, default_value_t = 1_000_000)]
        trials: u64,
        /// Deployments (drop realisations) the trials are spread over.
        #[arg(long, default_value_t = 100)]
        deployments: u64,
        /// Seed of every random draw.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Range noise standard deviation, metres.
        #[arg(long, default_value_t = RangeCalibration::PAPER.sigma_m)]
        sigma: f64,
        /// Write the report as JSON to this file.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Fly a whole mission kinematically, faster than real time.
    Simulate {
        #[command(flatten)]
        mission: MissionArgs,
        /// End action at the last path point.
        #[arg(long, value_enum, default_value_t = EndChoice::Land)]
        end: EndChoice,
        /// Write the report (trajectory, anchors, metrics) as JSON.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Fly every scenario with every planner and print the comparison table.
    Compare {
        /// Scenario files (default: every file in sitl/scenarios/ and sitl/scenarios/planning/).
        #[arg(long = "scenario")]
        scenarios: Vec<PathBuf>,
        /// The tag's selection to plan with and judge on (default: a table for each).
        #[arg(long, value_enum)]
        selection: Option<SelectionArg>,
        /// Seed of every run.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Write the rows as JSON.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// How few drops each mission could need: a bounded exhaustive search over the planners'
    /// ranked sites, against greedy and the default planner (noise-free).
    Fewest {
        /// Scenario files (default: every file in sitl/scenarios/ and sitl/scenarios/planning/).
        #[arg(long = "scenario")]
        scenarios: Vec<PathBuf>,
        /// The tag's selection (default: a row for each).
        #[arg(long, value_enum)]
        selection: Option<SelectionArg>,
        /// Sites tried at each drop.
        #[arg(long, default_value_t = 4)]
        branch: usize,
        /// Rankings the search may make per scenario before it stops.
        #[arg(long = "max-nodes", default_value_t = 20_000)]
        max_nodes: u64,
        /// Sites tried at one drop at least this far apart, metres (default: the scenario's
        /// lookahead `separation_m`).
        #[arg(long = "separation")]
        separation_m: Option<f64>,
        /// Seed of the flights (noise-free: it seeds nothing else).
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Write the rows as JSON.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// The paper's Taguchi L9 design over w, r and n (Tables DoE and FactorComb).
    Tune {
        /// Scenario TOML.
        #[arg(long)]
        scenario: PathBuf,
        /// The tag's selection (default: the scenario's `selection`, else best, the paper's).
        #[arg(long, value_enum)]
        selection: Option<SelectionArg>,
        /// Seeds per run (1..=N).
        #[arg(long, default_value_t = 3)]
        seeds: u64,
        /// Write the report as JSON.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// PDoP level map of a flown mission (Figs. HeatmapGANP / HeatmapTrivial), and the PDoP
    /// along the mission for GANP against the trivial rule (Fig. PDoPComparison) beside it.
    Heatmap {
        #[command(flatten)]
        mission: MissionArgs,
        /// Output .svg or .png; the comparison goes to <stem>-pdop.<ext> beside it.
        #[arg(long)]
        out: PathBuf,
    },
    /// The daemon against a simulated vehicle and DWM1001 (software in the loop).
    Sitl {
        /// Scenario TOML; the built-in 60 m corridor when omitted.
        #[arg(long)]
        scenario: Option<PathBuf>,
        /// Autopilot of the simulated vehicle (and of the daemon's config).
        #[arg(long, value_enum, default_value_t = AutopilotChoice::Px4)]
        autopilot: AutopilotChoice,
        /// Simulated seconds per wall-clock second.
        #[arg(long, default_value_t = 10.0)]
        speedup: f64,
        /// The PANS interface the daemon uses: shell (lec stream) or tlv (dwm_loc_get).
        #[arg(long, value_enum, default_value_t = InterfaceChoice::Shell)]
        interface: InterfaceChoice,
        /// Timed faults (see sitl/faults/).
        #[arg(long)]
        faults: Option<PathBuf>,
        /// Flight log, state and scenario copy go here.
        #[arg(long, default_value = "sitl-logs")]
        log_dir: PathBuf,
        /// Seed of the simulated ranging noise.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Seconds from a release until the tag can range to the new module.
        #[arg(long, default_value_t = 2.0)]
        join_delay: f64,
        /// Flight time of the simulated battery from full to empty, seconds (the daemon lands
        /// below `mission.battery_land_percent`).
        #[arg(long, default_value_t = 3600.0)]
        endurance: f64,
        /// Heading error of the simulated EKF, degrees (a compass bias): it turns the velocity
        /// of LOCAL_POSITION_NED, which `ranging.joint.autopilot_velocity` feeds the map.
        #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
        heading_error_deg: f64,
        /// The vehicle serves the scenario's path as its mission (the daemon downloads it:
        /// mission.path_source = "autopilot").
        #[arg(long)]
        serve_mission: bool,
        /// A setting of the daemon's configuration over the defaults, KEY=VALUE with a dotted
        /// key and a TOML value (repeatable), e.g. `--set ranging.joint_estimator=false`.
        #[arg(long = "set", value_parser = parse_set)]
        set: Vec<(String, String)>,
        /// Write the report (the `simulate` contract plus `daemon`) as JSON.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// The simulated vehicle and DWM1001 alone, in real time, for a `ganpd run` started
    /// separately with your own config: prints the pty serial device and the UDP port to use.
    SimVehicle {
        /// Scenario TOML (its anchors, start and payload); the built-in corridor when omitted.
        #[arg(long)]
        scenario: Option<PathBuf>,
        /// Autopilot to behave like.
        #[arg(long, value_enum, default_value_t = AutopilotChoice::Px4)]
        autopilot: AutopilotChoice,
        /// UDP port on 127.0.0.1 the vehicle listens on.
        #[arg(long, default_value_t = 14540)]
        port: u16,
        /// Timed faults (see sitl/faults/; restart and serial_vanish do not apply).
        #[arg(long)]
        faults: Option<PathBuf>,
        /// An autopilot parameter unlike the README's settings, NAME=VALUE (repeatable).
        #[arg(long = "param", value_parser = parse_param)]
        params: Vec<(String, f64)>,
        /// Report and scenario copy go here.
        #[arg(long, default_value = "sitl-logs")]
        log_dir: PathBuf,
        /// Seed of the simulated ranging noise.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Seconds from a release until the tag can range to the new module.
        #[arg(long, default_value_t = 2.0)]
        join_delay: f64,
        /// The vehicle serves the scenario's path as its mission (the daemon downloads it:
        /// mission.path_source = "autopilot").
        #[arg(long)]
        serve_mission: bool,
        /// Write the report as JSON at the end.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// A flight record's time series as CSV (fixes, events, plans).
    Export {
        /// The flight record.
        log: PathBuf,
        /// Output directory.
        #[arg(long)]
        csv: PathBuf,
    },
    /// Review a flight record (flight-*.jsonl): report.html and summary.json.
    Review {
        /// The flight record.
        log: PathBuf,
        /// Output directory.
        #[arg(long, default_value = "review")]
        out: PathBuf,
    },
    /// Repeat the planner's calls from a flight record: every one (compared with what was
    /// recorded), or one in full with `--id`.
    Replan {
        /// The flight record.
        log: PathBuf,
        /// The plan_request id to show in full.
        #[arg(long)]
        id: Option<u64>,
        /// Replay with this margin instead of the recorded one (a what-if).
        #[arg(long)]
        margin: Option<f64>,
        /// Replay with this planner range margin under rho^m, metres (a what-if).
        #[arg(long = "range-margin")]
        range_margin: Option<f64>,
    },
    /// The onboard service: DWM1001 serial in, MAVLink to the autopilot, the planner in between.
    Run {
        /// Configuration file (default /etc/ganpd/ganpd.toml when present).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Start a new mission over the state file, whether corrupt, of another mission or
        /// resumable (a copy is kept beside it).
        #[arg(long)]
        fresh: bool,
    },
    /// Preflight check: configuration, mission, the DWM1001 on the serial port, the autopilot's
    /// heartbeat and parameters. One line per check; exit 0 ok, 1 a check failed, 78 bad config.
    Check {
        /// Configuration file (default /etc/ganpd/ganpd.toml when present).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Seconds to wait for the autopilot's heartbeat.
        #[arg(long, default_value_t = 10.0)]
        heartbeat_wait: f64,
    },
    /// Fit the ranging model (bias = a + b d, sigma) from surveyed samples.
    Calibrate {
        /// CSV of `true_distance_m,measured_m[,anchor]` rows.
        #[arg(long)]
        samples: PathBuf,
        /// Write the fits as JSON to this file.
        #[arg(long)]
        json: Option<PathBuf>,
    },
}

/// Which mission to fly: scenario, planner, seed.
#[derive(clap::Args)]
struct MissionArgs {
    /// Scenario TOML (see sitl/scenarios/); the built-in 60 m corridor when omitted.
    #[arg(long)]
    scenario: Option<PathBuf>,
    /// Planner.
    #[arg(long, value_enum, default_value_t = PlannerArg::Ganp)]
    planner: PlannerArg,
    /// Seed of the ranging noise and the planner.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// The tag's selection (default: the scenario's `selection`, else best, the paper's).
    #[arg(long, value_enum)]
    selection: Option<SelectionArg>,
}

/// `--selection`: which 4 anchors the simulated tag ranges to and the planner assumes.
#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum SelectionArg {
    /// The 4 nearest within range (what a DWM1001 does).
    Nearest,
    /// The best 4 by PDoP (the paper's model).
    Best,
}

impl From<SelectionArg> for Selection {
    fn from(s: SelectionArg) -> Self {
        match s {
            SelectionArg::Nearest => Selection::Nearest,
            SelectionArg::Best => Selection::Best,
        }
    }
}

/// The scenario with `--selection` applied, if given.
fn with_selection(mut s: Scenario, sel: Option<SelectionArg>) -> Scenario {
    if let Some(sel) = sel {
        s.selection = sel.into();
    }
    s
}

/// `--planner`: the library's [`PlannerChoice`] as a flag (the library knows no clap).
#[derive(Clone, Copy, clap::ValueEnum)]
enum PlannerArg {
    /// The paper's GANP.
    Ganp,
    /// One anchor at a time, at the site that extends the verified path the furthest.
    Greedy,
    /// Greedy's best sites, each followed by the drops after it (the daemon's default).
    Lookahead,
    /// The paper's trivial baseline.
    Trivial,
    /// The offline yardstick (path known before take-off).
    Offline,
}

impl From<PlannerArg> for PlannerChoice {
    fn from(p: PlannerArg) -> Self {
        match p {
            PlannerArg::Ganp => PlannerChoice::Ganp,
            PlannerArg::Greedy => PlannerChoice::Greedy,
            PlannerArg::Lookahead => PlannerChoice::Lookahead,
            PlannerArg::Trivial => PlannerChoice::Trivial,
            PlannerArg::Offline => PlannerChoice::Offline,
        }
    }
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum InterfaceChoice {
    /// Shell mode, `lec` stream.
    Shell,
    /// Generic TLV mode, `dwm_loc_get` polling.
    Tlv,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum AutopilotChoice {
    /// PX4 (OFFBOARD).
    Px4,
    /// ArduPilot Copter (GUIDED).
    Ardupilot,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum EndChoice {
    /// Land and become an anchor.
    Land,
    /// Fly back along the path.
    Return,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    if let Command::Run { config, fresh } = cli.command {
        // The service sets up its own logging from its configuration.
        return match ganpd::daemon::service::main(config, fresh) {
            Ok(()) => ExitCode::SUCCESS,
            Err(stop) => {
                // Under systemd the journal reads "<3>" as priority "err".
                let prio = if ganpd::daemon::service::under_journald() {
                    "<3>"
                } else {
                    ""
                };
                eprintln!("{prio}error: {}", stop.message);
                ExitCode::from(stop.code)
            }
        };
    }
    if let Command::Check {
        config,
        heartbeat_wait,
    } = &cli.command
    {
        let waits = ganpd::daemon::check::Waits {
            heartbeat_s: heartbeat_wait.clamp(0.5, 600.0),
            ..Default::default()
        };
        return ExitCode::from(ganpd::daemon::check::main(config.as_deref(), waits));
    }
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    match dispatch(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn dispatch(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Montecarlo {
            trials,
            deployments,
            seed,
            sigma,
            json,
        } => run_montecarlo(trials, deployments, seed, sigma, json),
        Command::Calibrate { samples, json } => run_calibrate(samples, json),
        Command::Simulate { mission, end, json } => run_simulate(mission, end, json),
        Command::Compare {
            scenarios,
            selection,
            seed,
            json,
        } => run_compare(scenarios, selection, seed, json),
        Command::Tune {
            scenario,
            selection,
            seeds,
            json,
        } => run_tune(scenario, selection, seeds, json),
        Command::Fewest {
            scenarios,
            selection,
            branch,
            max_nodes,
            separation_m,
            seed,
            json,
        } => run_fewest(
            scenarios,
            selection,
            &ganpd::tools::fewest::FewestOptions {
                branch,
                max_nodes,
                separation_m,
                seed,
            },
            json,
        ),
        Command::Heatmap { mission, out } => run_heatmap(mission, out),
        Command::Run { .. } | Command::Check { .. } => unreachable!("handled in main"),
        Command::Export { log, csv } => {
            let n = ganpd::tools::review::export_csv(&log, &csv).map_err(anyhow::Error::msg)?;
            println!(
                "{} fixes, {} events, {} plans, {} setpoints, {} ranges written to {}",
                n[0],
                n[1],
                n[2],
                n[3],
                n[4],
                csv.display()
            );
            Ok(())
        }
        Command::Replan {
            log,
            id,
            margin,
            range_margin,
        } => run_replan(
            &log,
            id,
            &ganpd::tools::replan::WhatIf {
                margin,
                range_margin_m: range_margin,
            },
        ),
        Command::Review { log, out } => {
            let r = ganpd::tools::review::review(&log).map_err(anyhow::Error::msg)?;
            ganpd::tools::review::write(&r, &out).map_err(anyhow::Error::msg)?;
            let s = &r.summary;
            println!(
                "{}: {} anchors dropped, {:.0} s, max PDoP {:.3}, {} failsafe event(s){}",
                s.scenario,
                s.anchors_dropped,
                s.duration_s,
                s.max_pdop,
                s.failsafes.len(),
                if s.bad_lines > 0 {
                    format!(", {} unreadable line(s)", s.bad_lines)
                } else {
                    String::new()
                }
            );
            println!("report: {}", out.join("report.html").display());
            Ok(())
        }
        Command::Sitl {
            scenario,
            autopilot,
            speedup,
            interface,
            faults,
            log_dir,
            seed,
            join_delay,
            endurance,
            heading_error_deg,
            serve_mission,
            set,
            json,
        } => run_sitl(SitlArgs {
            endurance_s: endurance,
            heading_error_deg,
            serve_mission,
            set,
            params: Vec::new(),
            external_port: None,
            scenario,
            autopilot,
            speedup,
            interface: match interface {
                InterfaceChoice::Shell => ganpd::dwm::Interface::Shell,
                InterfaceChoice::Tlv => ganpd::dwm::Interface::Tlv,
            },
            faults,
            log_dir,
            seed,
            join_delay,
            json,
        }),
        Command::SimVehicle {
            scenario,
            autopilot,
            port,
            faults,
            log_dir,
            seed,
            join_delay,
            serve_mission,
            params,
            json,
        } => run_sitl(SitlArgs {
            endurance_s: 3600.0,
            heading_error_deg: 0.0,
            serve_mission,
            set: Vec::new(),
            params,
            external_port: Some(port),
            scenario,
            autopilot,
            speedup: 1.0,
            interface: ganpd::dwm::Interface::Shell,
            faults,
            log_dir,
            seed,
            join_delay,
            json,
        }),
    }
}

fn run_montecarlo(
    trials: u64,
    deployments: u64,
    seed: u64,
    sigma: f64,
    json: Option<PathBuf>,
) -> Result<()> {
    anyhow::ensure!(
        sigma.is_finite() && sigma > 0.0,
        "--sigma must be a positive number of metres, got {sigma}"
    );
    let mut cfg = montecarlo::StudyConfig::paper_like(trials, seed);
    cfg.deployments = deployments;
    cfg.ranging.sigma_m = sigma;
    tracing::info!(
        trials,
        deployments,
        seed,
        sigma,
        threads = rayon::current_num_threads(),
        "monte carlo study"
    );
    let bar = ProgressBar::new(trials);
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} trials {per_sec} eta {eta}")
            .expect("static template"),
    );
    let report = montecarlo::run(&cfg, &|n| bar.inc(n))?;
    bar.finish_and_clear();
    print!("{}", montecarlo::render(&report));
    if let Some(path) = json {
        let text = serde_json::to_string_pretty(&report)?;
        std::fs::write(&path, text + "\n")
            .with_context(|| format!("writing {}", path.display()))?;
        println!("report written to {}", path.display());
    }
    Ok(())
}

fn run_calibrate(samples: PathBuf, json: Option<PathBuf>) -> Result<()> {
    let name = samples.display().to_string();
    let text = std::fs::read_to_string(&samples).with_context(|| format!("reading {name}"))?;
    let parsed = calibration::parse_samples(&name, &text)?;
    let fits = calibration::fit(&name, &parsed)?;
    print!("{}", calibration::render_table(&fits));
    println!("\n# config snippet\n{}", calibration::render_config(&fits));
    if let Some(path) = json {
        std::fs::write(&path, serde_json::to_string_pretty(&fits)? + "\n")
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

fn run_simulate(m: MissionArgs, end: EndChoice, json: Option<PathBuf>) -> Result<()> {
    let MissionArgs {
        scenario,
        planner,
        seed,
        selection,
    } = m;
    let planner = PlannerChoice::from(planner);
    let s = with_selection(load_or_default(scenario.as_deref())?, selection);
    tracing::info!(scenario = %s.name, planner = planner.name(), selection = ?s.selection, seed, "simulate");
    let opts = SimOptions {
        planner,
        seed,
        end_action: match end {
            EndChoice::Land => EndAction::Land,
            EndChoice::Return => EndAction::ReturnToStart,
        },
        ..SimOptions::default()
    };
    let report = sim::simulate(&s, &opts);
    print!("{}", sim::summary(&report));
    if let Some(path) = json {
        write_json(&path, &report)?;
        println!("report written to {}", path.display());
    }
    Ok(())
}

/// `sitl` and `sim-vehicle`, validated by clap.
struct SitlArgs {
    external_port: Option<u16>,
    scenario: Option<PathBuf>,
    autopilot: AutopilotChoice,
    speedup: f64,
    interface: ganpd::dwm::Interface,
    faults: Option<PathBuf>,
    log_dir: PathBuf,
    seed: u64,
    join_delay: f64,
    endurance_s: f64,
    heading_error_deg: f64,
    serve_mission: bool,
    set: Vec<(String, String)>,
    params: Vec<(String, f64)>,
    json: Option<PathBuf>,
}

/// `KEY=VALUE` of `sitl --set`.
fn parse_set(s: &str) -> Result<(String, String), String> {
    let (k, v) = s
        .split_once('=')
        .ok_or_else(|| format!("`{s}`: expected KEY=VALUE"))?;
    Ok((k.trim().to_string(), v.trim().to_string()))
}

/// `NAME=VALUE` of `sim-vehicle --param`.
fn parse_param(s: &str) -> Result<(String, f64), String> {
    let (n, v) = s
        .split_once('=')
        .ok_or_else(|| format!("`{s}`: expected NAME=VALUE"))?;
    let v: f64 = v
        .trim()
        .parse()
        .map_err(|_| format!("`{s}`: `{v}` is not a number"))?;
    if n.is_empty() || n.len() > 16 || !v.is_finite() {
        return Err(format!(
            "`{s}`: a name of 1 to 16 characters and a finite value"
        ));
    }
    Ok((n.to_string(), v))
}

fn run_sitl(a: SitlArgs) -> Result<()> {
    let SitlArgs {
        external_port,
        scenario,
        autopilot,
        speedup,
        interface,
        faults,
        log_dir,
        seed,
        join_delay,
        endurance_s,
        heading_error_deg,
        serve_mission,
        set,
        params,
        json,
    } = a;
    if !(heading_error_deg.is_finite() && heading_error_deg.abs() <= 180.0) {
        anyhow::bail!("--heading-error-deg {heading_error_deg}: must be within -180..=180");
    }
    if !(endurance_s.is_finite() && endurance_s >= 60.0) {
        anyhow::bail!("--endurance {endurance_s}: must be at least 60 seconds");
    }
    if !(join_delay.is_finite() && (0.0..=60.0).contains(&join_delay)) {
        anyhow::bail!("--join-delay {join_delay}: must be within 0..=60 seconds");
    }
    if !(speedup.is_finite() && (0.1..=100.0).contains(&speedup)) {
        anyhow::bail!("--speedup {speedup}: must be within 0.1..=100");
    }
    let s = load_or_default(scenario.as_deref())?;
    let faults = match &faults {
        Some(p) => ganpd::sitl::faults::load(p).map_err(anyhow::Error::msg)?,
        None => Vec::new(),
    };
    let autopilot = match autopilot {
        AutopilotChoice::Px4 => ganpd::config::Autopilot::Px4,
        AutopilotChoice::Ardupilot => ganpd::config::Autopilot::Ardupilot,
    };
    tracing::info!(scenario = %s.name, ?autopilot, speedup, seed, faults = faults.len(), "sitl");
    let opts = ganpd::sitl::run::SitlOptions {
        scenario: s,
        scenario_path: scenario,
        autopilot,
        speedup,
        seed,
        log_dir,
        faults,
        status_line: true,
        interface,
        external_port,
        join_delay_s: join_delay,
        endurance_s,
        heading_error_deg,
        params,
        serve_mission,
        config_set: set,
    };
    let report = ganpd::sitl::run::run_sitl(&opts).map_err(anyhow::Error::msg)?;
    print!("{}", ganpd::sitl::run::summary(&report));
    if let Some(path) = json {
        write_json(&path, &report)?;
        println!("report written to {}", path.display());
    }
    Ok(())
}

/// Write `value` as JSON through a temporary file and a rename, so a reader never sees half.
fn write_json<T: serde::Serialize>(path: &std::path::Path, value: &T) -> Result<()> {
    let tmp = path.with_extension("json.tmp");
    let text = serde_json::to_string(value)?;
    std::fs::write(&tmp, text + "\n").with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("renaming to {}", path.display()))?;
    Ok(())
}

fn bar(len: u64, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(len);
    bar.set_style(
        ProgressStyle::with_template(&format!("{{bar:40}} {{pos}}/{{len}} {what} eta {{eta}}"))
            .expect("static template"),
    );
    bar
}

/// The SITL scenarios, then the planning ones (`sitl/scenarios/planning/`).
fn shipped_scenarios() -> Result<Vec<PathBuf>> {
    let mut all = Vec::new();
    for dir in ["sitl/scenarios", "sitl/scenarios/planning"] {
        let dir = PathBuf::from(dir);
        let mut v: Vec<PathBuf> = std::fs::read_dir(&dir)
            .with_context(|| {
                format!(
                    "listing {} (run from the repository, or pass --scenario)",
                    dir.display()
                )
            })?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|e| e == "toml"))
            .collect();
        v.sort();
        all.extend(v);
    }
    Ok(all)
}

/// The scenarios given (every shipped one when none is) and the selections asked for (both
/// when none is), for `compare` and `fewest`.
fn scenarios_and_selections(
    files: Vec<PathBuf>,
    selection: Option<SelectionArg>,
) -> Result<(Vec<Scenario>, Vec<SelectionArg>)> {
    let files = if files.is_empty() {
        shipped_scenarios()?
    } else {
        files
    };
    let loaded = files
        .iter()
        .map(|f| Scenario::load(f))
        .collect::<Result<Vec<_>, _>>()?;
    let selections = match selection {
        Some(s) => vec![s],
        None => vec![SelectionArg::Best, SelectionArg::Nearest],
    };
    Ok((loaded, selections))
}

fn run_compare(
    files: Vec<PathBuf>,
    selection: Option<SelectionArg>,
    seed: u64,
    json: Option<PathBuf>,
) -> Result<()> {
    let (loaded, selections) = scenarios_and_selections(files, selection)?;
    let scenarios: Vec<Scenario> = selections
        .iter()
        .flat_map(|sel| loaded.iter().map(|s| with_selection(s.clone(), Some(*sel))))
        .collect();
    let planners = [
        PlannerChoice::Lookahead,
        PlannerChoice::Greedy,
        PlannerChoice::Ganp,
        PlannerChoice::Trivial,
        PlannerChoice::Offline,
    ];
    tracing::info!(scenarios = scenarios.len(), seed, "compare");
    let b = bar((scenarios.len() * planners.len()) as u64, "missions");
    let rows = experiments::compare(&scenarios, &planners, seed, &|| b.inc(1));
    b.finish_and_clear();
    print!("{}", experiments::render_compare(&rows));
    if let Some(path) = json {
        write_json(&path, &rows)?;
    }
    Ok(())
}

fn run_fewest(
    files: Vec<PathBuf>,
    selection: Option<SelectionArg>,
    o: &ganpd::tools::fewest::FewestOptions,
    json: Option<PathBuf>,
) -> Result<()> {
    anyhow::ensure!(o.branch >= 1, "--branch must be at least 1");
    anyhow::ensure!(
        o.separation_m.is_none_or(|m| m.is_finite() && m >= 0.0),
        "--separation must be a finite number >= 0"
    );
    let (loaded, selections) = scenarios_and_selections(files, selection)?;
    tracing::info!(
        scenarios = loaded.len(),
        branch = o.branch,
        max_nodes = o.max_nodes,
        seed = o.seed,
        "fewest"
    );
    let mut rows = Vec::new();
    for sel in selections {
        for s in &loaded {
            let row = ganpd::tools::fewest::study(&with_selection(s.clone(), Some(sel)), o);
            tracing::info!(scenario = %row.scenario, fewest = ?row.fewest, nodes = row.nodes, "searched");
            rows.push(row);
        }
    }
    print!("{}", ganpd::tools::fewest::render(&rows));
    if let Some(path) = json {
        write_json(&path, &rows)?;
    }
    Ok(())
}

fn run_tune(
    scenario: PathBuf,
    selection: Option<SelectionArg>,
    seeds: u64,
    json: Option<PathBuf>,
) -> Result<()> {
    anyhow::ensure!(seeds >= 1, "--seeds must be at least 1");
    let s = with_selection(Scenario::load(&scenario)?, selection);
    let seeds: Vec<u64> = (1..=seeds).collect();
    tracing::info!(scenario = %s.name, ?seeds, "tune");
    let b = bar(9 * seeds.len() as u64, "missions");
    let report = experiments::tune(&s, &seeds, &|| b.inc(1));
    b.finish_and_clear();
    print!("{}", experiments::render_tune(&report));
    if let Some(path) = json {
        write_json(&path, &report)?;
    }
    Ok(())
}

fn run_replan(
    log: &std::path::Path,
    id: Option<u64>,
    what_if: &ganpd::tools::replan::WhatIf,
) -> Result<()> {
    use ganpd::tools::replan;
    if let Some(m) = what_if.margin {
        if !(m > 0.0 && m <= 1.0) {
            anyhow::bail!("--margin {m}: must be in (0, 1]");
        }
    }
    if let Some(r) = what_if.range_margin_m {
        let max = ganpd::planner::RANGE_MARGIN_MAX_M;
        if !(0.0..=max).contains(&r) {
            anyhow::bail!("--range-margin {r}: must be in [0, {max}] metres");
        }
    }
    let recs = replan::read(log).map_err(anyhow::Error::msg)?;
    match id {
        Some(id) => {
            let rec = recs.iter().find(|r| r.id == id).ok_or_else(|| {
                anyhow::anyhow!(
                    "{}: no plan_request with id {id} (the record has {} of them{})",
                    log.display(),
                    recs.len(),
                    match (recs.first(), recs.last()) {
                        (Some(a), Some(b)) => format!(", ids {}..={}", a.id, b.id),
                        _ => String::new(),
                    }
                )
            })?;
            print!("{}", replan::detail(&replan::replay(rec, what_if)));
        }
        None => {
            let all: Vec<_> = recs.iter().map(|r| replan::replay(r, what_if)).collect();
            print!("{}", replan::summary_table(&all));
            let same = all.iter().filter(|r| r.same == Some(true)).count();
            let compared = all.iter().filter(|r| r.same.is_some()).count();
            println!("{same} of {compared} replayed requests give the recorded outcome and sites");
        }
    }
    Ok(())
}

fn run_heatmap(m: MissionArgs, out: PathBuf) -> Result<()> {
    let MissionArgs {
        scenario,
        planner,
        seed,
        selection,
    } = m;
    let planner = PlannerChoice::from(planner);
    let ext = out
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    anyhow::ensure!(
        ext == "svg" || ext == "png",
        "--out {} must end in .svg or .png",
        out.display()
    );
    let write_figure = |path: &std::path::Path, svg: String| -> Result<()> {
        let bytes = if ext == "png" {
            ganpd::tools::plot::svg_to_png(&svg)?
        } else {
            svg.into_bytes()
        };
        std::fs::write(path, bytes).with_context(|| format!("writing {}", path.display()))
    };
    let s = with_selection(load_or_default(scenario.as_deref())?, selection);
    let opts = |p| SimOptions {
        planner: p,
        seed,
        ..SimOptions::default()
    };
    let r = sim::simulate(&s, &opts(planner));
    write_figure(&out, experiments::map_figure(&s, &r, 1000.0))?;
    let ganp = if planner == PlannerChoice::Ganp {
        r.clone()
    } else {
        sim::simulate(&s, &opts(PlannerChoice::Ganp))
    };
    let trivial = if planner == PlannerChoice::Trivial {
        r
    } else {
        sim::simulate(&s, &opts(PlannerChoice::Trivial))
    };
    let stem = out
        .file_stem()
        .map(|s| s.to_string_lossy().to_string())
        .unwrap_or_default();
    let cmp = out.with_file_name(format!("{stem}-pdop.{ext}"));
    write_figure(
        &cmp,
        experiments::pdop_comparison(&[&ganp, &trivial], s.pdop_max),
    )?;
    println!(
        "map written to {}, PDoP comparison to {}",
        out.display(),
        cmp.display()
    );
    Ok(())
}

/// The scenario at `path`, or the built-in corridor (the paper's set-up) when none is given.
fn load_or_default(path: Option<&std::path::Path>) -> Result<Scenario> {
    Ok(match path {
        Some(p) => Scenario::load(p)?,
        None => Scenario::parse(
            "<built-in corridor-60m>",
            include_str!("../sitl/scenarios/corridor-60m.toml"),
        )?,
    })
}
