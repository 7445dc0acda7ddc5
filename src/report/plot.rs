//! A small chart on the `svg` crate: linear axes with ticks and labelled
//! units, a clipped plot area, and marks that carry a `<title>` each (the
//! browser shows it on hover, no script needed). The figures in
//! [`super::figures`] are built from these pieces only.

use svg::node::element::{
    ClipPath, Definitions, Group, Image, Line, Polyline, Rectangle, Text as TextElement, Title,
};
use svg::Document;

/// The palette: colour-blind-safe (Okabe & Ito 2008), in a fixed order.
pub const PALETTE: [&str; 8] = [
    "#0072B2", "#E69F00", "#009E73", "#CC79A7", "#56B4E9", "#D55E00", "#F0E442", "#000000",
];

/// A linear map from data to pixels.
#[derive(Debug, Clone, Copy)]
pub struct Scale {
    pub lo: f64,
    pub hi: f64,
    px_lo: f64,
    px_hi: f64,
}

impl Scale {
    fn new(lo: f64, hi: f64, px_lo: f64, px_hi: f64) -> Self {
        Self {
            lo,
            hi,
            px_lo,
            px_hi,
        }
    }

    pub fn px(&self, v: f64) -> f64 {
        let t = (v - self.lo) / (self.hi - self.lo);
        self.px_lo + t * (self.px_hi - self.px_lo)
    }
}

/// A data range that is never empty or inverted, padded by `pad` of its
/// span on each side.
pub fn range(values: impl IntoIterator<Item = f64>, pad: f64) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in values.into_iter().filter(|v| v.is_finite()) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    let span = hi - lo;
    if span <= 1e-12 * (1.0 + lo.abs()) {
        let half = if lo.abs() > 0.0 { lo.abs() * 0.1 } else { 0.5 };
        return (lo - half, hi + half);
    }
    (lo - pad * span, hi + pad * span)
}

/// Round tick values over `lo..=hi`, about `target` of them: steps of 1, 2
/// or 5 times a power of ten.
pub fn ticks(lo: f64, hi: f64, target: usize) -> Vec<f64> {
    let span = hi - lo;
    if span <= 0.0 || !span.is_finite() {
        return vec![lo];
    }
    let raw = span / target.max(1) as f64;
    let magnitude = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0]
        .into_iter()
        .map(|m| m * magnitude)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * magnitude);
    let first = (lo / step).ceil() as i64;
    let last = (hi / step).floor() as i64;
    (first..=last).map(|k| k as f64 * step).collect()
}

/// A tick's label with as many decimals as the step needs.
fn tick_label(v: f64, step: f64) -> String {
    let decimals = if step >= 1.0 {
        0
    } else {
        (-step.log10().floor()) as usize
    };
    let text = format!("{v:.decimals$}");
    if text
        .trim_start_matches('-')
        .chars()
        .all(|c| c == '0' || c == '.')
    {
        "0".to_owned()
    } else {
        text
    }
}

/// What a chart shows and how big it is.
#[derive(Debug, Clone)]
pub struct ChartSpec {
    /// The figure's id in the page (also names its clip path).
    pub id: String,
    pub title: String,
    /// Axis labels, each with its unit, e.g. `"frame"`, `"ICP RMSE (mm)"`.
    pub x_label: String,
    pub y_label: String,
    pub x_range: (f64, f64),
    pub y_range: (f64, f64),
    /// Plot area size, pixels.
    pub width: f64,
    pub height: f64,
    /// One data unit is the same number of pixels on both axes (maps and
    /// trajectories); the ranges are widened to fit the area.
    pub equal_aspect: bool,
    /// Names for the y values 0, 1, 2, … in place of numeric ticks (a
    /// category axis); empty for a numeric one.
    pub y_categories: Vec<String>,
}

const LEFT: f64 = 96.0;
const RIGHT: f64 = 16.0;
const TOP: f64 = 44.0;
const BOTTOM: f64 = 46.0;
/// The height of each legend row after the first.
const LEGEND_ROW: f64 = 15.0;

/// How a legend entry is drawn.
#[derive(Debug, Clone, Copy)]
pub enum Mark {
    Line,
    Dashed,
    Dot,
    Block,
}

/// A chart being drawn.
pub struct Chart {
    spec: ChartSpec,
    left: f64,
    pub x: Scale,
    pub y: Scale,
    plot: Group,
    legend: Vec<(String, String, Mark)>,
}

impl Chart {
    pub fn new(mut spec: ChartSpec) -> Self {
        if spec.equal_aspect {
            let (x0, x1) = spec.x_range;
            let (y0, y1) = spec.y_range;
            let per_px = ((x1 - x0) / spec.width).max((y1 - y0) / spec.height);
            let (cx, cy) = (0.5 * (x0 + x1), 0.5 * (y0 + y1));
            spec.x_range = (
                cx - 0.5 * per_px * spec.width,
                cx + 0.5 * per_px * spec.width,
            );
            spec.y_range = (
                cy - 0.5 * per_px * spec.height,
                cy + 0.5 * per_px * spec.height,
            );
        }
        // Room on the left for the longest category name, if any.
        let longest = spec
            .y_categories
            .iter()
            .map(|c| c.chars().count())
            .max()
            .unwrap_or(0);
        let left = LEFT.max(30.0 + 6.5 * longest as f64);
        let x = Scale::new(spec.x_range.0, spec.x_range.1, left, left + spec.width);
        let y = Scale::new(spec.y_range.0, spec.y_range.1, TOP + spec.height, TOP);
        let plot = Group::new()
            .set("class", "plot")
            .set("clip-path", format!("url(#clip-{})", spec.id));
        Self {
            spec,
            left,
            x,
            y,
            plot,
            legend: Vec::new(),
        }
    }

    fn add(&mut self, node: impl Into<Box<dyn svg::Node>>) {
        let plot = std::mem::replace(&mut self.plot, Group::new());
        self.plot = plot.add(node);
    }

    /// A legend entry for a series drawn with `colour`.
    pub fn legend(&mut self, label: &str, colour: &str, mark: Mark) {
        self.legend
            .push((label.to_owned(), colour.to_owned(), mark));
    }

    /// A polyline through `points` (data units); NaN values break it.
    pub fn line(&mut self, points: &[(f64, f64)], colour: &str, class: &str, dashed: bool) {
        self.stroke(points, colour, class, 1.5, dashed);
    }

    /// A wide pale line under the others (a reference they can be read against).
    pub fn halo(&mut self, points: &[(f64, f64)], colour: &str, class: &str) {
        self.stroke(points, colour, class, 5.0, false);
    }

    fn stroke(
        &mut self,
        points: &[(f64, f64)],
        colour: &str,
        class: &str,
        width: f64,
        dashed: bool,
    ) {
        for run in points
            .split(|p| !p.0.is_finite() || !p.1.is_finite())
            .filter(|r| r.len() >= 2)
        {
            let pts: Vec<String> = run
                .iter()
                .map(|&(x, y)| format!("{:.1},{:.1}", self.x.px(x), self.y.px(y)))
                .collect();
            let mut line = Polyline::new()
                .set("class", class.to_owned())
                .set("points", pts.join(" "))
                .set("fill", "none")
                .set("stroke", colour.to_owned())
                .set("stroke-width", width)
                .set("stroke-linejoin", "round");
            if dashed {
                line = line.set("stroke-dasharray", "5 3");
            }
            self.add(line);
        }
    }

    /// One dot per point, each with its hover text.
    pub fn dots(&mut self, points: &[(f64, f64, String)], colour: &str, class: &str, r: f64) {
        let mut group = Group::new()
            .set("class", class.to_owned())
            .set("fill", colour.to_owned());
        for (x, y, title) in points.iter().filter(|p| p.0.is_finite() && p.1.is_finite()) {
            group = group.add(
                svg::node::element::Circle::new()
                    .set("class", "pt")
                    .set("cx", format!("{:.1}", self.x.px(*x)))
                    .set("cy", format!("{:.1}", self.y.px(*y)))
                    .set("r", r)
                    .add(Title::new(title.clone())),
            );
        }
        self.add(group);
    }

    /// A segment between two data points, with its hover text.
    pub fn segment(
        &mut self,
        a: (f64, f64),
        b: (f64, f64),
        colour: &str,
        class: &str,
        dashed: bool,
        title: &str,
    ) {
        let mut line = Line::new()
            .set("class", class.to_owned())
            .set("x1", format!("{:.1}", self.x.px(a.0)))
            .set("y1", format!("{:.1}", self.y.px(a.1)))
            .set("x2", format!("{:.1}", self.x.px(b.0)))
            .set("y2", format!("{:.1}", self.y.px(b.1)))
            .set("stroke", colour.to_owned())
            .set("stroke-width", 1.0)
            .set("stroke-opacity", 0.6)
            .add(Title::new(title.to_owned()));
        if dashed {
            line = line.set("stroke-dasharray", "3 3");
        }
        self.add(line);
    }

    /// A filled rectangle over `x0..x1` × `y0..y1` (data units), with its
    /// hover text.
    pub fn rect(
        &mut self,
        (x0, x1): (f64, f64),
        (y0, y1): (f64, f64),
        colour: &str,
        class: &str,
        title: &str,
    ) {
        let (px0, px1) = (self.x.px(x0), self.x.px(x1));
        let (py0, py1) = (self.y.px(y0), self.y.px(y1));
        self.add(
            Rectangle::new()
                .set("class", class.to_owned())
                .set("x", format!("{:.2}", px0.min(px1)))
                .set("y", format!("{:.2}", py0.min(py1)))
                .set("width", format!("{:.2}", (px1 - px0).abs().max(0.5)))
                .set("height", format!("{:.2}", (py1 - py0).abs()))
                .set("fill", colour.to_owned())
                .add(Title::new(title.to_owned())),
        );
    }

    /// A band over `x0..x1` across the whole height (shading a stretch).
    pub fn band(&mut self, x0: f64, x1: f64, colour: &str, class: &str, title: &str) {
        let y = (self.y.lo, self.y.hi);
        self.rect((x0, x1), y, colour, class, title);
    }

    /// A raster image (a `data:` URI) over the data rectangle `x` × `y`.
    pub fn image(&mut self, href: &str, (x0, x1): (f64, f64), (y0, y1): (f64, f64)) {
        let (px0, px1) = (self.x.px(x0), self.x.px(x1));
        let (py0, py1) = (self.y.px(y0), self.y.px(y1));
        self.add(
            Image::new()
                .set("class", "raster")
                .set("href", href.to_owned())
                .set("x", format!("{:.2}", px0.min(px1)))
                .set("y", format!("{:.2}", py0.min(py1)))
                .set("width", format!("{:.2}", (px1 - px0).abs()))
                .set("height", format!("{:.2}", (py1 - py0).abs()))
                .set("preserveAspectRatio", "none")
                .set("image-rendering", "pixelated"),
        );
    }

    /// The whole figure's size, pixels.
    pub fn size(&self) -> (f64, f64) {
        let rows = self.legend_layout().last().map_or(0, |e| e.1) as f64;
        (
            self.left + self.spec.width + RIGHT,
            TOP + LEGEND_ROW * rows + self.spec.height + BOTTOM,
        )
    }

    /// Each legend entry's x and row: entries laid out left to right by an
    /// estimate of their text's width, wrapping at the plot's right edge.
    fn legend_layout(&self) -> Vec<(f64, usize)> {
        let mut out = Vec::with_capacity(self.legend.len());
        let (mut x, mut row) = (self.left, 0);
        for (text, _, _) in &self.legend {
            let width = 20.0 + 6.5 * text.chars().count() as f64 + 14.0;
            if x > self.left && x + width > self.left + self.spec.width + RIGHT {
                x = self.left;
                row += 1;
            }
            out.push((x, row));
            x += width;
        }
        out
    }

    /// The finished figure: axes, ticks, labels, legend and the plot.
    pub fn finish(self) -> Document {
        let s = &self.spec;
        let (w, h) = self.size();
        let left = self.left;
        let clip = ClipPath::new().set("id", format!("clip-{}", s.id)).add(
            Rectangle::new()
                .set("x", left)
                .set("y", TOP)
                .set("width", s.width)
                .set("height", s.height),
        );
        let mut grid = Group::new().set("class", "grid").set("stroke", "#e2e2e2");
        let mut axes = Group::new()
            .set("class", "axes")
            .set("stroke", "#444")
            .set("font-size", 11)
            .set("font-family", "sans-serif");
        axes = axes.add(
            Rectangle::new()
                .set("class", "frame")
                .set("x", left)
                .set("y", TOP)
                .set("width", s.width)
                .set("height", s.height)
                .set("fill", "none"),
        );
        let xt = ticks(
            self.x.lo,
            self.x.hi,
            (s.width / 90.0).round().max(2.0) as usize,
        );
        let xstep = if xt.len() > 1 { xt[1] - xt[0] } else { 1.0 };
        for v in &xt {
            let px = self.x.px(*v);
            axes = axes
                .add(
                    Line::new()
                        .set("x1", format!("{px:.1}"))
                        .set("x2", format!("{px:.1}"))
                        .set("y1", TOP + s.height)
                        .set("y2", TOP + s.height + 4.0),
                )
                .add(
                    TextElement::new(tick_label(*v, xstep))
                        .set("class", "tick")
                        .set("x", format!("{px:.1}"))
                        .set("y", TOP + s.height + 16.0)
                        .set("text-anchor", "middle")
                        .set("stroke", "none")
                        .set("fill", "#222"),
                );
        }
        let yt = if s.y_categories.is_empty() {
            ticks(
                self.y.lo,
                self.y.hi,
                (s.height / 45.0).round().max(2.0) as usize,
            )
        } else {
            (0..s.y_categories.len()).map(|k| k as f64).collect()
        };
        let ystep = if yt.len() > 1 { yt[1] - yt[0] } else { 1.0 };
        for v in &yt {
            let label = match s.y_categories.get(*v as usize) {
                Some(name) if !s.y_categories.is_empty() => name.clone(),
                _ => tick_label(*v, ystep),
            };
            let py = self.y.px(*v);
            grid = grid.add(
                Line::new()
                    .set("x1", left)
                    .set("x2", left + s.width)
                    .set("y1", format!("{py:.1}"))
                    .set("y2", format!("{py:.1}")),
            );
            axes = axes
                .add(
                    Line::new()
                        .set("x1", left - 4.0)
                        .set("x2", left)
                        .set("y1", format!("{py:.1}"))
                        .set("y2", format!("{py:.1}")),
                )
                .add(
                    TextElement::new(label)
                        .set("class", "tick")
                        .set("x", left - 7.0)
                        .set("y", format!("{:.1}", py + 4.0))
                        .set("text-anchor", "end")
                        .set("stroke", "none")
                        .set("fill", "#222"),
                );
        }
        let label = |text: &str, class: &str| {
            TextElement::new(text.to_owned())
                .set("class", class.to_owned())
                .set("stroke", "none")
                .set("fill", "#000")
                .set("font-size", 12)
        };
        axes = axes
            .add(
                label(&s.x_label, "x-label")
                    .set("x", left + 0.5 * s.width)
                    .set("y", TOP + s.height + BOTTOM - 8.0)
                    .set("text-anchor", "middle"),
            )
            .add(
                label(&s.y_label, "y-label")
                    .set("x", 14.0)
                    .set("y", TOP + 0.5 * s.height)
                    .set("text-anchor", "middle")
                    .set(
                        "transform",
                        format!("rotate(-90 14 {:.1})", TOP + 0.5 * s.height),
                    ),
            );
        let title = label(&s.title, "title")
            .set("x", left)
            .set("y", 16.0)
            .set("font-size", 13)
            .set("font-weight", "bold");
        // The legend: one row above the plot, right-aligned entries laid out
        // from the left by an estimate of their text width.
        let mut legend = Group::new()
            .set("class", "legend")
            .set("font-size", 11)
            .set("font-family", "sans-serif");
        let layout = self.legend_layout();
        let shift = LEGEND_ROW * layout.last().map_or(0, |e| e.1) as f64;
        for ((text, colour, mark), (x, row)) in self.legend.iter().zip(layout) {
            let y = TOP - 10.0 + LEGEND_ROW * row as f64;
            let swatch: Box<dyn svg::Node> = match mark {
                Mark::Line | Mark::Dashed => {
                    let mut l = Line::new()
                        .set("x1", x)
                        .set("x2", x + 16.0)
                        .set("y1", y - 4.0)
                        .set("y2", y - 4.0)
                        .set("stroke", colour.clone())
                        .set("stroke-width", 2);
                    if matches!(mark, Mark::Dashed) {
                        l = l.set("stroke-dasharray", "4 2");
                    }
                    Box::new(l)
                }
                Mark::Dot => Box::new(
                    svg::node::element::Circle::new()
                        .set("cx", x + 8.0)
                        .set("cy", y - 4.0)
                        .set("r", 3)
                        .set("fill", colour.clone()),
                ),
                Mark::Block => Box::new(
                    Rectangle::new()
                        .set("x", x + 2.0)
                        .set("y", y - 9.0)
                        .set("width", 12)
                        .set("height", 10)
                        .set("fill", colour.clone()),
                ),
            };
            legend = legend.add(swatch).add(
                TextElement::new(text.clone())
                    .set("x", x + 20.0)
                    .set("y", y)
                    .set("fill", "#222"),
            );
        }
        Document::new()
            .set("id", s.id.clone())
            .set("class", "figure")
            .set("width", w)
            .set("height", h)
            .set("viewBox", (0, 0, w, h))
            .add(Title::new(s.title.clone()))
            .add(title)
            .add(legend)
            .add(
                // The plot and its axes below the legend's rows.
                Group::new()
                    .set("transform", format!("translate(0 {shift})"))
                    .add(Definitions::new().add(clip))
                    .add(grid)
                    .add(self.plot)
                    .add(axes),
            )
    }
}

/// Escapes text for HTML content and attribute values.
pub fn escape_html(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for c in text.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c => out.push(c),
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_are_round_and_inside() {
        assert_eq!(ticks(0.0, 10.0, 5), vec![0.0, 2.0, 4.0, 6.0, 8.0, 10.0]);
        let t = ticks(-0.37, 1.23, 4);
        // 1.6 over about 4 ticks: a raw step of 0.4, rounded up to 0.5.
        assert_eq!(t, vec![0.0, 0.5, 1.0]);
        assert!(t.iter().all(|v| (-0.37..=1.23).contains(v)));
        let step = t[1] - t[0];
        assert!((step - 0.5).abs() < 1e-12, "{t:?}");
    }

    #[test]
    fn tick_labels_show_the_step_s_decimals() {
        assert_eq!(tick_label(0.5, 0.5), "0.5");
        assert_eq!(tick_label(2.0, 1.0), "2");
        assert_eq!(tick_label(-0.0, 0.02), "0");
        assert_eq!(tick_label(0.04, 0.02), "0.04");
    }

    #[test]
    fn ranges_are_never_empty() {
        assert_eq!(range([3.0, 3.0], 0.05), (2.7, 3.3));
        assert_eq!(range([], 0.05), (0.0, 1.0));
        assert_eq!(range([f64::NAN, 0.0, 10.0], 0.1), (-1.0, 11.0));
    }

    fn spec(width: f64) -> ChartSpec {
        ChartSpec {
            id: "t".into(),
            title: "t".into(),
            x_label: "x (m)".into(),
            y_label: "y (m)".into(),
            x_range: (0.0, 1.0),
            y_range: (0.0, 1.0),
            width,
            height: 100.0,
            equal_aspect: false,
            y_categories: Vec::new(),
        }
    }

    /// The number after `key` in `text`.
    fn number_after(text: &str, key: &str) -> f64 {
        let rest = &text[text.find(key).unwrap() + key.len()..];
        let end = rest
            .find(|c: char| !(c.is_ascii_digit() || c == '.'))
            .unwrap();
        rest[..end].parse().unwrap()
    }

    #[test]
    fn a_wrapped_legend_moves_the_plot_down_and_keeps_the_x_label_inside() {
        let mut c = Chart::new(spec(200.0));
        for name in [
            "ground truth (aligned)",
            "odometry",
            "loop edges",
            "adjusted",
        ] {
            c.legend(name, "#000", Mark::Line);
        }
        let (_, h) = c.size();
        let svg = c.finish().to_string();
        let shift = number_after(&svg, "translate(0 ");
        assert!(
            shift >= 2.0 * LEGEND_ROW,
            "three rows at 200 px: shift {shift}"
        );
        let label = &svg[svg.find("class=\"x-label\"").unwrap()..];
        let y = number_after(label, "y=\"");
        assert!(y + shift < h, "x label at {} of {h}", y + shift);
        // One row when it fits: no shift.
        let mut c = Chart::new(spec(800.0));
        c.legend("odometry", "#000", Mark::Line);
        assert!(c.finish().to_string().contains("translate(0 0)"));
    }

    #[test]
    fn equal_aspect_gives_both_axes_one_scale() {
        let c = Chart::new(ChartSpec {
            id: "t".into(),
            title: "t".into(),
            x_label: "x (m)".into(),
            y_label: "y (m)".into(),
            x_range: (0.0, 4.0),
            y_range: (0.0, 1.0),
            width: 400.0,
            height: 200.0,
            equal_aspect: true,
            y_categories: Vec::new(),
        });
        let sx = c.x.px(1.0) - c.x.px(0.0);
        let sy = c.y.px(0.0) - c.y.px(1.0);
        assert!((sx - sy).abs() < 1e-9 && (sx - 100.0).abs() < 1e-9);
    }
}
