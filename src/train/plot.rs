//! Dependency-light PNG line charts for training curves.
//!
//! Panels are stacked vertically and share the x axis (the training step). Text uses an embedded
//! 5x7 bitmap font; lines are drawn with Bresenham and a 2x2 brush. Long series are reduced to a
//! per-pixel-column min/max envelope while drawing, so 100k-point curves render in milliseconds.
//! Output is deterministic: same chart, same bytes.

use anyhow::{bail, Context, Result};
use std::io::Write;
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};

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

/// Series colours, cycled per panel (matplotlib's tab10, so curves look familiar).
const PALETTE: [Rgb; 10] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [127, 127, 127],
    [188, 189, 34],
    [23, 190, 207],
];
const BG: Rgb = [255, 255, 255];
const GRID: Rgb = [222, 222, 222];
const MINOR_GRID: Rgb = [240, 240, 240];
const FRAME: Rgb = [40, 40, 40];
const TEXT: Rgb = [20, 20, 20];
const LEGEND_BG: Rgb = [250, 250, 250];
const LEGEND_BORDER: Rgb = [160, 160, 160];

// Layout, in pixels.
const GLYPH_W: i64 = 5;
const GLYPH_H: i64 = 7;
const ADVANCE: i64 = GLYPH_W + 1;
const CHART_TITLE_H: i64 = 30;
const TOP_PAD: i64 = 8;
const PANEL_TITLE_H: i64 = 26;
const X_TICKS_H: i64 = 24;
const X_LABEL_H: i64 = 16;
const RIGHT_PAD: i64 = 24;
const TICK_LEN: i64 = 4;

/// 5x7 glyphs (plus 2 descender rows) for ASCII 32..=126; one byte per row, bit 4 is the
/// leftmost column.
/// Generated from the readable art in `tools/font_gen.py`.
#[rustfmt::skip]
const FONT: [[u8; 9]; 95] = [
    [0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00], // ' '
    [0x04, 0x04, 0x04, 0x04, 0x04, 0x00, 0x04, 0x00, 0x00], // '!'
    [0x0A, 0x0A, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00], // '"'
    [0x0A, 0x0A, 0x1F, 0x0A, 0x1F, 0x0A, 0x0A, 0x00, 0x00], // '#'
    [0x04, 0x0F, 0x14, 0x0E, 0x05, 0x1E, 0x04, 0x00, 0x00], // '$'
    [0x18, 0x19, 0x02, 0x04, 0x08, 0x13, 0x03, 0x00, 0x00], // '%'
    [0x0C, 0x12, 0x14, 0x08, 0x15, 0x12, 0x0D, 0x00, 0x00], // '&'
    [0x04, 0x04, 0x08, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00], // '\''
    [0x02, 0x04, 0x08, 0x08, 0x08, 0x04, 0x02, 0x00, 0x00], // '('
    [0x08, 0x04, 0x02, 0x02, 0x02, 0x04, 0x08, 0x00, 0x00], // ')'
    [0x00, 0x04, 0x15, 0x0E, 0x15, 0x04, 0x00, 0x00, 0x00], // '*'
    [0x00, 0x04, 0x04, 0x1F, 0x04, 0x04, 0x00, 0x00, 0x00], // '+'
    [0x00, 0x00, 0x00, 0x00, 0x00, 0x0C, 0x0C, 0x04, 0x08], // ','
    [0x00, 0x00, 0x00, 0x1F, 0x00, 0x00, 0x00, 0x00, 0x00], // '-'
    [0x00, 0x00, 0x00, 0x00, 0x00, 0x0C, 0x0C, 0x00, 0x00], // '.'
    [0x00, 0x01, 0x02, 0x04, 0x08, 0x10, 0x00, 0x00, 0x00], // '/'
    [0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E, 0x00, 0x00], // '0'
    [0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E, 0x00, 0x00], // '1'
    [0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F, 0x00, 0x00], // '2'
    [0x1F, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0E, 0x00, 0x00], // '3'
    [0x02, 0x06, 0x0A, 0x12, 0x1F, 0x02, 0x02, 0x00, 0x00], // '4'
    [0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E, 0x00, 0x00], // '5'
    [0x06, 0x08, 0x10, 0x1E, 0x11, 0x11, 0x0E, 0x00, 0x00], // '6'
    [0x1F, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08, 0x00, 0x00], // '7'
    [0x0E, 0x11, 0x11, 0x0E, 0x11, 0x11, 0x0E, 0x00, 0x00], // '8'
    [0x0E, 0x11, 0x11, 0x0F, 0x01, 0x02, 0x0C, 0x00, 0x00], // '9'
    [0x00, 0x0C, 0x0C, 0x00, 0x0C, 0x0C, 0x00, 0x00, 0x00], // ':'
    [0x00, 0x00, 0x0C, 0x0C, 0x00, 0x0C, 0x0C, 0x04, 0x08], // ';'
    [0x02, 0x04, 0x08, 0x10, 0x08, 0x04, 0x02, 0x00, 0x00], // '<'
    [0x00, 0x00, 0x1F, 0x00, 0x1F, 0x00, 0x00, 0x00, 0x00], // '='
    [0x08, 0x04, 0x02, 0x01, 0x02, 0x04, 0x08, 0x00, 0x00], // '>'
    [0x0E, 0x11, 0x01, 0x02, 0x04, 0x00, 0x04, 0x00, 0x00], // '?'
    [0x0E, 0x11, 0x01, 0x0D, 0x15, 0x15, 0x0E, 0x00, 0x00], // '@'
    [0x0E, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11, 0x00, 0x00], // 'A'
    [0x1E, 0x11, 0x11, 0x1E, 0x11, 0x11, 0x1E, 0x00, 0x00], // 'B'
    [0x0E, 0x11, 0x10, 0x10, 0x10, 0x11, 0x0E, 0x00, 0x00], // 'C'
    [0x1C, 0x12, 0x11, 0x11, 0x11, 0x12, 0x1C, 0x00, 0x00], // 'D'
    [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x1F, 0x00, 0x00], // 'E'
    [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x10, 0x00, 0x00], // 'F'
    [0x0E, 0x11, 0x10, 0x17, 0x11, 0x11, 0x0F, 0x00, 0x00], // 'G'
    [0x11, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11, 0x00, 0x00], // 'H'
    [0x0E, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0E, 0x00, 0x00], // 'I'
    [0x07, 0x02, 0x02, 0x02, 0x02, 0x12, 0x0C, 0x00, 0x00], // 'J'
    [0x11, 0x12, 0x14, 0x18, 0x14, 0x12, 0x11, 0x00, 0x00], // 'K'
    [0x10, 0x10, 0x10, 0x10, 0x10, 0x10, 0x1F, 0x00, 0x00], // 'L'
    [0x11, 0x1B, 0x15, 0x15, 0x11, 0x11, 0x11, 0x00, 0x00], // 'M'
    [0x11, 0x11, 0x19, 0x15, 0x13, 0x11, 0x11, 0x00, 0x00], // 'N'
    [0x0E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E, 0x00, 0x00], // 'O'
    [0x1E, 0x11, 0x11, 0x1E, 0x10, 0x10, 0x10, 0x00, 0x00], // 'P'
    [0x0E, 0x11, 0x11, 0x11, 0x15, 0x12, 0x0D, 0x00, 0x00], // 'Q'
    [0x1E, 0x11, 0x11, 0x1E, 0x14, 0x12, 0x11, 0x00, 0x00], // 'R'
    [0x0F, 0x10, 0x10, 0x0E, 0x01, 0x01, 0x1E, 0x00, 0x00], // 'S'
    [0x1F, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04, 0x00, 0x00], // 'T'
    [0x11, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E, 0x00, 0x00], // 'U'
    [0x11, 0x11, 0x11, 0x11, 0x11, 0x0A, 0x04, 0x00, 0x00], // 'V'
    [0x11, 0x11, 0x11, 0x15, 0x15, 0x15, 0x0A, 0x00, 0x00], // 'W'
    [0x11, 0x11, 0x0A, 0x04, 0x0A, 0x11, 0x11, 0x00, 0x00], // 'X'
    [0x11, 0x11, 0x0A, 0x04, 0x04, 0x04, 0x04, 0x00, 0x00], // 'Y'
    [0x1F, 0x01, 0x02, 0x04, 0x08, 0x10, 0x1F, 0x00, 0x00], // 'Z'
    [0x0E, 0x08, 0x08, 0x08, 0x08, 0x08, 0x0E, 0x00, 0x00], // '['
    [0x00, 0x10, 0x08, 0x04, 0x02, 0x01, 0x00, 0x00, 0x00], // '\\'
    [0x0E, 0x02, 0x02, 0x02, 0x02, 0x02, 0x0E, 0x00, 0x00], // ']'
    [0x04, 0x0A, 0x11, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00], // '^'
    [0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x1F, 0x00, 0x00], // '_'
    [0x08, 0x04, 0x02, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00], // '`'
    [0x00, 0x00, 0x0E, 0x01, 0x0F, 0x11, 0x0F, 0x00, 0x00], // 'a'
    [0x10, 0x10, 0x16, 0x19, 0x11, 0x11, 0x1E, 0x00, 0x00], // 'b'
    [0x00, 0x00, 0x0E, 0x10, 0x10, 0x11, 0x0E, 0x00, 0x00], // 'c'
    [0x01, 0x01, 0x0D, 0x13, 0x11, 0x11, 0x0F, 0x00, 0x00], // 'd'
    [0x00, 0x00, 0x0E, 0x11, 0x1F, 0x10, 0x0E, 0x00, 0x00], // 'e'
    [0x06, 0x09, 0x08, 0x1C, 0x08, 0x08, 0x08, 0x00, 0x00], // 'f'
    [0x00, 0x00, 0x0F, 0x11, 0x11, 0x11, 0x0F, 0x01, 0x0E], // 'g'
    [0x10, 0x10, 0x16, 0x19, 0x11, 0x11, 0x11, 0x00, 0x00], // 'h'
    [0x04, 0x00, 0x0C, 0x04, 0x04, 0x04, 0x0E, 0x00, 0x00], // 'i'
    [0x02, 0x00, 0x06, 0x02, 0x02, 0x02, 0x02, 0x12, 0x0C], // 'j'
    [0x10, 0x10, 0x12, 0x14, 0x18, 0x14, 0x12, 0x00, 0x00], // 'k'
    [0x0C, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0E, 0x00, 0x00], // 'l'
    [0x00, 0x00, 0x1A, 0x15, 0x15, 0x11, 0x11, 0x00, 0x00], // 'm'
    [0x00, 0x00, 0x16, 0x19, 0x11, 0x11, 0x11, 0x00, 0x00], // 'n'
    [0x00, 0x00, 0x0E, 0x11, 0x11, 0x11, 0x0E, 0x00, 0x00], // 'o'
    [0x00, 0x00, 0x1E, 0x11, 0x11, 0x11, 0x1E, 0x10, 0x10], // 'p'
    [0x00, 0x00, 0x0F, 0x11, 0x11, 0x11, 0x0F, 0x01, 0x01], // 'q'
    [0x00, 0x00, 0x16, 0x19, 0x10, 0x10, 0x10, 0x00, 0x00], // 'r'
    [0x00, 0x00, 0x0E, 0x10, 0x0E, 0x01, 0x1E, 0x00, 0x00], // 's'
    [0x08, 0x08, 0x1C, 0x08, 0x08, 0x09, 0x06, 0x00, 0x00], // 't'
    [0x00, 0x00, 0x11, 0x11, 0x11, 0x13, 0x0D, 0x00, 0x00], // 'u'
    [0x00, 0x00, 0x11, 0x11, 0x11, 0x0A, 0x04, 0x00, 0x00], // 'v'
    [0x00, 0x00, 0x11, 0x11, 0x15, 0x15, 0x0A, 0x00, 0x00], // 'w'
    [0x00, 0x00, 0x11, 0x0A, 0x04, 0x0A, 0x11, 0x00, 0x00], // 'x'
    [0x00, 0x00, 0x11, 0x11, 0x11, 0x11, 0x0F, 0x01, 0x0E], // 'y'
    [0x00, 0x00, 0x1F, 0x02, 0x04, 0x08, 0x1F, 0x00, 0x00], // 'z'
    [0x02, 0x04, 0x04, 0x08, 0x04, 0x04, 0x02, 0x00, 0x00], // '{'
    [0x04, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04, 0x00, 0x00], // '|'
    [0x08, 0x04, 0x04, 0x02, 0x04, 0x04, 0x08, 0x00, 0x00], // '}'
    [0x00, 0x00, 0x08, 0x15, 0x02, 0x00, 0x00, 0x00, 0x00], // '~'
];

fn glyph(c: char) -> &'static [u8; 9] {
    let code = c as u32;
    if (32..=126).contains(&code) {
        &FONT[(code - 32) as usize]
    } else {
        &FONT[('?' as u32 - 32) as usize]
    }
}

/// Pixel width of `s` drawn at `scale` (no trailing gap).
fn text_width(s: &str, scale: i64) -> i64 {
    let n = s.chars().count() as i64;
    if n == 0 {
        0
    } else {
        (n * ADVANCE - 1) * scale
    }
}

/// Inclusive pixel bounds of a plot area.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Rect {
    x0: i64,
    y0: i64,
    x1: i64,
    y1: i64,
}

impl Rect {
    fn contains(&self, x: i64, y: i64) -> bool {
        x >= self.x0 && x <= self.x1 && y >= self.y0 && y <= self.y1
    }
}

struct Canvas {
    w: i64,
    h: i64,
    px: Vec<u8>,
    /// Marks pixels covered by series strokes, used to place legends where they hide least.
    data: Vec<bool>,
}

impl Canvas {
    fn new(w: u32, h: u32) -> Canvas {
        let n = w as usize * h as usize;
        let mut px = Vec::with_capacity(n * 3);
        for _ in 0..n {
            px.extend_from_slice(&BG);
        }
        Canvas {
            w: w as i64,
            h: h as i64,
            px,
            data: vec![false; n],
        }
    }

    fn set(&mut self, x: i64, y: i64, c: Rgb) {
        if x >= 0 && y >= 0 && x < self.w && y < self.h {
            let i = (y * self.w + x) as usize * 3;
            self.px[i..i + 3].copy_from_slice(&c);
        }
    }

    fn fill(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, c: Rgb) {
        for y in y0.max(0)..=y1.min(self.h - 1) {
            for x in x0.max(0)..=x1.min(self.w - 1) {
                self.set(x, y, c);
            }
        }
    }

    fn outline(&mut self, r: Rect, c: Rgb) {
        self.fill(r.x0, r.y0, r.x1, r.y0, c);
        self.fill(r.x0, r.y1, r.x1, r.y1, c);
        self.fill(r.x0, r.y0, r.x0, r.y1, c);
        self.fill(r.x1, r.y0, r.x1, r.y1, c);
    }

    /// Draws `s` with its top-left corner at (x, y).
    fn text(&mut self, x: i64, y: i64, s: &str, scale: i64, c: Rgb) {
        for (i, ch) in s.chars().enumerate() {
            let gx = x + i as i64 * ADVANCE * scale;
            for (row, bits) in glyph(ch).iter().enumerate() {
                for col in 0..GLYPH_W {
                    if bits & (0x10 >> col) != 0 {
                        let px = gx + col * scale;
                        let py = y + row as i64 * scale;
                        self.fill(px, py, px + scale - 1, py + scale - 1, c);
                    }
                }
            }
        }
    }

    /// Draws `s` rotated 90 degrees counter-clockwise (reading bottom to top), starting at the
    /// bottom-left corner (x, y).
    fn text_up(&mut self, x: i64, y: i64, s: &str, scale: i64, c: Rgb) {
        for (i, ch) in s.chars().enumerate() {
            let base = y - i as i64 * ADVANCE * scale;
            for (row, bits) in glyph(ch).iter().enumerate() {
                for col in 0..GLYPH_W {
                    if bits & (0x10 >> col) != 0 {
                        let px = x + row as i64 * scale;
                        let py = base - col * scale;
                        self.fill(px, py - scale + 1, px + scale - 1, py, c);
                    }
                }
            }
        }
    }

    /// 2x2 brush clipped to the plot area; marks the data mask.
    fn brush(&mut self, clip: Rect, x: i64, y: i64, c: Rgb) {
        for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
            let (px, py) = (x + dx, y + dy);
            if clip.contains(px, py) {
                self.set(px, py, c);
                self.data[(py * self.w + px) as usize] = true;
            }
        }
    }

    fn line(&mut self, clip: Rect, (x0, y0): (i64, i64), (x1, y1): (i64, i64), c: Rgb) {
        let dx = (x1 - x0).abs();
        let dy = -(y1 - y0).abs();
        let sx = if x0 < x1 { 1 } else { -1 };
        let sy = if y0 < y1 { 1 } else { -1 };
        let (mut x, mut y, mut err) = (x0, y0, dx + dy);
        loop {
            self.brush(clip, x, y, c);
            if x == x1 && y == y1 {
                break;
            }
            let e2 = 2 * err;
            if e2 >= dy {
                err += dy;
                x += sx;
            }
            if e2 <= dx {
                err += dx;
                y += sy;
            }
        }
    }

    fn data_count(&self, x0: i64, y0: i64, x1: i64, y1: i64) -> usize {
        let mut n = 0;
        for y in y0.max(0)..=y1.min(self.h - 1) {
            for x in x0.max(0)..=x1.min(self.w - 1) {
                n += self.data[(y * self.w + x) as usize] as usize;
            }
        }
        n
    }
}

#[derive(Debug, Clone, PartialEq)]
struct Tick {
    /// Position in axis units (log10 of the value on log axes).
    pos: f64,
    label: Option<String>,
    major: bool,
}

/// An axis range in axis units: values on linear axes, log10(value) on log axes.
#[derive(Debug, Clone, PartialEq)]
struct Axis {
    lo: f64,
    hi: f64,
    log: bool,
    ticks: Vec<Tick>,
}

impl Axis {
    /// Axis units of a data value, or None when it cannot be shown (non-finite, or <= 0 on log).
    fn unit(&self, v: f64) -> Option<f64> {
        if !v.is_finite() {
            return None;
        }
        if self.log {
            if v > 0.0 {
                Some(v.log10())
            } else {
                None
            }
        } else {
            Some(v)
        }
    }

    /// Fraction 0..1 along the axis for a position in axis units.
    fn frac(&self, u: f64) -> f64 {
        (u - self.lo) / (self.hi - self.lo)
    }
}

/// Smallest 1-2-5 step that is >= `raw`.
fn nice_step(raw: f64) -> f64 {
    let raw = if raw.is_finite() && raw > 0.0 {
        raw
    } else {
        1.0
    };
    let e = raw.log10().floor();
    let p = 10f64.powf(e);
    for m in [1.0, 2.0, 5.0, 10.0] {
        if m * p >= raw * (1.0 - 1e-9) {
            return m * p;
        }
    }
    10.0 * p
}

/// The 1-2-5 step nearest to `raw` (in log terms).
fn nearest_step(raw: f64) -> f64 {
    let up = nice_step(raw);
    let down = nice_step(up * 0.4);
    if down < up && (raw / down).ln() < (up / raw).ln() {
        down
    } else {
        up
    }
}

/// The next 1-2-5 step above `step`.
fn next_step(step: f64) -> f64 {
    nice_step(step * 1.5)
}

/// Strips trailing zeros after a decimal point ("2.50" -> "2.5", "3.0" -> "3").
fn trim_zeros(s: String) -> String {
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    }
}

/// Decimal places needed to write multiples of `step` exactly (0.25 -> 2, 5000 -> 0).
fn step_decimals(step: f64) -> i32 {
    (0..15)
        .find(|&d| {
            let s = step * 10f64.powi(d);
            (s - s.round()).abs() <= s.abs() * 1e-9
        })
        .unwrap_or(15)
}

/// Formats a tick value on a linear axis whose tick step is `step`.
fn fmt_tick(v: f64, step: f64) -> String {
    if v.abs() < step * 1e-6 {
        return "0".to_string();
    }
    let d = step_decimals(step);
    let mag = v.abs().log10().floor() as i32;
    if !(-4..6).contains(&mag) {
        let mant = v / 10f64.powi(mag);
        let digits = (mag + d).clamp(0, 6) as usize;
        format!("{}e{}", trim_zeros(format!("{:.*}", digits, mant)), mag)
    } else {
        trim_zeros(format!("{:.*}", d as usize, v))
    }
}

/// Formats `m * 10^k` for log-axis labels.
fn fmt_pow(m: f64, k: i32) -> String {
    if (-4..=5).contains(&k) {
        trim_zeros(format!("{:.*}", (-k).max(0) as usize, m * 10f64.powi(k)))
    } else {
        format!("{}e{}", m, k)
    }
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

/// Linear axis over `range` (data units), padded by `pad` of the span, with 1-2-5 ticks at
/// about `target_px` apart and at least `min_gap(label)` pixels apart along `len_px`.
fn linear_axis(
    range: Option<(f64, f64)>,
    pad: f64,
    len_px: i64,
    target_px: f64,
    min_gap: impl Fn(&str) -> i64,
) -> Axis {
    let (mut lo, mut hi) = range.unwrap_or((0.0, 1.0));
    if hi - lo <= lo.abs().max(hi.abs()) * 1e-12 {
        // All-equal values: open a window around the value so the line sits mid-panel.
        let d = if lo == 0.0 { 1.0 } else { lo.abs() * 0.1 };
        lo -= d;
        hi += d;
    } else {
        let d = (hi - lo) * pad;
        lo -= d;
        hi += d;
    }
    let len = len_px.max(1) as f64;
    let mut step = nearest_step((hi - lo) / (len / target_px).clamp(2.0, 12.0));
    loop {
        let ticks = linear_ticks(lo, hi, step);
        let gap_px = len * step / (hi - lo);
        let need = ticks
            .iter()
            .filter_map(|t| t.label.as_deref())
            .map(&min_gap)
            .max()
            .unwrap_or(0);
        if gap_px >= need as f64 || ticks.len() <= 2 {
            return Axis {
                lo,
                hi,
                log: false,
                ticks,
            };
        }
        step = next_step(step);
    }
}

fn linear_ticks(lo: f64, hi: f64, step: f64) -> Vec<Tick> {
    let first = (lo / step).ceil() as i64;
    let last = (hi / step).floor() as i64;
    (first..=last)
        .map(|i| {
            let v = i as f64 * step;
            Tick {
                pos: v,
                label: Some(fmt_tick(v, step)),
                major: true,
            }
        })
        .collect()
}

/// Log axis over positive `range` (data units) with decade ticks; labels 2 and 5 too when a
/// decade is tall enough, and thins decade labels when they would crowd.
fn log_axis(range: Option<(f64, f64)>, len_px: i64, min_gap_px: i64) -> Axis {
    let (a, b) = range.unwrap_or((1.0, 10.0));
    let (mut lo, mut hi) = (a.log10(), b.log10());
    if hi - lo < 1e-9 {
        lo -= 0.5;
        hi += 0.5;
    } else {
        let d = (hi - lo) * 0.05;
        lo -= d;
        hi += d;
    }
    let len = len_px.max(1) as f64;
    let decade_px = len / (hi - lo);
    let label_every = ((min_gap_px as f64 / decade_px).ceil() as i64).max(1);
    let minor_grid = decade_px >= 30.0;
    let mut ticks = Vec::new();
    for k in (lo.floor() as i64)..=(hi.ceil() as i64) {
        let kd = k as f64;
        if kd >= lo && kd <= hi {
            let label = (k.rem_euclid(label_every) == 0).then(|| fmt_pow(1.0, k as i32));
            ticks.push(Tick {
                pos: kd,
                label,
                major: true,
            });
        }
        if minor_grid {
            for m in 2..=9 {
                let pos = kd + (m as f64).log10();
                if pos >= lo && pos <= hi {
                    let labelled = (decade_px >= 90.0 && (m == 2 || m == 5)) || decade_px >= 400.0;
                    let label = labelled.then(|| fmt_pow(m as f64, k as i32));
                    ticks.push(Tick {
                        pos,
                        label,
                        major: false,
                    });
                }
            }
        }
    }
    ticks.sort_by(|x, y| x.pos.total_cmp(&y.pos));
    Axis {
        lo,
        hi,
        log: true,
        ticks,
    }
}

/// Legend text per series: its name, with " (no data)" when none of its points can be drawn.
fn legend_labels(panel: &Panel) -> Vec<String> {
    panel
        .series
        .iter()
        .map(|s| {
            let drawable = s
                .points
                .iter()
                .any(|&(x, y)| x.is_finite() && y.is_finite() && (!panel.log_y || y > 0.0));
            if drawable {
                s.name.clone()
            } else {
                format!("{} (no data)", s.name)
            }
        })
        .collect()
}

fn drawable(panel: &Panel, x: f64, y: f64) -> bool {
    x.is_finite() && y.is_finite() && (!panel.log_y || y > 0.0)
}

/// Positions of everything, computed before any pixel is drawn (and reused by tests).
#[derive(Debug, Clone)]
struct Layout {
    width: u32,
    height: u32,
    x_axis: Axis,
    panels: Vec<(Rect, Axis)>,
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
    let height = title_h + hp * chart.panels.len() as i64 + xlabel_h;
    if height > MAX_SIDE as i64 {
        bail!(
            "chart {:?}: total height {} exceeds {}",
            chart.title,
            height,
            MAX_SIDE
        );
    }

    // Y axes first: their label widths set the left margin shared by all panels.
    let y_gap = GLYPH_H + 12;
    let plot_h = hp - PANEL_TITLE_H - X_TICKS_H;
    let y_axes: Vec<Axis> = chart
        .panels
        .iter()
        .map(|p| {
            let vals = p
                .series
                .iter()
                .flat_map(|s| s.points.iter())
                .filter(|&&(x, y)| drawable(p, x, y))
                .map(|&(_, y)| y);
            let range = min_max(vals);
            if p.log_y {
                log_axis(range, plot_h, y_gap)
            } else {
                linear_axis(range, 0.05, plot_h, 40.0, |_| y_gap)
            }
        })
        .collect();
    let label_w = y_axes
        .iter()
        .flat_map(|a| a.ticks.iter())
        .filter_map(|t| t.label.as_deref())
        .map(|l| text_width(l, 1))
        .max()
        .unwrap_or(0);
    let has_ylabel = chart.panels.iter().any(|p| !p.y_label.is_empty());
    let x0 = 6 + if has_ylabel { GLYPH_H + 8 } else { 0 } + label_w + TICK_LEN + 4;
    let x1 = chart.width as i64 - 1 - RIGHT_PAD;
    if x1 - x0 < 60 {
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
    let x_axis = linear_axis(min_max(xs), 0.01, x1 - x0, 70.0, |l| text_width(l, 1) + 14);

    let panels = y_axes
        .into_iter()
        .enumerate()
        .map(|(i, a)| {
            let top = title_h + hp * i as i64;
            let r = Rect {
                x0,
                y0: top + PANEL_TITLE_H,
                x1,
                y1: top + hp - X_TICKS_H,
            };
            (r, a)
        })
        .collect();
    Ok(Layout {
        width: chart.width,
        height: height as u32,
        x_axis,
        panels,
    })
}

fn px_x(r: &Rect, a: &Axis, u: f64) -> f64 {
    r.x0 as f64 + a.frac(u) * (r.x1 - r.x0) as f64
}

fn px_y(r: &Rect, a: &Axis, u: f64) -> f64 {
    r.y1 as f64 - a.frac(u) * (r.y1 - r.y0) as f64
}

/// Per-column envelope of one unbroken run: consecutive points landing in the same pixel
/// column collapse into a vertical span, so drawing costs O(points + columns * rows).
struct Stroke {
    prev: Option<(i64, i64)>,
    col: Option<(i64, i64, i64, i64, i64)>, // (x, first, min, max, last)
    cols_in_run: usize,
}

impl Stroke {
    fn new() -> Stroke {
        Stroke {
            prev: None,
            col: None,
            cols_in_run: 0,
        }
    }

    fn push(&mut self, cv: &mut Canvas, clip: Rect, c: Rgb, x: i64, y: i64) {
        match &mut self.col {
            Some((cx, _, lo, hi, last)) if *cx == x => {
                *lo = (*lo).min(y);
                *hi = (*hi).max(y);
                *last = y;
            }
            _ => {
                self.flush(cv, clip, c);
                self.col = Some((x, y, y, y, y));
            }
        }
    }

    fn flush(&mut self, cv: &mut Canvas, clip: Rect, c: Rgb) {
        if let Some((x, first, lo, hi, last)) = self.col.take() {
            if let Some(p) = self.prev {
                cv.line(clip, p, (x, first), c);
            }
            cv.line(clip, (x, lo), (x, hi), c);
            self.prev = Some((x, last));
            self.cols_in_run += 1;
        }
    }

    /// Ends the run (at a NaN or the series end); a lone point gets a dot so it stays visible.
    fn end(&mut self, cv: &mut Canvas, clip: Rect, c: Rgb) {
        let lone = matches!(self.col, Some((_, _, lo, hi, _)) if lo == hi) && self.cols_in_run == 0;
        self.flush(cv, clip, c);
        if lone {
            if let Some((x, y)) = self.prev {
                for (dx, dy) in [(-1, -1), (-1, 0), (0, -1)] {
                    cv.brush(clip, x + dx, y + dy, c);
                }
            }
        }
        *self = Stroke::new();
    }
}

fn draw_series(cv: &mut Canvas, panel: &Panel, s: &Series, c: Rgb, r: Rect, xa: &Axis, ya: &Axis) {
    let mut stroke = Stroke::new();
    for &(x, y) in &s.points {
        let u = if x.is_finite() { ya.unit(y) } else { None };
        match u {
            Some(uy) if drawable(panel, x, y) => {
                // Clamp guards the line loop against rounding just outside the frame.
                let px = px_x(&r, xa, x)
                    .round()
                    .clamp((r.x0 - 2) as f64, (r.x1 + 2) as f64) as i64;
                let py = px_y(&r, ya, uy)
                    .round()
                    .clamp((r.y0 - 2) as f64, (r.y1 + 2) as f64) as i64;
                stroke.push(cv, r, c, px, py);
            }
            _ => stroke.end(cv, r, c),
        }
    }
    stroke.end(cv, r, c);
}

fn draw_legend(cv: &mut Canvas, panel: &Panel, r: Rect) {
    let labels = legend_labels(panel);
    if labels.is_empty() {
        return;
    }
    let (pad, swatch, row_h) = (6, 18, GLYPH_H + 5);
    let w = pad + swatch + 6 + labels.iter().map(|l| text_width(l, 1)).max().unwrap_or(0) + pad;
    let h = pad + row_h * labels.len() as i64 - 5 + pad;
    let inset = 6;
    // Corners in preference order; the one hiding the fewest data pixels wins.
    let corners = [
        (r.x1 - inset - w, r.y0 + inset),
        (r.x0 + inset, r.y0 + inset),
        (r.x1 - inset - w, r.y1 - inset - h),
        (r.x0 + inset, r.y1 - inset - h),
    ];
    let (bx, by) = corners
        .iter()
        .copied()
        .min_by_key(|&(x, y)| cv.data_count(x - 2, y - 2, x + w + 2, y + h + 2))
        .unwrap_or(corners[0]);
    cv.fill(bx, by, bx + w, by + h, LEGEND_BG);
    cv.outline(
        Rect {
            x0: bx,
            y0: by,
            x1: bx + w,
            y1: by + h,
        },
        LEGEND_BORDER,
    );
    for (i, (label, s)) in labels.iter().zip(&panel.series).enumerate() {
        let ty = by + pad + row_h * i as i64;
        let has_data = s.points.iter().any(|&(x, y)| drawable(panel, x, y));
        if has_data {
            let c = PALETTE[i % PALETTE.len()];
            cv.fill(bx + pad, ty + 2, bx + pad + swatch - 1, ty + 4, c);
        }
        cv.text(bx + pad + swatch + 6, ty, label, 1, TEXT);
    }
}

/// Renders `chart` to RGB8 pixels, row-major: returns (width, height, pixels).
pub fn render_rgb(chart: &Chart) -> Result<(u32, u32, Vec<u8>)> {
    let lay = layout(chart)?;
    let mut cv = Canvas::new(lay.width, lay.height);
    let xa = &lay.x_axis;

    if !chart.title.is_empty() {
        let tw = text_width(&chart.title, 2);
        cv.text((cv.w - tw) / 2, 8, &chart.title, 2, TEXT);
    }

    for (pi, (panel, (r, ya))) in chart.panels.iter().zip(&lay.panels).enumerate() {
        let r = *r;
        // Grid first, minor under major.
        for t in ya.ticks.iter().filter(|t| !t.major) {
            let y = px_y(&r, ya, t.pos).round() as i64;
            cv.fill(r.x0, y, r.x1, y, MINOR_GRID);
        }
        for t in ya.ticks.iter().filter(|t| t.major) {
            let y = px_y(&r, ya, t.pos).round() as i64;
            cv.fill(r.x0, y, r.x1, y, GRID);
        }
        for t in &xa.ticks {
            let x = px_x(&r, xa, t.pos).round() as i64;
            cv.fill(x, r.y0, x, r.y1, GRID);
        }

        for (si, s) in panel.series.iter().enumerate() {
            draw_series(&mut cv, panel, s, PALETTE[si % PALETTE.len()], r, xa, ya);
        }
        cv.outline(r, FRAME);

        // Y ticks and labels, right-aligned against the frame.
        for t in &ya.ticks {
            let y = px_y(&r, ya, t.pos).round() as i64;
            let len = if t.major { TICK_LEN } else { TICK_LEN / 2 };
            cv.fill(r.x0 - len, y, r.x0 - 1, y, FRAME);
            if let Some(l) = &t.label {
                let lx = r.x0 - TICK_LEN - 3 - text_width(l, 1);
                cv.text(lx, y - GLYPH_H / 2, l, 1, TEXT);
            }
        }
        // X ticks and labels under every panel; labels are kept inside the image.
        for t in &xa.ticks {
            let x = px_x(&r, xa, t.pos).round() as i64;
            cv.fill(x, r.y1 + 1, x, r.y1 + TICK_LEN, FRAME);
            if let Some(l) = &t.label {
                let tw = text_width(l, 1);
                let lx = (x - tw / 2).clamp(0, cv.w - tw);
                cv.text(lx, r.y1 + TICK_LEN + 3, l, 1, TEXT);
            }
        }

        if !panel.y_label.is_empty() {
            let tw = text_width(&panel.y_label, 1);
            let cy = (r.y0 + r.y1) / 2;
            cv.text_up(6, (cy + tw / 2).min(r.y1), &panel.y_label, 1, TEXT);
        }
        if !panel.title.is_empty() {
            let tw = text_width(&panel.title, 2);
            let tx = (r.x0 + (r.x1 - r.x0 - tw) / 2).max(0);
            cv.text(tx, r.y0 - 4 - GLYPH_H * 2, &panel.title, 2, TEXT);
        }

        if !panel
            .series
            .iter()
            .any(|s| s.points.iter().any(|&(x, y)| drawable(panel, x, y)))
        {
            let msg = "(no data)";
            let tw = text_width(msg, 2);
            cv.text(
                (r.x0 + r.x1 - tw) / 2,
                (r.y0 + r.y1) / 2 - GLYPH_H,
                msg,
                2,
                LEGEND_BORDER,
            );
        }
        draw_legend(&mut cv, panel, r);

        if pi + 1 == chart.panels.len() && !chart.x_label.is_empty() {
            let tw = text_width(&chart.x_label, 1);
            cv.text(
                (r.x0 + r.x1 - tw) / 2,
                r.y1 + X_TICKS_H - 2,
                &chart.x_label,
                1,
                TEXT,
            );
        }
    }
    Ok((lay.width, lay.height, cv.px))
}

/// Renders `chart` and encodes it as PNG bytes (fixed compression and filter, no timestamp
/// or other ancillary chunks, so equal charts give equal bytes).
pub fn encode_png(chart: &Chart) -> Result<Vec<u8>> {
    let (w, h, px) = render_rgb(chart)?;
    crate::dataset::reader::encode_png_rgb(&px, w, h)
        .with_context(|| format!("encoding chart {:?}", chart.title))
}

static TMP_COUNTER: AtomicU64 = AtomicU64::new(0);

/// Renders `chart` to a PNG at `path`, atomically: the bytes go to a temporary file in the
/// same folder, which is synced and then renamed over `path`. On error no temp file is left.
pub fn write_png(chart: &Chart, path: &Path) -> Result<()> {
    let bytes = encode_png(chart)?;
    let name = path
        .file_name()
        .with_context(|| format!("PNG path {} has no file name", path.display()))?;
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => std::path::PathBuf::from("."),
    };
    let n = TMP_COUNTER.fetch_add(1, Ordering::Relaxed);
    let tmp = dir.join(format!(
        ".{}.{}.{}.tmp",
        name.to_string_lossy(),
        std::process::id(),
        n
    ));
    let res = (|| -> Result<()> {
        let mut f = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&tmp)
            .with_context(|| format!("creating temp file {}", tmp.display()))?;
        f.write_all(&bytes)
            .with_context(|| format!("writing {}", tmp.display()))?;
        f.sync_all()
            .with_context(|| format!("syncing {}", tmp.display()))?;
        drop(f);
        std::fs::rename(&tmp, path)
            .with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))
    })();
    if res.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    res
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

    fn pixel(px: &[u8], w: u32, x: i64, y: i64) -> Rgb {
        let i = (y as usize * w as usize + x as usize) * 3;
        [px[i], px[i + 1], px[i + 2]]
    }

    /// Rows (inside the frame) in column `x` that have colour `c`.
    fn rows_with(px: &[u8], w: u32, r: &Rect, x: i64, c: Rgb) -> Vec<i64> {
        (r.y0 + 1..r.y1)
            .filter(|&y| pixel(px, w, x, y) == c)
            .collect()
    }

    fn count_colour(px: &[u8], c: Rgb) -> usize {
        px.chunks_exact(3).filter(|p| *p == c).count()
    }

    #[test]
    fn png_decodes_to_stated_size() {
        let chart = loss_chart();
        let (w, h, px) = render_rgb(&chart).unwrap();
        assert_eq!(w, 640);
        assert_eq!(h as i64, CHART_TITLE_H + 2 * 240 + X_LABEL_H);
        assert_eq!(px.len(), w as usize * h as usize * 3);
        let bytes = encode_png(&chart).unwrap();
        let mut rd = png::Decoder::new(std::io::Cursor::new(bytes))
            .read_info()
            .unwrap();
        let mut buf = vec![0; rd.output_buffer_size()];
        let info = rd.next_frame(&mut buf).unwrap();
        assert_eq!((info.width, info.height), (w, h));
        assert_eq!(info.color_type, png::ColorType::Rgb);
        assert_eq!(info.bit_depth, png::BitDepth::Eight);
        assert_eq!(&buf[..info.buffer_size()], &px[..]);
    }

    #[test]
    fn renders_are_byte_identical() {
        let a = encode_png(&loss_chart()).unwrap();
        let b = encode_png(&loss_chart().clone()).unwrap();
        assert_eq!(a, b);
        assert_eq!(
            render_rgb(&loss_chart()).unwrap(),
            render_rgb(&loss_chart()).unwrap()
        );
    }

    #[test]
    fn constant_series_draws_on_mapped_row() {
        let chart = one_panel(
            false,
            vec![series("c", (0..=100).map(|i| (i as f64, 0.5)).collect())],
        );
        let lay = layout(&chart).unwrap();
        let (r, ya) = &lay.panels[0];
        assert!(ya.lo < 0.5 && ya.hi > 0.5);
        let row = px_y(r, ya, 0.5).round() as i64;
        // All-equal values get a symmetric window, so the line sits mid-panel.
        assert!(
            (row - (r.y0 + r.y1) / 2).abs() <= 1,
            "row {row} not mid-panel {r:?}"
        );
        let (w, _, px) = render_rgb(&chart).unwrap();
        let c = PALETTE[0];
        let cols = r.x0 + 2..r.x1 - 1;
        let n = cols.clone().count();
        let on_row = cols.clone().filter(|&x| pixel(&px, w, x, row) == c).count();
        assert!(
            on_row * 10 >= n * 9,
            "{on_row} of {n} columns have the colour on row {row}"
        );
        for far in [row - 4, row + 5] {
            assert_eq!(
                cols.clone().filter(|&x| pixel(&px, w, x, far) == c).count(),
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
        let lay = layout(&chart).unwrap();
        let (r, ya) = &lay.panels[0];
        let (w, _, px) = render_rgb(&chart).unwrap();
        for xv in [30.0, 100.0, 170.0] {
            let x = px_x(r, &lay.x_axis, xv).round() as i64;
            let want = px_y(r, ya, xv * 0.5).round() as i64;
            let rows = rows_with(&px, w, r, x, PALETTE[0]);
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
        let (r, ya) = &lay.panels[0];
        assert!(ya.lo.is_finite() && ya.hi.is_finite() && ya.lo < 1.0 && ya.hi > 1.0);
        let (w, _, px) = render_rgb(&chart).unwrap();
        let row = px_y(r, ya, 1.0).round() as i64;
        for xv in [20.0, 85.0] {
            let x = px_x(r, &lay.x_axis, xv).round() as i64;
            assert!(
                rows_with(&px, w, r, x, PALETTE[0]).contains(&row),
                "line missing at x={xv}"
            );
        }
        let gap = px_x(r, &lay.x_axis, 50.0).round() as i64;
        assert!(
            rows_with(&px, w, r, gap, PALETTE[0]).is_empty(),
            "line drawn through the NaN gap"
        );
        assert_eq!(
            legend_labels(&chart.panels[0]),
            vec!["gappy".to_string(), "ghost (no data)".to_string()]
        );
        assert_eq!(
            count_colour(&px, PALETTE[1]),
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
        for c in PALETTE {
            assert_eq!(count_colour(&px, c), 0);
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
        let (r, ya) = &lay.panels[0];
        assert!(
            ya.log && ya.lo < 0.0 && ya.lo > -0.5 && ya.hi > 2.0 && ya.hi < 2.5,
            "{ya:?}"
        );
        let majors: Vec<f64> = ya.ticks.iter().filter(|t| t.major).map(|t| t.pos).collect();
        assert_eq!(majors, vec![0.0, 1.0, 2.0]);
        let (w, _, px) = render_rgb(&chart).unwrap();
        let gap = px_x(r, &lay.x_axis, 50.0).round() as i64;
        assert!(
            rows_with(&px, w, r, gap, PALETTE[0]).is_empty(),
            "non-positive values were drawn"
        );
        let x = px_x(r, &lay.x_axis, 25.0).round() as i64;
        let want = px_y(r, ya, 0.5).round() as i64;
        let rows = rows_with(&px, w, r, x, PALETTE[0]);
        assert!(
            !rows.is_empty() && rows.iter().all(|&y| (y - want).abs() <= 3),
            "rows {rows:?}, want ~{want}"
        );
    }

    #[test]
    fn all_equal_values_give_a_window() {
        for v in [0.0, 1e-8, -3.0, 2.5e9] {
            let lay = layout(&one_panel(
                false,
                vec![series("k", vec![(0.0, v), (1.0, v)])],
            ))
            .unwrap();
            let a = &lay.panels[0].1;
            assert!(
                a.lo < v && a.hi > v && a.lo.is_finite() && a.hi.is_finite(),
                "{v}: {a:?}"
            );
            assert!(
                a.ticks.iter().filter(|t| t.label.is_some()).count() >= 2,
                "{v}: {a:?}"
            );
        }
        let lay = layout(&one_panel(
            true,
            vec![series("k", vec![(0.0, 3.0), (1.0, 3.0)])],
        ))
        .unwrap();
        let a = &lay.panels[0].1;
        assert!(a.lo < 3f64.log10() && a.hi > 3f64.log10());
        // A single x value also gets a window.
        assert!(lay.x_axis.lo < 0.0 && lay.x_axis.hi > 1.0);
        let lay = layout(&one_panel(false, vec![series("k", vec![(7.0, 1.0)])])).unwrap();
        assert!(lay.x_axis.lo < 7.0 && lay.x_axis.hi > 7.0);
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

    fn scratch_dir(tag: &str) -> std::path::PathBuf {
        let d = std::env::temp_dir().join(format!("unimem_plot_{}_{}", tag, std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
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
        let d = scratch_dir("atomic");
        let path = d.join("curves.png");
        write_png(&loss_chart(), &path).unwrap();
        let first = std::fs::read(&path).unwrap();
        let mut other = loss_chart();
        other.title = "second".into();
        write_png(&other, &path).unwrap();
        assert_eq!(entries(&d), vec!["curves.png"]);
        let second = std::fs::read(&path).unwrap();
        assert_ne!(first, second);
        assert_eq!(second, encode_png(&other).unwrap());
        let rd = png::Decoder::new(std::fs::File::open(&path).unwrap())
            .read_info()
            .unwrap();
        assert_eq!(rd.info().width, 640);

        // Failures leave the old file untouched and no temp behind.
        let mut bad = loss_chart();
        bad.panels.clear();
        assert!(write_png(&bad, &path).is_err());
        assert!(write_png(&loss_chart(), &d.join("missing").join("x.png")).is_err());
        assert_eq!(entries(&d), vec!["curves.png"]);
        assert_eq!(std::fs::read(&path).unwrap(), second);
        std::fs::remove_dir_all(&d).unwrap();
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
        let lay = layout(&chart).unwrap();
        let (r, ya) = &lay.panels[0];
        let (w, _, px) = render_rgb(&chart).unwrap();
        assert!(count_colour(&px, PALETTE[0]) > 0);
        let col = |i: usize| px_x(r, &lay.x_axis, i as f64).round() as i64;
        let spike = (40..60)
            .map(|k| k * 1000 + 500)
            .find(|&i| col(i - 5) == col(i) && col(i + 5) == col(i))
            .unwrap();
        let x = col(spike);
        let rows = rows_with(&px, w, r, x, PALETTE[1]);
        let (top, bottom) = (
            px_y(r, ya, 1.0).round() as i64,
            px_y(r, ya, 0.0).round() as i64,
        );
        assert!(
            rows.contains(&top) && rows.contains(&bottom),
            "{rows:?} vs {top}..{bottom}"
        );
        // The span is solid except where the other series was drawn over it.
        let covered = (top..=bottom)
            .filter(|&y| pixel(&px, w, x, y) != BG)
            .count();
        assert_eq!(covered as i64, bottom - top + 1);
        // Between spikes the line stays on the zero row.
        let quiet = rows_with(&px, w, r, x + 2, PALETTE[1]);
        assert!(
            !quiet.is_empty() && quiet.iter().all(|&y| (y - bottom).abs() <= 1),
            "{quiet:?}"
        );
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
        let lay = layout(&chart).unwrap();
        let r = lay.panels[0].0;
        let (w, _, px) = render_rgb(&chart).unwrap();
        let (mx, my) = ((r.x0 + r.x1) / 2, (r.y0 + r.y1) / 2);
        let count = |xs: std::ops::Range<i64>, ys: std::ops::Range<i64>| {
            ys.flat_map(|y| xs.clone().map(move |x| (x, y)))
                .filter(|&(x, y)| pixel(&px, w, x, y) == LEGEND_BG)
                .count()
        };
        assert!(count(r.x0..mx, r.y0..my) > 100);
        assert_eq!(count(mx..r.x1, r.y0..my), 0);
        assert_eq!(count(r.x0..mx, my..r.y1), 0);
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
            let r = lay.panels[0].0;
            let spans: Vec<(i64, i64)> = lay
                .x_axis
                .ticks
                .iter()
                .filter_map(|t| {
                    t.label.as_ref().map(|l| {
                        (
                            px_x(&r, &lay.x_axis, t.pos).round() as i64,
                            text_width(l, 1),
                        )
                    })
                })
                .map(|(x, tw)| (x - tw / 2, x - tw / 2 + tw))
                .collect();
            assert!(spans.len() >= 2, "width {width}: {spans:?}");
            assert!(
                spans.windows(2).all(|p| p[0].1 + 4 < p[1].0),
                "width {width}: {spans:?}"
            );
        }
    }

    #[test]
    fn tick_steps_and_labels() {
        assert_eq!(nice_step(0.23), 0.5);
        assert_eq!(nice_step(1.0), 1.0);
        assert_eq!(nice_step(3.0), 5.0);
        assert_eq!(nice_step(7.0), 10.0);
        assert!((nice_step(0.0012) - 0.002).abs() < 1e-15);
        assert_eq!(nearest_step(1.3), 1.0);
        assert_eq!(nearest_step(1.5), 2.0);
        assert_eq!(nearest_step(3.5), 5.0);
        assert_eq!(nearest_step(7.5), 10.0);
        assert_eq!(nearest_step(1.0), 1.0);
        assert_eq!(fmt_tick(0.1 + 0.2, 0.1), "0.3");
        assert_eq!(fmt_tick(20000.0, 5000.0), "20000");
        assert_eq!(fmt_tick(-0.0, 0.5), "0");
        assert_eq!(fmt_tick(1e-17, 0.2), "0");
        assert_eq!(fmt_tick(2.5e-5, 5e-6), "2.5e-5");
        assert_eq!(fmt_tick(1.5e7, 5e6), "1.5e7");
        assert_eq!(fmt_tick(-1.25, 0.25), "-1.25");
        assert_eq!(fmt_tick(7.5, 2.5), "7.5");
        assert_eq!(fmt_tick(0.0003, 0.0001), "0.0003");
        assert_eq!(step_decimals(5000.0), 0);
        assert_eq!(fmt_pow(1.0, -2), "0.01");
        assert_eq!(fmt_pow(5.0, 0), "5");
        assert_eq!(fmt_pow(1.0, 7), "1e7");
        assert_eq!(fmt_pow(2.0, -6), "2e-6");
        let a = linear_axis(Some((0.0, 1.0)), 0.05, 300, 40.0, |_| 19);
        let pos: Vec<f64> = a.ticks.iter().map(|t| t.pos).collect();
        assert_eq!(pos.len(), 6);
        assert!(
            pos.iter()
                .enumerate()
                .all(|(i, &p)| (p - 0.2 * i as f64).abs() < 1e-12),
            "{pos:?}"
        );
        // Many decades: labels thinned so they stay apart.
        let a = log_axis(Some((1e-12, 1e12)), 150, 19);
        let labelled: Vec<f64> = a
            .ticks
            .iter()
            .filter(|t| t.label.is_some())
            .map(|t| t.pos)
            .collect();
        assert!(labelled.len() >= 2);
        let px_per_unit = 150.0 / (a.hi - a.lo);
        assert!(
            labelled
                .windows(2)
                .all(|p| (p[1] - p[0]) * px_per_unit >= 19.0),
            "{labelled:?}"
        );
    }

    #[test]
    fn glyphs_cover_printable_ascii() {
        assert_eq!(glyph(' '), &[0; 9]);
        for c in '!'..='~' {
            assert!(glyph(c).iter().any(|&b| b != 0), "glyph {c:?} is blank");
            assert!(
                glyph(c).iter().all(|&b| b < 0x20),
                "glyph {c:?} wider than 5"
            );
        }
        let mut seen = std::collections::HashSet::new();
        for c in '!'..='~' {
            assert!(seen.insert(*glyph(c)), "glyph {c:?} duplicates another");
        }
        assert_eq!(glyph('λ'), glyph('?'));
        // Non-ASCII names render (as '?') rather than failing.
        let chart = one_panel(false, vec![series("λ-loss", vec![(0.0, 1.0), (1.0, 2.0)])]);
        render_rgb(&chart).unwrap();
    }
}
