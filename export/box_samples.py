"""Test inputs from an envelope box: inside it, on its faces, at its corners and outside it.

Used to verify an export against its reference and the generated C against ONNX Runtime (rpod.sil.foreign)
where no closed-loop simulation says which states matter.
"""

from __future__ import annotations

import numpy as np


def box_samples(lo: np.ndarray, hi: np.ndarray, n: int, seed: int) -> dict[str, np.ndarray]:
    """n inputs in named groups: "inside" (uniform in the box, half of n), "faces" (one component on lo or hi,
    a quarter), "corners" (every corner when there are few, else random ones), "outside" (1-3 components
    5 %-200 % of the span beyond an edge, the rest inside)."""
    if n < 16:
        raise ValueError(f"need at least 16 samples, got {n}")
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(lo, np.float64).reshape(-1), np.asarray(hi, np.float64).reshape(-1)
    d = lo.size
    span = hi - lo

    def uniform(m: int) -> np.ndarray:
        return lo + rng.random((m, d)) * span

    inside = uniform(n // 2)
    faces = uniform(n // 4)
    k = rng.integers(0, d, len(faces))
    faces[np.arange(len(faces)), k] = np.where(rng.random(len(faces)) < 0.5, lo[k], hi[k])
    n_c = n // 8
    if d < 20 and 2 ** d <= n_c:
        bits = (np.arange(2 ** d)[:, None] >> np.arange(d)) & 1
    else:
        bits = rng.integers(0, 2, (n_c, d))
    corners = np.where(bits == 1, hi, lo)
    outside = uniform(n - len(inside) - len(faces) - len(corners))
    push = np.where(span > 0, span, np.maximum(1.0, np.abs(hi)))
    for row in outside:
        for i in rng.choice(d, size=int(rng.integers(1, min(3, d) + 1)), replace=False):
            f = rng.uniform(0.05, 2.0)
            row[i] = hi[i] + f * push[i] if rng.random() < 0.5 else lo[i] - f * push[i]
    return {"inside": inside, "faces": faces, "corners": corners, "outside": outside}
