//! The paper's experiments, reproduced on the simulator: the scenarios x planners table, the
//! Taguchi L9 tuning of Table DoE / Table FactorComb, and the PDoP maps of Figs. HeatmapGANP,
//! HeatmapTrivial and PDoPComparison.

use crate::math::pdop::{Selection, selected_pdop};
use crate::mission::scenario::Scenario;
use crate::mission::setup::PlannerChoice;
use crate::sim::{AnchorReport, Metrics, SimOptions, SimReport, simulate};
use crate::tools::plot::{Frame, LineChart, Series, Svg, iso_segments, palette, pdop_band_color};
use serde::Serialize;
use std::fmt::Write as _;

/// One row of the comparison table.
#[derive(Debug, Clone, Serialize)]
pub struct CompareRow {
    pub scenario: String,
    pub planner: String,
    /// The selection planned with and judged on (`best` or `nearest`).
    pub selection: Selection,
    pub metrics: Metrics,
    /// "completed" or "not completed: <reason>".
    pub completion: String,
}

impl CompareRow {
    fn of(r: &SimReport) -> Self {
        Self {
            scenario: r.scenario.clone(),
            planner: r.planner.clone(),
            selection: r.selection,
            metrics: r.metrics.clone(),
            completion: r.completion(),
        }
    }
}

/// Fly every scenario with every planner (sequentially, so planning times are not disturbed
/// by each other).
pub fn compare(
    scenarios: &[Scenario],
    planners: &[PlannerChoice],
    seed: u64,
    progress: &dyn Fn(),
) -> Vec<CompareRow> {
    let mut rows = Vec::new();
    for s in scenarios {
        // The offline cover assumes an added anchor never raises PDoP, true of the best 4
        // only: under the nearest 4 it is no yardstick (README "Planners").
        let fits = |p: &&PlannerChoice| {
            !(**p == PlannerChoice::Offline && s.selection == Selection::Nearest)
        };
        for p in planners.iter().filter(fits) {
            let r = simulate(
                s,
                &SimOptions {
                    planner: *p,
                    seed,
                    ..SimOptions::default()
                },
            );
            rows.push(CompareRow::of(&r));
            progress();
        }
    }
    rows
}

/// The comparison as Markdown: one table per selection, each followed by the anchors each
/// planner placed summed over the scenarios, and their ratio to greedy's.
pub fn render_compare(rows: &[CompareRow]) -> String {
    let mut out = String::new();
    for sel in [Selection::Best, Selection::Nearest] {
        let part: Vec<&CompareRow> = rows.iter().filter(|r| r.selection == sel).collect();
        if part.is_empty() {
            continue;
        }
        if !out.is_empty() {
            out.push('\n');
        }
        let _ = writeln!(out, "selection {}:\n", sel.name());
        out += &render_table(&part);
        out += &render_sums(&part);
    }
    out
}

/// Anchors summed per planner over the scenarios, and each sum over greedy's.
fn render_sums(rows: &[&CompareRow]) -> String {
    let mut planners: Vec<&str> = Vec::new();
    for r in rows {
        if !planners.contains(&r.planner.as_str()) {
            planners.push(&r.planner);
        }
    }
    let sum = |p: &str| -> (usize, usize, usize) {
        let mine: Vec<&&CompareRow> = rows.iter().filter(|r| r.planner == p).collect();
        (
            mine.iter().map(|r| r.metrics.anchors_deployed).sum(),
            mine.iter().filter(|r| r.metrics.completed).count(),
            mine.len(),
        )
    };
    let greedy = planners.contains(&"greedy").then(|| sum("greedy").0);
    let mut s =
        String::from("\n| planner | anchors summed | completed | / greedy |\n|---|---|---|---|\n");
    for p in planners {
        let (n, done, of) = sum(p);
        let ratio = match greedy {
            Some(g) if g > 0 => format!("{:.3}", n as f64 / g as f64),
            _ => "-".into(),
        };
        let _ = writeln!(s, "| {p} | {n} | {done} of {of} | {ratio} |");
    }
    s
}

fn render_table(rows: &[&CompareRow]) -> String {
    let mut s = String::from(
        "| scenario | planner | anchors | distance [m] | max PDoP | rows > p^m | planning total [ms] | worst call [ms] | completed |\n|---|---|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        let m = &r.metrics;
        let _ = writeln!(
            s,
            "| {} | {} | {} | {:.1} | {:.3} | {} | {:.1} | {:.1} | {} |",
            r.scenario,
            r.planner,
            m.anchors_deployed,
            m.distance_m,
            m.max_pdop,
            m.violations,
            m.planning_ms_total,
            m.planning_ms_max,
            r.completion
        );
    }
    s
}

/// The L9 orthogonal array (levels 0..3 of factors A, B, C).
pub const L9: [[usize; 3]; 9] = [
    [0, 0, 0],
    [0, 1, 1],
    [0, 2, 2],
    [1, 0, 1],
    [1, 1, 2],
    [1, 2, 0],
    [2, 0, 2],
    [2, 1, 0],
    [2, 2, 1],
];
/// The paper's factor levels: w [m], r [points], n.
pub const W_LEVELS: [f64; 3] = [10.0, 30.0, 50.0];
pub const R_LEVELS: [usize; 3] = [10, 20, 30];
pub const N_LEVELS: [usize; 3] = [2, 3, 4];

/// One L9 run, averaged over seeds.
#[derive(Debug, Clone, Serialize)]
pub struct TuneRun {
    pub w_m: f64,
    pub r: usize,
    pub n: usize,
    /// Per seed: anchors m, travelled distance d_t [m], computation time c_t [s].
    pub m: Vec<f64>,
    pub d_t: Vec<f64>,
    pub c_t: Vec<f64>,
    /// Seeds whose mission did not complete (their figures are still counted).
    pub incomplete: usize,
    /// Rows above p^m summed over seeds.
    pub violations: usize,
}

/// The tuning result.
#[derive(Debug, Clone, Serialize)]
pub struct TuneReport {
    pub scenario: String,
    pub seeds: Vec<u64>,
    pub runs: Vec<TuneRun>,
    /// Smaller-the-better S/N per response (m, d_t, c_t), factor (w, r, n) and level.
    pub sn: [[[f64; 3]; 3]; 3],
    /// Best level value per response: [w, r, n] for m, d_t, c_t.
    pub best: [[f64; 3]; 3],
}

fn sn_smaller_better(ys: &[f64]) -> f64 {
    let ms = ys.iter().map(|y| y * y).sum::<f64>() / ys.len().max(1) as f64;
    -10.0 * ms.max(1e-300).log10()
}

/// Run the L9 design on `s` with the given seeds.
pub fn tune(s: &Scenario, seeds: &[u64], progress: &dyn Fn()) -> TuneReport {
    let mut runs = Vec::new();
    for row in L9 {
        let mut sc = s.clone();
        sc.ganp.width_m = W_LEVELS[row[0]];
        sc.ganp.horizon_points = R_LEVELS[row[1]];
        sc.ganp.sub_areas = N_LEVELS[row[2]];
        let mut run = TuneRun {
            w_m: sc.ganp.width_m,
            r: sc.ganp.horizon_points,
            n: sc.ganp.sub_areas,
            m: Vec::new(),
            d_t: Vec::new(),
            c_t: Vec::new(),
            incomplete: 0,
            violations: 0,
        };
        for &seed in seeds {
            let r = simulate(
                &sc,
                &SimOptions {
                    seed,
                    ..SimOptions::default()
                },
            );
            run.m.push(r.metrics.anchors_deployed as f64);
            run.d_t.push(r.metrics.distance_m);
            run.c_t.push(r.metrics.planning_ms_total / 1e3);
            run.incomplete += usize::from(!r.metrics.completed);
            run.violations += r.metrics.violations;
            progress();
        }
        runs.push(run);
    }
    let mut sn = [[[0.0; 3]; 3]; 3];
    let mut best = [[0.0; 3]; 3];
    for (resp, sn_resp) in sn.iter_mut().enumerate() {
        let per_run: Vec<f64> = runs
            .iter()
            .map(|r| {
                sn_smaller_better(match resp {
                    0 => &r.m,
                    1 => &r.d_t,
                    _ => &r.c_t,
                })
            })
            .collect();
        for (factor, sn_factor) in sn_resp.iter_mut().enumerate() {
            for (level, v) in sn_factor.iter_mut().enumerate() {
                let vals: Vec<f64> = L9
                    .iter()
                    .zip(&per_run)
                    .filter(|(row, _)| row[factor] == level)
                    .map(|(_, v)| *v)
                    .collect();
                *v = vals.iter().sum::<f64>() / vals.len() as f64;
            }
            let lvl = (0..3)
                .max_by(|&a, &b| sn_factor[a].total_cmp(&sn_factor[b]))
                .expect("three levels");
            best[resp][factor] = match factor {
                0 => W_LEVELS[lvl],
                1 => R_LEVELS[lvl] as f64,
                _ => N_LEVELS[lvl] as f64,
            };
        }
    }
    TuneReport {
        scenario: s.name.clone(),
        seeds: seeds.to_vec(),
        runs,
        sn,
        best,
    }
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

/// The tuning as text: Table DoE, the S/N table, and Table FactorComb.
pub fn render_tune(t: &TuneReport) -> String {
    let mut s = format!("Taguchi L9 on {} over seeds {:?}\n\n", t.scenario, t.seeds);
    s += "| run | w [m] | r | n | m | d_t [m] | c_t [s] | incomplete | rows > p^m |\n|---|---|---|---|---|---|---|---|---|\n";
    for (k, r) in t.runs.iter().enumerate() {
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {:.1} | {:.1} | {:.3} | {} | {} |",
            k + 1,
            r.w_m,
            r.r,
            r.n,
            mean(&r.m),
            mean(&r.d_t),
            mean(&r.c_t),
            r.incomplete,
            r.violations
        );
    }
    s += "\nS/N (smaller the better, dB) per factor level:\n\n| response | factor | level 1 | level 2 | level 3 |\n|---|---|---|---|---|\n";
    for (ri, rn) in ["m", "d_t", "c_t"].iter().enumerate() {
        for (fi, fname) in ["w", "r", "n"].iter().enumerate() {
            let v = t.sn[ri][fi];
            let _ = writeln!(
                s,
                "| {rn} | {fname} | {:.2} | {:.2} | {:.2} |",
                v[0], v[1], v[2]
            );
        }
    }
    s += "\nBest level per index (Table FactorComb):\n\n| index | w [m] | r | n |\n|---|---|---|---|\n";
    for (ri, rn) in ["m", "d_t", "c_t"].iter().enumerate() {
        let b = t.best[ri];
        let _ = writeln!(s, "| {rn} | {} | {} | {} |", b[0], b[1], b[2]);
    }
    let avg = |f: usize| (t.best[0][f] + t.best[1][f] + t.best[2][f]) / 3.0;
    let _ = writeln!(
        s,
        "| average | {:.0} | {:.0} | {:.0} |",
        avg(0),
        avg(1),
        avg(2)
    );
    s
}

/// What the map figure draws of a flight: its title, the path, the trajectory flown, the
/// anchors (true positions, drop estimates and corrections).
#[derive(Debug, Clone, Copy)]
pub struct MapFlight<'a> {
    /// Who flew it: the planner (simulator), "flown" (a review).
    pub flown_by: &'a str,
    /// The path points q_i.
    pub path: &'a [[f64; 2]],
    /// `[t_s, x_m, y_m]` rows.
    pub trajectory: &'a [[f64; 3]],
    pub anchors: &'a [AnchorReport],
    pub anchors_dropped: usize,
    /// The largest PDoP of the flight, for the title.
    pub max_pdop: f64,
}

impl<'a> From<&'a SimReport> for MapFlight<'a> {
    fn from(r: &'a SimReport) -> Self {
        MapFlight {
            flown_by: &r.planner,
            path: &r.path,
            trajectory: &r.trajectory,
            anchors: &r.anchors,
            anchors_dropped: r.metrics.anchors_deployed,
            max_pdop: r.metrics.max_pdop,
        }
    }
}

/// Bounds of everything worth showing on a map, with a margin.
fn map_bounds(s: &Scenario, r: &MapFlight, margin: f64) -> (f64, f64, f64, f64) {
    let mut b = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    let mut add = |x: f64, y: f64| {
        b.0 = b.0.min(x);
        b.1 = b.1.max(x);
        b.2 = b.2.min(y);
        b.3 = b.3.max(y);
    };
    for p in r.path {
        add(p[0], p[1]);
    }
    for t in r.trajectory {
        add(t[1], t[2]);
    }
    for a in r.anchors {
        add(a.x, a.y);
    }
    for a in &s.anchors {
        add(a.position.x, a.position.y);
    }
    (b.0 - margin, b.1 + margin, b.2 - margin, b.3 + margin)
}

/// The largest of 1, 2, 5 x 10^k not above `x` (at least 1).
fn nice_length(x: f64) -> f64 {
    let mag = 10f64.powf(x.max(1.0).log10().floor());
    [5.0, 2.0, 1.0]
        .iter()
        .map(|m| m * mag)
        .find(|v| *v <= x)
        .unwrap_or(mag)
        .max(1.0)
}

/// The PDoP map of a flown mission: level bands and iso-lines of the final true anchor set,
/// the planned path, the flown trajectory, surveyed and dropped anchors.
pub fn map_figure(s: &Scenario, r: &SimReport, width: f64) -> String {
    map_figure_with(s, &MapFlight::from(r), width, &MapExtras::default())
}

/// What a flight review adds to the map: the estimated trajectory is `r.trajectory` and
/// labelled so, the true one (SITL) is drawn beside it, and each dropped anchor's drop estimate
/// is joined to the position in use (corrected) and to its true position.
#[derive(Debug, Clone, Default)]
pub struct MapExtras {
    /// Label of `r.trajectory` ("flown (true)" when empty).
    pub trajectory_label: Option<String>,
    /// The true trajectory, rows of (t, x, y).
    pub truth_trajectory: Option<Vec<[f64; 3]>>,
    /// True anchor positions by id.
    pub truth_anchors: Vec<(String, f64, f64)>,
}

/// [`map_figure`] with a review's additions.
pub fn map_figure_with(s: &Scenario, r: &MapFlight, width: f64, extra: &MapExtras) -> String {
    let (x0, x1, y0, y1) = map_bounds(s, r, 6.0);
    let plot_w = width - 40.0;
    let scale = plot_w / (x1 - x0);
    let plot_h = ((y1 - y0) * scale).clamp(120.0, 1400.0);
    let scale = scale.min(plot_h / (y1 - y0));
    let (pw, ph) = ((x1 - x0) * scale, (y1 - y0) * scale);
    let height = ph + 130.0;
    let mut svg = Svg::new(width, height);
    let f = Frame {
        x0,
        x1,
        y0,
        y1,
        left: 20.0,
        top: 36.0,
        width: pw,
        height: ph,
    };
    svg.text(
        width / 2.0,
        22.0,
        14.0,
        "middle",
        &format!(
            "{} / {}: {} anchors dropped, max PDoP {:.3} (p^m = {})",
            s.name, r.flown_by, r.anchors_dropped, r.max_pdop, s.pdop_max
        ),
    );
    // PDoP grid of the final true anchor set.
    let anchors: Vec<crate::math::geometry::Vec2> = r
        .anchors
        .iter()
        .map(|a| crate::math::geometry::v2(a.x, a.y))
        .collect();
    let cell = ((x1 - x0).max(y1 - y0) / 180.0).max(0.25);
    let nx = ((x1 - x0) / cell).ceil() as usize;
    let ny = ((y1 - y0) / cell).ceil() as usize;
    let mut grid = vec![0.0; nx * ny];
    for j in 0..ny {
        for i in 0..nx {
            let p = crate::math::geometry::v2(
                x0 + (i as f64 + 0.5) * cell,
                y0 + (j as f64 + 0.5) * cell,
            );
            grid[j * nx + i] = selected_pdop(&anchors, p, s.range_max_m, s.selection);
        }
    }
    for j in 0..ny {
        let mut i = 0;
        while i < nx {
            let c = pdop_band_color(grid[j * nx + i], s.pdop_max);
            let mut k = i + 1;
            while k < nx && pdop_band_color(grid[j * nx + k], s.pdop_max) == c {
                k += 1;
            }
            let (ax, ay) = f.px(x0 + i as f64 * cell, y0 + (j + 1) as f64 * cell);
            svg.rect(
                ax,
                ay,
                (k - i) as f64 * cell * scale + 0.3,
                cell * scale + 0.3,
                c,
                None,
            );
            i = k;
        }
    }
    let to_px = |g: (f64, f64)| f.px(x0 + (g.0 + 0.5) * cell, y0 + (g.1 + 0.5) * cell);
    for (level, color, w) in [
        (1.2, "#41ab5d", 0.8),
        (s.pdop_max, palette::RED, 1.6),
        (2.0, "#a63603", 0.8),
    ] {
        for (a, b) in iso_segments(&grid, nx, ny, level) {
            svg.line(to_px(a), to_px(b), color, w, None);
        }
    }
    let path: Vec<(f64, f64)> = r.path.iter().map(|p| f.px(p[0], p[1])).collect();
    svg.polyline(&path, palette::GREY, 2.0, Some("6 4"));
    let traj: Vec<(f64, f64)> = r
        .trajectory
        .iter()
        .step_by(2)
        .map(|t| f.px(t[1], t[2]))
        .collect();
    svg.polyline(&traj, palette::BLUE, 1.4, None);
    if let Some(t) = &extra.truth_trajectory {
        let pts: Vec<(f64, f64)> = t.iter().step_by(2).map(|t| f.px(t[1], t[2])).collect();
        svg.polyline(&pts, palette::BLACK, 1.0, Some("2 2"));
    }
    for a in r.anchors {
        let (px, py) = f.px(a.x, a.y);
        if let Some((_, tx, ty)) = extra.truth_anchors.iter().find(|t| t.0 == a.id) {
            let (qx, qy) = f.px(*tx, *ty);
            svg.line((px, py), (qx, qy), palette::BLACK, 0.8, None);
            svg.rect(qx - 2.0, qy - 2.0, 4.0, 4.0, palette::BLACK, None);
        }
        if let (Some(ex), Some(ey), true) = (a.x_est, a.y_est, a.x_corr.is_some()) {
            let (qx, qy) = f.px(ex, ey);
            svg.line((px, py), (qx, qy), palette::GREEN, 1.0, None);
            svg.circle(qx, qy, 3.0, "none", palette::GREEN);
        }
        if a.deployed {
            svg.circle(px, py, 4.5, palette::ORANGE, palette::BLACK);
            svg.text(px + 6.0, py - 6.0, 10.0, "start", &a.id);
        } else {
            svg.rect(px - 4.5, py - 4.5, 9.0, 9.0, palette::BLACK, None);
        }
    }
    svg.polyline(
        &[
            (f.left, f.top),
            (f.left + pw, f.top),
            (f.left + pw, f.top + ph),
            (f.left, f.top + ph),
            (f.left, f.top),
        ],
        "#444",
        1.0,
        None,
    );
    // Scale bar and legend.
    let bar = nice_length((x1 - x0) / 6.0);
    let (bx, by) = (f.left, f.top + ph + 18.0);
    svg.line((bx, by), (bx + bar * scale, by), palette::BLACK, 2.0, None);
    svg.text(
        bx + bar * scale / 2.0,
        by + 14.0,
        11.0,
        "middle",
        &format!("{bar} m"),
    );
    let mut lx = bx + bar * scale + 30.0;
    let ly = by + 4.0;
    let items: [(&str, &str); 6] = [
        ("#edf8e9", "PDoP <= 1.1"),
        ("#a1d99b", "<= 1.3"),
        ("#74c476", "<= p^m"),
        ("#fdd0a2", "<= 2"),
        ("#fd8d3c", "> 2"),
        ("#d9d9d9", "< 4 anchors"),
    ];
    for (c, name) in items {
        svg.rect(lx, ly - 9.0, 14.0, 10.0, c, Some("#999"));
        svg.text(lx + 18.0, ly, 11.0, "start", name);
        lx += 30.0 + 7.0 * name.len() as f64;
    }
    let ly2 = ly + 22.0;
    let mut lx = bx;
    let flown = extra
        .trajectory_label
        .clone()
        .unwrap_or_else(|| "flown (true)".into());
    let mut lines = vec![
        (palette::GREY, Some("6 4"), "planned path".to_string()),
        (palette::BLUE, None, flown),
    ];
    if extra.truth_trajectory.is_some() {
        lines.push((palette::BLACK, Some("2 2"), "flown (true)".to_string()));
    }
    lines.push((palette::RED, None, "PDoP = p^m".to_string()));
    for (color, dash, name) in lines {
        svg.line((lx, ly2 - 4.0), (lx + 18.0, ly2 - 4.0), color, 2.0, dash);
        svg.text(lx + 22.0, ly2, 11.0, "start", &name);
        lx += 40.0 + 6.5 * name.len() as f64;
    }
    svg.rect(lx, ly2 - 9.0, 9.0, 9.0, palette::BLACK, None);
    svg.text(lx + 14.0, ly2, 11.0, "start", "surveyed");
    lx += 80.0;
    svg.circle(lx + 4.0, ly2 - 4.0, 4.5, palette::ORANGE, palette::BLACK);
    svg.text(lx + 14.0, ly2, 11.0, "start", "dropped");
    let ly3 = ly2 + 20.0;
    let mut lx = bx;
    if r.anchors.iter().any(|a| a.x_corr.is_some()) {
        svg.circle(lx + 4.0, ly3 - 4.0, 3.0, "none", palette::GREEN);
        svg.text(
            lx + 14.0,
            ly3,
            11.0,
            "start",
            "drop estimate, joined to the corrected position",
        );
        lx += 320.0;
    }
    if !extra.truth_anchors.is_empty() {
        svg.rect(lx + 2.0, ly3 - 6.0, 4.0, 4.0, palette::BLACK, None);
        svg.text(
            lx + 14.0,
            ly3,
            11.0,
            "start",
            "true anchor position (SITL), joined to the one in use",
        );
    }
    svg.finish()
}

/// True PDoP along the mission for several reports (Fig. PDoPComparison), against distance
/// flown.
pub fn pdop_comparison(reports: &[&SimReport], pdop_max: f64) -> String {
    let colors = [
        palette::BLUE,
        palette::ORANGE,
        palette::GREEN,
        palette::PURPLE,
    ];
    let series = reports
        .iter()
        .zip(colors.iter().cycle())
        .map(|(r, c)| {
            let mut d = 0.0;
            let mut pts = Vec::with_capacity(r.trajectory.len());
            for (k, (row, p)) in r.trajectory.iter().zip(&r.pdop).enumerate() {
                if k > 0 {
                    let prev = r.trajectory[k - 1];
                    d += ((row[1] - prev[1]).powi(2) + (row[2] - prev[2]).powi(2)).sqrt();
                }
                pts.push((d, p[1].min(3.0)));
            }
            Series {
                name: format!("{} ({} anchors)", r.planner, r.metrics.anchors_deployed),
                color: c.to_string(),
                points: pts,
            }
        })
        .collect();
    LineChart {
        title: format!(
            "True PDoP along the mission: {}",
            reports.first().map_or("", |r| r.scenario.as_str())
        ),
        x_label: "distance flown [m]".into(),
        y_label: "PDoP (best 4, true anchors)".into(),
        series,
        hlines: vec![(pdop_max, format!("p^m = {pdop_max}"), palette::RED.into())],
        bands: Vec::new(),
        y_range: Some((1.0, (pdop_max * 1.4).max(2.0))),
    }
    .render(900.0, 360.0)
}
