//! Camera frames into the model's square input: bilinear resize that keeps the aspect ratio,
//! centred on black (openpi's `resize_with_pad`, shared with the training loader).

use anyhow::{anyhow, ensure, Result};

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

/// Resizes `f` to fit `size × size` and pads with black; returns `size·size·3` bytes. The same
/// function as the training loader's ([`crate::dataset::image::resize_with_pad`], openpi's
/// client-side resize), so the policy is served the pixels it was trained on.
pub fn resize_with_pad(f: &Frame, size: usize) -> Result<Vec<u8>> {
    f.check()?;
    let size = u32::try_from(size).map_err(|_| anyhow!("image size {size} is too large"))?;
    crate::dataset::image::resize_with_pad(&f.data, f.width, f.height, size, size)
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

    /// Served frames get the training loader's size: 848x480 fits 224x224 as 224x126 (openpi
    /// truncates), 49 black rows above and below. Rounding used to give 224x127 here.
    #[test]
    fn wide_frames_fit_with_the_training_size() {
        let f = Frame {
            width: 848,
            height: 480,
            data: vec![90; 848 * 480 * 3],
        };
        let o = resize_with_pad(&f, 224).unwrap();
        let black = |y: usize| o[y * 224 * 3..(y + 1) * 224 * 3].iter().all(|&v| v == 0);
        assert!((0..49).all(black) && (175..224).all(black));
        assert!(!black(49) && !black(174));
    }
}
