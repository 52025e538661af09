"""Sound bounds of a feed-forward network over an input box: interval propagation (IBP), CROWN-style
linear relaxation, and branch-and-bound over input splits.

The network is a `netread.Net`.  Its comparisons (the quaternion hemisphere flip: `q . q_ref < 0`) make
the input map piecewise; on a box, a comparison whose operand interval lies (with a floating-point
slack) on one side is decided, otherwise both outcomes are analysed as separate *cases* and the bounds
are the hull of the cases.  Each case is a straight chain of affine maps and elementwise functions
(`Chain`), on which:

* IBP propagates centre/radius through affine maps and exact ranges through the monotone or
  piecewise-linear elementwise functions;
* CROWN back-substitutes every pre-activation and output to the input box through linear relaxations
  of the elementwise functions (chord slope, offsets at the exact extremes of f(x) - s x on [l, u],
  i.e. the tightest lines of that slope), intersecting with IBP layer by layer;
* branch-and-bound (`branch_and_bound`) splits the boxes whose bounds on the objectives (the last dense
  layer's outputs, i.e. the pre-saturation actions) are furthest from the values attained at the box
  centres, along the input with the largest width x |linear coefficient|, until a budget.

All arithmetic is float64; every bound is widened by `MARGIN_REL` x (1 + magnitude of the terms), which
dominates the float64 rounding of the bound computation itself (a few hundred operations of relative
error 2^-53 each), so the bounds are sound for the real-valued network.  The evaluation of a box
depends only on the box: results do not depend on how boxes are grouped or distributed (see
`evaluate_leaves`; chunks are fixed by leaf index).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from rpod.sil.jacobian import abs_max, chain_jacobian
from rpod.sil.netread import BOOL, CertifyError, Net, apply_act

MARGIN_REL = 1e-9
MAX_CASES = 64
CHUNK = 32  # leaves per work unit (fixed: determinism does not depend on the worker count)


# ------------------------------------------------------------------------------------------ chain
@dataclass
class Layer:
    kind: str                 # "affine" | "elem"
    vid: int                  # IR value this layer's output is (the last op merged into it)
    M: np.ndarray | None = None   # affine: [out, in]
    c: np.ndarray | None = None   # affine: [out]
    attrs: dict | None = None     # elem: activation attrs


@dataclass
class Chain:
    layers: list[Layer]
    n_in: int


def _slack(a_lo, a_hi, b_lo, b_hi, scale):
    return 1e-5 * (1.0 + np.maximum(np.abs(a_lo), np.abs(a_hi)) + np.maximum(np.abs(b_lo), np.abs(b_hi)) + scale)


def ibp_all(net: Net, lo: np.ndarray, hi: np.ndarray) -> tuple[dict, dict, dict]:
    """Interval of every float IR value and decision of every bool value on box [lo, hi] (1-D).

    Returns (intervals vid -> (lo, hi), decisions vid -> int8 array (1 true, 0 false, -1 undecided),
    magnitude vid -> sum of |terms| of the producing dense op, used for the comparison slack)."""
    iv: dict[int, tuple[np.ndarray, np.ndarray]] = {0: (lo, hi)}
    dec: dict[int, np.ndarray] = {}
    mag: dict[int, np.ndarray] = {0: np.maximum(np.abs(lo), np.abs(hi))}

    def get(a, n):
        if a[0] == "const":
            v = np.broadcast_to(a[1], (n,)).astype(np.float64) if a[1].dtype != np.bool_ else None
            return (v, v) if v is not None else None
        l, h = iv[a[1]]
        return np.broadcast_to(l, (n,)), np.broadcast_to(h, (n,))

    def getb(a, n):
        if a[0] == "const":
            return np.broadcast_to(a[1].astype(np.int8), (n,))
        return np.broadcast_to(dec[a[1]], (n,))

    for op in net.ops:
        n = net.lengths[op.out]
        k = op.kind
        if net.kinds[op.out] == BOOL:
            if k == "compare":
                (al, ah), (bl, bh) = get(op.args[0], n), get(op.args[1], n)
                s = _slack(al, ah, bl, bh, sum(np.broadcast_to(mag.get(a[1], 0.0), (n,)) for a in op.args if a[0] == "ref"))
                fn = op.attrs["fn"]
                if fn in ("lt", "le"):
                    true, false = ah + s < bl, al - s > bh
                else:
                    true, false = al - s > bh, ah + s < bl
                dec[op.out] = np.where(true, 1, np.where(false, 0, -1)).astype(np.int8)
            elif k == "not":
                d = getb(op.args[0], n)
                dec[op.out] = np.where(d < 0, -1, 1 - d).astype(np.int8)
            elif k == "cast_bool":
                l, h = get(op.args[0], n)
                dec[op.out] = np.where((l > 0) | (h < 0), 1, np.where((l == 0) & (h == 0), 0, -1)).astype(np.int8)
            continue
        if k == "dense":
            l, h = get(op.args[0], op.weight.shape[0])
            c, r = (l + h) / 2, (h - l) / 2
            W = op.weight
            mid = c @ W + op.bias
            rad = r @ np.abs(W)
            m = np.maximum(np.abs(l), np.abs(h)) @ np.abs(W) + np.abs(op.bias)
            rad = rad + MARGIN_REL * (1.0 + m)
            iv[op.out] = (mid - rad, mid + rad)
            mag[op.out] = m
        elif k == "act":
            l, h = get(op.args[0], n)
            iv[op.out] = elem_range(op.attrs, l, h)
        elif k == "neg":
            l, h = get(op.args[0], n)
            iv[op.out] = (-h, -l)
        elif k == "binary":
            (al, ah), (bl, bh) = get(op.args[0], n), get(op.args[1], n)
            iv[op.out] = _binary_range(op.attrs["fn"], al, ah, bl, bh)
        elif k == "where":
            d = getb(op.args[0], n)
            (al, ah), (bl, bh) = get(op.args[1], n), get(op.args[2], n)
            iv[op.out] = (np.where(d == 1, al, np.where(d == 0, bl, np.minimum(al, bl))),
                          np.where(d == 1, ah, np.where(d == 0, bh, np.maximum(ah, bh))))
        elif k == "cast_float":
            d = getb(op.args[0], n).astype(np.float64)
            iv[op.out] = (np.where(d < 0, 0.0, d), np.where(d < 0, 1.0, d))
        else:  # pragma: no cover
            raise CertifyError(f"internal: op kind {k}")
    return iv, dec, mag


def _binary_range(fn, al, ah, bl, bh):
    if fn == "add":
        lo, hi = al + bl, ah + bh
    elif fn == "sub":
        lo, hi = al - bh, ah - bl
    elif fn == "mul":
        p = np.stack([al * bl, al * bh, ah * bl, ah * bh])
        lo, hi = p.min(0), p.max(0)
    elif fn == "div":
        if np.any((bl <= 0) & (bh >= 0)):
            raise CertifyError("a division by an interval containing 0: the network is not bounded on this box")
        p = np.stack([al / bl, al / bh, ah / bl, ah / bh])
        lo, hi = p.min(0), p.max(0)
    elif fn == "min":
        lo, hi = np.minimum(al, bl), np.minimum(ah, bh)
    else:
        lo, hi = np.maximum(al, bl), np.maximum(ah, bh)
    m = MARGIN_REL * (1.0 + np.maximum(np.abs(lo), np.abs(hi)))
    return lo - m, hi + m


def cases(net: Net, dec: dict) -> list[dict[int, np.ndarray]]:
    """Every assignment of the undecided comparison outputs (vid -> bool vector), at most MAX_CASES."""
    cmp_ops = [op for op in net.ops if op.kind == "compare"]
    free = [(op.out, i) for op in cmp_ops for i in np.flatnonzero(dec[op.out] < 0)]
    if 2 ** len(free) > MAX_CASES:
        raise CertifyError(f"{len(free)} undecided comparisons on one box (at most {int(math.log2(MAX_CASES))}); "
                           "use a smaller --box")
    out = []
    for bits in itertools.product((0, 1), repeat=len(free)):
        asg = {op.out: dec[op.out].astype(bool).copy() for op in cmp_ops}
        for (vid, i), b in zip(free, bits):
            asg[vid][i] = bool(b)
        out.append(asg)
    return out


def chain_for_case(net: Net, asg: dict[int, np.ndarray]) -> Chain:
    """The straight-line float data path from the input to the output for fixed comparison outcomes."""
    producer = net.producer()
    boolv: dict[int, np.ndarray] = dict(asg)

    def bval(a, n):
        if a[0] == "const":
            return np.broadcast_to(a[1].astype(bool), (n,))
        vid = a[1]
        if vid not in boolv:
            op = producer[vid]
            if op.kind == "not":
                boolv[vid] = ~bval(op.args[0], net.lengths[vid])
            else:
                raise CertifyError(f"node {op.node!r}: a boolean the certifier cannot decide ({op.kind})")
        return np.broadcast_to(boolv[vid], (n,))

    layers: list[Layer] = []
    vid = net.output
    while vid != 0:
        op = producer[vid]
        n = net.lengths[vid]
        refs = [a for a in op.args if a[0] == "ref" and net.kinds[a[1]] != BOOL]
        if op.kind == "dense":
            layers.append(Layer("affine", vid, op.weight.T.copy(), op.bias.copy()))
            vid = op.args[0][1]
            continue
        if op.kind == "act":
            layers.append(Layer("elem", vid, attrs=op.attrs))
            vid = op.args[0][1]
            continue
        if op.kind == "where":
            cond = bval(op.args[0], n)
            picks = [op.args[1] if c else op.args[2] for c in cond]
            prefs = {p[1] for p in picks if p[0] == "ref"}
            if len(prefs) != 1:
                raise CertifyError(f"node {op.node!r}: Where mixing two run-time values is not supported")
            src = prefs.pop()
            m = net.lengths[src]
            M, c = np.zeros((n, m)), np.zeros(n)
            for i, p in enumerate(picks):
                if p[0] == "ref":
                    M[i, 0 if m == 1 else i] = 1.0
                else:
                    c[i] = np.broadcast_to(p[1], (n,))[i]
            layers.append(Layer("affine", vid, M, c))
            vid = src
            continue
        if len(refs) != 1:
            raise CertifyError(f"node {op.node!r} ({op.kind}) combines {len(refs)} run-time values; "
                               "only chains (MLPs) can be certified")
        src = refs[0][1]
        m = net.lengths[src]
        E = np.zeros((n, m))
        E[np.arange(n), 0 if m == 1 else np.arange(n)] = 1.0
        if op.kind == "neg":
            layers.append(Layer("affine", vid, -E, np.zeros(n)))
        elif op.kind == "binary":
            fn = op.attrs["fn"]
            ci = next(i for i, a in enumerate(op.args) if a[0] == "const")
            k = np.broadcast_to(op.args[ci][1], (n,)).astype(np.float64)
            if fn == "add":
                layers.append(Layer("affine", vid, E, k.copy()))
            elif fn == "sub":
                layers.append(Layer("affine", vid, E if ci == 1 else -E, -k if ci == 1 else k.copy()))
            elif fn == "mul":
                layers.append(Layer("affine", vid, k[:, None] * E, np.zeros(n)))
            elif fn == "div":
                if ci != 1:
                    raise CertifyError(f"node {op.node!r}: constant / run-time value is not supported")
                layers.append(Layer("affine", vid, E / k[:, None], np.zeros(n)))
            else:  # min/max with a constant: a clip
                lo, hi = (-np.inf, k) if fn == "min" else (k, np.inf)
                if m != n:
                    layers.append(Layer("affine", vid, E, np.zeros(n)))
                layers.append(Layer("elem", vid, attrs={"fn": "clipv", "lo": np.broadcast_to(lo, (n,)),
                                                         "hi": np.broadcast_to(hi, (n,))}))
        else:
            raise CertifyError(f"node {op.node!r}: {op.kind} on the data path is not supported")
        vid = src
    layers.reverse()
    return Chain(_merge_affine(layers), net.n_in)


def _merge_affine(layers: list[Layer]) -> list[Layer]:
    out: list[Layer] = []
    for L in layers:
        if L.kind == "affine" and out and out[-1].kind == "affine":
            P = out[-1]
            out[-1] = Layer("affine", L.vid, L.M @ P.M, L.M @ P.c + L.c)
        else:
            out.append(L)
    return out


# ------------------------------------------------------------------------------------------ elementwise
def _f(attrs, x):
    if attrs["fn"] == "clipv":
        return np.clip(x, attrs["lo"], attrs["hi"])
    return apply_act(attrs, x)


def _breakpoints(attrs, l):
    fn = attrs["fn"]
    if fn in ("relu", "leaky_relu"):
        return [np.zeros_like(l)]
    if fn == "clip":
        return [np.full_like(l, attrs["lo"] if math.isfinite(attrs["lo"]) else 0.0),
                np.full_like(l, attrs["hi"] if math.isfinite(attrs["hi"]) else 0.0)]
    if fn == "clipv":
        lo = np.broadcast_to(attrs["lo"], l.shape)
        hi = np.broadcast_to(attrs["hi"], l.shape)
        return [np.where(np.isfinite(lo), lo, 0.0), np.where(np.isfinite(hi), hi, 0.0)]
    return []


def elem_range(attrs, l, h):
    """Exact range of f over [l, h] (endpoints and breakpoints), widened by the margin."""
    cands = [l, h] + [np.clip(b, l, h) for b in _breakpoints(attrs, l)]
    v = np.stack([_f(attrs, c) for c in cands])
    lo, hi = v.min(0), v.max(0)
    m = MARGIN_REL * (1.0 + np.abs(lo) + np.abs(hi))
    return lo - m, hi + m


def _deriv(attrs, x):
    fn = attrs["fn"]
    if fn == "tanh":
        return 1.0 - np.tanh(x) ** 2
    if fn == "sigmoid":
        s = 1.0 / (1.0 + np.exp(-x))
        return s * (1 - s)
    if fn == "relu":
        return (x > 0).astype(np.float64)
    if fn == "leaky_relu":
        return np.where(x < 0, attrs["alpha"], 1.0)
    lo, hi = (attrs["lo"], attrs["hi"])
    return ((x > lo) & (x < hi)).astype(np.float64)


def relax(attrs, l, h):
    """Parallel linear bounds a x + bl <= f(x) <= a x + bu on [l, h]: a = chord slope (derivative at the
    centre for a point interval), offsets = exact min / max of f(x) - a x over [l, h]."""
    w = h - l
    fl, fh = _f(attrs, l), _f(attrs, h)
    with np.errstate(invalid="ignore", divide="ignore"):
        a = np.where(w > 1e-9 * (1 + np.abs(l)), (fh - fl) / np.where(w > 0, w, 1.0), _deriv(attrs, (l + h) / 2))
    cands = [l, h] + [np.clip(b, l, h) for b in _breakpoints(attrs, l)]
    fn = attrs["fn"]
    if fn in ("tanh", "sigmoid"):
        with np.errstate(invalid="ignore", divide="ignore"):
            if fn == "tanh":  # 1 - tanh^2 = a
                t = np.sqrt(np.clip(1.0 - a, 0.0, 1.0))
                xs = np.arctanh(np.clip(t, 0.0, 1.0 - 1e-16))
            else:  # s(1 - s) = a
                s = 0.5 * (1 + np.sqrt(np.clip(1 - 4 * a, 0.0, 1.0)))
                s = np.clip(s, 0.5, 1 - 1e-16)
                xs = np.log(s / (1 - s))
        xs = np.where(np.isfinite(xs), xs, 0.0)
        cands += [np.clip(xs, l, h), np.clip(-xs, l, h)]
    g = np.stack([_f(attrs, c) - a * c for c in cands])
    m = MARGIN_REL * (1.0 + np.abs(a) * np.maximum(np.abs(l), np.abs(h)) + 1.0)
    return a, g.min(0) - m, g.max(0) + m


# ------------------------------------------------------------------------------------------ CROWN
def _back(chain: Chain, k: int, A: np.ndarray, c0: np.ndarray, rel: dict, x0, r):
    """Lower and upper bounds (and input coefficients) of A v_k + c0 over the box, v_k = input of layer k.

    A: [B, m, n_k], c0: [B, m]; rel[j] = (a, bl, bu) for elem layers j < k."""
    AL, AU = A.copy(), A.copy()
    cL, cU = c0.copy(), c0.copy()
    scale = np.abs(c0).copy()
    for j in range(k - 1, -1, -1):
        L = chain.layers[j]
        if L.kind == "affine":
            cL = cL + AL @ L.c
            cU = cU + AU @ L.c
            scale = scale + np.abs(AL) @ np.abs(L.c)
            AL = AL @ L.M
            AU = AU @ L.M
        else:
            a, bl, bu = rel[j]  # [B, n]
            Lp, Ln = np.maximum(AL, 0), np.minimum(AL, 0)
            Up, Un = np.maximum(AU, 0), np.minimum(AU, 0)
            cL = cL + (Lp @ bl[:, :, None])[..., 0] + (Ln @ bu[:, :, None])[..., 0]
            cU = cU + (Up @ bu[:, :, None])[..., 0] + (Un @ bl[:, :, None])[..., 0]
            scale = scale + (np.abs(AL) @ (np.abs(bl) + np.abs(bu))[:, :, None])[..., 0]
            AL = AL * a[:, None, :]
            AU = AU * a[:, None, :]
    lo = (AL @ x0[:, :, None])[..., 0] - (np.abs(AL) @ r[:, :, None])[..., 0] + cL
    hi = (AU @ x0[:, :, None])[..., 0] + (np.abs(AU) @ r[:, :, None])[..., 0] + cU
    mag = (np.abs(AL) @ (np.abs(x0) + r)[:, :, None])[..., 0] + scale
    m = MARGIN_REL * (1.0 + mag + np.abs(lo) + np.abs(hi))
    return lo - m, hi + m, AL, AU


def chain_bounds(chain: Chain, lo: np.ndarray, hi: np.ndarray, method: str = "crown",
                 objective: np.ndarray | None = None, coef_vid: int | None = None):
    """Bounds of every layer output of a chain on a batch of boxes [B, n_in].

    Returns (bounds: list per layer of (lo, hi) [B, n_layer], coefficient matrices of the last affine
    layer, or of the layer producing `coef_vid`, (AL, AU) [B, n_out, n_in] for the split heuristic, objective bounds or None).  `objective`
    [m, n_out]: also bound objective @ output (VNN-LIB constraints), by back-substitution."""
    x0, r = (lo + hi) / 2, (hi - lo) / 2
    B = lo.shape[0]
    bounds: list[tuple[np.ndarray, np.ndarray]] = []
    rel: dict[int, tuple] = {}
    cur = (lo, hi)
    coef = None
    for k, L in enumerate(chain.layers):
        if L.kind == "affine":
            c, rr = (cur[0] + cur[1]) / 2, (cur[1] - cur[0]) / 2
            mid = c @ L.M.T + L.c
            rad = rr @ np.abs(L.M).T
            mag = np.maximum(np.abs(cur[0]), np.abs(cur[1])) @ np.abs(L.M).T + np.abs(L.c)
            rad = rad + MARGIN_REL * (1.0 + mag)
            blo, bhi = mid - rad, mid + rad
            if method == "crown" and k > 0:
                A = np.broadcast_to(L.M, (B,) + L.M.shape)
                clo, chi, AL, AU = _back(chain, k, A, np.broadcast_to(L.c, (B, L.c.size)), rel, x0, r)
                blo, bhi = np.maximum(blo, clo), np.minimum(bhi, chi)
                if coef_vid is None or L.vid == coef_vid or coef is None:
                    coef = (AL, AU)
            elif k == 0:
                coef = (np.broadcast_to(L.M, (B,) + L.M.shape),) * 2
            cur = (blo, bhi)
        else:
            rel[k] = relax(L.attrs, cur[0], cur[1])
            cur = elem_range(L.attrs, cur[0], cur[1])
        bounds.append(cur)
    obj = None
    if objective is not None:
        n = len(chain.layers)
        A = np.broadcast_to(objective, (B,) + objective.shape)
        olo = ohi = None
        if method == "crown":
            olo, ohi, _, _ = _back(chain, n, A, np.zeros((B, objective.shape[0])), rel, x0, r)
        Pp, Pn = np.maximum(objective, 0).T, np.minimum(objective, 0).T
        ilo = bounds[-1][0] @ Pp + bounds[-1][1] @ Pn
        ihi = bounds[-1][1] @ Pp + bounds[-1][0] @ Pn
        m = MARGIN_REL * (1.0 + np.maximum(np.abs(bounds[-1][0]), np.abs(bounds[-1][1])) @ np.abs(objective).T)
        ilo, ihi = ilo - m, ihi + m
        obj = (ilo, ihi) if olo is None else (np.maximum(ilo, olo), np.minimum(ihi, ohi))
    return bounds, coef, obj


# ------------------------------------------------------------------------------------------ leaves
def objective_vid(net: Net) -> int:
    """The value B&B tightens: the last dense layer's output (the pre-saturation actions of an MLP)."""
    dense = [op for op in net.ops if op.kind == "dense"]
    return dense[-1].out if dense else net.output


def _case_key(asg: dict[int, np.ndarray]) -> tuple:
    return tuple((vid, tuple(bool(b) for b in v)) for vid, v in sorted(asg.items()))


@dataclass
class LeafBounds:
    """Bounds of a batch of B leaves (hull over each leaf's cases)."""

    lo: np.ndarray                      # [B, n_in]
    hi: np.ndarray
    values: dict[int, tuple[np.ndarray, np.ndarray]]  # vid -> ([B, n], [B, n]) for every chain layer output
    obj: tuple[np.ndarray, np.ndarray]  # objective vid bounds [B, n_obj]
    score: np.ndarray                   # [B, n_in] split priority per input
    center: np.ndarray                  # [B, n_obj] objective at the box centre (float64)
    n_cases: np.ndarray                 # [B]
    extra: dict                         # per-case results of the `per_case` callback, merged


def analyse_leaves(net: Net, lo: np.ndarray, hi: np.ndarray, method: str = "crown", per_case=None,
                   objective: np.ndarray | None = None) -> LeafBounds:
    """Bounds on a batch of boxes. `per_case(net, chain, asg, lo, hi, layer_bounds, jacobians, ibp)` -> dict of
    [b, ...] arrays, combined over cases by element-wise max (it must return worst-case quantities);
    `objective` [m, n_out] adds key "objective" = (lo, hi) of objective @ output."""
    from rpod.sil.netread import evaluate

    B = lo.shape[0]
    ibps, keys, asgs = [], [], {}
    for b in range(B):
        iv, dec, _ = ibp_all(net, lo[b], hi[b])
        ibps.append(iv)
        cs = cases(net, dec)
        ks = []
        for a in cs:
            k = _case_key(a)
            asgs.setdefault(k, a)
            ks.append(k)
        keys.append(ks)
    ovid = objective_vid(net)
    n_obj = net.lengths[ovid]
    values: dict[int, list] = {}
    obj_lo = np.full((B, n_obj), np.inf)
    obj_hi = np.full((B, n_obj), -np.inf)
    score = np.zeros((B, net.n_in))
    extra: dict[str, np.ndarray] = {}
    ob_lo = ob_hi = None
    for k in sorted(asgs):
        idx = np.array([b for b in range(B) if k in keys[b]])
        chain = chain_for_case(net, asgs[k])
        bl, coef, ob = chain_bounds(chain, lo[idx], hi[idx], method, objective, coef_vid=ovid)
        layer_bounds = {}
        for L, (l, h) in zip(chain.layers, bl):
            layer_bounds[L.vid] = (l, h)
            if L.vid not in values:
                values[L.vid] = [np.full((B, l.shape[1]), np.inf), np.full((B, l.shape[1]), -np.inf)]
            values[L.vid][0][idx] = np.minimum(values[L.vid][0][idx], l)
            values[L.vid][1][idx] = np.maximum(values[L.vid][1][idx], h)
        if ovid in layer_bounds:
            obj_lo[idx] = np.minimum(obj_lo[idx], layer_bounds[ovid][0])
            obj_hi[idx] = np.maximum(obj_hi[idx], layer_bounds[ovid][1])
        jac = chain_jacobian(chain, bl, len(idx))
        jo = next((j for L, j in zip(chain.layers, jac) if L.vid == ovid), jac[-1])
        score[idx] += (hi[idx] - lo[idx]) * abs_max(*jo).sum(1)  # smear: width x max |d objective / d x_i|
        if ob is not None:
            if ob_lo is None:
                ob_lo = np.full((B, objective.shape[0]), np.inf)
                ob_hi = np.full((B, objective.shape[0]), -np.inf)
            ob_lo[idx] = np.minimum(ob_lo[idx], ob[0])
            ob_hi[idx] = np.maximum(ob_hi[idx], ob[1])
        if per_case is not None:
            res = per_case(net, chain, asgs[k], lo[idx], hi[idx], bl, jac, [ibps[b] for b in idx])
            for name, v in res.items():
                if name not in extra:
                    extra[name] = np.full((B,) + v.shape[1:], -np.inf)
                extra[name][idx] = np.maximum(extra[name][idx], v)
    if ob_lo is not None:
        extra["objective_lo"], extra["objective_hi"] = ob_lo, ob_hi
    center = evaluate(net, (lo + hi) / 2)
    if ovid != net.output:
        center = _evaluate_value(net, (lo + hi) / 2, ovid)
    return LeafBounds(lo, hi, {v: (a, b) for v, (a, b) in values.items()}, (obj_lo, obj_hi), score, center,
                      np.array([len(k) for k in keys]), extra)


def _evaluate_value(net: Net, x: np.ndarray, vid: int) -> np.ndarray:
    """Float64 value of IR value `vid` (evaluate a truncated copy of the net)."""
    from copy import copy

    from rpod.sil.netread import evaluate

    sub = copy(net)
    sub.output = vid
    sub.ops = [op for op in net.ops if op.out <= vid]
    return evaluate(sub, x)


def split(lo: np.ndarray, hi: np.ndarray, score: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Halve one box along the input of largest score (ties: lowest index)."""
    d = int(np.argmax(score))
    if not score[d] > 0:
        d = int(np.argmax((hi - lo) / np.maximum(np.abs(hi) + np.abs(lo), 1e-300)))
    m = 0.5 * (lo[d] + hi[d])
    hi1, lo2 = hi.copy(), lo.copy()
    hi1[d], lo2[d] = m, m
    return lo.copy(), hi1, lo2, hi.copy()


def branch_and_bound(net: Net, lo: np.ndarray, hi: np.ndarray, evaluate_chunks, max_leaves: int = 2048,
                     max_rounds: int = 40, frac: float = 0.5, targets: tuple[np.ndarray, np.ndarray] | None = None,
                     log=None) -> dict:
    """Tighten the objective bounds by splitting boxes.

    `evaluate_chunks(list of (lo [b, n], hi [b, n]))` -> list of LeafBounds (any executor; chunks are
    CHUNK consecutive leaves, so results do not depend on it).  Each round splits, for every objective
    bound (lower and upper of each objective output), the leaves whose bound lies beyond
    attained + frac x (worst - attained), attained = best value seen at any box centre (or in
    `targets`, e.g. from sampling).  Returns the leaves and their LeafBounds, merged."""
    leaves_lo, leaves_hi = lo[None, :].copy(), hi[None, :].copy()
    res = _eval_all(leaves_lo, leaves_hi, evaluate_chunks)
    history = []
    for rnd in range(max_rounds):
        olo, ohi = res.obj
        att_lo, att_hi = res.center.min(0), res.center.max(0)
        if targets is not None:
            att_lo, att_hi = np.minimum(att_lo, targets[0]), np.maximum(att_hi, targets[1])
        worst_lo, worst_hi = olo.min(0), ohi.max(0)
        history.append({"round": rnd, "leaves": int(len(leaves_lo)), "lower": worst_lo.tolist(), "upper": worst_hi.tolist()})
        if log:
            log(f"B&B round {rnd}: {len(leaves_lo)} boxes, max gap "
                f"{float(np.max(np.maximum(att_lo - worst_lo, worst_hi - att_hi))):.4g}")
        thr_lo = att_lo - frac * (att_lo - worst_lo)
        thr_hi = att_hi + frac * (worst_hi - att_hi)
        excess = np.maximum(((thr_lo - olo) / np.maximum(att_lo - worst_lo, 1e-300)).max(1),
                            ((ohi - thr_hi) / np.maximum(worst_hi - att_hi, 1e-300)).max(1))
        pick = np.flatnonzero(excess > 0)
        room = (max_leaves - len(leaves_lo))
        if room <= 0 or len(pick) == 0:
            break
        if len(pick) > room:
            order = np.lexsort((pick, -excess[pick]))  # largest excess first, then index
            pick = np.sort(pick[order[:room]])
        keep = np.setdiff1d(np.arange(len(leaves_lo)), pick)
        new_lo, new_hi = [], []
        for i in pick:
            a, b, c, d = split(leaves_lo[i], leaves_hi[i], res.score[i])
            new_lo += [a, c]
            new_hi += [b, d]
        new_lo, new_hi = np.array(new_lo), np.array(new_hi)
        child = _eval_all(new_lo, new_hi, evaluate_chunks)
        leaves_lo = np.concatenate([leaves_lo[keep], new_lo])
        leaves_hi = np.concatenate([leaves_hi[keep], new_hi])
        res = _concat([_take(res, keep), child])
    return {"lo": leaves_lo, "hi": leaves_hi, "result": res, "history": history}


def _eval_all(lo, hi, evaluate_chunks) -> LeafBounds:
    chunks = [(lo[i:i + CHUNK], hi[i:i + CHUNK]) for i in range(0, len(lo), CHUNK)]
    return _concat(evaluate_chunks(chunks))


def _take(r: LeafBounds, idx) -> LeafBounds:
    return LeafBounds(r.lo[idx], r.hi[idx], {v: (a[idx], b[idx]) for v, (a, b) in r.values.items()},
                      (r.obj[0][idx], r.obj[1][idx]), r.score[idx], r.center[idx], r.n_cases[idx],
                      {k: v[idx] for k, v in r.extra.items()})


def _concat(parts: list[LeafBounds]) -> LeafBounds:
    vids = set().union(*[p.values.keys() for p in parts])

    def cat(get, fill_shape_from):
        return np.concatenate([get(p) for p in parts])

    values = {}
    for v in vids:
        ref = next(p.values[v] for p in parts if v in p.values)
        los, his = [], []
        for p in parts:
            if v in p.values:
                los.append(p.values[v][0])
                his.append(p.values[v][1])
            else:  # a value no case of these leaves computes (another hemisphere's path): empty hull
                n = len(p.lo)
                los.append(np.full((n, ref[0].shape[1]), np.inf))
                his.append(np.full((n, ref[0].shape[1]), -np.inf))
        values[v] = (np.concatenate(los), np.concatenate(his))
    keys = set().union(*[p.extra.keys() for p in parts])
    extra = {k: np.concatenate([p.extra[k] for p in parts]) for k in keys}
    return LeafBounds(cat(lambda p: p.lo, 0), cat(lambda p: p.hi, 0), values,
                      (cat(lambda p: p.obj[0], 0), cat(lambda p: p.obj[1], 0)), cat(lambda p: p.score, 0),
                      cat(lambda p: p.center, 0), cat(lambda p: p.n_cases, 0), extra)
