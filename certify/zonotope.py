"""Affine forms (zonotopes) of a real value and of its error, on a batch of boxes, outward-rounded.

A `Form` holds, for B boxes and n values, c [B, n] + G [B, n, N] . eps + rho with every noise symbol
eps_k in [-1, 1] and |rho| <= r [B, n]: the symbols are shared by every form of one analysis (the first
ones are the box's inputs, x = centre + half-width . eps), so two forms over the same symbols keep their
correlation: (W' - W) a with a an affine form keeps the sign of every weight's rounding for the inputs
of the box, and an error carried through a later layer is a signed sum, not a sum of magnitudes.
A term with no known correlation (a rounding, a linearisation's remainder) gets a fresh symbol of its
own ("fresh", one per value), so where it reaches an output its coefficient is still the signed sum
over every path from it. r collects only float64 rounding (a relative widening of MARGIN_REL).

`Pair` is the real network's value a and the integer's error e = a^ - a over the same symbols:
* affine layer: a -> M a + c;
* integer dense layer: e -> (W^ - W) a + W^ e + (b^ - b) + fresh(the shift's floor), W^ the weights as
  the integers scale them (signed, known matrices times affine forms);
* tanh, real: a chord-slope linearisation over the value's interval, tanh(y) = lam y + mu + fresh(beta)
  (the remainder's exact range from the endpoints and the tangent points, as DeepZ does with its slope);
* tanh, error: tanh(y + e) - tanh(y) = s e with s in tanh' over the hull of y and y + e (mean value
  theorem): s_mid e + a ball (`Balls`) holding (s - s_mid) e by its Euclidean norm, + fresh(the integer
  tanh's own error).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

MARGIN_REL = 1e-9   # relative outward widening of every float64 inner product (>> n * 2^-53 for n < 10^6)
TANH_ABS = 1e-15    # absolute widening of a float64 tanh (within a few ulp of a value <= 1)


@dataclass
class Form:
    c: np.ndarray   # [B, n]
    G: np.ndarray   # [B, n, N]
    r: np.ndarray   # [B, n] >= 0

    def radius(self) -> np.ndarray:
        return (np.abs(self.G).sum(2) + self.r) * (1 + 1e-12) + 1e-300

    def range(self) -> tuple[np.ndarray, np.ndarray]:
        rad = self.radius() + 1e-15 * np.abs(self.c)
        return self.c - rad, self.c + rad

    def mag(self) -> np.ndarray:
        """max |value| (widened)."""
        return (np.abs(self.c) + self.radius()) * (1 + 1e-12)

    def linear(self, M: np.ndarray, c0: np.ndarray | None = None) -> Form:
        """M value + c0, M [out, in] (one matrix for every box)."""
        aM = np.abs(M)
        c = self.c @ M.T + (0.0 if c0 is None else c0)
        G = M @ self.G
        mag = (np.abs(self.c) + np.abs(self.G).sum(2) + self.r) @ aM.T + (0.0 if c0 is None else np.abs(c0))
        return Form(c, G, self.r @ aM.T + MARGIN_REL * (1.0 + mag))

    def scale(self, s: np.ndarray, add: np.ndarray | float = 0.0) -> Form:
        """s * value + add, elementwise s [B, n]."""
        c = s * self.c + add
        mag = np.abs(s) * (np.abs(self.c) + np.abs(self.G).sum(2) + self.r) + np.abs(add)
        return Form(c, s[:, :, None] * self.G, np.abs(s) * self.r + MARGIN_REL * mag)

    def __add__(self, o: Form) -> Form:
        G = _pad(self.G, o.G.shape[2]) + _pad(o.G, self.G.shape[2])
        mag = np.abs(self.c) + np.abs(o.c) + self.radius() + o.radius()
        return Form(self.c + o.c, G, self.r + o.r + MARGIN_REL * mag)

    def width(self, N: int) -> Form:
        return Form(self.c, _pad(self.G, N), self.r)


def _pad(G: np.ndarray, N: int) -> np.ndarray:
    if G.shape[2] >= N:
        return G
    return np.concatenate([G, np.zeros(G.shape[:2] + (N - G.shape[2],))], axis=2)


def fresh(f: Form, rad: np.ndarray) -> Form:
    """f + a fresh symbol per value with radius rad [B, n] (>= 0)."""
    B, n = rad.shape
    new = np.zeros((B, n, n))
    new[:, np.arange(n), np.arange(n)] = rad
    return Form(f.c, np.concatenate([f.G, new], axis=2), f.r)


def box_form(lo: np.ndarray, hi: np.ndarray) -> Form:
    """The box [lo, hi] [B, n] itself over its n input symbols (x = c + half-width eps, centre exact
    up to rounding: the rounding of the centre and of the half-width goes to r)."""
    c = (lo + hi) / 2
    h = (hi - lo) / 2
    B, n = lo.shape
    G = np.zeros((B, n, n))
    G[:, np.arange(n), np.arange(n)] = h
    r = 4e-16 * (np.abs(lo) + np.abs(hi))  # |c - true centre| + |h - true half-width| <= 2 ulp of |lo| + |hi|
    return Form(c, G, r)


def tanh_chord(y: Form, l: np.ndarray, u: np.ndarray) -> Form:
    """tanh of a form whose value lies in [l, u]: lam y + mu + fresh(beta), lam the chord's slope, mu and
    beta the centre and radius of tanh(t) - lam t over [l, u] (its extremes at the ends and at the
    tangent points tanh'(t) = lam)."""
    narrow = (u - l) <= 1e-9 * (1.0 + np.abs(l) + np.abs(u))
    mid = (l + u) / 2
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = np.where(narrow, 1.0 - np.tanh(mid) ** 2, (np.tanh(u) - np.tanh(l)) / np.where(narrow, 1.0, u - l))
    lam = np.clip(lam, 0.0, 1.0)
    lam = np.where(lam < 1e-10, 0.0, lam)  # below that, the tangent point's atanh is not representable

    def d(t):
        return np.tanh(t) - lam * t

    cand = [d(l), d(u)]
    with np.errstate(divide="ignore", invalid="ignore"):
        ts = np.arctanh(np.sqrt(1.0 - lam))
    for t in (ts, -ts):
        inside = (lam > 0) & np.isfinite(t) & (t > l) & (t < u)
        cand.append(np.where(inside, d(np.where(inside, t, l)), cand[0]))
    dmin, dmax = np.minimum.reduce(cand), np.maximum.reduce(cand)
    tol = TANH_ABS * (1.0 + lam * np.maximum(np.abs(l), np.abs(u)))
    dmin, dmax = dmin - tol, dmax + tol
    out = y.scale(lam, (dmin + dmax) / 2)
    return fresh(out, (dmax - dmin) / 2 * (1 + 1e-12))


def spectral_norm(A: np.ndarray) -> np.ndarray:
    """Upper bound on the largest singular value of each A[b] ([B, m, n] -> [B]): the top eigenvalue of the
    smaller Gram matrix, widened for the rounding of the Gram product (<= n eps ||A||_F^2) and of eigvalsh
    (<= p(n) eps ||A||_2^2), both far below MARGIN_REL."""
    if A.shape[1] == 0 or A.shape[2] == 0:
        return np.zeros(A.shape[0])
    if A.shape[1] > A.shape[2]:
        A = A.transpose(0, 2, 1)
    lam = np.linalg.eigvalsh(A @ A.transpose(0, 2, 1))[:, -1]
    return np.sqrt(np.maximum(lam, 0.0) * (1 + MARGIN_REL) + MARGIN_REL * (A * A).sum((1, 2)))


@dataclass
class Balls:
    """sum_k L_k u_k over unit l2 balls ||u_k||_2 <= 1 of their own (L_k [B, n, K_k]): an error term known
    only by a Euclidean norm bound, mapped exactly by the later layers. Its value's component j is at most
    sum_k ||L_k[j]||_2; a diagonal factor diag(t) with |t| <= s maps it into the ball of radius
    sum_k ||diag(s) L_k||_2 (spectral norms), whatever t is: an uncertain slope does not break the signed
    sums of the later weights, as it does for box symbols."""

    L: list[np.ndarray] = field(default_factory=list)

    def mag(self, B: int, n: int) -> np.ndarray:
        out = np.zeros((B, n))
        for L in self.L:
            out += np.sqrt((L * L).sum(2))
        return out * (1 + 1e-12)

    def linear(self, M: np.ndarray) -> tuple[Balls, np.ndarray | float]:
        """M value (M [out, in]) and the float64 slack of the product per component (for the error's r)."""
        if not self.L:
            return self, 0.0
        rows = self.mag(self.L[0].shape[0], M.shape[1])
        return Balls([M @ L for L in self.L]), MARGIN_REL * (rows @ np.abs(M).T)

    def scale(self, s: np.ndarray) -> tuple[Balls, np.ndarray | float]:
        """diag(s) value (s [B, n]) and the float64 slack per component."""
        if not self.L:
            return self, 0.0
        rows = self.mag(*s.shape)
        return Balls([s[:, :, None] * L for L in self.L]), MARGIN_REL * np.abs(s) * rows

    def closure(self, s: np.ndarray) -> np.ndarray:
        """[B]: a bound on ||diag(t) value||_2 over |t| <= s [B, n]."""
        out = np.zeros(s.shape[0])
        for L in self.L:
            out += spectral_norm(s[:, :, None] * L)
        return out

    def add(self, L: np.ndarray) -> Balls:
        return Balls(self.L + [L])


@dataclass
class Pair:
    """The real value a and the integer's error e over shared symbols (plus, optionally, error terms known
    by their Euclidean norm only: balls)."""

    a: Form
    e: Form
    balls: Balls = field(default_factory=Balls)

    @property
    def n_sym(self) -> int:
        return max(self.a.G.shape[2], self.e.G.shape[2])

    def aligned(self) -> Pair:
        N = self.n_sym
        return Pair(self.a.width(N), self.e.width(N), self.balls)

    def with_fresh_error(self, rad: np.ndarray) -> Pair:
        p = self.aligned()
        e = fresh(p.e, rad)
        return Pair(p.a.width(e.G.shape[2]), e, self.balls)

    def with_fresh_real(self, a: Form) -> Pair:
        N = max(a.G.shape[2], self.e.G.shape[2])
        return Pair(a.width(N), self.e.width(N), self.balls)

    def err_mag(self) -> np.ndarray:
        """max |e| per value: the affine part's and the balls'."""
        B, n = self.e.c.shape
        return self.e.mag() + self.balls.mag(B, n)

    def int_range(self) -> tuple[np.ndarray, np.ndarray]:
        """The integer value's range a + e (correlated; the balls by their magnitude)."""
        lo, hi = (self.a + self.e).range()
        b = self.balls.mag(*lo.shape)
        return lo - b, hi + b
