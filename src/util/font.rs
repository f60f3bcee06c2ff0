//! The one font of unimem's PNG text (training charts, the samples contact sheet): DejaVu Sans,
//! embedded from `assets/fonts/` (licence beside it), so drawing needs no system fonts and gives
//! the same pixels on every machine.
//!
//! Glyphs are rasterized here with ab_glyph rather than through plotters' own ab_glyph text,
//! which drops each glyph's left side bearing (gaps before "T", "Y" and the like). The font is
//! also registered with plotters, whose layout code measures some text itself.

use std::sync::OnceLock;

use ab_glyph::{point, Font, FontRef, PxScale, ScaleFont};
use anyhow::{anyhow, Result};
use plotters::style::{register_font, FontDesc, FontFamily, FontStyle, RGBColor, TextStyle};

static DEJAVU_SANS: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");

fn face() -> Result<&'static FontRef<'static>> {
    static FACE: OnceLock<Option<FontRef<'static>>> = OnceLock::new();
    FACE.get_or_init(|| {
        let face = FontRef::try_from_slice(DEJAVU_SANS).ok()?;
        // Under plotters' default family name, so text plotters measures by itself (legend
        // boxes) uses this font's metrics too.
        register_font(
            FontFamily::SansSerif.as_str(),
            FontStyle::Normal,
            DEJAVU_SANS,
        )
        .ok()?;
        Some(face)
    })
    .as_ref()
    .ok_or_else(|| anyhow!("the embedded font assets/fonts/DejaVuSans.ttf could not be parsed"))
}

/// A plotters text style: the font at `px` pixels (line height) in colour `rgb`.
pub fn style(px: f64, rgb: [u8; 3]) -> Result<TextStyle<'static>> {
    face()?;
    Ok(FontDesc::new(FontFamily::SansSerif, px, FontStyle::Normal)
        .color(&RGBColor(rgb[0], rgb[1], rgb[2])))
}

/// Size in pixels of the line box of `text` at `px` pixels: the advance width (kerning
/// included) by the line height.
pub fn text_size(text: &str, px: f64) -> Result<(u32, u32)> {
    let f = face()?.as_scaled(PxScale::from(px as f32));
    let mut width = 0.0f32;
    let mut prev = None;
    for c in text.chars() {
        let id = f.glyph_id(c);
        if let Some(p) = prev {
            width += f.kern(p, id);
        }
        width += f.h_advance(id);
        prev = Some(id);
    }
    Ok((
        width.ceil().max(0.0) as u32,
        (f.ascent() - f.descent()).ceil() as u32,
    ))
}

/// Rasterizes `text` at `px` pixels, calling `put(x, y, coverage)` for every pixel it touches,
/// with (0, 0) the top-left corner of its line box.
pub fn rasterize(text: &str, px: f64, mut put: impl FnMut(i32, i32, f32)) -> Result<()> {
    let font = face()?;
    let scale = PxScale::from(px as f32);
    let f = font.as_scaled(scale);
    let mut pen = 0.0f32;
    let mut prev = None;
    for c in text.chars() {
        let id = f.glyph_id(c);
        if let Some(p) = prev {
            pen += f.kern(p, id);
        }
        let glyph = id.with_scale_and_position(scale, point(pen, f.ascent()));
        if let Some(o) = font.outline_glyph(glyph) {
            let b = o.px_bounds();
            let (x0, y0) = (b.min.x as i32, b.min.y as i32);
            o.draw(|x, y, cov| put(x0 + x as i32, y0 + y as i32, cov));
        }
        pen += f.h_advance(id);
        prev = Some(id);
    }
    Ok(())
}

/// Draws `text` in `rgb` at `px` pixels with its line box's top-left corner at (x, y) onto the
/// RGB8 image `img` of width `w`, blending by coverage; pixels outside the image are dropped.
pub fn draw_rgb(
    img: &mut [u8],
    w: usize,
    (x, y): (i32, i32),
    text: &str,
    px: f64,
    rgb: [u8; 3],
) -> Result<()> {
    let h = img.len() / 3 / w.max(1);
    rasterize(text, px, |gx, gy, cov| {
        let (ix, iy) = (x + gx, y + gy);
        if ix < 0 || iy < 0 || ix as usize >= w || iy as usize >= h {
            return;
        }
        let i = (iy as usize * w + ix as usize) * 3;
        let a = cov.clamp(0.0, 1.0);
        for (dst, src) in img[i..i + 3].iter_mut().zip(rgb) {
            *dst = (*dst as f32 * (1.0 - a) + src as f32 * a).round() as u8;
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn embedded_font_measures_proportionally() {
        let (w1, h1) = text_size("step", 12.0).unwrap();
        let (w2, _) = text_size("step step", 12.0).unwrap();
        let (w3, h3) = text_size("step", 24.0).unwrap();
        assert!(w1 > 10 && h1 == 12, "{w1}x{h1}");
        assert!(w2 > 2 * w1, "{w2} vs {w1}");
        assert!(w3 > w1 * 3 / 2 && h3 == 24, "{w3}x{h3} vs {w1}x{h1}");
        assert!(text_size("iiii", 12.0).unwrap().0 < text_size("WWWW", 12.0).unwrap().0);
        // Beyond ASCII (Greek is in DejaVu Sans).
        assert!(text_size("λ", 12.0).unwrap().0 > 0);
        style(12.0, [0, 0, 0]).unwrap();
    }

    /// The leftmost column of `img` (width `w`) with ink in it.
    fn first_ink(img: &[u8], w: usize) -> Option<usize> {
        (0..w).find(|&x| img.chunks_exact(w * 3).any(|row| row[x * 3] < 128))
    }

    #[test]
    fn glyphs_keep_their_side_bearings() {
        // At the same pen position "N" (left side bearing ~0.1 em) starts inking right of "T"
        // (bearing ~0); a renderer that drops bearings starts both at the pen.
        let (w, h) = (80usize, 40usize);
        let ink = |text: &str| {
            let mut img = vec![255u8; w * h * 3];
            draw_rgb(&mut img, w, (10, 2), text, 32.0, [0, 0, 0]).unwrap();
            (first_ink(&img, w).unwrap(), img)
        };
        let ((n, _), (t, a)) = (ink("N"), ink("T"));
        assert!(n >= t + 2, "N starts at {n}, T at {t}");
        // Deterministic, and inside the line box.
        assert_eq!(ink("T").1, a);
        let (tw, th) = text_size("Tq", 32.0).unwrap();
        let mut outside = 0;
        rasterize("Tq", 32.0, |x, y, c| {
            if c > 0.0 && (x < -1 || y < 0 || x > tw as i32 || y > th as i32) {
                outside += 1;
            }
        })
        .unwrap();
        assert_eq!(outside, 0);
    }
}
