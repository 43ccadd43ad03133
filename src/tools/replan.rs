//! `ganpd replan LOG [--id N] [--margin X] [--range-margin M]`: repeat the planner's calls from a flight record.
//!
//! Every `plan_request` record carries the planner's inputs but the path (the `start` record
//! before it has that): believed anchors, path index, budget, seed, limits, the planner and its
//! settings, and how far an earlier plan verified. The planner is a pure function of them, so
//! replaying a request must give the recorded `plan_result` bit for bit; `--margin` asks "what
//! if" with another margin. Without `--id` every request is replayed and compared (a check of
//! determinism and of a planner change against flown data); with it, one request is shown in
//! full: its outcome and the PDoP of every horizon point with the anchors before and after.

use crate::math::geometry::Vec2;
use crate::planner::{self, PlanOutcome, PlanRequest, PlannerKind};
use crate::record::{self, Record};
use std::fmt::Write as _;
use std::path::Path;
use std::sync::Arc;

/// What the flight recorded as a request's result: its outcome label and its sites.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedResult {
    pub outcome: String,
    pub sites: Vec<Vec2>,
}

/// One recorded request, rebuilt.
#[derive(Debug, Clone)]
pub struct Recorded {
    pub id: u64,
    pub t: f64,
    pub request: PlanRequest,
    /// The `plan_result` record of the same id, if the flight got that far.
    pub result: Option<RecordedResult>,
}

/// A replayed request.
#[derive(Debug, Clone)]
pub struct Replayed {
    pub recorded: Recorded,
    /// The request as replayed (the recorded one, or with the what-if margin).
    pub request: PlanRequest,
    pub outcome: PlanOutcome,
    /// Whether the replay's outcome label and sites equal the recorded ones (None: no result
    /// was recorded).
    pub same: Option<bool>,
}

/// Read every `plan_request` of the record at `log` (and its `plan_result`). A
/// `plan_request` line that does not read (a record of an older ganpd without the planner's
/// settings, say) is an error naming the line; other unreadable lines (one cut by a kill) are
/// skipped, as `review` does.
pub fn read(log: &Path) -> Result<Vec<Recorded>, String> {
    let name = log.display().to_string();
    let file = record::read_file(log)?;
    if let Some(u) = file
        .unread
        .iter()
        .find(|u| u.kind.as_deref() == Some("plan_request"))
    {
        return Err(format!(
            "{name}:{}: `plan_request` cannot be replayed ({}); records before ganpd 0.1 of 2026-12-12 have no planner `settings`",
            u.line, u.error
        ));
    }
    let mut path: Option<Arc<[Vec2]>> = None;
    let mut out: Vec<Recorded> = Vec::new();
    for (line, r) in file.records {
        match r {
            Record::Start { path: p, .. } => {
                path = Some(p.iter().map(|q| Vec2::new(q[0], q[1])).collect());
            }
            Record::PlanRequest { t, id, request, .. } => {
                let path = path.clone().ok_or_else(|| {
                    format!("{name}:{line}: `plan_request` before any `start` record")
                })?;
                let mut request = *request;
                if request.index >= path.len() {
                    return Err(format!(
                        "{name}:{line}: `plan_request` {id} at path index {}, but the path has {} points",
                        request.index,
                        path.len()
                    ));
                }
                request.path = path;
                out.push(Recorded {
                    id,
                    t,
                    request,
                    result: None,
                });
            }
            Record::PlanResult {
                id, outcome, sites, ..
            } => {
                if let Some(r) = out.iter_mut().rev().find(|r| r.id == id) {
                    r.result = Some(RecordedResult {
                        outcome,
                        sites: sites.iter().map(|q| Vec2::new(q[0], q[1])).collect(),
                    });
                }
            }
            _ => {}
        }
    }
    Ok(out)
}

/// The sites of a plan in drop order.
pub fn sites(outcome: &PlanOutcome) -> Vec<Vec2> {
    match outcome {
        PlanOutcome::Plan(p) => p.manoeuvre.sites().collect(),
        _ => Vec::new(),
    }
}

/// What to change in a recorded request before replaying it (nothing by default).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct WhatIf {
    /// The PDoP margin (fraction of p^m on path points).
    pub margin: Option<f64>,
    /// The planner's range margin under rho^m, metres.
    pub range_margin_m: Option<f64>,
}

/// Replay one recorded request, with the limits `what_if` names replaced.
pub fn replay(rec: &Recorded, what_if: &WhatIf) -> Replayed {
    let mut req = rec.request.clone();
    if let Some(m) = what_if.margin {
        req.limits.margin = m;
        if let PlannerKind::Ganp(g) = &mut req.planner {
            g.margin = m;
        }
    }
    if let Some(r) = what_if.range_margin_m {
        req.limits.range_margin_m = r;
    }
    let outcome = planner::plan(&req);
    let same = rec.result.as_ref().map(|r| {
        let now = sites(&outcome);
        r.outcome == outcome.label()
            && r.sites.len() == now.len()
            && r.sites.iter().zip(&now).all(|(a, b)| (a - b).norm() < 1e-9)
    });
    Replayed {
        recorded: rec.clone(),
        request: req,
        outcome,
        same,
    }
}

/// One line per replayed request.
pub fn summary_table(all: &[Replayed]) -> String {
    let mut s = String::from("  id        t  index  recorded -> replayed\n");
    for r in all {
        let rec = r
            .recorded
            .result
            .as_ref()
            .map_or("(no result recorded)", |r| r.outcome.as_str());
        let now = r.outcome.label();
        let mark = match r.same {
            Some(true) => "same",
            Some(false) => "DIFFERS",
            None => "-",
        };
        let _ = writeln!(
            s,
            "{:>4} {:>8.1} {:>6}  [{mark}] {rec}{}",
            r.recorded.id,
            r.recorded.t,
            r.recorded.request.index,
            if r.same == Some(true) {
                String::new()
            } else {
                format!(" -> {now}")
            }
        );
    }
    s
}

/// One request in full: inputs, outcome, and the horizon's PDoP before and after the plan.
pub fn detail(r: &Replayed) -> String {
    let req = &r.request;
    let mut s = String::new();
    let q = req.path[req.index];
    let _ = writeln!(
        s,
        "plan_request {} at t {:.2} s: q_{} ({:.2}, {:.2}) of {} points, {} anchors in the map, budget {}, seed {}",
        r.recorded.id,
        r.recorded.t,
        req.index,
        q.x,
        q.y,
        req.path.len(),
        req.anchors.len(),
        req.budget,
        req.seed
    );
    let _ = writeln!(
        s,
        "limits: p^m {:.3}, margin {:.3} (path limit {:.3}), p* {:.3}, rho^m {:.0} m (planned within {:.1} m), selection {:?}, verified until {}",
        req.limits.pdop_max,
        req.limits.margin,
        req.limits.path_limit(),
        req.limits.detour_limit(),
        req.limits.range_max_m,
        req.limits.planning_range_m(),
        req.limits.selection,
        req.verified_until
            .map_or("-".to_string(), |v| format!("q_{v}"))
    );
    if let Some(v) = &r.recorded.result {
        let _ = writeln!(s, "recorded: {}", v.outcome);
    }
    let _ = writeln!(s, "replayed: {}", r.outcome.label());
    if let PlanOutcome::Plan(p) = &r.outcome {
        let _ = writeln!(
            s,
            "  {:?}, predicted max PDoP {:.3}, verified to q_{}",
            p.manoeuvre.kind, p.predicted_max_pdop, p.horizon_end
        );
        for l in &p.manoeuvre.legs {
            for site in &l.sites {
                let _ = writeln!(
                    s,
                    "  from q_{}: site ({:.2}, {:.2})",
                    l.junction, site.x, site.y
                );
            }
        }
    }
    let r_points = req.planner.horizon_points();
    let end = (req.index + r_points).min(req.path.len() - 1);
    let mut after = req.anchors.clone();
    after.extend(sites(&r.outcome));
    let _ = writeln!(s, "  point        x        y   PDoP now   PDoP after");
    for j in req.index..=end {
        let p = req.path[j];
        let now = req.limits.pdop(&req.anchors, p);
        let then = req.limits.pdop(&after, p);
        let flag = if now > req.limits.path_limit() {
            " *"
        } else {
            ""
        };
        let _ = writeln!(
            s,
            "  q_{j:<5} {:>8.2} {:>8.2} {:>10.3} {:>12.3}{flag}",
            p.x, p.y, now, then
        );
    }
    let _ = writeln!(s, "  (* above the path limit with the anchors now)");
    s
}
