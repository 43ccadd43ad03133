//! Self-contained SVG figures: a small builder, a line chart with limit lines and state bands,
//! and a map with PDoP level bands and iso-lines, anchors and paths. Pure string building: the
//! caller writes the file.

use std::fmt::Write as _;

/// Colours used across figures (colour-blind-safe Okabe-Ito set).
pub mod palette {
    pub const BLUE: &str = "#0072B2";
    pub const ORANGE: &str = "#E69F00";
    pub const GREEN: &str = "#009E73";
    pub const RED: &str = "#D55E00";
    pub const PURPLE: &str = "#CC79A7";
    pub const SKY: &str = "#56B4E9";
    pub const YELLOW: &str = "#F0E442";
    pub const GREY: &str = "#666666";
    pub const BLACK: &str = "#111111";
}

fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// An SVG document under construction.
#[derive(Debug, Clone)]
pub struct Svg {
    width: f64,
    height: f64,
    body: String,
}

impl Svg {
    /// A blank `width` x `height` pixel drawing with a white background.
    pub fn new(width: f64, height: f64) -> Self {
        let mut s = Self {
            width,
            height,
            body: String::new(),
        };
        s.rect(0.0, 0.0, width, height, "#ffffff", None);
        s
    }

    /// A filled rectangle (pixel coordinates, y down).
    pub fn rect(&mut self, x: f64, y: f64, w: f64, h: f64, fill: &str, stroke: Option<&str>) {
        let _ = write!(
            self.body,
            r#"<rect x="{x:.2}" y="{y:.2}" width="{w:.2}" height="{h:.2}" fill="{fill}"{}/>"#,
            stroke.map_or(String::new(), |c| format!(r#" stroke="{c}""#))
        );
    }

    /// A polyline through pixel points.
    pub fn polyline(&mut self, pts: &[(f64, f64)], stroke: &str, width: f64, dash: Option<&str>) {
        if pts.len() < 2 {
            return;
        }
        let mut d = String::with_capacity(pts.len() * 14);
        for (x, y) in pts {
            let _ = write!(d, "{x:.1},{y:.1} ");
        }
        let _ = write!(
            self.body,
            r#"<polyline points="{}" fill="none" stroke="{stroke}" stroke-width="{width}" stroke-linejoin="round"{}/>"#,
            d.trim_end(),
            dash.map_or(String::new(), |v| format!(r#" stroke-dasharray="{v}""#))
        );
    }

    /// A line segment.
    pub fn line(
        &mut self,
        a: (f64, f64),
        b: (f64, f64),
        stroke: &str,
        width: f64,
        dash: Option<&str>,
    ) {
        self.polyline(&[a, b], stroke, width, dash);
    }

    /// A circle.
    pub fn circle(&mut self, x: f64, y: f64, r: f64, fill: &str, stroke: &str) {
        let _ = write!(
            self.body,
            r#"<circle cx="{x:.1}" cy="{y:.1}" r="{r}" fill="{fill}" stroke="{stroke}" stroke-width="1"/>"#
        );
    }

    /// Text; `anchor` is start, middle or end.
    pub fn text(&mut self, x: f64, y: f64, size: f64, anchor: &str, content: &str) {
        let _ = write!(
            self.body,
            r##"<text x="{x:.1}" y="{y:.1}" font-size="{size}" font-family="sans-serif" text-anchor="{anchor}" fill="#222222">{}</text>"##,
            esc(content)
        );
    }

    /// Text rotated -90 degrees (a y-axis label).
    pub fn vtext(&mut self, x: f64, y: f64, size: f64, content: &str) {
        let _ = write!(
            self.body,
            r##"<text x="{x:.1}" y="{y:.1}" font-size="{size}" font-family="sans-serif" text-anchor="middle" fill="#222222" transform="rotate(-90 {x:.1} {y:.1})">{}</text>"##,
            esc(content)
        );
    }

    /// The document.
    pub fn finish(self) -> String {
        format!(
            r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}">{}</svg>"#,
            self.body,
            w = self.width,
            h = self.height
        )
    }
}

/// A linear map from data coordinates to a pixel box (y up in data, down in pixels).
#[derive(Debug, Clone, Copy)]
pub struct Frame {
    pub x0: f64,
    pub x1: f64,
    pub y0: f64,
    pub y1: f64,
    pub left: f64,
    pub top: f64,
    pub width: f64,
    pub height: f64,
}

impl Frame {
    /// Pixel position of data point (x, y).
    pub fn px(&self, x: f64, y: f64) -> (f64, f64) {
        (
            self.left + (x - self.x0) / (self.x1 - self.x0) * self.width,
            self.top + (1.0 - (y - self.y0) / (self.y1 - self.y0)) * self.height,
        )
    }
}

/// "Nice" tick positions covering [lo, hi], about `n` of them.
pub fn ticks(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    if hi.partial_cmp(&lo) != Some(std::cmp::Ordering::Greater)
        || !lo.is_finite()
        || !hi.is_finite()
    {
        return vec![lo];
    }
    let raw = (hi - lo) / n.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 2.5, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * mag);
    let mut t = (lo / step).ceil() * step;
    let mut out = Vec::new();
    while t <= hi + 1e-9 * step {
        // Round away the accumulated binary error (1.2000000000000002 -> 1.2).
        let r = (t / step).round() * step;
        out.push(if r.abs() < 1e-12 * step {
            0.0
        } else {
            (r * 1e9).round() / 1e9
        });
        t += step;
    }
    out
}

fn fmt_tick(v: f64) -> String {
    if v.abs() >= 100.0 || v.fract().abs() < 1e-9 {
        format!("{v:.0}")
    } else if (v * 10.0).fract().abs() < 1e-9 {
        format!("{v:.1}")
    } else {
        format!("{v:.2}")
    }
}

/// Axes with ticks, grid and labels around `f`.
pub fn axes(svg: &mut Svg, f: &Frame, x_label: &str, y_label: &str) {
    for x in ticks(f.x0, f.x1, 8) {
        let (px, _) = f.px(x, f.y0);
        svg.line((px, f.top), (px, f.top + f.height), "#e5e5e5", 1.0, None);
        svg.text(px, f.top + f.height + 14.0, 11.0, "middle", &fmt_tick(x));
    }
    for y in ticks(f.y0, f.y1, 6) {
        let (_, py) = f.px(f.x0, y);
        svg.line((f.left, py), (f.left + f.width, py), "#e5e5e5", 1.0, None);
        svg.text(f.left - 5.0, py + 4.0, 11.0, "end", &fmt_tick(y));
    }
    let (l, t, w, h) = (f.left, f.top, f.width, f.height);
    svg.polyline(
        &[(l, t), (l + w, t), (l + w, t + h), (l, t + h), (l, t)],
        "#444",
        1.0,
        None,
    );
    svg.text(l + w / 2.0, t + h + 32.0, 12.0, "middle", x_label);
    svg.vtext(l - 40.0, t + h / 2.0, 12.0, y_label);
}

/// One series of a line chart.
#[derive(Debug, Clone)]
pub struct Series {
    pub name: String,
    pub color: String,
    pub points: Vec<(f64, f64)>,
}

/// A shaded x-interval (e.g. a state of the mission) with a legend name.
#[derive(Debug, Clone)]
pub struct Band {
    pub x0: f64,
    pub x1: f64,
    pub color: String,
    pub name: String,
}

/// A line chart.
#[derive(Debug, Clone, Default)]
pub struct LineChart {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub series: Vec<Series>,
    /// Horizontal reference lines: (y, label, colour).
    pub hlines: Vec<(f64, String, String)>,
    pub bands: Vec<Band>,
    /// Fixed y range; derived from the data when `None`.
    pub y_range: Option<(f64, f64)>,
}

impl LineChart {
    /// Render at `width` x `height` pixels.
    pub fn render(&self, width: f64, height: f64) -> String {
        let mut svg = Svg::new(width, height);
        let pts = self.series.iter().flat_map(|s| s.points.iter());
        let (mut x0, mut x1, mut y0, mut y1) = (
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
        );
        for (x, y) in pts {
            if x.is_finite() && y.is_finite() {
                x0 = x0.min(*x);
                x1 = x1.max(*x);
                y0 = y0.min(*y);
                y1 = y1.max(*y);
            }
        }
        for (y, ..) in &self.hlines {
            y0 = y0.min(*y);
            y1 = y1.max(*y);
        }
        if let Some((a, b)) = self.y_range {
            y0 = a;
            y1 = b;
        }
        if !x0.is_finite() {
            (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
        }
        if x1 <= x0 {
            x1 = x0 + 1.0;
        }
        if y1 <= y0 {
            y1 = y0 + 1.0;
        }
        let pad = 0.05 * (y1 - y0);
        let f = Frame {
            x0,
            x1,
            y0: y0 - pad,
            y1: y1 + pad,
            left: 60.0,
            top: 34.0,
            width: width - 80.0,
            height: height - 90.0,
        };
        svg.text(width / 2.0, 20.0, 14.0, "middle", &self.title);
        for b in &self.bands {
            let (a, _) = f.px(b.x0.max(x0), f.y1);
            let (c, _) = f.px(b.x1.min(x1), f.y1);
            svg.rect(a, f.top, (c - a).max(0.5), f.height, &b.color, None);
        }
        axes(&mut svg, &f, &self.x_label, &self.y_label);
        for (y, label, color) in &self.hlines {
            let (_, py) = f.px(x0, *y);
            svg.line(
                (f.left, py),
                (f.left + f.width, py),
                color,
                1.5,
                Some("6 4"),
            );
            svg.text(f.left + f.width - 4.0, py - 4.0, 11.0, "end", label);
        }
        for s in &self.series {
            let clip = |(x, y): &(f64, f64)| f.px(*x, y.clamp(f.y0, f.y1));
            let px: Vec<(f64, f64)> = s
                .points
                .iter()
                .filter(|(x, y)| x.is_finite() && y.is_finite())
                .map(clip)
                .collect();
            svg.polyline(&px, &s.color, 1.6, None);
        }
        // Legend: series, then bands (first of each name).
        let mut lx = f.left + 8.0;
        let ly = height - 12.0;
        for s in &self.series {
            svg.line((lx, ly - 4.0), (lx + 18.0, ly - 4.0), &s.color, 3.0, None);
            svg.text(lx + 22.0, ly, 11.0, "start", &s.name);
            lx += 30.0 + 7.0 * s.name.len() as f64;
        }
        let mut seen: Vec<&str> = Vec::new();
        for b in &self.bands {
            if seen.contains(&b.name.as_str()) {
                continue;
            }
            seen.push(&b.name);
            svg.rect(lx, ly - 10.0, 14.0, 10.0, &b.color, Some("#999"));
            svg.text(lx + 18.0, ly, 11.0, "start", &b.name);
            lx += 26.0 + 7.0 * b.name.len() as f64;
        }
        svg.finish()
    }
}

/// Why an SVG could not be rasterised.
#[derive(Debug, thiserror::Error)]
pub enum RasterError {
    #[error("SVG parse error: {0}")]
    Parse(String),
    #[error("image of zero or excessive size")]
    Size,
    #[error("PNG encoding: {0}")]
    Encode(String),
    /// Built without the `png` feature (the lean onboard build).
    #[error(
        "PNG output needs the `png` cargo feature, left out of this build; write .svg, or build with `cargo build --release` (the feature is on by default)"
    )]
    NoPng,
}

/// Without the `png` feature (the lean onboard build) there is no rasteriser.
#[cfg(not(feature = "png"))]
pub fn svg_to_png(_svg: &str) -> Result<Vec<u8>, RasterError> {
    Err(RasterError::NoPng)
}

/// Rasterise an SVG produced here to PNG bytes (resvg; text in the system's sans-serif font,
/// left out where the machine has no fonts). Needs the `png` feature (on by default).
#[cfg(feature = "png")]
pub fn svg_to_png(svg: &str) -> Result<Vec<u8>, RasterError> {
    let mut opt = resvg::usvg::Options::default();
    let db = opt.fontdb_mut();
    db.load_system_fonts();
    // fontdb maps "sans-serif" to Arial; use a sans face this machine has.
    let have = |name: &str| {
        db.faces()
            .any(|f| f.families.iter().any(|(n, _)| n == name))
    };
    let family = [
        "DejaVu Sans",
        "Liberation Sans",
        "Noto Sans",
        "FreeSans",
        "Arial",
    ]
    .into_iter()
    .find(|n| have(n))
    .map(str::to_string)
    .or_else(|| {
        db.faces()
            .next()
            .and_then(|f| f.families.first().map(|(n, _)| n.clone()))
    });
    if let Some(family) = family {
        db.set_sans_serif_family(family.clone());
        opt.font_family = family;
    }
    let tree =
        resvg::usvg::Tree::from_str(svg, &opt).map_err(|e| RasterError::Parse(e.to_string()))?;
    let size = tree.size().to_int_size();
    let mut pixmap =
        resvg::tiny_skia::Pixmap::new(size.width(), size.height()).ok_or(RasterError::Size)?;
    resvg::render(
        &tree,
        resvg::tiny_skia::Transform::default(),
        &mut pixmap.as_mut(),
    );
    pixmap
        .encode_png()
        .map_err(|e| RasterError::Encode(e.to_string()))
}

/// Fill colour of a PDoP value in the map's level bands.
pub fn pdop_band_color(p: f64, limit: f64) -> &'static str {
    // Light, sequential greens up to the limit; warm colours above it.
    if p <= 1.1 {
        "#edf8e9"
    } else if p <= 1.2 {
        "#c7e9c0"
    } else if p <= 1.3 {
        "#a1d99b"
    } else if p <= limit {
        "#74c476"
    } else if p <= 2.0 {
        "#fdd0a2"
    } else if p.is_finite() {
        "#fd8d3c"
    } else {
        "#d9d9d9"
    }
}

/// A line segment between two points.
pub type Segment = ((f64, f64), (f64, f64));

/// Iso-line segments of `level` over a grid of values at cell centres (row-major, `nx` wide),
/// by marching squares with linear interpolation; returned in grid coordinates.
pub fn iso_segments(
    values: &[f64],
    nx: usize,
    ny: usize,
    level: f64,
) -> Vec<((f64, f64), (f64, f64))> {
    let mut out = Vec::new();
    let v = |i: usize, j: usize| {
        let x = values[j * nx + i];
        if x.is_finite() { x } else { 1e6 }
    };
    let lerp = |a: f64, b: f64| {
        if (b - a).abs() < 1e-12 {
            0.5
        } else {
            ((level - a) / (b - a)).clamp(0.0, 1.0)
        }
    };
    for j in 0..ny.saturating_sub(1) {
        for i in 0..nx.saturating_sub(1) {
            let (a, b, c, d) = (v(i, j), v(i + 1, j), v(i + 1, j + 1), v(i, j + 1));
            let code = (usize::from(a > level))
                | (usize::from(b > level) << 1)
                | (usize::from(c > level) << 2)
                | (usize::from(d > level) << 3);
            if code == 0 || code == 15 {
                continue;
            }
            let (x, y) = (i as f64, j as f64);
            let e0 = (x + lerp(a, b), y); // bottom a-b
            let e1 = (x + 1.0, y + lerp(b, c)); // right b-c
            let e2 = (x + lerp(d, c), y + 1.0); // top d-c
            let e3 = (x, y + lerp(a, d)); // left a-d
            let segs: &[Segment] = match code {
                1 | 14 => &[(e0, e3)],
                2 | 13 => &[(e0, e1)],
                3 | 12 => &[(e1, e3)],
                4 | 11 => &[(e1, e2)],
                6 | 9 => &[(e0, e2)],
                7 | 8 => &[(e2, e3)],
                5 => &[(e0, e1), (e2, e3)],
                10 => &[(e0, e3), (e1, e2)],
                _ => &[],
            };
            out.extend_from_slice(segs);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_are_round() {
        assert_eq!(ticks(0.0, 10.0, 5), vec![0.0, 2.0, 4.0, 6.0, 8.0, 10.0]);
        assert_eq!(ticks(1.0, 1.5, 5), vec![1.0, 1.1, 1.2, 1.3, 1.4, 1.5]);
    }

    #[test]
    fn iso_line_of_a_ramp_is_straight() {
        // v = x on a 5 x 3 grid: the level 2.5 line is x = 2.5.
        let nx = 5;
        let vals: Vec<f64> = (0..15).map(|k| (k % nx) as f64).collect();
        let segs = iso_segments(&vals, nx, 3, 2.5);
        assert_eq!(segs.len(), 2);
        assert!(
            segs.iter()
                .all(|(a, b)| (a.0 - 2.5).abs() < 1e-12 && (b.0 - 2.5).abs() < 1e-12)
        );
    }

    #[cfg(feature = "png")]
    #[test]
    fn rasterises_to_a_png_that_is_not_blank() {
        let mut svg = Svg::new(40.0, 30.0);
        svg.rect(10.0, 10.0, 20.0, 10.0, "#ff0000", None);
        let png = svg_to_png(&svg.finish()).unwrap();
        assert_eq!(&png[1..4], b"PNG");
        // Red pixels exist where the rectangle is: decode by rendering again and sampling.
        let tree = resvg::usvg::Tree::from_str(
            &{
                let mut s = Svg::new(40.0, 30.0);
                s.rect(10.0, 10.0, 20.0, 10.0, "#ff0000", None);
                s.finish()
            },
            &resvg::usvg::Options::default(),
        )
        .unwrap();
        let mut pm = resvg::tiny_skia::Pixmap::new(40, 30).unwrap();
        resvg::render(
            &tree,
            resvg::tiny_skia::Transform::default(),
            &mut pm.as_mut(),
        );
        let px = pm.pixel(20, 15).unwrap();
        assert_eq!((px.red(), px.green(), px.blue()), (255, 0, 0));
        let corner = pm.pixel(2, 2).unwrap();
        assert_eq!(
            (corner.red(), corner.green(), corner.blue()),
            (255, 255, 255)
        );
    }

    #[test]
    fn chart_renders_valid_looking_svg() {
        let c = LineChart {
            title: "t <1>".into(),
            x_label: "x".into(),
            y_label: "y".into(),
            series: vec![Series {
                name: "a".into(),
                color: palette::BLUE.into(),
                points: vec![(0.0, 1.0), (1.0, 2.0)],
            }],
            hlines: vec![(1.5, "limit".into(), palette::RED.into())],
            ..LineChart::default()
        };
        let s = c.render(400.0, 300.0);
        assert!(s.starts_with("<svg") && s.ends_with("</svg>"));
        assert!(s.contains("t &lt;1&gt;"));
        assert!(s.contains("<polyline"));
    }
}
