//! The one frame resize of training (the samples loader) and serving (runtime sessions), so that
//! a policy is served the pixels it was trained on. It is openpi's client-side
//! `openpi_client.image_tools.resize_with_pad`: the fitted size truncates (`int(w / ratio)`), the
//! resample is Pillow's `Image.resize(..., BILINEAR)`, and the picture is centred on black.
//!
//! Pillow's BILINEAR is not 2-tap interpolation: the triangle filter is widened by the scale
//! factor when shrinking (so every source pixel contributes, as an antialiasing filter), it runs
//! as a horizontal then a vertical pass with 8-bit rounding in between, and its weights are
//! 22-bit fixed point. All of that is reproduced, so the bytes equal Pillow's (the tests compare
//! against the openpi-client peer).

use anyhow::{ensure, Result};

/// Fixed-point fraction bits of the filter weights (Pillow: 32 - 8 bits of value - 2 of headroom).
const FRAC_BITS: u32 = 22;

/// `(width, height)` of a `w`×`h` frame fitted into `tw`×`th` with its aspect ratio kept:
/// `ratio = max(w / tw, h / th)`, then `int(w / ratio)`, `int(h / ratio)` as openpi computes it
/// (truncation, not rounding: 848×480 into 224×224 is 224×126). At least 1 pixel, where openpi
/// would hand Pillow a zero size and fail.
pub fn fit_size(w: u32, h: u32, tw: u32, th: u32) -> (u32, u32) {
    let ratio = (w as f64 / tw as f64).max(h as f64 / th as f64);
    (
        ((w as f64 / ratio) as u32).clamp(1, tw.max(1)),
        ((h as f64 / ratio) as u32).clamp(1, th.max(1)),
    )
}

fn check_rgb(data: &[u8], w: u32, h: u32) -> Result<()> {
    ensure!(w > 0 && h > 0, "frame of size {w}x{h}");
    let want = w as usize * h as usize * 3;
    ensure!(
        data.len() == want,
        "frame {w}x{h} has {} bytes, expected {want} (RGB)",
        data.len()
    );
    Ok(())
}

/// One pass of the separable filter: for output index `o`, source indices
/// `first[o] .. first[o] + count[o]` with weights `weights[o * taps ..]`.
struct Pass {
    first: Vec<usize>,
    count: Vec<usize>,
    taps: usize,
    weights: Vec<i32>,
}

impl Pass {
    fn new(src: usize, dst: usize) -> Pass {
        let scale = src as f64 / dst as f64;
        // Shrinking widens the filter to cover every source pixel; enlarging keeps 2 taps.
        let widen = scale.max(1.0);
        let support = widen; // the triangle's half-width is 1 source pixel before widening
        let taps = support.ceil() as usize * 2 + 1;
        let mut first = Vec::with_capacity(dst);
        let mut count = Vec::with_capacity(dst);
        let mut weights = vec![0i32; dst * taps];
        let mut w = vec![0f64; taps];
        // Multiplying by the reciprocal (not dividing) keeps the weights bit-identical to Pillow's.
        let inv = 1.0 / widen;
        for o in 0..dst {
            let center = (o as f64 + 0.5) * scale;
            // `as i64` truncates toward zero, like the C cast these bounds are defined by.
            let lo = ((center - support + 0.5) as i64).max(0) as usize;
            let hi = ((center + support + 0.5) as i64)
                .min(src as i64)
                .max(lo as i64) as usize;
            let n = (hi - lo).min(taps);
            let mut sum = 0.0;
            for (i, wi) in w.iter_mut().enumerate().take(n) {
                let d = (((lo + i) as f64 - center + 0.5) * inv).abs();
                *wi = if d < 1.0 { 1.0 - d } else { 0.0 };
                sum += *wi;
            }
            for (i, wi) in w.iter().enumerate().take(n) {
                let v = if sum != 0.0 { wi / sum } else { *wi };
                // The weights are never negative, so rounding is +0.5 then truncation.
                weights[o * taps + i] = (0.5 + v * (1u32 << FRAC_BITS) as f64) as i32;
            }
            first.push(lo);
            count.push(n);
        }
        Pass {
            first,
            count,
            taps,
            weights,
        }
    }

    /// The taps of output `o`: the first source index and the weights.
    fn taps(&self, o: usize) -> (usize, &[i32]) {
        let n = self.count[o];
        (
            self.first[o],
            &self.weights[o * self.taps..o * self.taps + n],
        )
    }
}

/// The fixed-point accumulator rounded to 8 bits.
fn to_u8(acc: i32) -> u8 {
    (acc >> FRAC_BITS).clamp(0, 255) as u8
}

/// The rounding offset every accumulator starts from.
const HALF: i32 = 1 << (FRAC_BITS - 1);

/// Pillow's `Image.resize((nw, nh), BILINEAR)` of an RGB24 frame (row-major `h × w × 3`).
pub fn resize_bilinear(src: &[u8], w: u32, h: u32, nw: u32, nh: u32) -> Result<Vec<u8>> {
    check_rgb(src, w, h)?;
    ensure!(nw > 0 && nh > 0, "cannot resize a frame to {nw}x{nh}");
    let (w, h, nw, nh) = (w as usize, h as usize, nw as usize, nh as usize);
    // The loops are written once and compiled twice: the baseline x86-64 build has no 32-bit
    // integer vector multiply (SSE2 emulates it with shuffles), AVX2 does (~2x the vertical
    // pass). std's run-time check picks the copy; a dependency for two copies is not needed.
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2, checked just above.
        return Ok(unsafe { resample_avx2(src, w, h, nw, nh) });
    }
    Ok(resample(src, w, h, nw, nh))
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn resample_avx2(src: &[u8], w: usize, h: usize, nw: usize, nh: usize) -> Vec<u8> {
    resample(src, w, h, nw, nh)
}

/// [`resize_bilinear`] after its checks.
#[inline(always)]
fn resample(src: &[u8], w: usize, h: usize, nw: usize, nh: usize) -> Vec<u8> {
    let vertical = Pass::new(h, nh);
    // Only the source rows some output row reads go through the horizontal pass.
    let (row0, row1) = (
        vertical.first[0],
        vertical.first[nh - 1] + vertical.count[nh - 1],
    );
    let mid = if nw == w {
        src[row0 * w * 3..row1 * w * 3].to_vec()
    } else {
        let horizontal = Pass::new(w, nw);
        let mut mid = vec![0u8; (row1 - row0) * nw * 3];
        let lines = src[row0 * w * 3..row1 * w * 3].chunks_exact(w * 3);
        let outs = mid.chunks_exact_mut(nw * 3);
        // A fixed tap count lets the compiler unroll the taps and drop the bounds checks (the
        // usual sizes: 3 taps enlarging, 5-9 shrinking by up to 4x).
        match horizontal.taps {
            3 if w >= 3 => horizontal_fixed::<3>(&horizontal, w, lines, outs),
            5 if w >= 5 => horizontal_fixed::<5>(&horizontal, w, lines, outs),
            7 if w >= 7 => horizontal_fixed::<7>(&horizontal, w, lines, outs),
            9 if w >= 9 => horizontal_fixed::<9>(&horizontal, w, lines, outs),
            _ => {
                for (line, out) in lines.zip(outs) {
                    // The three channels of a pixel share its taps: one pass, three sums.
                    for (x, px) in out.chunks_exact_mut(3).enumerate() {
                        let (first, k) = horizontal.taps(x);
                        let mut acc = [HALF; 3];
                        for (&wi, p) in k.iter().zip(line[first * 3..].chunks_exact(3)) {
                            acc[0] += p[0] as i32 * wi;
                            acc[1] += p[1] as i32 * wi;
                            acc[2] += p[2] as i32 * wi;
                        }
                        px.copy_from_slice(&acc.map(to_u8));
                    }
                }
            }
        }
        mid
    };
    if nh == h {
        return mid;
    }
    // Row at a time: each tap adds a whole source row to the output row's sums, a loop the
    // compiler vectorises (integer sums, so the order does not change the bytes).
    let stride = nw * 3;
    let mut out = vec![0u8; nh * stride];
    let mut acc = vec![0i32; stride];
    for (y, row) in out.chunks_exact_mut(stride).enumerate() {
        acc.fill(HALF);
        let (first, k) = vertical.taps(y);
        for (i, &wi) in k.iter().enumerate() {
            let r = first + i - row0;
            for (a, &p) in acc.iter_mut().zip(&mid[r * stride..(r + 1) * stride]) {
                *a += p as i32 * wi;
            }
        }
        for (o, &a) in row.iter_mut().zip(&acc) {
            *o = to_u8(a);
        }
    }
    out
}

/// The horizontal pass with every output reading exactly `T` (= `pass.taps`, ≤ `w`) source
/// pixels. A window that would run past the right edge starts earlier, its weights moved along
/// with it; the weights past an output's own taps are 0, so every sum is the one the variable
/// taps give, to the bit.
#[inline(always)]
fn horizontal_fixed<'a, const T: usize>(
    pass: &Pass,
    w: usize,
    lines: impl Iterator<Item = &'a [u8]>,
    outs: impl Iterator<Item = &'a mut [u8]>,
) {
    let n = pass.first.len();
    let mut start = Vec::with_capacity(n);
    let mut weights = vec![[0i32; T]; n];
    for (o, k) in weights.iter_mut().enumerate() {
        let (first, taps) = pass.taps(o);
        let s = first.min(w - T);
        k[first - s..first - s + taps.len()].copy_from_slice(taps);
        start.push(s * 3);
    }
    for (line, out) in lines.zip(outs) {
        for ((px, &s), k) in out.chunks_exact_mut(3).zip(&start).zip(&weights) {
            let p = &line[s..s + 3 * T];
            let mut acc = [HALF; 3];
            for t in 0..T {
                acc[0] += p[3 * t] as i32 * k[t];
                acc[1] += p[3 * t + 1] as i32 * k[t];
                acc[2] += p[3 * t + 2] as i32 * k[t];
            }
            // Non-negative weights: the sums are never negative, so only the top clips (a
            // branch-free min; the two-sided clamp compiled to branches here).
            px.copy_from_slice(&acc.map(|a| ((a as u32) >> FRAC_BITS).min(255) as u8));
        }
    }
}

/// Centres the `w`×`h` RGB frame `img` on the black `tw`×`th` canvas `dst` (openpi pastes at
/// `int((tw - w) / 2)`, `int((th - h) / 2)`). `img` must fit.
pub fn pad_into(img: &[u8], w: u32, h: u32, dst: &mut [u8], tw: u32, th: u32) {
    let (w, h, tw, th) = (w as usize, h as usize, tw as usize, th as usize);
    debug_assert!(w <= tw && h <= th && dst.len() == tw * th * 3);
    if w == 0 || h == 0 {
        dst.fill(0);
        return;
    }
    let (top, left) = ((th - h) / 2, (tw - w) / 2);
    // Only the border is blackened: `dst` may hold an older frame (the loader reuses its
    // batch buffers), and writing each byte once is half the memory traffic of fill-then-copy.
    let (row, start, end) = (tw * 3, top * tw * 3, (top + h) * tw * 3);
    dst[..start].fill(0);
    dst[end..].fill(0);
    for (line, src) in dst[start..end]
        .chunks_exact_mut(row)
        .zip(img.chunks_exact(w * 3))
    {
        line[..left * 3].fill(0);
        line[left * 3..(left + w) * 3].copy_from_slice(src);
        line[(left + w) * 3..].fill(0);
    }
}

/// Translates the `w`×`h` RGB frame `img` in place by `dx`, `dy` pixels (the content moves right
/// and down for positive values), repeating the edge pixels into the uncovered border: the random
/// shift augmentation of DrQ (pad by replication, then crop), without the padded copy.
pub fn shift_in_place(img: &mut [u8], w: u32, h: u32, dx: i32, dy: i32) {
    if dx == 0 && dy == 0 {
        return;
    }
    let (w, h) = (w as usize, h as usize);
    debug_assert!(img.len() == w * h * 3);
    let src = img.to_vec();
    let clamp = |v: i64, n: usize| v.clamp(0, n as i64 - 1) as usize;
    for y in 0..h {
        let sy = clamp(y as i64 - dy as i64, h);
        for x in 0..w {
            let sx = clamp(x as i64 - dx as i64, w);
            let (d, s) = ((y * w + x) * 3, (sy * w + sx) * 3);
            img[d..d + 3].copy_from_slice(&src[s..s + 3]);
        }
    }
}

/// openpi's `resize_with_pad(image, th, tw)` of an RGB24 frame: [`fit_size`], [`resize_bilinear`],
/// [`pad_into`]; a frame already `tw`×`th` is returned as it is. Returns `tw·th·3` bytes.
pub fn resize_with_pad(src: &[u8], w: u32, h: u32, tw: u32, th: u32) -> Result<Vec<u8>> {
    check_rgb(src, w, h)?;
    ensure!(tw > 0 && th > 0, "cannot resize a frame to {tw}x{th}");
    if (w, h) == (tw, th) {
        return Ok(src.to_vec());
    }
    let (nw, nh) = fit_size(w, h, tw, th);
    let img = resize_bilinear(src, w, h, nw, nh)?;
    let mut out = vec![0u8; tw as usize * th as usize * 3];
    pad_into(&img, nw, nh, &mut out, tw, th);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    #[test]
    fn shift_moves_content_and_repeats_the_edge() {
        // 3x2 frame, pixel value = its index
        let mut img: Vec<u8> = (0..6u8).flat_map(|i| [i, i, i]).collect();
        shift_in_place(&mut img, 3, 2, 1, 0);
        let px: Vec<u8> = img.chunks(3).map(|c| c[0]).collect();
        assert_eq!(px, vec![0, 0, 1, 3, 3, 4]);
        let mut img: Vec<u8> = (0..6u8).flat_map(|i| [i, i, i]).collect();
        shift_in_place(&mut img, 3, 2, -1, -1);
        let px: Vec<u8> = img.chunks(3).map(|c| c[0]).collect();
        assert_eq!(px, vec![4, 5, 5, 4, 5, 5]);
        let orig: Vec<u8> = (0..6u8).flat_map(|i| [i, i, i]).collect();
        let mut same = orig.clone();
        shift_in_place(&mut same, 3, 2, 0, 0);
        assert_eq!(same, orig);
    }
    use std::process::Command;

    /// Deterministic test content: smooth ramps (where a wrong filter shows as a shifted edge)
    /// plus pseudo-random noise (where wrong weights show at once).
    fn frame(w: u32, h: u32, seed: u64) -> Vec<u8> {
        let mut s = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
        let mut out = Vec::with_capacity((w * h * 3) as usize);
        for y in 0..h {
            for x in 0..w {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                let noise = (s >> 56) as u32;
                out.push(((x * 255 / w.max(1)) as u8).wrapping_add((noise % 32) as u8));
                out.push((y * 255 / h.max(1)) as u8);
                out.push(noise as u8);
            }
        }
        out
    }

    fn openpi_python() -> PathBuf {
        std::env::var_os("UNIMEM_OPENPI_PYTHON")
            .map(PathBuf::from)
            .unwrap_or_else(|| {
                PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(".venv-openpi/bin/python")
            })
    }

    /// The peer: openpi-client's own `image_tools.resize_with_pad` (Pillow BILINEAR) on the raw
    /// frame in `inp`, the result written raw to `out`.
    const PEER: &str = r#"
import sys, numpy as np
from openpi_client import image_tools
inp, out, w, h, t = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
img = np.fromfile(inp, dtype=np.uint8).reshape(h, w, 3)
r = image_tools.resize_with_pad(img, t, t)
assert r.dtype == np.uint8 and r.shape == (t, t, 3), (r.dtype, r.shape)
r.tofile(out)
"#;

    #[test]
    fn sizes_truncate_like_openpi() {
        assert_eq!(fit_size(848, 480, 224, 224), (224, 126));
        assert_eq!(fit_size(640, 480, 224, 224), (224, 168));
        assert_eq!(fit_size(1280, 720, 224, 224), (224, 126));
        assert_eq!(fit_size(96, 72, 224, 224), (224, 168));
        assert_eq!(fit_size(480, 848, 224, 224), (126, 224));
        // 10000 / (10000 / 224) is 223.99999999999997 in f64, so openpi gets 223 here, and
        // int(1 / ratio) = 0 becomes 1.
        assert_eq!(fit_size(10_000, 1, 224, 224), (223, 1));
    }

    #[test]
    fn same_size_is_a_copy_and_bad_frames_are_errors() {
        let f = frame(7, 5, 1);
        assert_eq!(resize_bilinear(&f, 7, 5, 7, 5).unwrap(), f);
        assert_eq!(resize_with_pad(&f, 7, 5, 7, 5).unwrap(), f);
        let e = resize_with_pad(&f[1..], 7, 5, 4, 4)
            .unwrap_err()
            .to_string();
        assert!(e.contains("7x5") && e.contains("104 bytes"), "{e}");
        assert!(resize_with_pad(&f, 7, 5, 0, 4).is_err());
        assert!(resize_bilinear(&[], 0, 5, 4, 4).is_err());
    }

    /// The filter as its definition reads: every output pixel sums its own taps, horizontal
    /// pass over all rows, then vertical.
    fn reference(src: &[u8], w: usize, h: usize, nw: usize, nh: usize) -> Vec<u8> {
        let (hp, vp) = (Pass::new(w, nw), Pass::new(h, nh));
        let mut mid = vec![0u8; h * nw * 3];
        for y in 0..h {
            for x in 0..nw {
                let (first, k) = hp.taps(x);
                for c in 0..3 {
                    let acc = k.iter().enumerate().fold(HALF, |a, (i, &wi)| {
                        a + src[(y * w + first + i) * 3 + c] as i32 * wi
                    });
                    mid[(y * nw + x) * 3 + c] = to_u8(acc);
                }
            }
        }
        let mut out = vec![0u8; nh * nw * 3];
        for y in 0..nh {
            let (first, k) = vp.taps(y);
            for i in 0..nw * 3 {
                let acc = k.iter().enumerate().fold(HALF, |a, (t, &wi)| {
                    a + mid[(first + t) * nw * 3 + i] as i32 * wi
                });
                out[y * nw * 3 + i] = to_u8(acc);
            }
        }
        out
    }

    /// The fixed-tap horizontal pass (windows moved off the right edge) and the AVX2 copy give
    /// the definition's bytes, enlarging and shrinking, at the edges of every tap count.
    #[test]
    fn fast_paths_equal_the_definition() {
        let mut sizes = vec![
            (96, 72, 224, 168),
            (640, 480, 224, 168),
            (848, 480, 224, 126),
        ];
        for w in 1..=24 {
            for nw in [1, 2, 3, 5, 7, 9, 16, 31, 64] {
                sizes.push((w, 1 + w % 5, nw, 1 + nw % 7));
            }
        }
        for (i, &(w, h, nw, nh)) in sizes.iter().enumerate() {
            let f = frame(w as u32, h as u32, i as u64 + 7);
            let want = reference(&f, w, h, nw, nh);
            let got = resize_bilinear(&f, w as u32, h as u32, nw as u32, nh as u32).unwrap();
            assert!(
                got == want,
                "{w}x{h} -> {nw}x{nh}: differs from the definition"
            );
            // the baseline (non-AVX2) copy of the loops
            assert!(
                resample(&f, w, h, nw, nh) == want,
                "{w}x{h} -> {nw}x{nh}: baseline"
            );
        }
    }

    #[test]
    fn a_flat_frame_stays_flat_and_pads_black() {
        let f = vec![200u8; 848 * 480 * 3];
        let o = resize_with_pad(&f, 848, 480, 224, 224).unwrap();
        // 224x126 centred: 49 black rows above, 49 below.
        let row = |y: usize| &o[y * 224 * 3..(y + 1) * 224 * 3];
        assert!((0..49)
            .chain(175..224)
            .all(|y| row(y).iter().all(|&v| v == 0)));
        assert!((49..175).all(|y| row(y).iter().all(|&v| v == 200)));
    }

    /// Byte-for-byte against openpi-client 0.1.2's `image_tools.resize_with_pad` (Pillow 13) on
    /// the camera sizes the datasets hold. Tolerance: 0 (the arithmetic is Pillow's own).
    #[test]
    fn equals_openpi_client_resize_with_pad() {
        let py = openpi_python();
        assert!(
            py.exists(),
            "{} missing: run ./setup.sh (it creates .venv-openpi with openpi-client 0.1.2), or set UNIMEM_OPENPI_PYTHON",
            py.display()
        );
        let dir = tempfile::tempdir().unwrap();
        let cases = [
            (848, 480, 224),
            (640, 480, 224),
            (1280, 720, 224),
            (96, 72, 224),
            (224, 224, 224),
            (256, 256, 224),
            (480, 848, 224),
            (100, 30, 224),
            (33, 17, 8),
        ];
        for (i, &(w, h, t)) in cases.iter().enumerate() {
            let f = frame(w, h, i as u64 + 1);
            let (inp, out) = (dir.path().join("in.raw"), dir.path().join("out.raw"));
            std::fs::write(&inp, &f).unwrap();
            let r = Command::new(&py)
                .args(["-c", PEER])
                .arg(&inp)
                .arg(&out)
                .args([w.to_string(), h.to_string(), t.to_string()])
                .output()
                .unwrap();
            assert!(
                r.status.success(),
                "{w}x{h}: {}",
                String::from_utf8_lossy(&r.stderr)
            );
            let want = std::fs::read(&out).unwrap();
            let got = resize_with_pad(&f, w, h, t, t).unwrap();
            assert_eq!(got.len(), want.len(), "{w}x{h} -> {t}");
            let (n, max) = got
                .iter()
                .zip(&want)
                .map(|(a, b)| a.abs_diff(*b))
                .fold((0, 0), |(n, m), d| (n + (d > 0) as usize, m.max(d)));
            assert_eq!(
                (n, max),
                (0, 0),
                "{w}x{h} -> {t}: {n} bytes differ, max abs diff {max}"
            );
        }
    }
}
