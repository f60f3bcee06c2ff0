"""Frame patterns that let a test tell which row a decoded video frame belongs to.

Two layouts, both robust to AV1/H.264 at crf 30 (bits are 8-px-wide black/white cells, decoded by the
mean luma of the cell interior against 127.5):

* "fixture" (the lerobot-written fixtures in tests/fixtures/lerobot, H = 64, W in {64, 80}):
  rows 0-15 frame_index (8 bits), rows 16-31 episode_index (8 bits), W/8-wide cells, MSB left;
  rows 32-63 a 16x16 square in the camera colour (camera 0 yellow, 1 cyan).
* "unimem" (data-samples, any W multiple of 8 with W >= 64 and H >= 40):
  with B = W/8 cells of 8 px,
  rows 0-15:  frame_index as B bits, MSB left;
  rows 16-31: cells 0-1 = camera index (2 bits, MSB left), cells 2..B-1 = episode_index (B-2 bits);
  rows 32-H:  free scene content (the generator draws the robot's scene there).
  96 px wide gives 12 bits of frame index (0..4095) and 10 of episode index (0..1023).
"""
from __future__ import annotations

import numpy as np

CELL = 8
FIXTURE_COLORS = [(255, 255, 0), (0, 255, 255)]


def _luma(img: np.ndarray) -> np.ndarray:
    return img.astype(np.float64).mean(axis=2)


def _read_bits(luma: np.ndarray, r0: int, cw: int, ncells: int, first: int = 0) -> tuple[int, float]:
    v, margin = 0, 1e9
    for c in range(first, ncells):
        m = luma[r0 + 3:r0 + 13, c * cw + 2:(c + 1) * cw - 2].mean()
        margin = min(margin, abs(m - 127.5))
        v = (v << 1) | int(m > 127.5)
    return v, margin


def draw_unimem_bits(img: np.ndarray, frame_index: int, episode_index: int, camera: int) -> None:
    """Draws the unimem pattern's two bit strips into rows 0-31 of img (H, W, 3) uint8, in place."""
    h, w, _ = img.shape
    if w % CELL or w < 64 or h < 40:
        raise ValueError(f"unimem pattern needs W % 8 == 0, W >= 64, H >= 40; got {w}x{h}")
    b = w // CELL
    if frame_index >= 1 << b or episode_index >= 1 << (b - 2) or camera > 3:
        raise ValueError(f"frame {frame_index} / episode {episode_index} / camera {camera} do not fit in {b} cells")
    img[0:32] = 0
    for c in range(b):
        if (frame_index >> (b - 1 - c)) & 1:
            img[0:16, c * CELL:(c + 1) * CELL] = 255
    word = (camera << (b - 2)) | episode_index
    for c in range(b):
        if (word >> (b - 1 - c)) & 1:
            img[16:32, c * CELL:(c + 1) * CELL] = 255


def decode_unimem(img: np.ndarray) -> dict:
    h, w, _ = img.shape
    b = w // CELL
    luma = _luma(img)
    fi, m1 = _read_bits(luma, 0, CELL, b)
    word, m2 = _read_bits(luma, 16, CELL, b)
    return {"frame_index": fi, "episode_index": word & ((1 << (b - 2)) - 1), "camera": word >> (b - 2),
            "margin": min(m1, m2)}


def decode_fixture(img: np.ndarray) -> dict:
    h, w, _ = img.shape
    cw = w // 8
    luma = _luma(img)
    fi, m1 = _read_bits(luma, 0, cw, 8)
    ei, m2 = _read_bits(luma, 16, cw, 8)
    cols = w // 16
    scores = []
    for k in range(2 * cols):
        r, c = divmod(k, cols)
        blk = img[32 + 16 * r + 3:32 + 16 * (r + 1) - 3, 16 * c + 3:16 * (c + 1) - 3].astype(np.float64)
        scores.append((blk.max(axis=2).mean(), k, blk.reshape(-1, 3).mean(axis=0)))
    scores.sort(key=lambda t: t[0])
    best = scores[-1]
    cam = 0 if best[2][0] > best[2][2] else 1
    return {"frame_index": fi, "episode_index": ei, "camera": cam, "square": best[1],
            "square_ok": best[1] == fi % (2 * cols), "margin": min(m1, m2)}


def decode(img: np.ndarray, pattern: str) -> dict:
    if pattern == "fixture":
        return decode_fixture(img)
    if pattern == "unimem":
        return decode_unimem(img)
    raise ValueError(f"unknown pattern {pattern!r}")


def pattern_fits(pattern: str, h: int, w: int) -> bool:
    if pattern == "fixture":
        return h == 64 and w % 16 == 0
    return w % CELL == 0 and w >= 64 and h >= 40
