//! Camera frames into the model's square input: bilinear resize that keeps the aspect ratio,
//! centred on black (openpi's `resize_with_pad`; the training loader letterboxes the same way).

use anyhow::{ensure, Result};

/// An RGB frame, row-major `height × width × 3`.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub width: u32,
    pub height: u32,
    pub data: Vec<u8>,
}

impl Frame {
    pub fn black(width: u32, height: u32) -> Frame {
        Frame {
            width,
            height,
            data: vec![0; width as usize * height as usize * 3],
        }
    }

    pub fn check(&self) -> Result<()> {
        ensure!(
            self.width > 0 && self.height > 0,
            "frame of size {}x{}",
            self.width,
            self.height
        );
        ensure!(
            self.data.len() == self.width as usize * self.height as usize * 3,
            "frame {}x{} has {} bytes, expected {}",
            self.width,
            self.height,
            self.data.len(),
            self.width as usize * self.height as usize * 3
        );
        Ok(())
    }
}

/// Resizes `f` to fit `size × size` and pads with black; returns `size·size·3` bytes.
pub fn resize_with_pad(f: &Frame, size: usize) -> Result<Vec<u8>> {
    f.check()?;
    let (w, h) = (f.width as usize, f.height as usize);
    if w == size && h == size {
        return Ok(f.data.clone());
    }
    let scale = (size as f64 / w as f64).min(size as f64 / h as f64);
    let nw = ((w as f64 * scale).round() as usize).clamp(1, size);
    let nh = ((h as f64 * scale).round() as usize).clamp(1, size);
    let (ox, oy) = ((size - nw) / 2, (size - nh) / 2);
    let mut out = vec![0u8; size * size * 3];
    let sx = w as f64 / nw as f64;
    let sy = h as f64 / nh as f64;
    for y in 0..nh {
        let fy = ((y as f64 + 0.5) * sy - 0.5).clamp(0.0, (h - 1) as f64);
        let y0 = fy.floor() as usize;
        let y1 = (y0 + 1).min(h - 1);
        let wy = fy - y0 as f64;
        for x in 0..nw {
            let fx = ((x as f64 + 0.5) * sx - 0.5).clamp(0.0, (w - 1) as f64);
            let x0 = fx.floor() as usize;
            let x1 = (x0 + 1).min(w - 1);
            let wx = fx - x0 as f64;
            for c in 0..3 {
                let px = |yy: usize, xx: usize| f.data[(yy * w + xx) * 3 + c] as f64;
                let top = px(y0, x0) * (1.0 - wx) + px(y0, x1) * wx;
                let bot = px(y1, x0) * (1.0 - wx) + px(y1, x1) * wx;
                out[((oy + y) * size + ox + x) * 3 + c] =
                    (top * (1.0 - wy) + bot * wy).round().clamp(0.0, 255.0) as u8;
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn letterboxes_wide_frames_and_keeps_squares() {
        let f = Frame {
            width: 4,
            height: 2,
            data: vec![200; 4 * 2 * 3],
        };
        let o = resize_with_pad(&f, 4).unwrap();
        // 4x2 -> 4x2 centred in 4x4: rows 0 and 3 black, rows 1-2 the image
        for y in 0..4 {
            let v = o[y * 12];
            assert_eq!(v, if y == 1 || y == 2 { 200 } else { 0 }, "row {y}");
        }
        let sq = Frame {
            width: 3,
            height: 3,
            data: (0..27).map(|i| i as u8).collect(),
        };
        assert_eq!(resize_with_pad(&sq, 3).unwrap(), sq.data);
        assert!(resize_with_pad(
            &Frame {
                width: 2,
                height: 2,
                data: vec![0; 5]
            },
            4
        )
        .is_err());
    }
}
