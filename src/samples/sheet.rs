//! Contact sheet: for a few samples, every image slot per camera with its source frame, the
//! label, the mode and the History, drawn with a built-in 3×5 bitmap font.

use std::path::Path;

use anyhow::{Context, Result};

use super::build::Slot;
use super::index::SampleIndex;
use super::loader::Batch;

/// 3×5 glyphs, one value (0..7, high bit = left pixel) per row. Lower case draws as upper case.
const GLYPHS: &[(char, [u8; 5])] = &[
    ('A', [2, 5, 7, 5, 5]),
    ('B', [6, 5, 6, 5, 6]),
    ('C', [3, 4, 4, 4, 3]),
    ('D', [6, 5, 5, 5, 6]),
    ('E', [7, 4, 6, 4, 7]),
    ('F', [7, 4, 6, 4, 4]),
    ('G', [3, 4, 5, 5, 3]),
    ('H', [5, 5, 7, 5, 5]),
    ('I', [7, 2, 2, 2, 7]),
    ('J', [1, 1, 1, 5, 2]),
    ('K', [5, 5, 6, 5, 5]),
    ('L', [4, 4, 4, 4, 7]),
    ('M', [5, 7, 7, 5, 5]),
    ('N', [6, 5, 5, 5, 5]),
    ('O', [2, 5, 5, 5, 2]),
    ('P', [6, 5, 6, 4, 4]),
    ('Q', [2, 5, 5, 6, 3]),
    ('R', [6, 5, 6, 5, 5]),
    ('S', [3, 4, 2, 1, 6]),
    ('T', [7, 2, 2, 2, 2]),
    ('U', [5, 5, 5, 5, 7]),
    ('V', [5, 5, 5, 5, 2]),
    ('W', [5, 5, 7, 7, 5]),
    ('X', [5, 5, 2, 5, 5]),
    ('Y', [5, 5, 2, 2, 2]),
    ('Z', [7, 1, 2, 4, 7]),
    ('0', [7, 5, 5, 5, 7]),
    ('1', [2, 6, 2, 2, 7]),
    ('2', [6, 1, 2, 4, 7]),
    ('3', [6, 1, 2, 1, 6]),
    ('4', [5, 5, 7, 1, 1]),
    ('5', [7, 4, 6, 1, 6]),
    ('6', [3, 4, 7, 5, 7]),
    ('7', [7, 1, 2, 2, 2]),
    ('8', [7, 5, 7, 5, 7]),
    ('9', [7, 5, 7, 1, 6]),
    (':', [0, 2, 0, 2, 0]),
    (',', [0, 0, 0, 2, 4]),
    ('.', [0, 0, 0, 0, 2]),
    ('=', [0, 7, 0, 7, 0]),
    ('(', [1, 2, 2, 2, 1]),
    (')', [4, 2, 2, 2, 4]),
    ('-', [0, 0, 7, 0, 0]),
    ('_', [0, 0, 0, 0, 7]),
    ('/', [1, 1, 2, 4, 4]),
    ('#', [5, 7, 5, 7, 5]),
    ('+', [0, 2, 7, 2, 0]),
    ('[', [3, 2, 2, 2, 3]),
    (']', [6, 2, 2, 2, 6]),
    ('\'', [2, 2, 0, 0, 0]),
    ('?', [6, 1, 2, 0, 2]),
    ('!', [2, 2, 2, 0, 2]),
    ('>', [4, 2, 1, 2, 4]),
    ('<', [1, 2, 4, 2, 1]),
    ('%', [5, 1, 2, 4, 5]),
];

const SCALE: usize = 2;
const CHAR_W: usize = 4 * SCALE;
const LINE_H: usize = 7 * SCALE;
const TILE: usize = 112;
const GAP: usize = 6;

struct Canvas {
    w: usize,
    h: usize,
    px: Vec<u8>,
}

impl Canvas {
    fn new(w: usize, h: usize) -> Canvas {
        Canvas {
            w,
            h,
            px: vec![24; w * h * 3],
        }
    }
    fn put(&mut self, x: usize, y: usize, c: [u8; 3]) {
        if x < self.w && y < self.h {
            let i = (y * self.w + x) * 3;
            self.px[i..i + 3].copy_from_slice(&c);
        }
    }
    fn text(&mut self, x: usize, y: usize, s: &str, c: [u8; 3]) {
        for (k, ch) in s.chars().enumerate() {
            let up = ch.to_ascii_uppercase();
            let Some((_, rows)) = GLYPHS.iter().find(|(g, _)| *g == up) else {
                continue;
            };
            for (r, bits) in rows.iter().enumerate() {
                for col in 0..3 {
                    if bits >> (2 - col) & 1 == 1 {
                        for dy in 0..SCALE {
                            for dx in 0..SCALE {
                                self.put(x + k * CHAR_W + col * SCALE + dx, y + r * SCALE + dy, c);
                            }
                        }
                    }
                }
            }
        }
    }
    /// Nearest-neighbour downscale of an RGB image into a TILE×TILE box.
    fn image(&mut self, x: usize, y: usize, src: &[u8], sw: usize, sh: usize) {
        for ty in 0..TILE {
            for tx in 0..TILE {
                let (sx, sy) = (tx * sw / TILE, ty * sh / TILE);
                let i = (sy * sw + sx) * 3;
                self.put(x + tx, y + ty, [src[i], src[i + 1], src[i + 2]]);
            }
        }
    }
}

fn wrap(s: &str, width: usize) -> Vec<String> {
    let mut lines = vec![String::new()];
    for word in s.split(' ') {
        let cur = lines.last_mut().expect("one line");
        if !cur.is_empty() && cur.len() + 1 + word.len() > width {
            lines.push(word.to_string());
        } else {
            if !cur.is_empty() {
                cur.push(' ');
            }
            cur.push_str(word);
        }
    }
    lines
}

fn caption(index: &SampleIndex, s: &Slot) -> (String, [u8; 3]) {
    match *s {
        Slot::Pad => ("PAD (BLACK)".into(), [150, 150, 150]),
        Slot::Initial => ("PAD F0".into(), [150, 150, 150]),
        Slot::Keyframe { frame, event } => (
            format!("KF F{frame} {}", index.event_name(event)),
            [120, 220, 255],
        ),
        Slot::Dropped { event } => (format!("DROP {}", index.event_name(event)), [255, 160, 80]),
        Slot::Stride { frame } => (format!("STRIDE F{frame}"), [200, 200, 120]),
        Slot::Current { frame } => (format!("CURRENT T{frame}"), [120, 255, 120]),
    }
}

/// Draws every sample of `batch` (up to `max_samples`) into one PNG.
pub fn write_sheet(
    path: &Path,
    index: &SampleIndex,
    batch: &Batch,
    max_samples: usize,
) -> Result<()> {
    let n = batch.plans.len().min(max_samples);
    let cols = batch.cameras * batch.slots;
    let w = (GAP + cols * (TILE + GAP)).max(600);
    let chars = (w - 2 * GAP) / CHAR_W;
    let mut blocks = Vec::new();
    let mut h = GAP;
    for p in batch.plans.iter().take(n) {
        let head = format!(
            "EP {} T {}  LABEL {} ({})  MODE {} -> {}{}  MEMORY {}",
            p.episode,
            p.t,
            index.event_name(p.label),
            p.label,
            p.mode,
            p.effective,
            if p.decisive { "  DECISIVE" } else { "" },
            p.memory
                .iter()
                .map(|&id| index.event_name(id))
                .collect::<Vec<_>>()
                .join(" ")
        );
        let mut lines = wrap(&head, chars);
        lines.extend(wrap(
            p.history
                .as_deref()
                .unwrap_or("(no History: video baseline)"),
            chars,
        ));
        let bh = lines.len() * LINE_H + LINE_H + TILE + 2 * LINE_H + GAP * 2;
        blocks.push((lines, h));
        h += bh;
    }
    let mut cv = Canvas::new(w, h);
    for (si, (lines, y0)) in blocks.iter().enumerate() {
        let p = &batch.plans[si];
        let mut y = *y0;
        for l in lines {
            cv.text(GAP, y, l, [240, 240, 240]);
            y += LINE_H;
        }
        for c in 0..batch.cameras {
            let x0 = GAP + c * batch.slots * (TILE + GAP);
            let name = index.cameras[c].rsplit('.').next().unwrap_or("");
            cv.text(x0, y, name, [200, 200, 255]);
        }
        y += LINE_H;
        for c in 0..batch.cameras {
            for s in 0..batch.slots {
                let x = GAP + (c * batch.slots + s) * (TILE + GAP);
                cv.image(
                    x,
                    y,
                    batch.image(si, c, s),
                    batch.width as usize,
                    batch.height as usize,
                );
                let (cap, col) = caption(index, &p.slots[c][s]);
                for (k, l) in wrap(&cap, TILE / CHAR_W).iter().take(2).enumerate() {
                    cv.text(x, y + TILE + 2 + k * LINE_H, l, col);
                }
            }
        }
    }
    let f = std::fs::File::create(path)
        .with_context(|| format!("{}: cannot create", path.display()))?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(f), w as u32, h as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut wr = enc
        .write_header()
        .with_context(|| format!("{}: writing PNG", path.display()))?;
    wr.write_image_data(&cv.px)
        .with_context(|| format!("{}: writing PNG", path.display()))?;
    Ok(())
}
