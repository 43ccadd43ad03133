//! The Monte Carlo study of section IV-B (Figs. MonteBias and CompLM_LS): what the drop error of
//! a dropped anchor does to later fixes, taken as zero-mean noise (the SLAM-like assumption the
//! paper rejects) or estimated as a constant offset by LM and by linearised LS.
//!
//! Set-up (all in the map frame, metres; see README "The Monte Carlo study"):
//! - surveyed anchors A0 at the corners of a 12 m x 8 m rectangle; ranges are drawn from the
//!   paper's model (bias 0.04 + 0.02 d, sigma configurable) and bias-corrected;
//! - a *deployment*: the drone, at the true drop site, fixes itself by WLS from A0 and drops the
//!   anchor there, so the map holds a_hat = s_hat and the anchor's true site is the drop site;
//!   delta = a_hat - a is then one realisation, constant for the rest of the flight;
//! - a *trial* (many per deployment): the drone flies back to the path, fixes itself from A0 at
//!   three later positions, averages 10 ranges to the new anchor at each, estimates delta by LM
//!   and by LS, then fixes itself at an evaluation point with the best 4 anchors, one of which
//!   is the new anchor, with four maps: (a) a_hat with its noise inflated by F Xi F^T
//!   (eq. deltaRV), (b) a_hat - delta_LM, (b') a_hat - delta_LS, and the true map as control.
//! - bias: for each deployment the mean fix error over its trials (the error that stays once
//!   ranging noise averages out), then the root mean square of those means over deployments,
//!   per axis. The paper shows one deployment; many deployments keep one lucky draw from
//!   deciding the figure.
//!
//! Every deployment has its own ChaCha8 stream of the one seed, so the result does not depend
//! on the thread count.

use crate::math::geometry::{Vec2, v2};
use crate::math::multilateration::{Fix, PositionError, RangeObs, wls};
use crate::math::offset::{LmOptions, OffsetObservation, estimate_offset_lm, estimate_offset_ls};
use crate::math::pdop::{best_pdop, best_subset};
use crate::math::ranging::RangeCalibration;
use crate::nav::joint::{AnchorInfo, JointEstimator, JointRange, JointSettings};
use nalgebra::{DMatrix, Matrix2};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::Serialize;
use std::time::{Duration, Instant};

/// Parameters of the study.
#[derive(Debug, Clone, Serialize)]
pub struct StudyConfig {
    /// Total trials over all deployments.
    pub trials: u64,
    /// Independent deployments (drop realisations) the trials are spread over.
    pub deployments: u64,
    /// Seed of every random draw.
    pub seed: u64,
    /// Ranging model the ranges are drawn from (and corrected with).
    pub ranging: RangeCalibration,
    /// Ranges averaged at each later position (the paper uses 10).
    pub ranges_per_position: u32,
    /// Surveyed anchors A0.
    pub surveyed: Vec<[f64; 2]>,
    /// True drop site.
    pub drop_site: [f64; 2],
    /// Later positions used for the offset estimate.
    pub offset_positions: Vec<[f64; 2]>,
    /// Where the fixes with the new anchor are evaluated.
    pub evaluation_point: [f64; 2],
    /// Range limit rho^m, metres.
    pub range_max_m: f64,
}

impl StudyConfig {
    /// The default set-up described in the module docs.
    pub fn paper_like(trials: u64, seed: u64) -> Self {
        Self {
            trials,
            deployments: 100,
            seed,
            ranging: RangeCalibration::PAPER,
            ranges_per_position: 10,
            surveyed: vec![[0.0, 0.0], [12.0, 0.0], [12.0, 8.0], [0.0, 8.0]],
            drop_site: [20.0, 10.0],
            offset_positions: vec![[12.0, 4.0], [18.0, 4.0], [24.0, 4.0]],
            evaluation_point: [26.0, 4.0],
            range_max_m: 60.0,
        }
    }
}

/// Why the study could not run.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StudyError {
    /// A parameter is out of range.
    #[error("invalid study parameter: {0}")]
    Invalid(String),
    /// The geometry does not make the new anchor part of the evaluation fix.
    #[error("the dropped anchor is not among the best 4 at the evaluation point")]
    AnchorUnused,
    /// A fix failed where the geometry should allow it.
    #[error("positioning failed: {0}")]
    Position(#[from] PositionError),
}

/// Mean and spread of one estimator's fixes.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct FixStats {
    /// Bias per axis [x, y], metres (RMS over deployments of the per-deployment mean error).
    pub bias_m: [f64; 2],
    /// Root mean square error of all fixes, metres (2-D).
    pub rmse_m: f64,
}

/// Results; the field names are the JSON contract of `ganpd montecarlo --json`.
#[derive(Debug, Clone, Serialize)]
pub struct StudyReport {
    pub trials: u64,
    pub deployments: u64,
    pub seed: u64,
    /// Trials that produced no result (degenerate offset geometry), left out of every figure.
    pub failed_trials: u64,
    /// (a) drop error treated as zero-mean noise.
    pub bias_uncorrected_m: [f64; 2],
    /// (b) offset estimated by LM.
    pub bias_corrected_lm_m: [f64; 2],
    /// (b') offset estimated by linearised LS.
    pub bias_corrected_ls_m: [f64; 2],
    /// (c) the anchor estimated jointly with the later positions ([`crate::nav::joint`]).
    pub bias_corrected_joint_m: [f64; 2],
    /// Control: the true anchor map.
    pub bias_true_map_m: [f64; 2],
    /// Noise floor of the bias figures: the standard error of a per-deployment mean.
    pub bias_noise_floor_m: f64,
    /// RMSE of every fix, metres, per map.
    pub fix_rmse_uncorrected_m: f64,
    pub fix_rmse_lm_m: f64,
    pub fix_rmse_ls_m: f64,
    pub fix_rmse_joint_m: f64,
    pub fix_rmse_true_map_m: f64,
    /// RMS of the drop error |delta| over deployments, metres.
    pub drop_error_rms_m: f64,
    /// RMSE of the offset estimate |delta_hat - delta|, metres.
    pub lm_rmse_m: f64,
    pub ls_rmse_m: f64,
    /// RMSE of the jointly estimated anchor position, metres.
    pub joint_rmse_m: f64,
    /// The Cramer-Rao bound of the drop site from the same measurements (the drop fix as the
    /// prior, every later range with the positions unknown): sqrt(trace(CRLB)), metres.
    pub crlb_m: f64,
    /// Efficiency of each estimator: its RMSE over `crlb_m` (1 is the bound).
    pub efficiency_lm: f64,
    pub efficiency_ls: f64,
    pub efficiency_joint: f64,
    pub joint_ns_per_solve: f64,
    /// LM time over LS time, both over every trial.
    pub lm_over_ls_time: f64,
    pub lm_ns_per_solve: f64,
    pub ls_ns_per_solve: f64,
    /// Mean LM iterations, and solves that hit the iteration limit.
    pub lm_iterations_mean: f64,
    pub lm_not_converged: u64,
    /// PDoP at the drop site (A0 only) and at the evaluation point (with the new anchor).
    pub pdop_drop_site: f64,
    pub pdop_evaluation: f64,
    pub wall_s: f64,
    pub config: StudyConfig,
}

#[derive(Default, Clone, Copy)]
struct Acc {
    sum: Vec2,
    sum2: f64,
}

impl Acc {
    fn add(&mut self, e: Vec2) {
        self.sum += e;
        self.sum2 += e.norm_squared();
    }
}

#[derive(Default)]
struct DeploymentResult {
    trials: u64,
    failed: u64,
    delta: Vec2,
    maps: [Acc; 5],
    lm_err2: f64,
    ls_err2: f64,
    joint_err2: f64,
    lm_time: Duration,
    ls_time: Duration,
    joint_time: Duration,
    lm_iters: u64,
    lm_not_converged: u64,
}

const MAP_SLAM: usize = 0;
const MAP_LM: usize = 1;
const MAP_LS: usize = 2;
const MAP_TRUE: usize = 3;
const MAP_JOINT: usize = 4;

/// The Cramer-Rao bound of the new anchor: information over (p_1..p_m, a) from the ranges to
/// the surveyed anchors at each later position (sigma), the averaged range from each to the
/// new anchor (sigma / sqrt(samples)) and the drop fix's information on a; the anchor block of
/// its inverse.
fn crlb(
    a0: &[Vec2],
    drop: Vec2,
    positions: &[Vec2],
    sigma: f64,
    samples: u32,
    xi: Matrix2<f64>,
) -> Matrix2<f64> {
    let m = positions.len();
    let n = 2 * m + 2;
    let mut h = DMatrix::<f64>::zeros(n, n);
    let ai = 2 * m;
    for (j, p) in positions.iter().enumerate() {
        for a in a0 {
            let u = (p - a).normalize();
            let blk = u * u.transpose() / (sigma * sigma);
            let mut v = h.view_mut((2 * j, 2 * j), (2, 2));
            v += blk;
        }
        let u = (p - drop).normalize();
        let blk = u * u.transpose() * f64::from(samples) / (sigma * sigma);
        for (r, c, sgn) in [
            (2 * j, 2 * j, 1.0),
            (ai, ai, 1.0),
            (2 * j, ai, -1.0),
            (ai, 2 * j, -1.0),
        ] {
            let mut v = h.view_mut((r, c), (2, 2));
            v += blk * sgn;
        }
    }
    let prior = xi.try_inverse().unwrap_or_else(Matrix2::zeros);
    let mut v = h.view_mut((ai, ai), (2, 2));
    v += prior;
    let inv = h
        .try_inverse()
        .unwrap_or_else(|| DMatrix::from_element(n, n, f64::INFINITY));
    let c = inv.view((ai, ai), (2, 2));
    Matrix2::new(c[(0, 0)], c[(0, 1)], c[(1, 0)], c[(1, 1)])
}

fn ranges_to(
    anchors_true: &[Vec2],
    anchors_believed: &[Vec2],
    s: Vec2,
    cal: &RangeCalibration,
    rng: &mut ChaCha8Rng,
    out: &mut Vec<RangeObs>,
) {
    out.clear();
    let sigma = cal.corrected_sigma();
    for (t, b) in anchors_true.iter().zip(anchors_believed) {
        let measured = cal.sample((s - t).norm(), rng);
        out.push(RangeObs {
            anchor: *b,
            range_m: cal.correct(measured),
            sigma_m: sigma,
        });
    }
}

/// Run the study; `progress` is called with the number of trials each finished chunk adds.
pub fn run(cfg: &StudyConfig, progress: &(dyn Fn(u64) + Sync)) -> Result<StudyReport, StudyError> {
    if cfg.trials == 0 || cfg.deployments == 0 || cfg.deployments > cfg.trials {
        return Err(StudyError::Invalid(format!(
            "need trials >= deployments >= 1 (trials {}, deployments {})",
            cfg.trials, cfg.deployments
        )));
    }
    if cfg.surveyed.len() < 3 {
        return Err(StudyError::Invalid("at least 3 surveyed anchors".into()));
    }
    if cfg.offset_positions.len() < 3 {
        return Err(StudyError::Invalid("at least 3 offset positions".into()));
    }
    if cfg.ranges_per_position == 0 {
        return Err(StudyError::Invalid(
            "ranges_per_position must be >= 1".into(),
        ));
    }
    let a0: Vec<Vec2> = cfg.surveyed.iter().map(|p| v2(p[0], p[1])).collect();
    let drop = v2(cfg.drop_site[0], cfg.drop_site[1]);
    let eval = v2(cfg.evaluation_point[0], cfg.evaluation_point[1]);
    // The evaluation fix uses the best 4 of A0 and the new anchor (planned on the true map).
    let mut all = a0.clone();
    all.push(drop);
    let subset = best_subset(&all, eval, cfg.range_max_m).ok_or(StudyError::AnchorUnused)?;
    let new_index = a0.len();
    if !subset.indices.contains(&new_index) {
        return Err(StudyError::AnchorUnused);
    }
    let eval_a0: Vec<usize> = subset
        .indices
        .iter()
        .copied()
        .filter(|&i| i != new_index)
        .collect();
    let started = Instant::now();
    let per = cfg.trials / cfg.deployments;
    let extra = cfg.trials % cfg.deployments;
    let results: Vec<Result<DeploymentResult, StudyError>> = (0..cfg.deployments)
        .into_par_iter()
        .map(|d| {
            let n = per + u64::from(d < extra);
            deployment(cfg, &a0, drop, eval, &eval_a0, d, n, progress)
        })
        .collect();
    let results: Vec<DeploymentResult> = results.into_iter().collect::<Result<_, _>>()?;
    let wall_s = started.elapsed().as_secs_f64();

    let ok: u64 = results.iter().map(|r| r.trials).sum();
    let failed: u64 = results.iter().map(|r| r.failed).sum();
    let okf = ok.max(1) as f64;
    let stats = |m: usize| -> FixStats {
        let mut b2 = [0.0, 0.0];
        let mut sum2 = 0.0;
        for r in &results {
            let t = r.trials.max(1) as f64;
            b2[0] += (r.maps[m].sum.x / t).powi(2);
            b2[1] += (r.maps[m].sum.y / t).powi(2);
            sum2 += r.maps[m].sum2;
        }
        let g = results.len() as f64;
        FixStats {
            bias_m: [(b2[0] / g).sqrt(), (b2[1] / g).sqrt()],
            rmse_m: (sum2 / okf).sqrt(),
        }
    };
    let [slam, lm, ls, truth, joint] = [MAP_SLAM, MAP_LM, MAP_LS, MAP_TRUE, MAP_JOINT].map(stats);
    let joint_time: Duration = results.iter().map(|r| r.joint_time).sum();
    let positions: Vec<Vec2> = cfg
        .offset_positions
        .iter()
        .map(|p| v2(p[0], p[1]))
        .collect();
    let sigma = cfg.ranging.corrected_sigma();
    let mut drop_obs = Vec::new();
    for a in &a0 {
        drop_obs.push(RangeObs {
            anchor: *a,
            range_m: (drop - a).norm(),
            sigma_m: sigma,
        });
    }
    let xi = wls(&drop_obs)?.covariance;
    let bound = crlb(&a0, drop, &positions, sigma, cfg.ranges_per_position, xi)
        .trace()
        .sqrt();
    let rmse = |e2: f64| (e2 / okf).sqrt();
    let lm_rmse = rmse(results.iter().map(|r| r.lm_err2).sum::<f64>());
    let ls_rmse = rmse(results.iter().map(|r| r.ls_err2).sum::<f64>());
    let joint_rmse = rmse(results.iter().map(|r| r.joint_err2).sum::<f64>());
    let lm_time: Duration = results.iter().map(|r| r.lm_time).sum();
    let ls_time: Duration = results.iter().map(|r| r.ls_time).sum();
    let per_dep = per.max(1) as f64;
    // Per-axis standard error of a deployment mean with the true map.
    let floor = truth.rmse_m / std::f64::consts::SQRT_2 / per_dep.sqrt();
    let mut with_new = a0.clone();
    with_new.push(drop);
    Ok(StudyReport {
        trials: cfg.trials,
        deployments: cfg.deployments,
        seed: cfg.seed,
        failed_trials: failed,
        bias_uncorrected_m: slam.bias_m,
        bias_corrected_lm_m: lm.bias_m,
        bias_corrected_ls_m: ls.bias_m,
        bias_corrected_joint_m: joint.bias_m,
        bias_true_map_m: truth.bias_m,
        bias_noise_floor_m: floor,
        fix_rmse_uncorrected_m: slam.rmse_m,
        fix_rmse_lm_m: lm.rmse_m,
        fix_rmse_ls_m: ls.rmse_m,
        fix_rmse_joint_m: joint.rmse_m,
        fix_rmse_true_map_m: truth.rmse_m,
        drop_error_rms_m: (results.iter().map(|r| r.delta.norm_squared()).sum::<f64>()
            / results.len() as f64)
            .sqrt(),
        lm_rmse_m: lm_rmse,
        ls_rmse_m: ls_rmse,
        joint_rmse_m: joint_rmse,
        crlb_m: bound,
        efficiency_lm: lm_rmse / bound,
        efficiency_ls: ls_rmse / bound,
        efficiency_joint: joint_rmse / bound,
        joint_ns_per_solve: joint_time.as_nanos() as f64 / okf,
        lm_over_ls_time: lm_time.as_secs_f64() / ls_time.as_secs_f64().max(1e-12),
        lm_ns_per_solve: lm_time.as_nanos() as f64 / okf,
        ls_ns_per_solve: ls_time.as_nanos() as f64 / okf,
        lm_iterations_mean: results.iter().map(|r| r.lm_iters).sum::<u64>() as f64 / okf,
        lm_not_converged: results.iter().map(|r| r.lm_not_converged).sum(),
        pdop_drop_site: best_pdop(&a0, drop, cfg.range_max_m),
        pdop_evaluation: subset.pdop,
        wall_s,
        config: cfg.clone(),
    })
}

/// The report as a human-readable table.
pub fn render(r: &StudyReport) -> String {
    let cm = |v: [f64; 2]| format!("{:>8.2} {:>8.2}", v[0] * 100.0, v[1] * 100.0);
    let mut s = String::new();
    s += &format!(
        "Monte Carlo study: {} trials over {} deployments, seed {}, sigma {:.3} m ({:.1} s)\n",
        r.trials, r.deployments, r.seed, r.config.ranging.sigma_m, r.wall_s
    );
    s += &format!(
        "PDoP at drop site {:.2}, at evaluation point {:.2}; drop error RMS {:.2} cm\n\n",
        r.pdop_drop_site,
        r.pdop_evaluation,
        r.drop_error_rms_m * 100.0
    );
    s += "map used for the fix                  bias x   bias y [cm]  fix RMSE [cm]\n";
    s += &format!(
        "(a) drop error as zero-mean noise   {}  {:>12.2}\n",
        cm(r.bias_uncorrected_m),
        r.fix_rmse_uncorrected_m * 100.0
    );
    s += &format!(
        "(b) offset estimated by LM          {}  {:>12.2}\n",
        cm(r.bias_corrected_lm_m),
        r.fix_rmse_lm_m * 100.0
    );
    s += &format!(
        "(b') offset estimated by LS         {}  {:>12.2}\n",
        cm(r.bias_corrected_ls_m),
        r.fix_rmse_ls_m * 100.0
    );
    s += &format!(
        "(c) estimated jointly (nav::joint)  {}  {:>12.2}\n",
        cm(r.bias_corrected_joint_m),
        r.fix_rmse_joint_m * 100.0
    );
    s += &format!(
        "control: true anchor map            {}  {:>12.2}\n",
        cm(r.bias_true_map_m),
        r.fix_rmse_true_map_m * 100.0
    );
    s += &format!(
        "noise floor of the bias figures: {:.2} cm\n\n",
        r.bias_noise_floor_m * 100.0
    );
    s += &format!(
        "offset RMSE: LM {:.2} cm, LS {:.2} cm; LM {:.0} ns, LS {:.0} ns per solve: LM/LS time {:.1}\n",
        r.lm_rmse_m * 100.0,
        r.ls_rmse_m * 100.0,
        r.lm_ns_per_solve,
        r.ls_ns_per_solve,
        r.lm_over_ls_time
    );
    s += &format!(
        "drop site: CRLB {:.2} cm; RMSE LM {:.2} cm, LS {:.2} cm, joint {:.2} cm; efficiency (RMSE/CRLB) LM {:.2}, LS {:.2}, joint {:.2}; joint {:.0} ns per solve\n",
        r.crlb_m * 100.0,
        r.lm_rmse_m * 100.0,
        r.ls_rmse_m * 100.0,
        r.joint_rmse_m * 100.0,
        r.efficiency_lm,
        r.efficiency_ls,
        r.efficiency_joint,
        r.joint_ns_per_solve
    );
    s += &format!(
        "LM iterations mean {:.1}, not converged {}, failed trials {}\n",
        r.lm_iterations_mean, r.lm_not_converged, r.failed_trials
    );
    s
}

const CHUNK: usize = 1024;

/// The dropped anchor's id in the joint estimator (A0 are 0, 1, ...).
const NEW_ANCHOR: u16 = u16::MAX;

#[allow(clippy::too_many_arguments)]
fn deployment(
    cfg: &StudyConfig,
    a0: &[Vec2],
    drop: Vec2,
    eval: Vec2,
    eval_a0: &[usize],
    index: u64,
    trials: u64,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<DeploymentResult, StudyError> {
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    rng.set_stream(index);
    let cal = cfg.ranging;
    let sigma = cal.corrected_sigma();
    let mut obs = Vec::with_capacity(8);
    // The drop: the anchor goes where the drone believes it is.
    ranges_to(a0, a0, drop, &cal, &mut rng, &mut obs);
    let drop_fix: Fix = wls(&obs)?;
    let a_hat = drop_fix.position;
    let delta = a_hat - drop;
    let positions: Vec<Vec2> = cfg
        .offset_positions
        .iter()
        .map(|p| v2(p[0], p[1]))
        .collect();
    let eval_true: Vec<Vec2> = eval_a0.iter().map(|&i| a0[i]).chain([drop]).collect();
    let mut res = DeploymentResult {
        delta,
        ..Default::default()
    };
    let lm_opts = LmOptions::default();
    let mut chunk_obs: Vec<[OffsetObservation; 8]> = Vec::with_capacity(CHUNK);
    // The same measurements for the joint estimator: per later position its fix (the first
    // guess) and the ranges to A0 with the averaged range to the new anchor.
    let mut chunk_joint: Vec<Vec<(Vec2, Vec<JointRange>)>> = Vec::with_capacity(CHUNK);
    let mut joint_out = Vec::with_capacity(CHUNK);
    let joint_settings = JointSettings {
        iterations: 5,
        release_sigma_m: 0.0,
        ..JointSettings::default()
    };
    let info = |id: u16| -> Option<AnchorInfo> {
        if id == NEW_ANCHOR {
            // The drop fix is made against the surveyed anchors alone, so its error owes
            // nothing to any estimate: the default (`auto`) takes it as an independent prior,
            // the exact model here.
            Some(AnchorInfo::Dropped {
                position: a_hat,
                covariance: drop_fix.covariance,
                independent: true,
            })
        } else {
            a0.get(usize::from(id)).map(|a| AnchorInfo::Surveyed(*a))
        }
    };
    let mut ls_out = Vec::with_capacity(CHUNK);
    let mut lm_out = Vec::with_capacity(CHUNK);
    let mut samples = vec![0.0; cfg.ranges_per_position as usize];
    let m = positions.len().min(8);
    let mut remaining = trials;
    while remaining > 0 {
        let n = remaining.min(CHUNK as u64) as usize;
        remaining -= n as u64;
        chunk_obs.clear();
        chunk_joint.clear();
        // Later positions: a fix from A0 and averaged ranges to the new anchor.
        for _ in 0..n {
            let mut o = [OffsetObservation {
                position: Vec2::zeros(),
                range_m: 0.0,
                samples: 0,
            }; 8];
            let mut epochs = Vec::with_capacity(m);
            for (j, p) in positions.iter().take(m).enumerate() {
                ranges_to(a0, a0, *p, &cal, &mut rng, &mut obs);
                let fix = wls(&obs)?;
                let d = (p - drop).norm();
                for s in samples.iter_mut() {
                    *s = cal.correct(cal.sample(d, &mut rng));
                }
                o[j] = OffsetObservation::from_ranges(fix.position, &samples)
                    .expect("samples are finite");
                let mut rs: Vec<JointRange> = obs
                    .iter()
                    .enumerate()
                    .map(|(i, r)| JointRange {
                        id: i as u16,
                        range_m: r.range_m,
                        sigma_m: r.sigma_m,
                    })
                    .collect();
                rs.push(JointRange {
                    id: NEW_ANCHOR,
                    range_m: o[j].range_m,
                    sigma_m: sigma / f64::from(o[j].samples).sqrt(),
                });
                epochs.push((fix.position, rs));
            }
            chunk_obs.push(o);
            chunk_joint.push(epochs);
        }
        // Time each solver over the whole chunk, so the clock costs nothing per solve.
        ls_out.clear();
        let t = Instant::now();
        for o in &chunk_obs {
            ls_out.push(estimate_offset_ls(a_hat, &o[..m]).ok());
        }
        res.ls_time += t.elapsed();
        lm_out.clear();
        let t = Instant::now();
        for o in &chunk_obs {
            lm_out.push(estimate_offset_lm(a_hat, &o[..m], &lm_opts).ok());
        }
        res.lm_time += t.elapsed();
        joint_out.clear();
        let t = Instant::now();
        for epochs in &chunk_joint {
            let mut est = JointEstimator::new(joint_settings);
            let mut last = None;
            for (j, (fix, rs)) in epochs.iter().enumerate() {
                // Positions 10 s apart: the motion factor says next to nothing.
                let u = est.update(j as f64 * 10.0, *fix, None, rs, info);
                last = u
                    .active
                    .iter()
                    .find(|e| e.id == NEW_ANCHOR)
                    .map(|e| e.position);
            }
            joint_out.push(last);
        }
        res.joint_time += t.elapsed();
        for k in 0..n {
            let (Some(ls), Some(lm), Some(joint)) = (ls_out[k], lm_out[k], joint_out[k]) else {
                res.failed += 1;
                continue;
            };
            res.trials += 1;
            res.lm_iters += u64::from(lm.iterations);
            res.lm_not_converged += u64::from(!lm.converged());
            res.lm_err2 += (lm.delta - delta).norm_squared();
            res.ls_err2 += (ls.delta - delta).norm_squared();
            res.joint_err2 += (joint - drop).norm_squared();
            // One set of ranges at the evaluation point, shared by the four maps.
            ranges_to(&eval_true, &eval_true, eval, &cal, &mut rng, &mut obs);
            let last = obs.len() - 1;
            let mut fix_with = |anchor: Vec2, sigma_new: f64| -> Result<Vec2, StudyError> {
                obs[last].anchor = anchor;
                obs[last].sigma_m = sigma_new;
                Ok(wls(&obs)?.position - eval)
            };
            res.maps[MAP_TRUE].add(fix_with(drop, sigma)?);
            // (a): a_hat taken as truth, its drop error as extra zero-mean noise
            // sigma_eta^2 = sigma^2 + F Xi F^T, F the bearing at the current estimate.
            let first = fix_with(a_hat, sigma)? + eval;
            let f = (first - a_hat)
                .try_normalize(0.0)
                .unwrap_or_else(|| v2(1.0, 0.0));
            let infl = (sigma * sigma + (f.transpose() * drop_fix.covariance * f)[(0, 0)]).sqrt();
            res.maps[MAP_SLAM].add(fix_with(a_hat, infl)?);
            res.maps[MAP_LM].add(fix_with(lm.corrected(a_hat), sigma)?);
            res.maps[MAP_LS].add(fix_with(ls.corrected(a_hat), sigma)?);
            res.maps[MAP_JOINT].add(fix_with(joint, sigma)?);
        }
        progress(n as u64);
    }
    Ok(res)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn deterministic_and_corrects_the_bias() {
        let cfg = StudyConfig {
            deployments: 40,
            ..StudyConfig::paper_like(40_000, 11)
        };
        let a = run(&cfg, &|_| {}).unwrap();
        let b = run(&cfg, &|_| {}).unwrap();
        assert_eq!(a.bias_uncorrected_m, b.bias_uncorrected_m);
        assert_eq!(a.lm_rmse_m, b.lm_rmse_m);
        assert_eq!(a.failed_trials, 0);
        let unc = a.bias_uncorrected_m[0].hypot(a.bias_uncorrected_m[1]);
        let lm = a.bias_corrected_lm_m[0].hypot(a.bias_corrected_lm_m[1]);
        assert!(unc > 5.0 * lm, "uncorrected {unc} vs LM {lm}");
        // The corrected maps are as unbiased as the true map, within sampling noise.
        let truth = a.bias_true_map_m[0].hypot(a.bias_true_map_m[1]);
        assert!(
            lm < 2.0 * truth + 4.0 * a.bias_noise_floor_m,
            "LM {lm} vs true map {truth}"
        );
        // The offset estimate is of the drop error's order, not wild.
        assert!(a.lm_rmse_m < 2.0 * a.drop_error_rms_m);
        assert!(a.lm_iterations_mean >= 1.0 && a.lm_not_converged == 0);
        // The joint estimate uses the drop fix and the later fixes' own uncertainty: at the
        // bound within 20 % (issue 13's target), and better than LM, which treats the later
        // fixes as known.
        assert!(
            a.crlb_m > 0.0 && a.crlb_m < a.drop_error_rms_m,
            "{}",
            a.crlb_m
        );
        assert!(
            a.efficiency_joint <= 1.2,
            "joint efficiency {}",
            a.efficiency_joint
        );
        assert!(
            a.joint_rmse_m < a.lm_rmse_m,
            "joint {} LM {}",
            a.joint_rmse_m,
            a.lm_rmse_m
        );
        let joint = a.bias_corrected_joint_m[0].hypot(a.bias_corrected_joint_m[1]);
        assert!(
            joint < 2.0 * truth + 4.0 * a.bias_noise_floor_m,
            "joint {joint} vs true map {truth}"
        );
    }

    #[test]
    fn rejects_bad_parameters() {
        let mut cfg = StudyConfig::paper_like(10, 1);
        assert!(matches!(run(&cfg, &|_| {}), Err(StudyError::Invalid(_))));
        cfg.deployments = 1;
        cfg.evaluation_point = [6.0, 4.0];
        assert_eq!(run(&cfg, &|_| {}).unwrap_err(), StudyError::AnchorUnused);
    }
}
