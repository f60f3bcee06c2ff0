//! PNG line charts for training curves, drawn with plotters into an RGB buffer.
//!
//! Panels are stacked vertically and share the x axis (the training step); all text uses the
//! embedded font (`util::font`). Each unbroken run of a series is reduced to a per-pixel-column
//! min/max envelope before drawing, so a 100k-point curve costs about as much as the plot is wide
//! and still shows every spike. Output is deterministic: same chart, same bytes.

use std::ops::Range;
use std::path::Path;

use anyhow::{bail, Context, Result};
use plotters::backend::BitMapBackend;
use plotters::coord::ranged1d::{BoldPoints, KeyPointHint, NoDefaultFormatting, ValueFormatter};
use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use plotters_backend::{self as pb, BackendColor, BackendCoord, DrawingErrorKind};

use crate::util::font;

/// One curve: `(step, value)` points in drawing order. Non-finite points break the line.
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    pub name: String,
    pub points: Vec<(f64, f64)>,
}

/// One stacked sub-plot. With `log_y`, non-positive values are skipped.
#[derive(Debug, Clone, PartialEq)]
pub struct Panel {
    pub title: String,
    pub y_label: String,
    pub log_y: bool,
    pub series: Vec<Series>,
}

/// A whole figure: `panels` stacked top to bottom, sharing the x axis.
/// Image size is `width` x (`height_per_panel` * panels + title and x-label strips).
#[derive(Debug, Clone, PartialEq)]
pub struct Chart {
    pub title: String,
    pub x_label: String,
    pub panels: Vec<Panel>,
    pub width: u32,
    pub height_per_panel: u32,
}

/// Smallest accepted `width`; below this the tick labels cannot fit.
pub const MIN_WIDTH: u32 = 240;
/// Smallest accepted `height_per_panel`.
pub const MIN_PANEL_HEIGHT: u32 = 120;
/// Largest accepted image side, to bound memory (16384^2 RGB = 768 MiB).
pub const MAX_SIDE: u32 = 16384;

type Rgb = [u8; 3];

use crate::util::png::PALETTE;
const BG: Rgb = [255, 255, 255];
const GRID: Rgb = [222, 222, 222];
const MINOR_GRID: Rgb = [240, 240, 240];
const FRAME: Rgb = [40, 40, 40];
const TEXT: Rgb = [20, 20, 20];
const LEGEND_BG: Rgb = [250, 250, 250];
const LEGEND_BORDER: Rgb = [160, 160, 160];

fn rgb(c: Rgb) -> RGBColor {
    RGBColor(c[0], c[1], c[2])
}

// Text sizes (plotters' font size, about the line height) and layout, in pixels.
const TITLE_PX: f64 = 18.0;
const PANEL_TITLE_PX: f64 = 15.0;
const LABEL_PX: f64 = 12.0;
const CHART_TITLE_H: i32 = 30;
const TOP_PAD: i32 = 8;
const PANEL_TITLE_H: i32 = 24;
const X_TICKS_H: i32 = 24;
const X_LABEL_H: i32 = 18;
const LEFT_PAD: i32 = 6;
const RIGHT_PAD: i32 = 24;
const TICK_LEN: i32 = 4;
/// Least free space between neighbouring x tick labels.
const X_LABEL_GAP: i32 = 12;
/// Vertical room per y tick label.
const Y_LABEL_PITCH: i32 = 28;

/// A y axis, linear or log10, over `lo..hi` in axis units (log10 of the value on log axes).
/// Its own key points replace plotters' log ticks, which are empty for ranges inside a decade.
#[derive(Debug, Clone, PartialEq)]
struct YAxis {
    lo: f64,
    hi: f64,
    log: bool,
}

impl YAxis {
    fn units(&self) -> RangedCoordf64 {
        (self.lo..self.hi).into()
    }
}

impl Ranged for YAxis {
    type FormatOption = NoDefaultFormatting;
    type ValueType = f64;

    fn map(&self, v: &f64, limit: (i32, i32)) -> i32 {
        let u = if self.log { v.log10() } else { *v };
        self.units().map(&u, limit)
    }

    fn key_points<H: KeyPointHint>(&self, hint: H) -> Vec<f64> {
        if !self.log {
            return self.units().key_points(hint);
        }
        let n = hint.bold_points();
        let mut ticks = log_ticks(self.lo, self.hi, n);
        // The light pass asks for more points than labels: 2..9 multiples as minor grid lines,
        // when the decades are tall enough for them.
        if hint.weight().allow_light_points()
            && hint.max_num_points() > n
            && self.hi - self.lo <= n as f64
        {
            ticks.extend(log_multiples(
                self.lo,
                self.hi,
                &[2.0, 3.0, 4.0, 6.0, 7.0, 8.0, 9.0],
            ));
        }
        ticks
    }

    fn range(&self) -> Range<f64> {
        if self.log {
            10f64.powf(self.lo)..10f64.powf(self.hi)
        } else {
            self.lo..self.hi
        }
    }
}

impl ValueFormatter<f64> for YAxis {
    fn format_ext(&self, v: &f64) -> String {
        // Log ticks are spaced like their own magnitude.
        fmt_tick(*v, if self.log { v.abs() } else { self.hi - self.lo })
    }
}

/// Strips trailing zeros after a decimal point ("2.50" -> "2.5", "3.0" -> "3").
fn trim_zeros(s: &str) -> String {
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s.to_string()
    }
}

/// Formats a tick value on an axis spanning about `scale`: as many decimals as that span needs,
/// trailing zeros trimmed, exponent form for large values and tiny spans (decided by the span, so
/// one axis does not mix "0.0001" and "5e-5"), and float noise ("0.30000000000000004", 1e-17 for
/// zero) gone.
fn fmt_tick(v: f64, scale: f64) -> String {
    let scale = if scale.is_finite() && scale > 0.0 {
        scale
    } else {
        v.abs().max(1.0)
    };
    if !v.is_finite() || v.abs() < scale * 1e-9 {
        return if v.is_finite() {
            "0".to_string()
        } else {
            v.to_string()
        };
    }
    let s_mag = scale.log10().floor() as i32;
    let mag = v.abs().log10().floor() as i32;
    if mag < 6 && s_mag >= -4 {
        let decimals = (2 - s_mag).clamp(0, 12) as usize;
        let s = trim_zeros(&format!("{v:.decimals$}"));
        if s == "-0" {
            "0".to_string()
        } else {
            s
        }
    } else {
        let digits = (mag - s_mag + 2).clamp(0, 6) as usize;
        let s = format!("{v:.digits$e}");
        let (m, e) = s.split_once('e').unwrap_or((&s, "0"));
        format!("{}e{e}", trim_zeros(m))
    }
}

/// The values `m * 10^k` (for `m` in `mantissas`) inside `lo..hi` (log10 units), ascending.
fn log_multiples(lo: f64, hi: f64, mantissas: &[f64]) -> Vec<f64> {
    (lo.floor() as i32..=hi.ceil() as i32)
        .flat_map(|k| mantissas.iter().map(move |m| m * 10f64.powi(k)))
        .filter(|v| {
            let u = v.log10();
            u >= lo - 1e-9 && u <= hi + 1e-9
        })
        .collect()
}

/// At most `n` labelled ticks of a log axis over `lo..hi` (log10 units): the densest of decades,
/// 1-2-5 and 1..9 multiples that fits; every k-th decade when even the decades crowd; plain
/// linear steps when the range is too short to hold two of them.
fn log_ticks(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    let n = n.max(2);
    let decades = log_multiples(lo, hi, &[1.0]);
    if decades.len() > n {
        let every = decades.len().div_ceil(n) as i64;
        return decades
            .into_iter()
            .filter(|v| (v.log10().round() as i64).rem_euclid(every) == 0)
            .collect();
    }
    let mut best = decades;
    for ms in [
        &[1.0, 2.0, 5.0][..],
        &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0],
    ] {
        let t = log_multiples(lo, hi, ms);
        if t.len() > n {
            break;
        }
        best = t;
    }
    if best.len() < 2 {
        let values: RangedCoordf64 = (10f64.powf(lo)..10f64.powf(hi)).into();
        return values.key_points(n);
    }
    best
}

/// Range of finite values, or None when there are none.
fn min_max(vals: impl Iterator<Item = f64>) -> Option<(f64, f64)> {
    let mut out: Option<(f64, f64)> = None;
    for v in vals.filter(|v| v.is_finite()) {
        out = Some(match out {
            None => (v, v),
            Some((a, b)) => (a.min(v), b.max(v)),
        });
    }
    out
}

/// The shown window for data spanning `range`, padded by `pad` of the span. All-equal values get
/// a window around them so the line sits mid-panel; no values give 0..1.
fn window(range: Option<(f64, f64)>, pad: f64) -> (f64, f64) {
    let (lo, hi) = range.unwrap_or((0.0, 1.0));
    if hi - lo <= lo.abs().max(hi.abs()) * 1e-12 {
        let d = if lo == 0.0 { 1.0 } else { lo.abs() * 0.1 };
        (lo - d, hi + d)
    } else {
        let d = (hi - lo) * pad;
        (lo - d, hi + d)
    }
}

/// The y axis of a panel whose drawable values span `range`.
fn y_axis(range: Option<(f64, f64)>, log: bool) -> YAxis {
    if log {
        let (a, b) = range.unwrap_or((1.0, 10.0));
        let (lo, hi) = (a.log10(), b.log10());
        let (lo, hi) = if hi - lo < 1e-9 {
            (lo - 0.5, hi + 0.5)
        } else {
            let d = (hi - lo) * 0.05;
            (lo - d, hi + d)
        };
        YAxis { lo, hi, log }
    } else {
        let (lo, hi) = window(range, 0.05);
        YAxis { lo, hi, log }
    }
}

fn drawable(panel: &Panel, x: f64, y: f64) -> bool {
    x.is_finite() && y.is_finite() && (!panel.log_y || y > 0.0)
}

/// Legend text per series: its name, with " (no data)" when none of its points can be drawn.
fn legend_labels(panel: &Panel) -> Vec<String> {
    panel
        .series
        .iter()
        .map(|s| {
            if s.points.iter().any(|&(x, y)| drawable(panel, x, y)) {
                s.name.clone()
            } else {
                format!("{} (no data)", s.name)
            }
        })
        .collect()
}

/// Everything placed before any pixel is drawn (and checked by tests).
#[derive(Debug, Clone)]
struct Layout {
    width: u32,
    height: u32,
    title_h: i32,
    /// The shared x window, in steps.
    x: (f64, f64),
    x_labels: usize,
    y_axes: Vec<YAxis>,
    y_labels: usize,
    /// Width of the y label area left of every plot (tick labels and the axis name), so all
    /// panels' plots line up on the shared x axis.
    y_area: i32,
    plot_w: i32,
}

fn x_coord(lay: &Layout) -> RangedCoordf64 {
    (lay.x.0..lay.x.1).into()
}

fn layout(chart: &Chart) -> Result<Layout> {
    if chart.panels.is_empty() {
        bail!("chart {:?} is empty: it has no panels", chart.title);
    }
    if chart.panels.iter().all(|p| p.series.is_empty()) {
        bail!(
            "chart {:?} is empty: none of its {} panels has a series",
            chart.title,
            chart.panels.len()
        );
    }
    if chart.width < MIN_WIDTH || chart.width > MAX_SIDE {
        bail!(
            "chart {:?}: width {} outside {}..={}",
            chart.title,
            chart.width,
            MIN_WIDTH,
            MAX_SIDE
        );
    }
    if chart.height_per_panel < MIN_PANEL_HEIGHT || chart.height_per_panel > MAX_SIDE {
        bail!(
            "chart {:?}: height_per_panel {} outside {}..={}",
            chart.title,
            chart.height_per_panel,
            MIN_PANEL_HEIGHT,
            MAX_SIDE
        );
    }
    let title_h = if chart.title.is_empty() {
        TOP_PAD
    } else {
        CHART_TITLE_H
    };
    let xlabel_h = if chart.x_label.is_empty() {
        0
    } else {
        X_LABEL_H
    };
    let hp = chart.height_per_panel as i64;
    let height = title_h as i64 + hp * chart.panels.len() as i64 + xlabel_h as i64;
    if height > MAX_SIDE as i64 {
        bail!(
            "chart {:?}: total height {} exceeds {}",
            chart.title,
            height,
            MAX_SIDE
        );
    }

    let plot_h = hp as i32 - PANEL_TITLE_H - X_TICKS_H;
    let y_labels = (plot_h / Y_LABEL_PITCH).clamp(2, 10) as usize;
    let y_axes: Vec<YAxis> = chart
        .panels
        .iter()
        .map(|p| {
            let ys = p
                .series
                .iter()
                .flat_map(|s| s.points.iter())
                .filter(|&&(x, y)| drawable(p, x, y))
                .map(|&(_, y)| y);
            y_axis(min_max(ys), p.log_y)
        })
        .collect();
    let mut label_w = 0;
    for a in &y_axes {
        for v in a.key_points(BoldPoints(y_labels)) {
            label_w = label_w.max(font::text_size(&a.format_ext(&v), LABEL_PX)?.0 as i32);
        }
    }
    let has_ylabel = chart.panels.iter().any(|p| !p.y_label.is_empty());
    let y_area = if has_ylabel { LABEL_PX as i32 + 6 } else { 0 } + label_w + 2 * TICK_LEN + 4;
    let plot_w = chart.width as i32 - LEFT_PAD - y_area - RIGHT_PAD;
    if plot_w < 60 {
        bail!(
            "chart {:?}: width {} leaves no room for the plot after the tick labels",
            chart.title,
            chart.width
        );
    }

    let xs = chart.panels.iter().flat_map(|p| {
        p.series
            .iter()
            .flat_map(|s| s.points.iter())
            .filter(move |&&(x, y)| drawable(p, x, y))
            .map(|&(x, _)| x)
    });
    let mut lay = Layout {
        width: chart.width,
        height: height as u32,
        title_h,
        x: window(min_max(xs), 0.01),
        x_labels: 2,
        y_axes,
        y_labels,
        y_area,
        plot_w,
    };
    // As many x labels as fit side by side with a gap.
    for n in (2..=(plot_w / 50).clamp(2, 12) as usize).rev() {
        lay.x_labels = n;
        let spans = x_label_spans(&lay)?;
        if spans.windows(2).all(|p| p[0].1 + X_LABEL_GAP <= p[1].0) {
            break;
        }
    }
    Ok(lay)
}

fn fmt_x(lay: &Layout, v: f64) -> String {
    fmt_tick(v, lay.x.1 - lay.x.0)
}

/// Horizontal pixel extent (relative to the plot's left edge) of each x tick label.
fn x_label_spans(lay: &Layout) -> Result<Vec<(i32, i32)>> {
    let coord = x_coord(lay);
    coord
        .key_points(BoldPoints(lay.x_labels))
        .into_iter()
        .map(|v| {
            let x = coord.map(&v, (0, lay.plot_w - 1));
            let w = font::text_size(&fmt_x(lay, v), LABEL_PX)?.0 as i32;
            Ok((x - w / 2, x - w / 2 + w))
        })
        .collect()
}

/// Per-pixel-column envelope of one unbroken run of pixel points: consecutive points in the same
/// column collapse to (first, min, max, last), which covers the pixels every segment would.
fn envelope(points: impl IntoIterator<Item = (i32, i32)>) -> Vec<(i32, i32)> {
    let mut out: Vec<(i32, i32)> = Vec::new();
    let mut push = |col: (i32, i32, i32, i32, i32)| {
        let (x, first, lo, hi, last) = col;
        for y in [first, lo, hi, last] {
            if out.last() != Some(&(x, y)) {
                out.push((x, y));
            }
        }
    };
    let mut col: Option<(i32, i32, i32, i32, i32)> = None;
    for (x, y) in points {
        match &mut col {
            Some((cx, _, lo, hi, last)) if *cx == x => {
                *lo = (*lo).min(y);
                *hi = (*hi).max(y);
                *last = y;
            }
            _ => {
                if let Some(c) = col.take() {
                    push(c);
                }
                col = Some((x, y, y, y, y));
            }
        }
    }
    if let Some(c) = col {
        push(c);
    }
    out
}

/// A 2-pixel stroke as four 1-pixel paths one pixel apart: plotters fills a wider path as one
/// outline polygon, which loses pixels where a noisy curve folds back on itself. A lone point
/// gets a 3x3 dot so it stays visible.
fn stroke(root: &DrawingArea<Canvas<'_>, Shift>, path: &[(i32, i32)], c: RGBColor) -> Result<()> {
    if let [(x, y)] = path {
        root.draw(&Rectangle::new(
            [(x - 1, y - 1), (x + 1, y + 1)],
            c.filled(),
        ))?;
        return Ok(());
    }
    for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
        let shifted: Vec<(i32, i32)> = path.iter().map(|&(x, y)| (x + dx, y + dy)).collect();
        root.draw(&PathElement::new(shifted, c.stroke_width(1)))?;
    }
    Ok(())
}

/// The legend corner that covers the fewest drawn points, in the order upper right, upper left,
/// lower right, lower left on ties.
fn legend_corner(
    runs: &[Vec<Vec<(i32, i32)>>],
    xr: &Range<i32>,
    yr: &Range<i32>,
) -> SeriesLabelPosition {
    let (mx, my) = ((xr.start + xr.end) / 2, (yr.start + yr.end) / 2);
    let count = |right: bool, lower: bool| {
        runs.iter()
            .flatten()
            .flatten()
            .filter(|&&(x, y)| (x >= mx) == right && (y >= my) == lower)
            .count()
    };
    let corners = [
        (SeriesLabelPosition::UpperRight, count(true, false)),
        (SeriesLabelPosition::UpperLeft, count(false, false)),
        (SeriesLabelPosition::LowerRight, count(true, true)),
        (SeriesLabelPosition::LowerLeft, count(false, true)),
    ];
    // min_by_key keeps the first of equal minima, so the order above breaks ties.
    corners
        .into_iter()
        .min_by_key(|c| c.1)
        .map(|c| c.0)
        .unwrap_or(SeriesLabelPosition::UpperRight)
}

/// plotters' bitmap backend with all text drawn by `util::font` (see there why).
struct Canvas<'a>(BitMapBackend<'a>);

type Drawing<E> = std::result::Result<(), DrawingErrorKind<E>>;

fn font_error<E: std::error::Error + Send + Sync>(e: anyhow::Error) -> DrawingErrorKind<E> {
    DrawingErrorKind::FontError(e.into())
}

impl<'a> DrawingBackend for Canvas<'a> {
    type ErrorType = <BitMapBackend<'a> as DrawingBackend>::ErrorType;

    fn get_size(&self) -> (u32, u32) {
        self.0.get_size()
    }
    fn ensure_prepared(&mut self) -> Drawing<Self::ErrorType> {
        self.0.ensure_prepared()
    }
    fn present(&mut self) -> Drawing<Self::ErrorType> {
        self.0.present()
    }
    fn draw_pixel(&mut self, p: BackendCoord, c: BackendColor) -> Drawing<Self::ErrorType> {
        self.0.draw_pixel(p, c)
    }
    fn draw_line<S: pb::BackendStyle>(
        &mut self,
        from: BackendCoord,
        to: BackendCoord,
        style: &S,
    ) -> Drawing<Self::ErrorType> {
        self.0.draw_line(from, to, style)
    }
    fn draw_rect<S: pb::BackendStyle>(
        &mut self,
        upper_left: BackendCoord,
        bottom_right: BackendCoord,
        style: &S,
        fill: bool,
    ) -> Drawing<Self::ErrorType> {
        self.0.draw_rect(upper_left, bottom_right, style, fill)
    }
    fn draw_path<S: pb::BackendStyle, I: IntoIterator<Item = BackendCoord>>(
        &mut self,
        path: I,
        style: &S,
    ) -> Drawing<Self::ErrorType> {
        self.0.draw_path(path, style)
    }
    fn draw_circle<S: pb::BackendStyle>(
        &mut self,
        center: BackendCoord,
        radius: u32,
        style: &S,
        fill: bool,
    ) -> Drawing<Self::ErrorType> {
        self.0.draw_circle(center, radius, style, fill)
    }
    fn fill_polygon<S: pb::BackendStyle, I: IntoIterator<Item = BackendCoord>>(
        &mut self,
        vert: I,
        style: &S,
    ) -> Drawing<Self::ErrorType> {
        self.0.fill_polygon(vert, style)
    }
    fn blit_bitmap(
        &mut self,
        pos: BackendCoord,
        size: (u32, u32),
        src: &[u8],
    ) -> Drawing<Self::ErrorType> {
        self.0.blit_bitmap(pos, size, src)
    }

    fn estimate_text_size<T: pb::BackendTextStyle>(
        &self,
        text: &str,
        style: &T,
    ) -> std::result::Result<(u32, u32), DrawingErrorKind<Self::ErrorType>> {
        font::text_size(text, style.size()).map_err(font_error)
    }

    /// Places the line box by the style's anchor and rotation, as plotters' own text does.
    fn draw_text<T: pb::BackendTextStyle>(
        &mut self,
        text: &str,
        style: &T,
        pos: BackendCoord,
    ) -> Drawing<Self::ErrorType> {
        let color = style.color();
        if color.alpha == 0.0 {
            return Ok(());
        }
        let (w, h) = font::text_size(text, style.size()).map_err(font_error)?;
        let (w, h) = (w as i32, h as i32);
        let anchor = style.anchor();
        let dx = match anchor.h_pos {
            HPos::Left => 0,
            HPos::Center => -w / 2,
            HPos::Right => -w,
        };
        let dy = match anchor.v_pos {
            VPos::Top => 0,
            VPos::Center => -h / 2,
            VPos::Bottom => -h,
        };
        let turn = style.transform();
        let mut res = Ok(());
        font::rasterize(text, style.size(), |x, y, cov| {
            if res.is_ok() {
                let (x, y) = turn.transform(x + dx, y + dy);
                let c = BackendColor {
                    alpha: color.alpha * f64::from(cov.clamp(0.0, 1.0)),
                    rgb: color.rgb,
                };
                res = self.0.draw_pixel((pos.0 + x, pos.1 + y), c);
            }
        })
        .map_err(font_error)?;
        res
    }
}

/// One drawn panel: its plot area in pixels (end-exclusive) and the mapping plotters used; the
/// tests map data to pixels with it.
#[cfg_attr(not(test), allow(dead_code))]
struct PanelGeom {
    xr: Range<i32>,
    yr: Range<i32>,
    coord: Cartesian2d<RangedCoordf64, YAxis>,
}

struct Drawn {
    width: u32,
    height: u32,
    px: Vec<u8>,
    #[cfg_attr(not(test), allow(dead_code))]
    panels: Vec<PanelGeom>,
}

fn draw(chart: &Chart) -> Result<Drawn> {
    let lay = layout(chart)?;
    paint(chart, &lay).with_context(|| format!("drawing chart {:?}", chart.title))
}

fn paint(chart: &Chart, lay: &Layout) -> Result<Drawn> {
    let (w, h) = (lay.width, lay.height);
    let hp = chart.height_per_panel as i32;
    let mut px = vec![0u8; w as usize * h as usize * 3];
    let mut panels = Vec::new();
    let label_style = font::style(LABEL_PX, TEXT)?;
    let top_center = Pos::new(HPos::Center, VPos::Top);
    {
        let root = Canvas(BitMapBackend::with_buffer(&mut px, (w, h))).into_drawing_area();
        root.fill(&rgb(BG))?;
        if !chart.title.is_empty() {
            let style = font::style(TITLE_PX, TEXT)?.pos(top_center);
            root.draw_text(&chart.title, &style, (w as i32 / 2, 7))?;
        }
        let fx = |v: &f64| fmt_x(lay, *v);
        for (i, (panel, ya)) in chart.panels.iter().zip(&lay.y_axes).enumerate() {
            let area = root
                .clone()
                .shrink((0, lay.title_h + hp * i as i32), (w, hp));
            let mut cc = ChartBuilder::on(&area)
                .margin_top(PANEL_TITLE_H)
                .margin_left(LEFT_PAD)
                .margin_right(RIGHT_PAD)
                .x_label_area_size(X_TICKS_H)
                .y_label_area_size(lay.y_area)
                .build_cartesian_2d(x_coord(lay), ya.clone())?;
            {
                let mut mesh = cc.configure_mesh();
                mesh.x_labels(lay.x_labels)
                    .y_labels(lay.y_labels)
                    .x_label_formatter(&fx)
                    .x_max_light_lines(0)
                    .y_max_light_lines(if ya.log { 10 } else { 0 })
                    .bold_line_style(rgb(GRID).stroke_width(1))
                    .light_line_style(rgb(MINOR_GRID).stroke_width(1))
                    .axis_style(rgb(FRAME).stroke_width(1))
                    .label_style(label_style.clone())
                    .set_all_tick_mark_size(TICK_LEN);
                if !panel.y_label.is_empty() {
                    mesh.y_desc(panel.y_label.as_str())
                        .axis_desc_style(label_style.clone());
                }
                mesh.draw()?;
            }
            let (xr, yr) = cc.plotting_area().get_pixel_range();

            // Series, in pixels: each unbroken run clamped into the plot, then enveloped.
            let to_px = |&(x, y): &(f64, f64)| {
                let (px, py) = cc.backend_coord(&(x, y));
                (
                    px.clamp(xr.start, xr.end - 1),
                    py.clamp(yr.start, yr.end - 1),
                )
            };
            let runs: Vec<Vec<Vec<(i32, i32)>>> = panel
                .series
                .iter()
                .map(|s| {
                    s.points
                        .split(|&(x, y)| !drawable(panel, x, y))
                        .filter(|run| !run.is_empty())
                        .map(|run| envelope(run.iter().map(to_px)))
                        .collect()
                })
                .collect();
            for (si, series_runs) in runs.iter().enumerate() {
                for run in series_runs {
                    stroke(&root, run, rgb(PALETTE[si % PALETTE.len()]))?;
                }
            }
            // The frame joins the axis lines plotters drew just outside the plot.
            root.draw(&Rectangle::new(
                [(xr.start - 1, yr.start - 1), (xr.end, yr.end)],
                rgb(FRAME).stroke_width(1),
            ))?;

            let mid_x = (xr.start + xr.end) / 2;
            if !panel.title.is_empty() {
                let style =
                    font::style(PANEL_TITLE_PX, TEXT)?.pos(Pos::new(HPos::Center, VPos::Bottom));
                root.draw_text(&panel.title, &style, (mid_x, yr.start - 5))?;
            }
            if runs.iter().all(|r| r.is_empty()) {
                let style = font::style(PANEL_TITLE_PX, LEGEND_BORDER)?
                    .pos(Pos::new(HPos::Center, VPos::Center));
                root.draw_text("(no data)", &style, (mid_x, (yr.start + yr.end) / 2))?;
            }
            if !panel.series.is_empty() {
                // Legend entries come from (empty) series on the chart context; series without
                // drawable points get no swatch.
                for (si, (label, series_runs)) in
                    legend_labels(panel).into_iter().zip(&runs).enumerate()
                {
                    let c = rgb(PALETTE[si % PALETTE.len()]);
                    let anno = cc.draw_series(std::iter::empty::<PathElement<(f64, f64)>>())?;
                    anno.label(label);
                    if !series_runs.is_empty() {
                        anno.legend(move |(x, y)| {
                            Rectangle::new([(x, y - 1), (x + 17, y + 1)], c.filled())
                        });
                    }
                }
                cc.configure_series_labels()
                    .position(legend_corner(&runs, &xr, &yr))
                    .margin(6)
                    .legend_area_size(24)
                    .background_style(rgb(LEGEND_BG).filled())
                    .border_style(rgb(LEGEND_BORDER).stroke_width(1))
                    .label_font(label_style.clone())
                    .draw()?;
            }
            if i + 1 == chart.panels.len() && !chart.x_label.is_empty() {
                let style = label_style.pos(top_center);
                root.draw_text(
                    &chart.x_label,
                    &style,
                    (mid_x, lay.title_h + hp * (i as i32 + 1) + 1),
                )?;
            }
            panels.push(PanelGeom {
                xr,
                yr,
                coord: cc.as_coord_spec().clone(),
            });
        }
        root.present()?;
    }
    Ok(Drawn {
        width: w,
        height: h,
        px,
        panels,
    })
}

/// Renders `chart` to RGB8 pixels, row-major: returns (width, height, pixels).
pub fn render_rgb(chart: &Chart) -> Result<(u32, u32, Vec<u8>)> {
    let d = draw(chart)?;
    Ok((d.width, d.height, d.px))
}

/// Renders `chart` and encodes it as PNG bytes with the project's one encoder (fixed
/// compression and filter, no timestamp or other ancillary chunks, so equal charts give equal
/// bytes).
pub fn encode_png(chart: &Chart) -> Result<Vec<u8>> {
    let (w, h, px) = render_rgb(chart)?;
    crate::util::png::encode_png_rgb(&px, w, h)
        .with_context(|| format!("encoding chart {:?}", chart.title))
}

/// Renders `chart` to a PNG at `path`, atomically (`util::atomic::write_file`).
pub fn write_png(chart: &Chart, path: &Path) -> Result<()> {
    let bytes = encode_png(chart)?;
    crate::util::atomic::write_file(path, &bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn series(name: &str, points: Vec<(f64, f64)>) -> Series {
        Series {
            name: name.to_string(),
            points,
        }
    }

    fn one_panel(log_y: bool, s: Vec<Series>) -> Chart {
        Chart {
            title: "test".into(),
            x_label: "step".into(),
            panels: vec![Panel {
                title: "p".into(),
                y_label: "v".into(),
                log_y,
                series: s,
            }],
            width: 420,
            height_per_panel: 220,
        }
    }

    fn loss_chart() -> Chart {
        let loss: Vec<(f64, f64)> = (0..500)
            .map(|i| (i as f64 * 10.0, 2.0 * (-(i as f64) / 150.0).exp() + 0.05))
            .collect();
        let acc: Vec<(f64, f64)> = (0..500)
            .map(|i| (i as f64 * 10.0, 1.0 - 0.5 * (-(i as f64) / 100.0).exp()))
            .collect();
        Chart {
            title: "run".into(),
            x_label: "step".into(),
            panels: vec![
                Panel {
                    title: "loss".into(),
                    y_label: "loss".into(),
                    log_y: true,
                    series: vec![series("total", loss)],
                },
                Panel {
                    title: "acc".into(),
                    y_label: "".into(),
                    log_y: false,
                    series: vec![series("event acc", acc)],
                },
            ],
            width: 640,
            height_per_panel: 240,
        }
    }

    fn pixel(d: &Drawn, x: i32, y: i32) -> Rgb {
        let i = (y as usize * d.width as usize + x as usize) * 3;
        [d.px[i], d.px[i + 1], d.px[i + 2]]
    }

    /// Rows strictly inside panel `g`'s plot in column `x` that have colour `c`.
    fn rows_with(d: &Drawn, g: &PanelGeom, x: i32, c: Rgb) -> Vec<i32> {
        (g.yr.start + 1..g.yr.end - 1)
            .filter(|&y| pixel(d, x, y) == c)
            .collect()
    }

    fn count_colour(px: &[u8], c: Rgb) -> usize {
        px.chunks_exact(3).filter(|p| *p == c).count()
    }

    fn at(g: &PanelGeom, x: f64, y: f64) -> (i32, i32) {
        g.coord.translate(&(x, y))
    }

    #[test]
    fn png_decodes_to_stated_size() {
        let chart = loss_chart();
        let (w, h, px) = render_rgb(&chart).unwrap();
        assert_eq!(w, 640);
        assert_eq!(h as i32, CHART_TITLE_H + 2 * 240 + X_LABEL_H);
        assert_eq!(px.len(), w as usize * h as usize * 3);
        let bytes = encode_png(&chart).unwrap();
        assert_eq!(
            crate::util::png::decode_png_rgb(&bytes).unwrap(),
            (w, h, px)
        );
    }

    #[test]
    fn renders_are_byte_identical() {
        let a = encode_png(&loss_chart()).unwrap();
        let b = encode_png(&loss_chart().clone()).unwrap();
        assert_eq!(a, b);
        let mut other = loss_chart();
        other.title = "run 2".into();
        assert_ne!(a, encode_png(&other).unwrap());
    }

    #[test]
    fn text_is_drawn_with_the_embedded_font() {
        let mut bare = loss_chart();
        bare.title = String::new();
        bare.x_label = String::new();
        for p in &mut bare.panels {
            p.title = String::new();
            p.y_label = String::new();
        }
        // Only the title strip changes between the two, and it gets dark, anti-aliased glyphs.
        let titled = draw(&loss_chart()).unwrap();
        let strip = |d: &Drawn| {
            (0..TOP_PAD)
                .flat_map(|y| (0..d.width as i32).map(move |x| (x, y)))
                .filter(|&(x, y)| pixel(d, x, y) != BG)
                .count()
        };
        assert_eq!(strip(&draw(&bare).unwrap()), 0);
        let title: Vec<Rgb> = (0..CHART_TITLE_H)
            .flat_map(|y| (0..640).map(move |x| (x, y)))
            .map(|(x, y)| pixel(&titled, x, y))
            .filter(|&p| p != BG)
            .collect();
        assert!(title.len() > 60, "{} title pixels", title.len());
        assert!(title.iter().any(|p| p[0] < 60), "no dark pixels");
        assert!(
            title.iter().any(|p| p[0] > 100 && p[0] < 240),
            "not anti-aliased"
        );
        // Names beyond ASCII render too.
        render_rgb(&one_panel(
            false,
            vec![series("λ-loss", vec![(0.0, 1.0), (1.0, 2.0)])],
        ))
        .unwrap();
    }

    #[test]
    fn constant_series_draws_on_mapped_row() {
        let chart = one_panel(
            false,
            vec![series("c", (0..=100).map(|i| (i as f64, 0.5)).collect())],
        );
        let d = draw(&chart).unwrap();
        let g = &d.panels[0];
        let row = at(g, 50.0, 0.5).1;
        // All-equal values get a symmetric window, so the line sits mid-panel.
        assert!(
            (row - (g.yr.start + g.yr.end) / 2).abs() <= 1,
            "row {row} not mid-panel {:?}",
            g.yr
        );
        let c = PALETTE[0];
        let cols = g.xr.start + 2..g.xr.end - 2;
        let n = cols.clone().count();
        let on_row = cols.clone().filter(|&x| pixel(&d, x, row) == c).count();
        assert!(
            on_row * 10 >= n * 9,
            "{on_row} of {n} columns have the colour on row {row}"
        );
        for far in [row - 4, row + 5] {
            assert_eq!(
                cols.clone().filter(|&x| pixel(&d, x, far) == c).count(),
                0,
                "colour on row {far}"
            );
        }
    }

    #[test]
    fn ramp_follows_axis_mapping() {
        let chart = one_panel(
            false,
            vec![series(
                "ramp",
                (0..=200).map(|i| (i as f64, i as f64 * 0.5)).collect(),
            )],
        );
        let d = draw(&chart).unwrap();
        let g = &d.panels[0];
        for xv in [30.0, 100.0, 170.0] {
            let (x, want) = at(g, xv, xv * 0.5);
            let rows = rows_with(&d, g, x, PALETTE[0]);
            assert!(!rows.is_empty(), "no colour in column {x}");
            assert!(
                rows.iter().all(|&y| (y - want).abs() <= 3),
                "column {x}: rows {rows:?}, want ~{want}"
            );
        }
    }

    #[test]
    fn nan_breaks_line_and_no_data_in_legend() {
        let pts: Vec<(f64, f64)> = (0..=100)
            .map(|i| {
                let y = match i {
                    40..=60 => f64::NAN,
                    70 => f64::INFINITY,
                    _ => 1.0,
                };
                (i as f64, y)
            })
            .collect();
        let empty = series(
            "ghost",
            vec![(0.0, f64::NAN), (f64::NAN, 1.0), (5.0, f64::NEG_INFINITY)],
        );
        let chart = one_panel(false, vec![series("gappy", pts), empty]);
        let lay = layout(&chart).unwrap();
        let ya = &lay.y_axes[0];
        assert!(ya.lo.is_finite() && ya.hi.is_finite() && ya.lo < 1.0 && ya.hi > 1.0);
        let d = draw(&chart).unwrap();
        let g = &d.panels[0];
        for xv in [20.0, 85.0] {
            let (x, row) = at(g, xv, 1.0);
            assert!(
                rows_with(&d, g, x, PALETTE[0]).contains(&row),
                "line missing at x={xv}"
            );
        }
        let gap = at(g, 50.0, 1.0).0;
        assert!(
            rows_with(&d, g, gap, PALETTE[0]).is_empty(),
            "line drawn through the NaN gap"
        );
        assert_eq!(
            legend_labels(&chart.panels[0]),
            vec!["gappy".to_string(), "ghost (no data)".to_string()]
        );
        assert_eq!(
            count_colour(&d.px, PALETTE[1]),
            0,
            "a series without data left pixels"
        );
    }

    #[test]
    fn chart_with_only_empty_series_renders() {
        let chart = one_panel(
            true,
            vec![
                series("none", vec![(0.0, f64::NAN)]),
                series("zero", vec![(1.0, 0.0)]),
            ],
        );
        let (_, _, px) = render_rgb(&chart).unwrap();
        // (Not the grey palette entry: anti-aliased text may hit it.)
        for c in &PALETTE[..2] {
            assert_eq!(count_colour(&px, *c), 0);
        }
        assert_eq!(
            legend_labels(&chart.panels[0]),
            vec!["none (no data)", "zero (no data)"]
        );
    }

    #[test]
    fn log_panel_skips_non_positive_values() {
        let pts: Vec<(f64, f64)> = (0..=100)
            .map(|i| {
                let y = match i {
                    45..=50 => 0.0,
                    51..=55 => -3.0,
                    _ => 10f64.powf(i as f64 / 50.0),
                };
                (i as f64, y)
            })
            .collect();
        let chart = one_panel(true, vec![series("loss", pts)]);
        let lay = layout(&chart).unwrap();
        let ya = &lay.y_axes[0];
        assert!(
            ya.log && ya.lo < 0.0 && ya.lo > -0.5 && ya.hi > 2.0 && ya.hi < 2.5,
            "{ya:?}"
        );
        assert_eq!(
            ya.key_points(BoldPoints(lay.y_labels)),
            vec![1.0, 10.0, 100.0]
        );
        let d = draw(&chart).unwrap();
        let g = &d.panels[0];
        let gap = at(g, 50.0, 1.0).0;
        assert!(
            rows_with(&d, g, gap, PALETTE[0]).is_empty(),
            "non-positive values were drawn"
        );
        let (x, want) = at(g, 25.0, 10f64.powf(0.5));
        let rows = rows_with(&d, g, x, PALETTE[0]);
        assert!(
            !rows.is_empty() && rows.iter().all(|&y| (y - want).abs() <= 3),
            "rows {rows:?}, want ~{want}"
        );
        // Decades this tall get unlabelled 2..9 grid lines; a linear panel gets none.
        let minor_rows = |d: &Drawn| {
            let g = &d.panels[0];
            g.yr.clone()
                .filter(|&y| {
                    let n =
                        g.xr.clone()
                            .filter(|&x| pixel(d, x, y) == MINOR_GRID)
                            .count();
                    n * 2 > g.xr.len()
                })
                .count()
        };
        assert!(minor_rows(&d) >= 10, "{} minor grid rows", minor_rows(&d));
        let linear = one_panel(false, vec![series("v", vec![(0.0, 1.0), (1.0, 100.0)])]);
        assert_eq!(minor_rows(&draw(&linear).unwrap()), 0);
    }

    #[test]
    fn all_equal_values_give_a_window() {
        for v in [0.0, 1e-8, -3.0, 2.5e9] {
            let lay = layout(&one_panel(
                false,
                vec![series("k", vec![(0.0, v), (1.0, v)])],
            ))
            .unwrap();
            let a = &lay.y_axes[0];
            assert!(
                a.lo < v && a.hi > v && a.lo.is_finite() && a.hi.is_finite(),
                "{v}: {a:?}"
            );
            assert!(
                a.key_points(BoldPoints(lay.y_labels)).len() >= 2,
                "{v}: {a:?}"
            );
        }
        let lay = layout(&one_panel(
            true,
            vec![series("k", vec![(0.0, 3.0), (1.0, 3.0)])],
        ))
        .unwrap();
        let a = &lay.y_axes[0];
        assert!(a.lo < 3f64.log10() && a.hi > 3f64.log10());
        assert!(a.key_points(BoldPoints(lay.y_labels)).len() >= 2, "{a:?}");
        // A single x value also gets a window.
        assert!(lay.x.0 < 0.0 && lay.x.1 > 1.0);
        let lay = layout(&one_panel(false, vec![series("k", vec![(7.0, 1.0)])])).unwrap();
        assert!(lay.x.0 < 7.0 && lay.x.1 > 7.0);
    }

    #[test]
    fn bad_charts_are_errors() {
        let mut c = loss_chart();
        c.panels.clear();
        assert!(render_rgb(&c).unwrap_err().to_string().contains("empty"));
        let mut c = loss_chart();
        for p in &mut c.panels {
            p.series.clear();
        }
        assert!(render_rgb(&c).unwrap_err().to_string().contains("empty"));
        let mut c = loss_chart();
        c.width = 100;
        assert!(render_rgb(&c).unwrap_err().to_string().contains("width"));
        let mut c = loss_chart();
        c.height_per_panel = 50;
        assert!(render_rgb(&c)
            .unwrap_err()
            .to_string()
            .contains("height_per_panel"));
        let mut c = loss_chart();
        c.height_per_panel = 9000;
        assert!(render_rgb(&c)
            .unwrap_err()
            .to_string()
            .contains("total height"));
    }

    fn entries(d: &Path) -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(d)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    }

    #[test]
    fn write_png_is_atomic_and_leaves_no_temp() {
        let d = tempfile::tempdir().unwrap();
        let path = d.path().join("curves.png");
        write_png(&loss_chart(), &path).unwrap();
        let first = std::fs::read(&path).unwrap();
        let mut other = loss_chart();
        other.title = "second".into();
        write_png(&other, &path).unwrap();
        assert_eq!(entries(d.path()), vec!["curves.png"]);
        let second = std::fs::read(&path).unwrap();
        assert_ne!(first, second);
        assert_eq!(second, encode_png(&other).unwrap());

        // Failures leave the old file untouched and no temp behind.
        let mut bad = loss_chart();
        bad.panels.clear();
        assert!(write_png(&bad, &path).is_err());
        std::fs::create_dir(d.path().join("taken")).unwrap();
        let err = write_png(&loss_chart(), &d.path().join("taken")).unwrap_err();
        assert!(format!("{err:#}").contains("taken"), "{err:#}");
        assert_eq!(entries(d.path()), vec!["curves.png", "taken"]);
        assert_eq!(std::fs::read(&path).unwrap(), second);
    }

    #[test]
    fn long_series_render_with_envelope() {
        let n = 100_000;
        let mut state = 1u64;
        let mut noisy = Vec::with_capacity(n);
        for i in 0..n {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let u = (state >> 11) as f64 / (1u64 << 53) as f64;
            noisy.push((i as f64, 1.0 + (-(i as f64) / 20_000.0).exp() + 0.3 * u));
        }
        // Zero with a one-point spike every 1000 points: the column holding a spike must show
        // the whole 0..1 span even though its first and last points are both 0.
        let spikes: Vec<(f64, f64)> = (0..n)
            .map(|i| (i as f64, (i % 1000 == 500) as u8 as f64))
            .collect();
        let chart = one_panel(
            false,
            vec![series("noisy", noisy), series("spikes", spikes)],
        );
        let d = draw(&chart).unwrap();
        let g = &d.panels[0];
        assert!(count_colour(&d.px, PALETTE[0]) > 0);
        let col = |i: usize| at(g, i as f64, 0.0).0;
        let spike = (40..60)
            .map(|k| k * 1000 + 500)
            .find(|&i| col(i - 5) == col(i) && col(i + 5) == col(i))
            .unwrap();
        let x = col(spike);
        let rows = rows_with(&d, g, x, PALETTE[1]);
        let (top, bottom) = (at(g, 0.0, 1.0).1, at(g, 0.0, 0.0).1);
        assert!(
            rows.contains(&top) && rows.contains(&bottom),
            "{rows:?} vs {top}..{bottom}"
        );
        // The span is solid except where the other series was drawn over it.
        let covered = (top..=bottom).filter(|&y| pixel(&d, x, y) != BG).count();
        assert_eq!(covered as i32, bottom - top + 1);
        // Past the 2-pixel stroke of the spike and before the next one, the line stays on the
        // zero row.
        let between = x + 2;
        assert!(between < col(spike + 1000));
        let quiet = rows_with(&d, g, between, PALETTE[1]);
        assert!(
            !quiet.is_empty() && quiet.iter().all(|&y| (y - bottom).abs() <= 1),
            "{quiet:?}"
        );
    }

    #[test]
    fn envelope_keeps_first_extremes_and_last_per_column() {
        let pts = [(0, 5), (0, 9), (0, 1), (0, 4), (1, 4), (2, 7), (2, 7)];
        assert_eq!(
            envelope(pts),
            vec![(0, 5), (0, 1), (0, 9), (0, 4), (1, 4), (2, 7)]
        );
        assert_eq!(envelope([(3, 3)]), vec![(3, 3)]);
    }

    #[test]
    fn legend_avoids_the_data() {
        // A rising ramp crosses the bottom-left and top-right corners; top-left stays free.
        let chart = one_panel(
            false,
            vec![series(
                "ramp",
                (0..=100).map(|i| (i as f64, i as f64)).collect(),
            )],
        );
        let d = draw(&chart).unwrap();
        let g = &d.panels[0];
        let (mx, my) = ((g.xr.start + g.xr.end) / 2, (g.yr.start + g.yr.end) / 2);
        let count = |xs: Range<i32>, ys: Range<i32>| {
            ys.flat_map(|y| xs.clone().map(move |x| (x, y)))
                .filter(|&(x, y)| pixel(&d, x, y) == LEGEND_BG)
                .count()
        };
        assert!(count(g.xr.start..mx, g.yr.start..my) > 100);
        assert_eq!(count(mx..g.xr.end, g.yr.start..my), 0);
        assert_eq!(count(g.xr.start..mx, my..g.yr.end), 0);
        // A falling ramp moves it to the upper right.
        let chart = one_panel(
            false,
            vec![series(
                "fall",
                (0..=100).map(|i| (i as f64, -(i as f64))).collect(),
            )],
        );
        let d = draw(&chart).unwrap();
        let g = &d.panels[0];
        let count = |xs: Range<i32>, ys: Range<i32>| {
            ys.flat_map(|y| xs.clone().map(move |x| (x, y)))
                .filter(|&(x, y)| pixel(&d, x, y) == LEGEND_BG)
                .count()
        };
        assert!(count(mx..g.xr.end, g.yr.start..my) > 100);
        assert_eq!(count(g.xr.start..mx, g.yr.start..my), 0);
    }

    #[test]
    fn x_tick_labels_do_not_overlap() {
        for width in [MIN_WIDTH, 300, 640, 1500] {
            let mut c = loss_chart();
            c.width = width;
            for p in &mut c.panels {
                for s in &mut p.series {
                    for pt in &mut s.points {
                        pt.0 *= 1234.5;
                    }
                }
            }
            let lay = layout(&c).unwrap();
            let spans = x_label_spans(&lay).unwrap();
            assert!(spans.len() >= 2, "width {width}: {spans:?}");
            assert!(
                spans.windows(2).all(|p| p[0].1 + 4 < p[1].0),
                "width {width}: {spans:?}"
            );
            if width >= 640 {
                assert!(spans.len() >= 4, "width {width}: {spans:?}");
            }
            render_rgb(&c).unwrap();
        }
    }

    #[test]
    fn tick_labels_and_log_ticks() {
        assert_eq!(fmt_tick(0.1 + 0.2, 1.0), "0.3");
        assert_eq!(fmt_tick(0.05, 1.0), "0.05");
        assert_eq!(fmt_tick(20000.0, 50000.0), "20000");
        assert_eq!(fmt_tick(-0.0, 2.0), "0");
        assert_eq!(fmt_tick(1e-17, 1.0), "0");
        assert_eq!(fmt_tick(-1e-5, 1.0), "0");
        assert_eq!(fmt_tick(2.5e-5, 1e-5), "2.5e-5");
        assert_eq!(fmt_tick(1.5e7, 5e7), "1.5e7");
        assert_eq!(fmt_tick(2.45e9, 5e8), "2.45e9");
        assert_eq!(fmt_tick(-1.25, 3.0), "-1.25");
        assert_eq!(fmt_tick(0.0003, 0.001), "0.0003");
        assert_eq!(fmt_tick(5e-5, 2e-4), "0.00005");
        // Log labels are spaced like their own magnitude.
        assert_eq!(fmt_tick(0.01, 0.01), "0.01");
        assert_eq!(fmt_tick(100.0, 100.0), "100");
        assert_eq!(fmt_tick(1e7, 1e7), "1e7");
        assert_eq!(fmt_tick(2e-6, 2e-6), "2e-6");

        let l = |a: f64, b: f64| (a.log10(), b.log10());
        let (lo, hi) = l(0.5, 250.0);
        assert_eq!(log_ticks(lo, hi, 5), vec![1.0, 10.0, 100.0]);
        assert_eq!(
            log_ticks(lo, hi, 10),
            vec![0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0, 200.0]
        );
        // Inside one decade: 1..9 multiples.
        let (lo, hi) = l(0.5, 0.9);
        assert_eq!(log_ticks(lo, hi, 5).len(), 5);
        // Too short for two multiples: plain linear steps, inside the range.
        let (lo, hi) = l(0.51, 0.52);
        let t = log_ticks(lo, hi, 5);
        assert!(
            t.len() >= 2 && t.iter().all(|&v| (0.51..=0.52).contains(&v)),
            "{t:?}"
        );
        // Many decades: every k-th, at most n.
        let t = log_ticks(-12.0, 12.0, 5);
        assert_eq!(t, vec![1e-10, 1e-5, 1.0, 1e5, 1e10]);
    }
}
