"""A sound bound on |int16 controller - the ONNX network in real arithmetic| over a box, from the integers.

The integer controller is given as data (`IntModel`: the input codes' formats, the normalisation's
multipliers, offsets and shifts, every layer's int16 weights, int32 biases and requantisation shifts,
the tanh table, the output clamps): this module evaluates it itself (`run`, checked bit for bit against
the generated C by the caller) and bounds its error against the network read from ONNX (`netread`), whose
layer bounds come from the certifier's bound engine (bounds.chain_bounds: IBP + CROWN) on every sub-box of
a branch-and-bound partition. It is the only int16 error bound: `rpod codegen --precision int16` picks its
hidden format by it and states it (box_bound, the envelope as one box) in its manifest.

Error model, per sub-box and comparison case: affine forms (certify/zonotope) of the real values a_k of
the chain and of the integer's errors e_k = a^_k - a_k, over shared noise symbols (the box's inputs, then a
fresh symbol per value for each rounding and linearisation remainder; and, for the error, Euclidean balls:
terms known by an l2 norm only, mapped exactly by the later layers), so that signs cancel as they do:

* input stage: (s A^ - d) x + (C^ - c0), affine in the inputs, + fresh(|A^| 2^-(fx+1) + half a code: the
  input conversion and the requantisation), and the clamp codes against the network's clip where reachable;
* dense layer: the weights as the integers really scale them, w^ = w_q 2^(f_in - shift - f_out), so a
  wrong shift is a wrong weight; e -> (W^ - W) a + W^ e + (b^ - b) + fresh(half an output code: the shift
  floors; the bias carries the rounding constant or not, the centre b^ says which);
* tanh: the real value by a chord linearisation over its interval (+ fresh remainder); the error by the
  mean value theorem, s e with s in tanh' over the hull of the real and integer pre-activations:
  s_mid e + a ball of radius max ||diag(s - s_mid) e||_2 (spectral norms: column-weighted for the affine
  part, plain for the balls), + fresh(the integer tanh's largest error over the Q16 codes the integer
  pre-activation can take on the sub-box, from an exhaustive table of every code's error per 2^-6 segment);
* output: max |e| of the output's form and balls, and the clamp codes against the network's (scaled)
  clip where reachable.

Every form is computed in float64 and widened outward. The bound holds wherever the integer hemisphere
test agrees with the network's (|w . x| > flip_margin); the interval layer bounds of the bound engine
(bounds.chain_bounds: IBP + CROWN, per sub-box) intersect each form's own range.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rpod.certify import zonotope as Z
from rpod.certify.bounds import Chain
from rpod.certify.chain_parts import affine_parts, elem_attrs
from rpod.certify.jacobian import deriv_range
from rpod.certify.netread import CertifyError

Z_FRAC = 16          # the integer tanh's input format (Q16), fixed by its kernel
MARGIN_REL = 1e-9    # outward widening of every float64-computed bound (relative to its magnitude)


@dataclass
class IntLayer:
    wq: np.ndarray        # int64 [n_in_pad, n_out_pad]
    bq: np.ndarray        # int64 [n_out_pad]: the accumulator's start (bias, with any rounding constant)
    shift: np.ndarray     # arithmetic right shift of the accumulator per output
    act: str              # "tanh" (to Q16, then the integer tanh) | "linear" (to Q(out_frac))
    f_in: int             # the input codes' format Q(f_in)
    out_frac: np.ndarray  # linear: the output codes' format per output; tanh: Z_FRAC
    # a layer computed per element (any other than a tanh hidden layer without a clip and a linear output
    # layer): its activation's codes clamped to [lo_code, hi_code]; "sigmoid" is 2^fh + the tanh code of the
    # halved pre-activation in Q(fh + 1); "leaky_relu" takes v < 0 to round_half_up(v leaky_a / 2^leaky_s)
    lo_code: np.ndarray | None = None
    hi_code: np.ndarray | None = None
    leaky_a: int = 0
    leaky_s: int = 1


@dataclass
class IntModel:
    fx: np.ndarray          # raw input i as Q(fx_i) int codes, round half away, saturated at +-x_sat
    x_sat: int
    flip_w: np.ndarray | None   # hemisphere test: flip when sum flip_w_i X_i < 0 (X: the input codes)
    flip_neg: np.ndarray | None  # components negated by the flip
    A: np.ndarray           # z code = clamp(round_half_up((X A + C) / 2^S), lo_code, hi_code), Q(fz)
    C: np.ndarray
    S: np.ndarray
    fz: int
    lo_code: np.ndarray
    hi_code: np.ndarray
    layers: list[IntLayer]
    out_lo_code: np.ndarray
    out_hi_code: np.ndarray
    tanh_table: np.ndarray  # tanh(k 2^-seg) in Q(tanh_frac), k = 0 .. n_seg (the last one: saturation)
    tanh_seg_bits: int      # Q16 codes per segment: 2^tanh_seg_bits
    tanh_frac: int
    fh: int                 # the integer tanh's output format Q(fh)
    # output affine map Y = round_half_up((y out_A + out_C) / 2^out_S) in Q(out_frac) (None: none)
    out_A: np.ndarray | None = None
    out_C: np.ndarray | None = None
    out_S: np.ndarray | None = None
    out_frac: np.ndarray | None = None
    _seg_err: np.ndarray | None = field(default=None, repr=False)
    _range: np.ndarray | None = field(default=None, repr=False)

    @classmethod
    def from_data(cls, d: dict[str, Any]) -> IntModel:
        arr = lambda v: np.asarray(v, dtype=np.int64)  # noqa: E731
        opt = lambda L, k: None if L.get(k) is None else arr(L[k])  # noqa: E731
        layers = [IntLayer(arr(L["wq"]), arr(L["bq"]), arr(L["shift"]), str(L["act"]), int(L["f_in"]),
                           arr(L["out_frac"]), opt(L, "lo_code"), opt(L, "hi_code"), int(L.get("leaky_a", 0)),
                           int(L.get("leaky_s", 1))) for L in d["layers"]]
        return cls(arr(d["fx"]), int(d["x_sat"]), None if d.get("flip_w") is None else arr(d["flip_w"]),
                   None if d.get("flip_neg") is None else np.asarray(d["flip_neg"], dtype=bool),
                   arr(d["A"]), arr(d["C"]), arr(d["S"]), int(d["fz"]), arr(d["lo_code"]), arr(d["hi_code"]),
                   layers, arr(d["out_lo_code"]), arr(d["out_hi_code"]), arr(d["tanh_table"]),
                   int(d["tanh_seg_bits"]), int(d["tanh_frac"]), int(d["fh"]), opt(d, "out_A"), opt(d, "out_C"),
                   opt(d, "out_S"), opt(d, "out_frac"))

    @property
    def tanh_sat(self) -> int:
        return (len(self.tanh_table) - 1) << self.tanh_seg_bits

    def tanh_codes(self, z: np.ndarray) -> np.ndarray:
        """The integer tanh: Q16 codes -> Q(fh) codes (linear interpolation of the table, rounded half up)."""
        z = np.asarray(z, dtype=np.int64)
        az = np.abs(z)
        sat = az >= self.tanh_sat
        k = np.where(sat, 0, az >> self.tanh_seg_bits)
        f = az & ((1 << self.tanh_seg_bits) - 1)
        t0, t1 = self.tanh_table[k], self.tanh_table[np.minimum(k + 1, len(self.tanh_table) - 1)]
        s = self.tanh_seg_bits + self.tanh_frac - self.fh
        y = np.where(sat, 1 << self.fh, ((t0 << self.tanh_seg_bits) + (t1 - t0) * f + (1 << (s - 1))) >> s)
        y = np.minimum(y, 32767)
        return np.where(z < 0, -y, y)

    def segment_errors(self) -> np.ndarray:
        """max |tanh_codes(z) 2^-fh - tanh(z 2^-16)| per segment of |z| (exhaustive), the last entry for
        |z| >= the saturation code (the constant top code against tanh's range there)."""
        if self._seg_err is None:
            z = np.arange(self.tanh_sat, dtype=np.int64)
            e = np.abs(self.tanh_codes(z) / 2.0 ** self.fh - np.tanh(z / 2.0 ** Z_FRAC))
            per = e.reshape(-1, 1 << self.tanh_seg_bits).max(1)
            top = float(self.tanh_codes(np.array([self.tanh_sat]))[0]) / 2.0 ** self.fh
            sat_err = max(abs(top - 1.0), abs(top - np.tanh(self.tanh_sat / 2.0 ** Z_FRAC)))
            self._seg_err = np.append(per, sat_err) * (1 + 1e-12) + 1e-16  # np.tanh: within an ulp
        return self._seg_err


def run(m: IntModel, x: np.ndarray) -> np.ndarray:
    """The integer controller on finite binary32 inputs (n, n_in) -> float64 outputs (n, n_out)."""
    x = np.asarray(x, dtype=np.float32).astype(np.float64)
    v = x * 2.0 ** m.fx.astype(np.float64)  # exact: a binary32 times a power of two
    X = (np.sign(v) * np.floor(np.abs(v) + 0.5))
    X = np.clip(X, -m.x_sat, m.x_sat).astype(np.int64)
    if m.flip_w is not None:
        flip = (X @ m.flip_w) < 0
        X = np.where(flip[:, None] & _flip_components(m)[None, :], -X, X)
    t = X * m.A + m.C
    h = np.clip((t >> m.S) + ((t >> (m.S - 1)) & 1), m.lo_code, m.hi_code)
    for L in m.layers:
        hp = np.zeros((len(h), L.wq.shape[0]), dtype=np.int64)
        hp[:, :h.shape[1]] = h[:, :L.wq.shape[0]]
        acc = hp @ L.wq + L.bq
        if L.lo_code is not None:
            h = act_codes(m, L, acc)
        else:
            h = m.tanh_codes(acc >> L.shift) if L.act == "tanh" else acc >> L.shift
    n_out = len(m.out_lo_code)
    h = h[:, :n_out]
    if m.out_A is not None and m.out_C is not None and m.out_S is not None:
        t = h * m.out_A + m.out_C
        h = (t >> m.out_S) + ((t >> (m.out_S - 1)) & 1)
    y = np.clip(h, m.out_lo_code, m.out_hi_code)
    return y * 2.0 ** (-final_frac(m))


def final_frac(m: IntModel) -> np.ndarray:
    """The output codes' formats (the output affine map's, else the last layer's)."""
    n_out = len(m.out_lo_code)
    return (m.out_frac if m.out_frac is not None else m.layers[-1].out_frac[:n_out]).astype(np.float64)


def act_codes(m: IntModel, L: IntLayer, acc: np.ndarray) -> np.ndarray:
    """A per-element layer's activation on its accumulators, clamped to its codes (see IntLayer)."""
    z = acc >> L.shift
    if L.act == "tanh":
        y = m.tanh_codes(z)
    elif L.act == "sigmoid":
        y = (1 << m.fh) + m.tanh_codes(z)
    elif L.act == "leaky_relu":
        y = np.where(z < 0, (z * L.leaky_a + (1 << (L.leaky_s - 1))) >> L.leaky_s, z)
    elif L.act in ("relu", "linear"):
        y = z
    else:
        raise CertifyError(f"int16 certification: unknown integer activation {L.act!r}")
    assert L.lo_code is not None and L.hi_code is not None
    return np.clip(y, L.lo_code, L.hi_code)


def _flip_components(m: IntModel) -> np.ndarray:
    """The components the hemisphere flip negates (a model with flip weights names them)."""
    if m.flip_neg is None:
        raise CertifyError("int16 certification: the integer model has flip weights but no flipped components")
    return m.flip_neg


def check_accumulators(m: IntModel) -> list[int]:
    """The largest |accumulator| of each layer over ALL input codes (exact integers); CertifyError beyond
    int32 (the C's accumulators are int32)."""
    worst = []
    xmax = np.maximum(np.abs(m.lo_code), np.abs(m.hi_code)).astype(object)
    for k, L in enumerate(m.layers):
        xm = np.zeros(L.wq.shape[0], dtype=object)
        xm[:len(xmax)] = xmax[:L.wq.shape[0]]
        acc = [abs(int(L.bq[j])) + int(np.abs(L.wq[:, j]).astype(object) @ xm) for j in range(L.wq.shape[1])]
        if max(acc) > 2**31 - 1:
            raise CertifyError(f"int16 layer {k + 1}: an accumulator can reach {max(acc)}, beyond int32")
        worst.append(max(acc))
        top = int(np.max(np.abs(m.tanh_codes(np.array([-2**40, 2**40])))))
        xmax = np.full(L.wq.shape[1], top if L.act == "tanh" else 0, dtype=object)
        if L.lo_code is not None and L.hi_code is not None:
            xmax = np.maximum(np.abs(L.lo_code), np.abs(L.hi_code)).astype(object)
    return worst


# ------------------------------------------------------------------------------------------ the structure
@dataclass
class Plan:
    """The real network's chain matched to the integer layers (real units throughout)."""

    front: int | None           # chain index of the input normalisation (diagonal affine; None: identity)
    clip: int | None            # chain index of its clip, if any
    dense: list[int]            # chain index of each integer layer's affine
    tanh: list[int | None]      # chain index of the tanh after it (None: the linear output layer)
    out_clip: tuple[np.ndarray, np.ndarray]  # the output clip in output units (+-inf: none)
    out_scale: np.ndarray       # the positive output scale folded into the last layer (ones: none)


def plan(chain: Chain, m: IntModel) -> Plan:
    """Match [diag affine?, clip?, (affine, tanh)*, affine, clip?, positive diag affine?] to the integers
    (without the first, an identity normalisation: the integers' input stage then codes x itself)."""
    L = chain.layers
    if m.out_A is not None or any(IL.lo_code is not None for IL in m.layers):
        raise CertifyError("int16 certification: per-element layers or an output affine map (general rules)")
    if L[0].kind == "affine" and _is_diag(affine_parts(L[0])[0]):
        try:
            return _match(chain, m, 0)
        except CertifyError:
            pass  # a diagonal first dense layer: try it as one
    return _match(chain, m, None)


def _match(chain: Chain, m: IntModel, front: int | None) -> Plan:
    L = chain.layers
    kinds = [(x.kind, (x.attrs or {}).get("fn")) for x in L]
    k = 0 if front is None else 1
    clip = None
    if front is not None and k < len(L) and kinds[k] in (("elem", "clip"), ("elem", "clipv")):
        clip, k = k, k + 1
    dense: list[int] = []
    tanh: list[int | None] = []
    while k < len(L) and kinds[k][0] == "affine" and len(dense) < len(m.layers):
        dense.append(k)
        act = m.layers[len(dense) - 1].act
        if act == "tanh":
            if k + 1 >= len(L) or kinds[k + 1] != ("elem", "tanh"):
                raise CertifyError(f"int16 certification: integer layer {len(dense)} is tanh, the network's is not")
            tanh.append(k + 1)
            k += 2
        else:
            tanh.append(None)
            k += 1
    n_out = affine_parts(L[dense[-1]])[0].shape[0] if dense else 0
    lo, hi, scale = np.full(n_out, -np.inf), np.full(n_out, np.inf), np.ones(n_out)
    if k < len(L) and kinds[k] in (("elem", "clip"), ("elem", "clipv")):
        lo = np.broadcast_to(np.asarray(elem_attrs(L[k])["lo"], dtype=np.float64), (n_out,)).copy()
        hi = np.broadcast_to(np.asarray(elem_attrs(L[k])["hi"], dtype=np.float64), (n_out,)).copy()
        k += 1
    if k < len(L) and kinds[k][0] == "affine" and _is_diag(affine_parts(L[k])[0]) \
            and np.all(np.diag(affine_parts(L[k])[0]) > 0) and not np.any(affine_parts(L[k])[1]):
        scale = np.diag(affine_parts(L[k])[0]).copy()
        k += 1
    if k != len(L) or len(dense) != len(m.layers) or tanh[-1] is not None:
        raise CertifyError("int16 certification: the network's layers do not match the integer controller's "
                           f"({len(dense)} dense layers matched of {len(m.layers)})")
    return Plan(front, clip, dense, tanh, (lo * scale, hi * scale), scale)


def _is_diag(M: np.ndarray) -> bool:
    return M.shape[0] == M.shape[1] and not np.any(M - np.diag(np.diag(M)))


# ------------------------------------------------------------------------------------------ local rules
def _clamp_err(e: np.ndarray, lo: np.ndarray, hi: np.ndarray, real: tuple[np.ndarray, np.ndarray],
               codes: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """|clamp(u^, codes) - clip(u, real)| <= max(|u^ - u|, |code bound - real bound|) where a bound is
    reachable by [lo - e, hi + e]; unbounded where only one of the two clips is."""
    out = e.copy()
    for r, c, reach in ((real[0], codes[0], lo - e <= np.maximum(real[0], codes[0])),
                        (real[1], codes[1], hi + e >= np.minimum(real[1], codes[1]))):
        gap = np.where(np.isfinite(r), np.abs(r - c), np.inf)
        out = np.where(reach, np.maximum(out, gap), out)
    return out


def _tanh_site(m: IntModel, pl: np.ndarray, ph: np.ndarray) -> np.ndarray:
    """The integer tanh's largest error over the Q16 codes of [pl, ph] (the integer pre-activation)."""
    seg = m.segment_errors()
    n = len(seg) - 1
    zl = np.floor(pl * 2.0 ** Z_FRAC)
    zh = np.ceil(ph * 2.0 ** Z_FRAC)
    a_lo = np.where((zl <= 0) & (zh >= 0), 0.0, np.minimum(np.abs(zl), np.abs(zh)))
    a_hi = np.maximum(np.abs(zl), np.abs(zh))
    s_lo = np.minimum(a_lo // (1 << m.tanh_seg_bits), n).astype(np.int64)
    s_hi = np.minimum(a_hi // (1 << m.tanh_seg_bits), n).astype(np.int64)
    table = _range_max(m)
    return table[s_lo, s_hi]


def _range_max(m: IntModel) -> np.ndarray:
    """[i, j] -> max of the segment errors i .. j (i <= j)."""
    if m._range is None:
        seg = m.segment_errors()
        n = len(seg)
        t = np.zeros((n, n))
        for i in range(n):
            t[i, i:] = np.maximum.accumulate(seg[i:])
        m._range = t
    return m._range


# ------------------------------------------------------------------------------------------ affine forms
def _front_pair(chain: Chain, p: Plan, m: IntModel, lo: np.ndarray, hi: np.ndarray, bl) -> Z.Pair:
    """The first layer's input z: the real normalisation d x + c0 and the integer's error
    (s A^ - d) x + (C^ - c0) + fresh(the input code's and the requantisation's roundings), both affine in
    the box's inputs; the clip/clamp codes, where reachable, as a fresh interval of each."""
    if p.front is None:
        d, c0 = np.ones(len(m.fx)), np.zeros(len(m.fx))
    else:
        M0, c0 = affine_parts(chain.layers[p.front])
        d = np.diag(M0)
    fx = m.fx.astype(np.float64)
    a_int = m.A * 2.0 ** (fx - m.S - m.fz)
    c_int = m.C * 2.0 ** (-m.S.astype(np.float64) - m.fz)
    s = _flip_signs(m, d, a_int)
    xmax = np.maximum(np.abs(lo), np.abs(hi))
    if np.any(xmax * 2.0 ** fx + 0.5 >= m.x_sat):
        raise CertifyError("int16 certification: the box reaches beyond the input codes' range (saturation)")
    B = lo.shape[0]
    x = Z.box_form(lo, hi)
    a = x.scale(np.broadcast_to(d, (B, d.size)), c0)
    e = x.scale(np.broadcast_to(s * a_int - d, (B, d.size)), c_int - c0)
    rnd = (np.abs(a_int) * 2.0 ** (-fx - 1) + 2.0 ** (-m.fz - 1)) * (1 + MARGIN_REL)
    pair = Z.Pair(a, e).with_fresh_error(np.broadcast_to(rnd, (B, d.size)).copy())
    if p.clip is None or p.front is None:
        return pair
    at = elem_attrs(chain.layers[p.clip])
    real = (np.broadcast_to(at["lo"], d.shape).astype(np.float64),
            np.broadcast_to(at["hi"], d.shape).astype(np.float64))
    codes = (m.lo_code * 2.0 ** -m.fz, m.hi_code * 2.0 ** -m.fz)
    return _clamped(pair, bl[p.front], real, codes)


def _flip_signs(m: IntModel, d: np.ndarray, a_int: np.ndarray) -> np.ndarray:
    """This case's hemisphere flip on the integer side: the sign that matches the network's factor."""
    s = np.ones_like(d)
    if m.flip_neg is not None:
        agree = np.sign(d) * np.sign(a_int)
        flips = agree[m.flip_neg & (d != 0)]
        if flips.size and np.any(flips != flips[0]):
            raise CertifyError("int16 certification: the hemisphere flip negates other components than the network's")
        s = np.where(m.flip_neg, flips[0] if flips.size else 1.0, 1.0)
    return s


def _clamped(pair: Z.Pair, bounds, real, codes) -> Z.Pair:
    """clip(a, real) and clamp(a + e, codes): unchanged where neither can act on the box; elsewhere the
    real value becomes its clipped interval and the error the clamp rule's bound, each a fresh symbol."""
    pair = pair.aligned()
    al, ah = pair.a.range()
    ul, uh = np.maximum(al, bounds[0]), np.minimum(ah, bounds[1])
    E = pair.err_mag()
    act = (ul - E <= np.maximum(real[0], codes[0])) | (uh + E >= np.minimum(real[1], codes[1]))
    if not np.any(act):
        return pair
    err = _clamp_err(E, ul, uh, real, codes)
    cl, ch = np.clip(ul, real[0], real[1]), np.clip(uh, real[0], real[1])
    a, e = pair.a, pair.e
    keep = ~act[:, :, None]
    a = Z.Form(np.where(act, (cl + ch) / 2, a.c), a.G * keep, np.where(act, 0.0, a.r))
    e = Z.Form(np.where(act, 0.0, e.c), e.G * keep, np.where(act, 0.0, e.r))
    a = Z.fresh(a, np.where(act, (ch - cl) / 2 * (1 + 1e-12) + 2.3e-16 * np.maximum(np.abs(cl), np.abs(ch)), 0.0))
    balls = Z.Balls([Lb * keep for Lb in pair.balls.L])  # where the clamp acts, err replaces the balls too
    return Z.Pair(a, e.width(a.G.shape[2]), balls).with_fresh_error(np.where(act, err, 0.0))


def _dense_pair(M: np.ndarray, c: np.ndarray, L: IntLayer, pair: Z.Pair) -> Z.Pair:
    """One integer dense layer (before its activation): a -> M a + c, e -> (W^ - W) a + W^ e + (b^ - b)
    + fresh(half an output code: the shift's floor, centred by the bias); the error's balls -> W^ balls."""
    n_out, n_in = M.shape
    if L.wq.shape[0] < n_in or L.wq.shape[1] < n_out or np.any(L.wq[n_in:, :n_out]):
        raise CertifyError("int16 certification: a layer's integer weights do not fit the network's shape")
    fo = np.full(n_out, Z_FRAC, dtype=np.float64) if L.act == "tanh" else L.out_frac[:n_out].astype(np.float64)
    unit = 2.0 ** (-L.shift[:n_out].astype(np.float64) - fo)       # real value of one accumulator step
    w_int = L.wq[:n_in, :n_out] * 2.0 ** L.f_in * unit[None, :]    # exact: integers times powers of two
    b_int = L.bq[:n_out] * unit - 2.0 ** (-fo - 1)                  # the floor of the shift: centre ...
    half = 2.0 ** (-fo - 1)                                          # ... and radius
    pair = pair.aligned()
    a = pair.a.linear(M, c)
    e = pair.a.linear((w_int - M.T).T, b_int - c) + pair.e.linear(w_int.T)
    balls, slack = pair.balls.linear(w_int.T)
    e = Z.Form(e.c, e.G, e.r + slack)
    B = a.c.shape[0]
    return Z.Pair(a, e, balls).with_fresh_error(np.broadcast_to(half * (1 + MARGIN_REL), (B, n_out)).copy())


def _pre_activation_ranges(pair, bounds):
    """The real pre-activation's range (its form's, within the bound engine's layer bounds), the error's
    magnitude E and the integer pre-activation's range (its own, within the real one widened by E)."""
    al, ah = pair.a.range()
    l, u = np.maximum(al, bounds[0]), np.minimum(ah, bounds[1])
    l, u = np.minimum(l, u), np.maximum(l, u)
    E = pair.err_mag()
    il, ih = pair.int_range()
    return l, u, E, np.maximum(il, l - E), np.minimum(ih, u + E)


def _tanh_pair(m: IntModel, pair: Z.Pair, bounds) -> Z.Pair:
    """Both through tanh: the real one by its chord linearisation over its interval, the error by the mean
    value theorem over the hull of the real and integer pre-activations, s e = s_mid e + (s - s_mid) e,
    plus the integer tanh's own error over the codes the integer pre-activation can take (a fresh symbol
    per value). The spread (s - s_mid) e, |s - s_mid| <= s_rad per value, becomes one ball of radius
    _spread_norm(affine part) + sum ||diag(s_rad) L_k||_2 (the balls' spectral norms), so that the later
    layers' signed weight sums still cancel on it."""
    pair = pair.aligned()
    l, u, E, il, ih = _pre_activation_ranges(pair, bounds)
    dl, dh = deriv_range({"fn": "tanh"}, np.minimum(l, il), np.maximum(u, ih))
    s_mid, s_rad = (dl + dh) / 2, (dh - dl) / 2
    e = pair.e.scale(s_mid)
    balls, slack = pair.balls.scale(s_mid)
    R = (pair.balls.closure(s_rad) + _spread_norm(pair.e, s_rad)) * (1 + 1e-9)
    balls = balls.add(R[:, None, None] * np.eye(s_rad.shape[1])[None])
    rad = _tanh_site(m, il, ih) * (1 + 1e-12) + MARGIN_REL * E
    a = Z.tanh_chord(pair.a, l, u)
    e = Z.Form(e.c, e.G, e.r + slack)
    return Z.Pair(a, e.width(a.G.shape[2]), balls).with_fresh_error(rad)


SPREAD_POWERS = (0.5, 0.75)  # column weights d_k = ||A_k||^p tried in _spread_norm (the smallest bound is kept)


def _spread_norm(e: Z.Form, s: np.ndarray) -> np.ndarray:
    """[B]: a bound on ||diag(t) e||_2 over |t| <= s and every value of the affine form e = c + G eps + r:
    the smaller of the componentwise one (||s max|e| ||_2) and, for A = diag(s) G, the column-weighted
    ||A D^-1||_2 ||d||_2 (A eps = (A D^-1)(D eps) and ||D eps||_2 <= ||d||_2 for any d > 0: the signed sums
    of the generators are kept, and many small symbols do not count as much as few large ones) plus the
    centre's and remainder's ||s (|c| + r)||_2."""
    comp = np.sqrt(((s * e.mag()) ** 2).sum(1))
    A = s[:, :, None] * e.G
    col = np.sqrt((A * A).sum(1)) + 1e-300                                  # [B, N]
    rest = np.sqrt(((s * (np.abs(e.c) + e.r)) ** 2).sum(1))
    best = comp
    for p in SPREAD_POWERS:
        d = col ** p
        weighted = Z.spectral_norm(A / d[:, None, :]) * np.sqrt((d * d).sum(1)) * (1 + 1e-9) + rest
        best = np.minimum(best, weighted * (1 + 1e-12))
    return best


def case_bound(chain: Chain, m: IntModel, lo: np.ndarray, hi: np.ndarray, bl) -> np.ndarray:
    """Bound on |integer output - real output| [B, n_out] on boxes [lo, hi] [B, n_in] for one comparison
    case (its chain and the chain's layer bounds bl, as from bounds.chain_bounds), by affine forms of the
    real values and of the integer's errors over the box's inputs and fresh symbols (certify/zonotope)."""
    try:
        p = plan(chain, m)
    except CertifyError:  # not rpod's own shape: the general MLP rules (a refusal names what does not match)
        return general_case_bound(chain, m, lo, hi, bl)
    pair = _front_pair(chain, p, m, lo, hi, bl)
    for k, (di, ti) in enumerate(zip(p.dense, p.tanh)):
        L, Lc = m.layers[k], chain.layers[di]
        M, c = affine_parts(Lc)
        if ti is None:
            M, c = M * p.out_scale[:, None], c * p.out_scale
        pair = _dense_pair(M, c, L, pair)
        pl, ph = bl[di]
        if ti is None:
            al, ah = pair.a.range()
            pl, ph = np.maximum(pl * p.out_scale, al), np.minimum(ph * p.out_scale, ah)
            fo = L.out_frac.astype(np.float64)
            codes = (m.out_lo_code * 2.0 ** (-fo[:len(m.out_lo_code)]),
                     m.out_hi_code * 2.0 ** (-fo[:len(m.out_hi_code)]))
            err = _clamp_err(pair.err_mag(), np.minimum(pl, ph), np.maximum(pl, ph), p.out_clip, codes)
            return np.where(np.isnan(err), np.inf, err)  # an unbounded clamp gap (inf * 0) stays unbounded
        pair = _tanh_pair(m, pair, (pl, ph))
    raise CertifyError("int16 certification: the network does not end in a linear layer")  # pragma: no cover


def flip_margin(m: IntModel, w: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    """Bound on |sum flip_w X 2^-fr - w . x| over the box, fr the flip weights' format (the integer test
    and the network's agree wherever |w . x| exceeds it)."""
    if m.flip_w is None:
        return 0.0
    fx = m.fx.astype(np.float64)
    nz = w != 0
    fr = np.median(np.log2(np.abs(m.flip_w[nz]) / np.abs(w[nz])) + fx[nz])
    fr = float(np.round(fr))
    om = np.abs(m.flip_w - w * 2.0 ** (fr - fx))
    xmax = np.maximum(np.abs(lo), np.abs(hi))
    return float(np.sum(np.abs(w) * 2.0 ** (-fx - 1) + om * (xmax * 2.0 ** (fx - fr) + 2.0 ** (-fr - 1))) * (1 + 1e-9))


# ------------------------------------------------------------------------------------------ over a box
def _per_case(model: IntModel, net, chain, asg, lo, hi, bl, jac, ibps) -> dict[str, np.ndarray]:
    return {"int16_err": case_bound(chain, model, lo, hi, bl)}


def _analyse(net, model: IntModel, lo: np.ndarray, hi: np.ndarray):
    from functools import partial

    from rpod.certify import bnb

    parts = [bnb.analyse_leaves(net, lo[i:i + bnb.CHUNK], hi[i:i + bnb.CHUNK], "crown",
                                per_case=partial(_per_case, model)) for i in range(0, len(lo), bnb.CHUNK)]
    return bnb.concat_leaves(parts)


def box_bound(net, model: IntModel, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The certified |integer - N| per output over the box [lo, hi] (1-D) as one sub-box (what `rpod codegen
    --precision int16` states in its manifest)."""
    return _analyse(net, model, lo[None], hi[None]).extra["int16_err"][0]


def bound_over_box(net, model: IntModel, lo: np.ndarray, hi: np.ndarray, limits: np.ndarray,
                   max_leaves: int = 64, log=None) -> dict[str, Any]:
    """The certified |integer - N| per output over the box [lo, hi] (1-D), by splitting the sub-boxes of
    largest bound / limit (up to max_leaves, bnb.CHUNK per round; split axis: branch-and-bound's), and
    the bound on the single state at the worst sub-box's centre (what splitting tends to). A half keeps
    the smaller of its own bound and its parent's (both hold on it: the bound is not monotone in the box)."""
    from rpod.certify import bnb

    res = _analyse(net, model, lo[None], hi[None])
    whole = res.extra["int16_err"].max(0)
    while len(res.lo) + bnb.CHUNK <= max_leaves:
        ratio = (res.extra["int16_err"] / limits).max(1)
        order = np.lexsort((np.arange(len(ratio)), -ratio))
        pick = np.sort(order[:min(bnb.CHUNK // 2, len(ratio))])
        keep = np.setdiff1d(np.arange(len(ratio)), pick)
        halves = [bnb.split(res.lo[i], res.hi[i], res.score[i]) for i in pick]
        new_lo = np.array([h[k] for h in halves for k in (0, 2)])
        new_hi = np.array([h[k] for h in halves for k in (1, 3)])
        child = _analyse(net, model, new_lo, new_hi)
        child.extra["int16_err"] = np.minimum(child.extra["int16_err"], np.repeat(res.extra["int16_err"][pick], 2, 0))
        res = bnb.concat_leaves([bnb.take_leaves(res, keep), child])
        if log:
            log(f"int16 bound: {len(res.lo)} sub-boxes, max bound / limit {float(ratio.max()):.4g}")
    err = res.extra["int16_err"]
    worst = int(np.argmax((err / limits).max(1)))
    centre = (res.lo[worst] + res.hi[worst]) / 2
    point = box_bound(net, model, centre, centre)
    return {"bound": err.max(0), "whole_box": whole, "sub_boxes": int(len(res.lo)), "at_a_point": point,
            "point": centre}


# ------------------------------------------------------------------------------------------ general MLPs
# Any other shape the int16 backend accepts (rpod's own is `plan` above): the input normalisation merged
# by the bound engine into the first affine layer (or kept, before a clip), then per integer layer an
# affine, its activation (tanh, sigmoid, relu, leaky_relu or none on the output layer) and any clips, then
# the output affine map (a diagonal affine of the chain) and clips. A linear hidden layer (merged with the
# next by the bound engine) is refused.
@dataclass
class GeneralStep:
    dense: int                       # chain index of the affine
    act: int | None                  # chain index of the activation
    clip: int | None                 # chain index of the last clip after it (their bounds intersected)
    clip_lo: np.ndarray
    clip_hi: np.ndarray


def _chain_clips(L, k: int, n: int) -> tuple[int, int | None, np.ndarray, np.ndarray]:
    """The clip layers from chain index k on: (next index, last clip's index, intersected bounds)."""
    lo, hi, last = np.full(n, -np.inf), np.full(n, np.inf), None
    while k < len(L) and L[k].kind == "elem" and (L[k].attrs or {}).get("fn") in ("clip", "clipv"):
        at = elem_attrs(L[k])
        lo = np.maximum(lo, np.broadcast_to(np.asarray(at["lo"], dtype=np.float64), (n,)))
        hi = np.minimum(hi, np.broadcast_to(np.asarray(at["hi"], dtype=np.float64), (n,)))
        last, k = k, k + 1
    return k, last, lo, hi


def general_plan(chain: Chain, m: IntModel) -> tuple[Plan | None, list[GeneralStep], int | None, GeneralStep]:
    """(front: the separate normalisation and its clip, or None where it is merged into the first affine;
    the integer layers' chain steps; the chain index of the output affine (None: none); the output clips)."""
    L = chain.layers
    if m.flip_w is not None:
        raise CertifyError("int16 certification: a hemisphere flip needs rpod's own network shape")
    k, front = 0, None
    if len(L) > 1 and L[0].kind == "affine" and _is_diag(affine_parts(L[0])[0]) \
            and (L[1].attrs or {}).get("fn") in ("clip", "clipv"):
        front = Plan(0, 1, [], [], (np.zeros(0), np.zeros(0)), np.zeros(0))
        k = 2
    steps = []
    for j, IL in enumerate(m.layers):
        if k >= len(L) or L[k].kind != "affine":
            raise CertifyError(f"int16 certification: the network has no affine layer for integer layer {j + 1}")
        if IL.act == "linear" and j < len(m.layers) - 1:
            raise CertifyError("int16 certification: a linear hidden layer (merged with the next by the bound "
                               "engine) is not supported")
        dense, n = k, affine_parts(L[k])[0].shape[0]
        k, act = k + 1, None
        if IL.act != "linear":
            if k >= len(L) or (L[k].attrs or {}).get("fn") != IL.act:
                raise CertifyError(f"int16 certification: integer layer {j + 1} is {IL.act}, the network's is not")
            act, k = k, k + 1
        k, clip, lo, hi = _chain_clips(L, k, n)
        steps.append(GeneralStep(dense, act, clip, lo, hi))
    out_affine = None
    n = len(m.out_lo_code)
    if k < len(L) and L[k].kind == "affine" and _is_diag(affine_parts(L[k])[0]):
        Md, cd = affine_parts(L[k])
        identity = bool(np.all(np.diag(Md) == 1.0) and not np.any(cd))  # an unscaling that composes to y
        out_affine, k = (None if identity and m.out_A is None else k), k + 1
    k, clip, lo, hi = _chain_clips(L, k, n)
    if k != len(L) or (out_affine is not None) != (m.out_A is not None):
        raise CertifyError("int16 certification: the network's layers do not match the integer controller's "
                           "(output scale and shift or clips)")
    return front, steps, out_affine, GeneralStep(-1, None, clip, lo, hi)


def _merged_front_pair(m: IntModel, lo: np.ndarray, hi: np.ndarray) -> Z.Pair:
    """The first affine's input taken as x itself, the integer's error as z^ - x: the integer normalisation
    (s A^ - 1) x + C^ + fresh(the input code's and the requantisation's roundings), affine in the inputs."""
    fx = m.fx.astype(np.float64)
    a_int = m.A * 2.0 ** (fx - m.S - m.fz)
    c_int = m.C * 2.0 ** (-m.S.astype(np.float64) - m.fz)
    if np.any(np.maximum(np.abs(lo), np.abs(hi)) * 2.0 ** fx + 0.5 >= m.x_sat):
        raise CertifyError("int16 certification: the box reaches beyond the input codes' range (saturation)")
    B, n = lo.shape
    x = Z.box_form(lo, hi)
    e = x.scale(np.broadcast_to(a_int - 1.0, (B, n)), np.broadcast_to(c_int, (B, n)))
    rnd = (np.abs(a_int) * 2.0 ** (-fx - 1) + 2.0 ** (-m.fz - 1)) * (1 + MARGIN_REL)
    pair = Z.Pair(x, e).with_fresh_error(np.broadcast_to(rnd, (B, n)).copy())
    zl, zh = pair.int_range()
    if np.any(zl * 2.0**m.fz <= m.lo_code) or np.any(zh * 2.0**m.fz >= m.hi_code):
        raise CertifyError("int16 certification: the first layer's input clamp can act on the box (no clip "
                           "in the network there)")
    return pair


def _piecewise_pair(pair: Z.Pair, bounds, alpha: float, L: IntLayer) -> Z.Pair:
    """relu (alpha 0) / leaky relu f of both: the real one by its chord over [l, u] (f(t) - lam t has its
    extremes at l, u and 0); the error by the mean value theorem, slope in [alpha, 1] over the hull of the
    real and integer pre-activations; plus, where the integer can be negative, leaky relu's own rounding of
    alpha' v (|alpha' - alpha| |v| + half a code; relu's clamp at 0 is exact on codes). The slope's spread
    as in _tanh_pair: s_mid e + one ball of the spread (of the affine part and of the balls)."""
    pair = pair.aligned()
    lo_, hi_, E, il, ih = _pre_activation_ranges(pair, bounds)
    f = lambda t: np.where(t < 0, alpha * t, t)  # noqa: E731
    width = hi_ - lo_
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = np.where(width > 0, (f(hi_) - f(lo_)) / np.where(width > 0, width, 1.0), np.where(lo_ >= 0, 1.0, alpha))
    cand = [f(lo_) - lam * lo_, f(hi_) - lam * hi_, np.where((lo_ < 0) & (hi_ > 0), 0.0, f(lo_) - lam * lo_)]
    dmin, dmax = np.minimum.reduce(cand), np.maximum.reduce(cand)
    tol = 1e-15 * (1.0 + np.maximum(np.abs(lo_), np.abs(hi_)))
    a = Z.fresh(pair.a.scale(lam, (dmin + dmax) / 2), ((dmax - dmin) / 2 + tol) * (1 + 1e-12))
    gl, gh = np.minimum(lo_, il), np.maximum(hi_, ih)
    s_lo = np.where(gh < 0, alpha, np.where(gl >= 0, 1.0, min(alpha, 1.0)))
    s_hi = np.where(gh < 0, alpha, np.where(gl >= 0, 1.0, max(alpha, 1.0)))
    s_mid, s_rad = (s_lo + s_hi) / 2, (s_hi - s_lo) / 2
    e = pair.e.scale(s_mid)
    balls, slack = pair.balls.scale(s_mid)
    R = (pair.balls.closure(s_rad) + _spread_norm(pair.e, s_rad)) * (1 + 1e-9)
    balls = balls.add(R[:, None, None] * np.eye(s_rad.shape[1])[None])
    e = Z.Form(e.c, e.G, e.r + slack)
    own = np.zeros_like(E)
    if L.act == "leaky_relu":
        fo = L.out_frac[:E.shape[1]].astype(np.float64)
        a_int = L.leaky_a / 2.0**L.leaky_s
        own = np.where(il < 0, abs(a_int - alpha) * np.maximum(0.0, -il) + 2.0 ** (-fo - 1), 0.0)
    rad = own * (1 + 1e-12) + MARGIN_REL * E
    return Z.Pair(a, e.width(a.G.shape[2]), balls).with_fresh_error(rad)


def _activation_pair(chain: Chain, m: IntModel, L: IntLayer, step: GeneralStep, pair: Z.Pair, bl) -> Z.Pair:
    """The integer layer's activation (after its dense pair) and its clamp, against the chain's."""
    if L.act in ("tanh", "sigmoid"):
        pb = bl[step.dense]
        if L.act == "sigmoid":  # the integers compute tanh(v / 2): the pair is of v / 2 (exact halving)
            pb = (pb[0] / 2, pb[1] / 2)
        pair = _tanh_pair(m, pair, pb)
        if L.act == "sigmoid":  # (1 + tanh) / 2: the codes 2^fh + t in Q(fh + 1) are exact
            half = np.full_like(pair.e.c, 0.5)
            balls, slack = pair.balls.scale(half)
            e = pair.e.scale(half)
            pair = Z.Pair(pair.a.scale(np.full_like(pair.a.c, 0.5), 0.5), Z.Form(e.c, e.G, e.r + slack), balls)
    elif L.act in ("relu", "leaky_relu"):
        assert step.act is not None
        alpha = float(elem_attrs(chain.layers[step.act]).get("alpha", 0.0)) if L.act == "leaky_relu" else 0.0
        pair = _piecewise_pair(pair, bl[step.dense], alpha, L)
    assert L.lo_code is not None and L.hi_code is not None
    n = step.clip_lo.shape[0]
    fo = L.out_frac[:n].astype(np.float64)
    codes = (L.lo_code[:n] * 2.0**-fo, L.hi_code[:n] * 2.0**-fo)
    real = (step.clip_lo, step.clip_hi)
    if L.act in ("relu", "sigmoid"):  # both >= 0 by construction: a clamp at 0 (and a clip below it) never acts
        off = (L.lo_code[:n] == 0) & (step.clip_lo <= 0)
        codes, real = (np.where(off, -np.inf, codes[0]), codes[1]), (np.where(off, -np.inf, real[0]), real[1])
    last = step.clip if step.clip is not None else (step.act if step.act is not None else step.dense)
    with np.errstate(invalid="ignore"):  # the gap of an absent bound pair (-inf - -inf) is never used
        return _clamped(pair, bl[last], real, codes)


def general_case_bound(chain: Chain, m: IntModel, lo: np.ndarray, hi: np.ndarray, bl) -> np.ndarray:
    """case_bound for the general shapes (general_plan): |integer output - real output| [B, n_out]."""
    front, steps, out_affine, out = general_plan(chain, m)
    pair = _front_pair(chain, front, m, lo, hi, bl) if front is not None else _merged_front_pair(m, lo, hi)
    for j, (L, st) in enumerate(zip(m.layers, steps)):
        M, c = affine_parts(chain.layers[st.dense])
        last = j == len(m.layers) - 1
        if L.lo_code is None and last:  # a linear output layer as rpod's own: its clips are the output's
            pair = _dense_pair(M, c, L, pair)
            out = GeneralStep(-1, None, None, np.maximum(out.clip_lo, st.clip_lo), np.minimum(out.clip_hi, st.clip_hi))
            break
        if L.act == "sigmoid":
            M, c = M / 2, c / 2
        Lq = IntLayer(L.wq, L.bq, L.shift, "tanh" if L.act == "sigmoid" else L.act, L.f_in, L.out_frac)
        pair = _dense_pair(M, c, Lq, pair)
        if L.lo_code is not None:
            pair = _activation_pair(chain, m, L, st, pair, bl)
        else:  # a tanh hidden layer without a clip
            pair = _tanh_pair(m, pair, bl[st.dense])
    fo = final_frac(m)
    if out_affine is not None:
        assert m.out_A is not None and m.out_C is not None and m.out_S is not None
        Md, cd = affine_parts(chain.layers[out_affine])
        d = np.diag(Md)
        fy = m.layers[-1].out_frac[:len(fo)].astype(np.float64)
        a_int = m.out_A * 2.0 ** (fy - m.out_S - fo)
        c_int = m.out_C * 2.0 ** (-m.out_S.astype(np.float64) - fo)
        pair = pair.aligned()
        B = pair.a.c.shape[0]
        a = pair.a.scale(np.broadcast_to(d, (B, d.size)), cd)
        e = pair.a.scale(np.broadcast_to(a_int - d, (B, d.size)), c_int - cd) + pair.e.scale(
            np.broadcast_to(a_int, (B, d.size)))
        balls, slack = pair.balls.scale(np.broadcast_to(a_int, (B, d.size)))
        half = np.broadcast_to(2.0 ** (-fo - 1) * (1 + MARGIN_REL), (B, d.size)).copy()
        pair = Z.Pair(a, Z.Form(e.c, e.G, e.r + slack), balls).with_fresh_error(half)
    al, ah = pair.a.range()
    st = steps[-1]
    pre = out_affine if out_affine is not None else (st.dense if st.act is None else st.act)
    if out_affine is not None or st.clip is None:  # the value before the output clips: the engine's bounds too
        al, ah = np.maximum(al, bl[pre][0]), np.minimum(ah, bl[pre][1])
    codes = (m.out_lo_code * 2.0**-fo, m.out_hi_code * 2.0**-fo)
    err = _clamp_err(pair.err_mag(), np.minimum(al, ah), np.maximum(al, ah), (out.clip_lo, out.clip_hi), codes)
    return np.where(np.isnan(err), np.inf, err)
