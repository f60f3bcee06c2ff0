//! Contact sheet: for a few samples, every image slot per camera with its source frame, the
//! label, the mode and the History, its text in the embedded font (`util::font`).

use std::path::Path;

use anyhow::{Context, Result};

use super::build::Slot;
use super::index::SampleIndex;
use super::loader::Batch;
use crate::util::font;

const TEXT_PX: f64 = 12.0;
const LINE_H: usize = 15;
const TILE: usize = 112;
const GAP: usize = 6;
const BG: u8 = 24;

/// Nearest-neighbour downscale of the RGB image `src` (`sw`×`sh`) into the TILE×TILE box at
/// (x, y) of the RGB canvas `px` of width `w`.
fn blit(px: &mut [u8], w: usize, (x, y): (usize, usize), src: &[u8], sw: usize, sh: usize) {
    for ty in 0..TILE {
        for tx in 0..TILE {
            let (sx, sy) = (tx * sw / TILE, ty * sh / TILE);
            let s = (sy * sw + sx) * 3;
            let d = ((y + ty) * w + x + tx) * 3;
            px[d..d + 3].copy_from_slice(&src[s..s + 3]);
        }
    }
}

/// Greedy word wrap into lines at most `max_px` wide in the sheet's font; a longer single word
/// keeps a line of its own.
fn wrap(s: &str, max_px: u32) -> Result<Vec<String>> {
    let mut lines = vec![String::new()];
    for word in s.split(' ') {
        let cur = lines.last_mut().expect("one line");
        let joined = if cur.is_empty() {
            word.to_string()
        } else {
            format!("{cur} {word}")
        };
        if !cur.is_empty() && font::text_size(&joined, TEXT_PX)?.0 > max_px {
            lines.push(word.to_string());
        } else {
            *cur = joined;
        }
    }
    Ok(lines)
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

/// Draws every sample of `batch` (up to `max_samples`) into one PNG at `path` (written
/// atomically; errors name the path).
pub fn write_sheet(
    path: &Path,
    index: &SampleIndex,
    batch: &Batch,
    max_samples: usize,
) -> Result<()> {
    let n = batch.plans.len().min(max_samples);
    let cols = batch.cameras * batch.slots;
    let w = (GAP + cols * (TILE + GAP)).max(600);
    let text_w = (w - 2 * GAP) as u32;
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
        let mut lines = wrap(&head, text_w)?;
        lines.extend(wrap(
            p.history
                .as_deref()
                .unwrap_or("(no History: video baseline)"),
            text_w,
        )?);
        let bh = lines.len() * LINE_H + LINE_H + TILE + 2 * LINE_H + GAP * 2;
        blocks.push((lines, h));
        h += bh;
    }

    let mut px = vec![BG; w * h * 3];
    for (si, (lines, y0)) in blocks.iter().enumerate() {
        let p = &batch.plans[si];
        let mut text = |s: &str, x: usize, y: usize, c: [u8; 3]| {
            font::draw_rgb(&mut px, w, (x as i32, y as i32), s, TEXT_PX, c)
        };
        let mut y = *y0;
        for l in lines {
            text(l, GAP, y, [240, 240, 240])?;
            y += LINE_H;
        }
        for c in 0..batch.cameras {
            let x0 = GAP + c * batch.slots * (TILE + GAP);
            let name = index.cameras[c].rsplit('.').next().unwrap_or("");
            text(name, x0, y, [200, 200, 255])?;
        }
        y += LINE_H;
        for c in 0..batch.cameras {
            for s in 0..batch.slots {
                let x = GAP + (c * batch.slots + s) * (TILE + GAP);
                blit(
                    &mut px,
                    w,
                    (x, y),
                    batch.image(si, c, s),
                    batch.width as usize,
                    batch.height as usize,
                );
                let (cap, col) = caption(index, &p.slots[c][s]);
                for (k, l) in wrap(&cap, TILE as u32)?.iter().take(2).enumerate() {
                    font::draw_rgb(
                        &mut px,
                        w,
                        (x as i32, (y + TILE + 2 + k * LINE_H) as i32),
                        l,
                        TEXT_PX,
                        col,
                    )?;
                }
            }
        }
    }
    let png = crate::util::png::encode_png_rgb(&px, w as u32, h as u32)
        .with_context(|| format!("{}: encoding PNG", path.display()))?;
    crate::util::atomic::write_file(path, &png)
}
