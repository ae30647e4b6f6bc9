//! Charts for people: confidence intervals per planner and learning curves, as PNG files.
//!
//! Drawn with `plotters` into an RGB buffer of our own (its bitmap backend without its image
//! encoder, which would pull a second `image` crate into the build), encoded with the
//! workspace's `image`. plotters draws the geometry only (axes, grid, bars, lines); the text is
//! laid out and rasterised here with `ab_glyph`, because plotters 0.3.7's ab_glyph text places
//! each glyph at the pen without its left side bearing ("MAR WIL") and mangles thin glyphs.
//! The font is compiled into the binary (`benchmark/assets/DejaVuSans-subset.ttf`, DejaVu Sans
//! cut to Latin-1 and a few symbols, licence beside it), so a bare CI machine with no system
//! fonts draws the same pixels as a desktop; plotters gets it too, so that its layout code
//! never lacks a font. Nothing here reads a clock or iterates a hash map: the same inputs give
//! the same bytes.

use std::sync::OnceLock;

use ab_glyph::{point, Font, FontRef, PxScale, ScaleFont};
use anyhow::{anyhow, Result};
use image::ImageEncoder as _;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use plotters::style::register_font;

/// The embedded font (see the module docs).
static FONT: &[u8] = include_bytes!("../assets/DejaVuSans-subset.ttf");

/// The family every chart's text uses.
const FAMILY: &str = "sans-serif";

/// Series colours, in order (colour-blind friendly, after Okabe and Ito).
const COLOURS: [RGBColor; 7] = [
    RGBColor(0, 114, 178),
    RGBColor(213, 94, 0),
    RGBColor(0, 158, 115),
    RGBColor(204, 121, 167),
    RGBColor(230, 159, 0),
    RGBColor(86, 180, 233),
    RGBColor(0, 0, 0),
];

/// Registers the embedded font with plotters, once per process.
fn font() -> Result<()> {
    static DONE: OnceLock<bool> = OnceLock::new();
    let ok = *DONE.get_or_init(|| register_font(FAMILY, FontStyle::Normal, FONT).is_ok());
    ok.then_some(())
        .ok_or_else(|| anyhow!("the embedded chart font does not parse"))
}

/// The colour of series `i`.
pub fn colour(i: usize) -> RGBColor {
    COLOURS[i % COLOURS.len()]
}

/// Horizontal alignment of a [`Label`] on its anchor.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Align {
    Left,
    Centre,
    Right,
}

/// Text to draw: anchored at pixel `at` (vertically centred on it), `size` px high.
struct Label {
    text: String,
    at: (i32, i32),
    size: f32,
    colour: RGBColor,
    align: Align,
}

impl Label {
    fn new(text: impl Into<String>, at: (i32, i32), size: f32, align: Align) -> Self {
        Self {
            text: text.into(),
            at,
            size,
            colour: BLACK,
            align,
        }
    }
}

/// Draws `text` in `colour`, `px` high, left-aligned with its vertical centre at `at`, into
/// the RGB buffer `rgb` of `size` pixels: captions on rendered frames (`render`).
pub fn draw_text(
    rgb: &mut [u8],
    size: (u32, u32),
    text: &str,
    at: (i32, i32),
    px: f32,
    colour: (u8, u8, u8),
) -> Result<()> {
    let mut l = Label::new(text, at, px, Align::Left);
    l.colour = RGBColor(colour.0, colour.1, colour.2);
    rasterise(rgb, size, &[l])
}

/// The embedded font, parsed.
fn font_ref() -> Result<FontRef<'static>> {
    FontRef::try_from_slice(FONT).map_err(|_| anyhow!("the embedded chart font does not parse"))
}

/// Rasterises `labels` into the RGB buffer `rgb` of `size` pixels (coverage blended).
fn rasterise(rgb: &mut [u8], size: (u32, u32), labels: &[Label]) -> Result<()> {
    let font = font_ref()?;
    for l in labels {
        let f = font.as_scaled(PxScale::from(l.size));
        let ids: Vec<_> = l.text.chars().map(|c| f.glyph_id(c)).collect();
        let mut width = 0.0;
        for (i, id) in ids.iter().enumerate() {
            if i > 0 {
                width += f.kern(ids[i - 1], *id);
            }
            width += f.h_advance(*id);
        }
        let x0 = match l.align {
            Align::Left => l.at.0 as f32,
            Align::Centre => l.at.0 as f32 - width / 2.0,
            Align::Right => l.at.0 as f32 - width,
        };
        // Baseline so that the cap height is centred on the anchor.
        let baseline = l.at.1 as f32 + (f.ascent() + f.descent()) / 2.0;
        let mut pen = x0;
        for (i, id) in ids.iter().enumerate() {
            if i > 0 {
                pen += f.kern(ids[i - 1], *id);
            }
            let glyph = id.with_scale_and_position(l.size, point(pen, baseline));
            if let Some(og) = font.outline_glyph(glyph) {
                let b = og.px_bounds();
                og.draw(|gx, gy, c| {
                    let (px, py) = (b.min.x as i32 + gx as i32, b.min.y as i32 + gy as i32);
                    if px < 0 || py < 0 || px >= size.0 as i32 || py >= size.1 as i32 {
                        return;
                    }
                    let k = (py as usize * size.0 as usize + px as usize) * 3;
                    let a = c.clamp(0.0, 1.0);
                    for (ch, v) in [l.colour.0, l.colour.1, l.colour.2].into_iter().enumerate() {
                        let old = rgb[k + ch] as f32;
                        rgb[k + ch] = (old + (v as f32 - old) * a).round() as u8;
                    }
                });
            }
            pen += f.h_advance(*id);
        }
    }
    Ok(())
}

/// Draws `size` pixels with `draw` (geometry through plotters; it returns the text to put
/// on top) and returns them as PNG bytes.
fn png(
    size: (u32, u32),
    draw: impl FnOnce(&DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>) -> Result<Vec<Label>>,
) -> Result<Vec<u8>> {
    font()?;
    let (w, h) = size;
    let mut rgb = vec![0u8; w as usize * h as usize * 3];
    let labels = {
        let root = BitMapBackend::with_buffer(&mut rgb, size).into_drawing_area();
        root.fill(&WHITE).map_err(|e| anyhow!("chart: {e}"))?;
        let labels = draw(&root)?;
        root.present().map_err(|e| anyhow!("chart: {e}"))?;
        labels
    };
    rasterise(&mut rgb, size, &labels)?;
    let mut out = Vec::new();
    image::codecs::png::PngEncoder::new(&mut out)
        .write_image(&rgb, w, h, image::ExtendedColorType::Rgb8)
        .map_err(|e| anyhow!("encoding a chart: {e}"))?;
    Ok(out)
}

/// The pixel rectangle of a drawing area: (left, top, right, bottom).
fn rect(area: &DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>) -> (i32, i32, i32, i32) {
    let (x, y) = area.get_base_pixel();
    let (w, h) = area.dim_in_pixel();
    (x, y, x + w as i32, y + h as i32)
}

/// Tick values plotters' mesh uses for `range` with at most `hint` of them.
fn ticks(range: (f64, f64), hint: usize) -> Vec<f64> {
    use plotters::coord::ranged1d::Ranged;
    RangedCoordf64::from(range.0..range.1).key_points(hint)
}

/// One interval: a label, a point estimate and its interval.
#[derive(Clone, Debug, PartialEq)]
pub struct Interval {
    /// Row label (the planner).
    pub label: String,
    /// Point estimate.
    pub point: f64,
    /// Lower end.
    pub lo: f64,
    /// Upper end.
    pub hi: f64,
}

/// A panel of intervals, one row each, on a shared x range.
#[derive(Clone, Debug, PartialEq)]
pub struct IntervalPanel {
    /// Panel title.
    pub title: String,
    /// The rows, top to bottom.
    pub items: Vec<Interval>,
}

/// Interval panels side by side, each row a dot at the point and a bar over the interval,
/// on the x range `x` labelled `x_label`; PNG bytes of `size` pixels.
pub fn intervals_png(
    panels: &[IntervalPanel],
    x: (f64, f64),
    x_label: &str,
    size: (u32, u32),
) -> Result<Vec<u8>> {
    png(size, |root| {
        let mut labels = Vec::new();
        let areas = root.split_evenly((1, panels.len().max(1)));
        for (panel, area) in panels.iter().zip(areas.iter()) {
            let n = panel.items.len().max(1) as f64;
            let mut chart = ChartBuilder::on(area)
                .margin(10)
                .margin_top(34)
                .x_label_area_size(40)
                .y_label_area_size(90)
                .build_cartesian_2d(x.0..x.1, -0.5..n - 0.5)
                .map_err(|e| anyhow!("chart: {e}"))?;
            let xt = ticks(x, 11);
            chart
                .configure_mesh()
                .disable_y_mesh()
                .x_labels(11)
                .x_max_light_lines(1)
                .x_label_formatter(&|_| String::new())
                .y_labels(0)
                .draw()
                .map_err(|e| anyhow!("chart: {e}"))?;
            let (l, t, r, _) = rect(area);
            labels.push(Label::new(
                panel.title.clone(),
                ((l + r) / 2, t + 16),
                16.0,
                Align::Centre,
            ));
            for v in &xt {
                let (px, py) = chart.backend_coord(&(*v, -0.5));
                labels.push(Label::new(
                    format!("{v:.0}"),
                    (px, py + 14),
                    12.0,
                    Align::Centre,
                ));
            }
            let (cx, cy) = chart.backend_coord(&((x.0 + x.1) / 2.0, -0.5));
            labels.push(Label::new(x_label, (cx, cy + 31), 12.0, Align::Centre));
            for (k, it) in panel.items.iter().enumerate() {
                let y = n - 1.0 - k as f64;
                let (px, py) = chart.backend_coord(&(x.0, y));
                labels.push(Label::new(
                    it.label.clone(),
                    (px - 8, py),
                    12.0,
                    Align::Right,
                ));
                if !(it.point.is_finite() && it.lo.is_finite() && it.hi.is_finite()) {
                    continue;
                }
                let c = colour(k);
                chart
                    .draw_series(std::iter::once(PathElement::new(
                        vec![(it.lo, y), (it.hi, y)],
                        c.stroke_width(4),
                    )))
                    .map_err(|e| anyhow!("chart: {e}"))?;
                for end in [it.lo, it.hi] {
                    chart
                        .draw_series(std::iter::once(PathElement::new(
                            vec![(end, y - 0.15), (end, y + 0.15)],
                            c.stroke_width(2),
                        )))
                        .map_err(|e| anyhow!("chart: {e}"))?;
                }
                chart
                    .draw_series(std::iter::once(Circle::new(
                        (it.point, y),
                        5,
                        BLACK.filled(),
                    )))
                    .map_err(|e| anyhow!("chart: {e}"))?;
            }
        }
        Ok(labels)
    })
}

/// One line of a line panel.
#[derive(Clone, Debug, PartialEq)]
pub struct Series {
    /// Legend name.
    pub name: String,
    /// (x, y) points in x order; non-finite ones are skipped.
    pub points: Vec<(f64, f64)>,
}

/// A small line chart: one metric, one series per run.
#[derive(Clone, Debug, PartialEq)]
pub struct LinePanel {
    /// Panel title (the metric).
    pub title: String,
    /// The lines.
    pub series: Vec<Series>,
}

/// A range around finite `values` with a 5 % margin; (−1, 1) around a single value.
fn range(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in values.filter(|v| v.is_finite()) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    let pad = if hi > lo {
        (hi - lo) * 0.05
    } else {
        lo.abs().max(1.0) * 0.1
    };
    (lo - pad, hi + pad)
}

/// Labels for ascending tick values: as many decimals as their spacing needs, exponent form
/// for very large or very small spacings, values within rounding of zero shown as 0.
fn tick_labels(values: &[f64]) -> Vec<String> {
    let step = values
        .windows(2)
        .map(|w| (w[1] - w[0]).abs())
        .fold(f64::INFINITY, f64::min);
    let step = if step.is_finite() && step > 0.0 {
        step
    } else {
        values.iter().map(|v| v.abs()).fold(1.0, f64::max)
    };
    let big = values.iter().any(|v| v.abs() >= 1e5);
    values
        .iter()
        .map(|&v| {
            let v = if v.abs() < step * 1e-6 { 0.0 } else { v };
            if v == 0.0 {
                "0".into()
            } else if big || step < 1e-4 {
                format!("{v:.1e}")
            } else {
                let digits = (-step.log10().floor()).clamp(0.0, 8.0) as usize;
                format!("{v:.digits$}")
            }
        })
        .collect()
}

/// A grid of line panels under one `title`, `columns` wide, with a legend of the series
/// names of the first panel with the most series; PNG bytes of `size` pixels.
pub fn lines_png(
    title: &str,
    panels: &[LinePanel],
    columns: usize,
    size: (u32, u32),
) -> Result<Vec<u8>> {
    png(size, |root| {
        let mut labels = vec![Label::new(title, (10, 14), 16.0, Align::Left)];
        // The legend: one coloured name per series of the first panel, top right.
        let most = panels.iter().map(|p| p.series.len()).max().unwrap_or(0);
        if let Some(first) = panels.iter().find(|p| p.series.len() == most) {
            // Each name gets the room its characters need (about 7 px each at 13 pt), at
            // least 80 px, laid out from the right edge.
            let widths: Vec<i32> = first
                .series
                .iter()
                .map(|s| (s.name.chars().count() as i32 * 7 + 24).max(80))
                .collect();
            let mut x = size.0 as i32 - widths.iter().sum::<i32>();
            for (i, (s, w)) in first.series.iter().zip(&widths).enumerate() {
                let mut l = Label::new(format!("— {}", s.name), (x, 14), 13.0, Align::Left);
                l.colour = colour(i);
                labels.push(l);
                x += w;
            }
        }
        let (_, body) = root.split_vertically(28);
        let columns = columns.clamp(1, panels.len().max(1));
        let rows = panels.len().div_ceil(columns).max(1);
        let areas = body.split_evenly((rows, columns));
        for (panel, area) in panels.iter().zip(areas.iter()) {
            let xs = range(
                panel
                    .series
                    .iter()
                    .flat_map(|s| s.points.iter().map(|p| p.0)),
            );
            let ys = range(
                panel
                    .series
                    .iter()
                    .flat_map(|s| s.points.iter().map(|p| p.1)),
            );
            let mut chart: ChartContext<'_, _, Cartesian2d<RangedCoordf64, RangedCoordf64>> =
                ChartBuilder::on(area)
                    .margin(6)
                    .margin_top(20)
                    .margin_right(12)
                    .x_label_area_size(18)
                    .y_label_area_size(50)
                    .build_cartesian_2d(xs.0..xs.1, ys.0..ys.1)
                    .map_err(|e| anyhow!("chart: {e}"))?;
            chart
                .configure_mesh()
                .x_labels(4)
                .y_labels(4)
                .x_max_light_lines(1)
                .y_max_light_lines(1)
                .x_label_formatter(&|_| String::new())
                .y_label_formatter(&|_| String::new())
                .draw()
                .map_err(|e| anyhow!("chart: {e}"))?;
            let (l, t, r, _) = rect(area);
            labels.push(Label::new(
                panel.title.clone(),
                ((l + r) / 2, t + 10),
                13.0,
                Align::Centre,
            ));
            let xt = ticks(xs, 4);
            for (v, t) in xt.iter().zip(tick_labels(&xt)) {
                let (px, py) = chart.backend_coord(&(*v, ys.0));
                labels.push(Label::new(t, (px, py + 11), 10.0, Align::Centre));
            }
            let yt = ticks(ys, 4);
            for (v, t) in yt.iter().zip(tick_labels(&yt)) {
                let (px, py) = chart.backend_coord(&(xs.0, *v));
                labels.push(Label::new(t, (px - 6, py), 10.0, Align::Right));
            }
            for (i, s) in panel.series.iter().enumerate() {
                let pts: Vec<(f64, f64)> = s
                    .points
                    .iter()
                    .copied()
                    .filter(|p| p.0.is_finite() && p.1.is_finite())
                    .collect();
                let c = colour(i);
                chart
                    .draw_series(LineSeries::new(pts.iter().copied(), c.stroke_width(2)))
                    .map_err(|e| anyhow!("chart: {e}"))?;
                if pts.len() <= 20 {
                    // Few points (short runs): mark each, or a single one would not show.
                    chart
                        .draw_series(pts.iter().map(|&p| Circle::new(p, 3, c.filled())))
                        .map_err(|e| anyhow!("chart: {e}"))?;
                }
            }
        }
        Ok(labels)
    })
}

/// A scatter panel: points (x, y) coloured by their class ([`colour`]), with no axis values
/// (a t-SNE map's coordinates mean nothing).
#[derive(Clone, Debug, PartialEq)]
pub struct ScatterPanel {
    /// Panel title.
    pub title: String,
    /// (x, y, class).
    pub points: Vec<(f64, f64, usize)>,
}

/// A panel of paths in one class's colour, on the shared metric axes of
/// [`scatter_and_paths_png`].
#[derive(Clone, Debug, PartialEq)]
pub struct PathPanel {
    /// Panel title.
    pub title: String,
    /// Paths of (horizontal, vertical) points [m].
    pub paths: Vec<Vec<(f64, f64)>>,
    /// The class whose colour the paths take.
    pub class: usize,
}

/// Scatter panels side by side on the top row and path panels side by side on the bottom
/// row, the paths on the ranges `x` and `y` [m] labelled `x_label` and `y_label`, under
/// `title`; PNG bytes of `size` pixels (the skill analysis' figure).
pub fn scatter_and_paths_png(
    title: &str,
    scatters: &[ScatterPanel],
    paths: &[PathPanel],
    (x, y): ((f64, f64), (f64, f64)),
    (x_label, y_label): (&str, &str),
    size: (u32, u32),
) -> Result<Vec<u8>> {
    png(size, |root| {
        let mut labels = vec![Label::new(title, (10, 14), 16.0, Align::Left)];
        let (_, body) = root.split_vertically(28);
        let h = body.dim_in_pixel().1;
        let (top, bottom) = body.split_vertically(h * 3 / 5);
        for (panel, area) in scatters
            .iter()
            .zip(top.split_evenly((1, scatters.len().max(1))).iter())
        {
            let xs = range(panel.points.iter().map(|p| p.0));
            let ys = range(panel.points.iter().map(|p| p.1));
            let mut chart = ChartBuilder::on(area)
                .margin(8)
                .margin_top(24)
                .build_cartesian_2d(xs.0..xs.1, ys.0..ys.1)
                .map_err(|e| anyhow!("chart: {e}"))?;
            chart
                .configure_mesh()
                .disable_mesh()
                .x_labels(0)
                .y_labels(0)
                .draw()
                .map_err(|e| anyhow!("chart: {e}"))?;
            let (l, t, r, _) = rect(area);
            labels.push(Label::new(
                panel.title.clone(),
                ((l + r) / 2, t + 12),
                13.0,
                Align::Centre,
            ));
            chart
                .draw_series(
                    panel
                        .points
                        .iter()
                        .filter(|p| p.0.is_finite() && p.1.is_finite())
                        .map(|&(px, py, class)| Circle::new((px, py), 2, colour(class).filled())),
                )
                .map_err(|e| anyhow!("chart: {e}"))?;
        }
        for (panel, area) in paths
            .iter()
            .zip(bottom.split_evenly((1, paths.len().max(1))).iter())
        {
            let mut chart = ChartBuilder::on(area)
                .margin(6)
                .margin_top(22)
                .x_label_area_size(30)
                .y_label_area_size(34)
                .build_cartesian_2d(x.0..x.1, y.0..y.1)
                .map_err(|e| anyhow!("chart: {e}"))?;
            chart
                .configure_mesh()
                .x_labels(3)
                .y_labels(4)
                .x_max_light_lines(1)
                .y_max_light_lines(1)
                .x_label_formatter(&|_| String::new())
                .y_label_formatter(&|_| String::new())
                .draw()
                .map_err(|e| anyhow!("chart: {e}"))?;
            let (l, t, r, _) = rect(area);
            labels.push(Label::new(
                panel.title.clone(),
                ((l + r) / 2, t + 10),
                12.0,
                Align::Centre,
            ));
            let xt = ticks(x, 3);
            for (v, t) in xt.iter().zip(tick_labels(&xt)) {
                let (px, py) = chart.backend_coord(&(*v, y.0));
                labels.push(Label::new(t, (px, py + 10), 10.0, Align::Centre));
            }
            let (cx, cy) = chart.backend_coord(&((x.0 + x.1) / 2.0, y.0));
            labels.push(Label::new(x_label, (cx, cy + 22), 10.0, Align::Centre));
            let yt = ticks(y, 4);
            for (v, t) in yt.iter().zip(tick_labels(&yt)) {
                let (px, py) = chart.backend_coord(&(x.0, *v));
                labels.push(Label::new(t, (px - 5, py), 10.0, Align::Right));
            }
            let (px, py) = chart.backend_coord(&(x.0, y.1));
            labels.push(Label::new(y_label, (px + 4, py + 8), 10.0, Align::Left));
            let c = colour(panel.class);
            for p in &panel.paths {
                chart
                    .draw_series(LineSeries::new(p.iter().copied(), c.stroke_width(1)))
                    .map_err(|e| anyhow!("chart: {e}"))?;
            }
        }
        Ok(labels)
    })
}
