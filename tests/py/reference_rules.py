"""numpy transcription of the reference labelers' detection rules used by the tests
(the authors' labelers in losterberg3/unimem-vla-openpi: examples/xarm/label_dataset_xarm.py xarm10 TapScoopPour and examples/libero/label_dataset_libero.py kitchen1 UpDown). Detection only: no windows,
no history strings. Used to prove that the generated data-samples carry detectable events."""
from __future__ import annotations

import numpy as np


def smooth(x, w=5):
    pad = w // 2
    xp = np.pad(x, (pad, pad), mode="edge")
    return np.convolve(xp, np.ones(w) / w, mode="valid")[: len(x)]


def crossings(grip, thr=0.25):
    closed = grip >= thr
    closes = [i for i in range(1, len(grip)) if closed[i] and not closed[i - 1]]
    opens = [i for i in range(1, len(grip)) if not closed[i] and closed[i - 1]]
    return closes, opens


def plateau(grip, c, L=60, tol=0.01):
    top = grip[c:min(len(grip), c + L)].max()
    for i in range(c, len(grip)):
        if grip[i] >= top - tol:
            return i
    return c


def xarm10(state, grip, human):
    """state (n,6) mm/deg, grip (n,), human (n,) -> dict of event frames (None when missing)."""
    n = len(state)
    out = {"human tap": None, "grabbed spoon": None, "scooped beans": None, "poured beans": None, "placed spoon": None}
    taps = np.flatnonzero(human == 1.0)
    if len(taps) == 0:
        return out
    tap = int(taps[0])
    out["human tap"] = tap
    closes, opens = crossings(grip)
    after = [c for c in closes if c > tap]
    if not after:
        return out
    grab = plateau(grip, after[0])
    out["grabbed spoon"] = grab
    x, y, z, roll, pitch, yaw = state.T
    dp = np.diff(smooth(pitch), prepend=smooth(pitch)[0])
    scoop = None
    for i in range(grab + 10, max(grab + 11, n - 45)):
        r, yw, zz, d = roll[i:i + 40], yaw[i:i + 40], z[i:i + 40], dp[i:i + 40]
        mr = r.mean()
        if (r.std() <= 5 and (160 <= mr <= 200 or -200 <= mr <= -160) and yw.std() <= 5 and zz.mean() <= 255
                and (d > 0).sum() >= 24):
            scoop = min(i + 30, n - 1)
            break
    out["scooped beans"] = scoop
    ref = scoop if scoop is not None else grab
    if scoop is not None:
        lo, hi = scoop + 150, min(scoop + 450, n)
        if lo < hi:
            out["poured beans"] = lo + int(np.argmin(roll[lo:hi]))
    pl = [o for o in opens if o > ref]
    out["placed spoon"] = pl[0] if pl else None
    return out


def kitchen1(actions):
    """actions (n,7) LIBERO deltas -> grab / retract / place frames."""
    g, dz = actions[:, 6], actions[:, 2]
    out = {"grabbed box": None, "retracted": None, "placed box": None}
    grab = next((i for i in range(1, len(g)) if g[i - 1] < 0 and g[i] > 0), None)
    if grab is None:
        return out
    out["grabbed box"] = grab
    seen_up, retract = False, None
    for i in range(grab + 1, len(dz)):
        if dz[i] > 0:
            seen_up = True
        elif dz[i] < 0 and seen_up:
            retract = i
            break
    out["retracted"] = retract
    if retract is not None:
        out["placed box"] = next((i for i in range(retract + 1, len(dz)) if abs(dz[i]) <= 1e-6), None)
    return out
