//! Fitting the ranging model (bias = a + b d, sigma) from (true distance, measured range)
//! samples, as the paper's Type A analysis (Table StatProp) does.
//!
//! Input is CSV text: `true_distance_m,measured_m[,anchor]`, one sample per line; a header
//! line, blank lines and `#` comments are skipped. Without an anchor column every sample
//! belongs to the anchor `all`. Errors name the source, line and column.

use crate::math::ranging::RangeCalibration;
use serde::Serialize;
use std::collections::BTreeMap;
use std::fmt::Write as _;

/// One calibration sample.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    /// Anchor short address (or `all`).
    pub anchor: String,
    /// Surveyed true distance, metres.
    pub true_m: f64,
    /// Range the DWM1001 reported, metres.
    pub measured_m: f64,
}

/// A malformed calibration file.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CalibrationError {
    /// A field is not a finite number or is missing.
    #[error("{source_name}:{line}: column {column}: {what}")]
    Parse {
        source_name: String,
        line: usize,
        column: usize,
        what: String,
    },
    /// Too few samples for an anchor to fit a model.
    #[error("{source_name}: anchor {anchor}: {got} samples, at least 3 are needed")]
    TooFewSamples {
        source_name: String,
        anchor: String,
        got: usize,
    },
}

/// Parse calibration CSV text; `source_name` names the file in errors.
pub fn parse_samples(source_name: &str, text: &str) -> Result<Vec<Sample>, CalibrationError> {
    let mut out = Vec::new();
    for (i, raw) in text.lines().enumerate() {
        let line = i + 1;
        let body = raw.split('#').next().unwrap_or("").trim();
        if body.is_empty() {
            continue;
        }
        let fields: Vec<&str> = body.split(',').map(str::trim).collect();
        let err = |column: usize, what: String| CalibrationError::Parse {
            source_name: source_name.to_string(),
            line,
            column,
            what,
        };
        // A header: the first non-empty line whose first field is not a number.
        if out.is_empty()
            && fields[0].parse::<f64>().is_err()
            && fields[0].chars().any(char::is_alphabetic)
        {
            continue;
        }
        if fields.len() < 2 || fields.len() > 3 {
            return Err(err(
                1,
                format!(
                    "expected 2 or 3 fields (true_distance_m,measured_m[,anchor]), found {}",
                    fields.len()
                ),
            ));
        }
        let num = |column: usize| -> Result<f64, CalibrationError> {
            let f = fields[column - 1];
            match f.parse::<f64>() {
                Ok(v) if v.is_finite() && v >= 0.0 => Ok(v),
                Ok(v) => Err(err(
                    column,
                    format!("{v} is not a finite non-negative distance"),
                )),
                Err(_) => Err(err(column, format!("`{f}` is not a number"))),
            }
        };
        let true_m = num(1)?;
        let measured_m = num(2)?;
        let anchor = fields.get(2).map_or("all", |s| s).to_string();
        if anchor.is_empty() {
            return Err(err(3, "empty anchor id".into()));
        }
        out.push(Sample {
            anchor,
            true_m,
            measured_m,
        });
    }
    Ok(out)
}

/// Bias and noise at one surveyed distance (a row of Table StatProp).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DistanceRow {
    /// True distance, metres.
    pub distance_m: f64,
    /// Samples at that distance.
    pub samples: usize,
    /// Mean of measured - true, metres.
    pub bias_m: f64,
    /// Sample standard deviation of the measured range, metres.
    pub sigma_m: f64,
}

/// The fitted model of one anchor.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AnchorFit {
    /// Anchor short address, or `all`.
    pub anchor: String,
    /// Number of samples.
    pub samples: usize,
    /// The fitted a, b and sigma (residual standard deviation about the line).
    pub calibration: RangeCalibration,
    /// Root mean square of the residuals after correction, metres.
    pub residual_rms_m: f64,
    /// Per-distance table.
    pub rows: Vec<DistanceRow>,
}

/// Fit a + b d by ordinary least squares on the errors of each anchor's samples; sigma is the
/// residual standard deviation (n - 2 degrees of freedom). With a single surveyed distance the
/// slope is not observable and is set to 0.
pub fn fit(source_name: &str, samples: &[Sample]) -> Result<Vec<AnchorFit>, CalibrationError> {
    let mut by_anchor: BTreeMap<&str, Vec<&Sample>> = BTreeMap::new();
    for s in samples {
        by_anchor.entry(&s.anchor).or_default().push(s);
    }
    if by_anchor.is_empty() {
        return Err(CalibrationError::TooFewSamples {
            source_name: source_name.into(),
            anchor: "all".into(),
            got: 0,
        });
    }
    let mut fits = Vec::new();
    for (anchor, ss) in by_anchor {
        let n = ss.len();
        if n < 3 {
            return Err(CalibrationError::TooFewSamples {
                source_name: source_name.into(),
                anchor: anchor.into(),
                got: n,
            });
        }
        let nf = n as f64;
        let md = ss.iter().map(|s| s.true_m).sum::<f64>() / nf;
        let me = ss.iter().map(|s| s.measured_m - s.true_m).sum::<f64>() / nf;
        let sxx: f64 = ss.iter().map(|s| (s.true_m - md).powi(2)).sum();
        let sxy: f64 = ss
            .iter()
            .map(|s| (s.true_m - md) * (s.measured_m - s.true_m - me))
            .sum();
        let b = if sxx > 1e-12 * nf { sxy / sxx } else { 0.0 };
        let a = me - b * md;
        let dof = if b == 0.0 { n - 1 } else { n - 2 };
        let ssr: f64 = ss
            .iter()
            .map(|s| (s.measured_m - s.true_m - a - b * s.true_m).powi(2))
            .sum();
        let sigma = (ssr / dof as f64).sqrt();
        let cal = RangeCalibration {
            bias_m: a,
            bias_per_m: b,
            sigma_m: sigma,
        };
        let residual_rms_m = (ss
            .iter()
            .map(|s| (cal.correct(s.measured_m) - s.true_m).powi(2))
            .sum::<f64>()
            / nf)
            .sqrt();
        // Group by distance at millimetre resolution.
        let mut groups: BTreeMap<i64, Vec<&Sample>> = BTreeMap::new();
        for s in &ss {
            groups
                .entry((s.true_m * 1000.0).round() as i64)
                .or_default()
                .push(s);
        }
        let rows = groups
            .into_values()
            .map(|g| {
                let k = g.len() as f64;
                let d = g.iter().map(|s| s.true_m).sum::<f64>() / k;
                let mm = g.iter().map(|s| s.measured_m).sum::<f64>() / k;
                let var = if g.len() > 1 {
                    g.iter().map(|s| (s.measured_m - mm).powi(2)).sum::<f64>() / (k - 1.0)
                } else {
                    0.0
                };
                DistanceRow {
                    distance_m: d,
                    samples: g.len(),
                    bias_m: mm - d,
                    sigma_m: var.sqrt(),
                }
            })
            .collect();
        fits.push(AnchorFit {
            anchor: anchor.to_string(),
            samples: n,
            calibration: cal,
            residual_rms_m,
            rows,
        });
    }
    Ok(fits)
}

/// A table like the paper's Table StatProp, then the fitted line, per anchor.
pub fn render_table(fits: &[AnchorFit]) -> String {
    let mut s = String::new();
    for f in fits {
        let _ = writeln!(s, "anchor {} ({} samples)", f.anchor, f.samples);
        let _ = writeln!(
            s,
            "  {:>10}  {:>8}  {:>9}  {:>10}",
            "rho [m]", "samples", "bias [m]", "sigma [m]"
        );
        for r in &f.rows {
            let _ = writeln!(
                s,
                "  {:>10.3}  {:>8}  {:>9.4}  {:>10.4}",
                r.distance_m, r.samples, r.bias_m, r.sigma_m
            );
        }
        let c = f.calibration;
        let _ = writeln!(
            s,
            "  fit: bias = {:.4} + {:.4} * d m, sigma = {:.4} m, residual rms after correction {:.4} m",
            c.bias_m, c.bias_per_m, c.sigma_m, f.residual_rms_m
        );
    }
    s
}

/// The config snippet that applies the fits (`all` becomes the default calibration).
pub fn render_config(fits: &[AnchorFit]) -> String {
    let mut s = String::new();
    for f in fits {
        let c = f.calibration;
        if f.anchor == "all" {
            let _ = writeln!(s, "[ranging.calibration]");
        } else {
            let _ = writeln!(s, "[ranging.anchor_calibration.\"{}\"]", f.anchor);
        }
        let _ = writeln!(
            s,
            "bias_m = {:.5}\nbias_per_m = {:.5}\nsigma_m = {:.5}\n",
            c.bias_m, c.bias_per_m, c.sigma_m
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn recovers_the_model() {
        let truth = RangeCalibration::PAPER;
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut csv = String::from("true_distance_m,measured_m,anchor\n# survey\n");
        for d in [1.0, 3.0, 7.0, 12.0] {
            for _ in 0..3000 {
                let _ = writeln!(csv, "{d},{:.4},1151", truth.sample(d, &mut rng));
            }
        }
        let samples = parse_samples("t.csv", &csv).unwrap();
        assert_eq!(samples.len(), 12000);
        let fits = fit("t.csv", &samples).unwrap();
        assert_eq!(fits.len(), 1);
        let c = fits[0].calibration;
        assert!((c.bias_m - 0.04).abs() < 2e-3, "{c:?}");
        assert!((c.bias_per_m - 0.02).abs() < 3e-4, "{c:?}");
        assert!((c.sigma_m - 0.03).abs() < 1e-3, "{c:?}");
        assert_eq!(fits[0].rows.len(), 4);
        assert!((fits[0].rows[1].bias_m - 0.10).abs() < 3e-3);
        let table = render_table(&fits);
        assert!(table.contains("anchor 1151"));
        let cfg = render_config(&fits);
        assert!(cfg.contains("[ranging.anchor_calibration.\"1151\"]"));
    }

    #[test]
    fn errors_name_line_and_column() {
        let e = parse_samples("f.csv", "d,m\n1.0,1.05\n2.0,abc\n").unwrap_err();
        assert_eq!(e.to_string(), "f.csv:3: column 2: `abc` is not a number");
        let e = parse_samples("f.csv", "1.0,inf\n").unwrap_err();
        assert!(e.to_string().starts_with("f.csv:1: column 2:"));
        let e = parse_samples("f.csv", "1.0\n").unwrap_err();
        assert!(e.to_string().contains("expected 2 or 3 fields"));
        let s = parse_samples("f.csv", "1.0,1.1\n2,2.1\n").unwrap();
        assert!(matches!(
            fit("f.csv", &s),
            Err(CalibrationError::TooFewSamples { got: 2, .. })
        ));
    }
}
