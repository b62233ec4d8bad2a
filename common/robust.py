"""Robust straight-line fits for the Jacobian coefficients (paper section 3, eqs. 10-19, Alg. 1).

Every coefficient ``J[s, r] = d f_s / d r`` is the slope ``a1`` of a line
``phi_s(r) = a1 r + a2`` (eq. 10) fitted to the k training samples ``f_s(r_i)`` by minimising
``E = sum_i rho(g_i)`` (eq. 12) with the Geman-McClure function (eq. 15)::

    rho(g) = g^2 / (g^2 + sigma),        g_i = f_s(r_i) - a1 r_i - a2   (eq. 13)

solved by IRLS with the weights of eq. (19), ``z_i = sigma^2 / (g_i^2 + sigma)^2``.

**Units of sigma.** ``g`` is in px, so ``sigma`` is in **px^2**. With the feature extractor's
noise ``sigma_n`` (px) we write ``sigma = (c * sigma_n)^2``; ``c = 3.79`` gives 95 % Gaussian
efficiency and an expected inlier weight ``E[z] = 0.891`` (``c = 1``, i.e. ``sigma =
sigma_n^2``, gives only 44 %).

**The start.** The paper starts IRLS from least squares (all ``z_i = 1``); that start is
captured by clustered outliers (a lamp that stays on for several poses at one end of the
sweep), see ``shared/design/ESTIMATION.md``. ``method="gm"`` starts instead from the two-point
line with the lowest GM cost over all pairs of sample poses (a high-breakdown start), then runs
the paper's IRLS. ``"gm-paper"`` is the paper's method as printed, ``"ls"`` ordinary least
squares; both are here for comparison.

**Automatic sigma** (``sigma=None``): the noise ``sigma_n`` is estimated from the data, pooled
over every line of the call: a least-median-of-squares pass gives a first scale, a robust fit
with it gives residuals, and ``sigma_n = 1.4826 * median |g|`` over the residuals with
``z > 0.5`` (corrected for the two fitted parameters), floored at ``noise_floor_px``.

**Support test** (section 4): a line is accepted when its support ``sum_i z_i`` reaches
``support_fraction * E[z] * n_valid``, where ``E[z]`` follows the ``c`` in force.

Everything is vectorised over the lines (columns of F): no Python loop over features.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

METHODS: tuple[str, ...] = ("gm", "gm-paper", "ls")
GM_C_DEFAULT = 3.79
"""``sigma = (c * sigma_n)^2`` with this c gives the GM estimator 95 % Gaussian efficiency."""
MAD_TO_STD = 1.4826

_HERMITE_X, _HERMITE_W = np.polynomial.hermite.hermgauss(80)
_XTOL = 1e-7
_ZTOL = 1e-7


def gm_rho(g_px: np.ndarray, sigma_px2: np.ndarray | float) -> np.ndarray:
    """Geman-McClure function, eq. (15): ``rho(g) = g^2 / (g^2 + sigma)`` (sigma in px^2)."""
    g2 = np.square(g_px)
    return g2 / (g2 + sigma_px2)


def gm_weight(g_px: np.ndarray, sigma_px2: np.ndarray | float) -> np.ndarray:
    """IRLS weight of eq. (19): ``z = sigma^2 / (g^2 + sigma)^2``, in (0, 1]."""
    return np.square(sigma_px2 / (np.square(g_px) + sigma_px2))


def expected_inlier_weight(c: np.ndarray | float) -> np.ndarray:
    """``E[z]`` for Gaussian residuals when ``sigma = (c sigma_n)^2``.

    ``z = (1 + u^2/c^2)^-2`` with ``u ~ N(0, 1)``, integrated by 80-point Gauss-Hermite
    quadrature. ``c = 3.79 -> 0.891``, ``c = 1 -> 0.5``.
    """
    c2 = np.square(np.asarray(c, dtype=float))[..., None]
    u2 = 2.0 * np.square(_HERMITE_X)
    return np.sum(_HERMITE_W * (1.0 + u2 / c2) ** -2, axis=-1) / np.sqrt(np.pi)


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a)
    a.flags.writeable = False
    return a


@dataclass(frozen=True, eq=False)
class LineFit:
    """Result of :func:`fit_lines` for m lines fitted to k samples (arrays are read-only).

    ``slope`` (m,) is ``a1`` (px per unit of r; NaN when no line can be fitted, e.g. all
    samples missing), ``intercept`` (m,) is ``a2`` (px, the line at r = 0), ``weights``
    (k, m) the final IRLS weights z (0 for a missing sample), ``residuals`` (k, m)
    ``g = f - (a1 r + a2)`` in px (NaN where missing), ``support`` (m,) ``sum z``,
    ``support_threshold`` (m,) and ``expected_weight`` (m,) the test's ``alpha E[z] n_valid``
    and ``E[z]``, ``accepted`` (m,) the support test's verdict (also False for too few valid
    samples or a fit that did not converge), ``sigma`` (m,) the GM scale used (px^2; NaN for
    "ls"), ``iterations`` (m,) IRLS iterations, ``converged`` (m,), ``n_valid`` (m,) finite
    samples, ``noise_px`` the pooled robust estimate of the extractor's noise sigma_n (px).
    """

    slope: np.ndarray
    intercept: np.ndarray
    weights: np.ndarray
    residuals: np.ndarray
    support: np.ndarray
    support_threshold: np.ndarray
    expected_weight: np.ndarray
    accepted: np.ndarray
    sigma: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    n_valid: np.ndarray
    noise_px: float
    sigma_source: str
    method: str

    def __post_init__(self) -> None:
        for name in ("slope", "intercept", "weights", "residuals", "support",
                     "support_threshold", "expected_weight", "accepted", "sigma", "iterations",
                     "converged", "n_valid"):
            object.__setattr__(self, name, _readonly(getattr(self, name)))

    @property
    def outliers(self) -> np.ndarray:
        """(k, m) bool: valid samples the fit down-weighted below z = 0.5 (rejected samples)."""
        return np.isfinite(self.residuals) & (self.weights < 0.5)

    @property
    def n_outliers(self) -> np.ndarray:
        """(m,) number of rejected samples per line."""
        return self.outliers.sum(axis=0)


@dataclass(frozen=True)
class _Options:
    method: str
    c: float
    noise_floor_px: float
    support_fraction: float
    min_valid: int
    max_iter: int
    max_pairs: int


@dataclass(frozen=True)
class _Stack:
    """All lines of a call side by side: R, F, valid (k, M), centred; anchors (U, M)."""

    R: np.ndarray
    F: np.ndarray
    valid: np.ndarray
    r_mean: np.ndarray
    f_ref: np.ndarray
    AR: np.ndarray
    AF: np.ndarray
    sizes: tuple[tuple[int, int], ...]


# ----------------------------------------------------------------------------- validation

def _check_group(r: np.ndarray, F: np.ndarray, where: str) -> tuple[np.ndarray, np.ndarray]:
    r = np.asarray(r, dtype=float)
    F = np.asarray(F, dtype=float)
    if r.ndim != 1:
        raise ValueError(f"{where}r must be 1-D (k,), got shape {r.shape}")
    if F.ndim != 2 or F.shape[0] != r.shape[0]:
        raise ValueError(f"{where}F must have shape (k, m) = ({r.shape[0]}, m) to match r, got "
                         f"{F.shape}; for a single feature pass F[:, None]")
    if F.shape[1] == 0:
        raise ValueError(f"{where}F has no columns: pass at least one feature")
    if not np.all(np.isfinite(r)):
        raise ValueError(f"{where}r must be finite (NaN marks a missing feature in F, not in r)")
    if np.unique(r).size < 2:
        raise ValueError(f"{where}r needs at least two distinct values to fit a line, got "
                         f"{np.unique(r).size}")
    if np.any(np.isinf(F)):
        raise ValueError(f"{where}F contains +-inf; mark a missing measurement with NaN")
    return r, F


def _options(method: str, c: float, noise_floor_px: float, support_fraction: float,
             min_valid: int, max_iter: int, max_pairs: int) -> _Options:
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    checks = {"c": (c, c > 0), "noise_floor_px": (noise_floor_px, noise_floor_px > 0),
              "support_fraction": (support_fraction, 0 <= support_fraction <= 1),
              "min_valid": (min_valid, min_valid >= 2), "max_iter": (max_iter, max_iter >= 1),
              "max_pairs": (max_pairs, max_pairs >= 1)}
    for name, (value, ok) in checks.items():
        if not ok:
            raise ValueError(f"{name}={value!r} is out of range (c, noise_floor_px > 0; "
                             "0 <= support_fraction <= 1; min_valid >= 2; max_iter, "
                             "max_pairs >= 1)")
    return _Options(method, float(c), float(noise_floor_px), float(support_fraction),
                    int(min_valid), int(max_iter), int(max_pairs))


def _sigma_columns(sigma: object, sizes: Sequence[tuple[int, int]]) -> np.ndarray | None:
    """Given sigma (float, or one float/(m,) array per group) as one (M,) array, or None."""
    if sigma is None:
        return None
    per_group = [sigma] * len(sizes) if np.ndim(sigma) == 0 else list(sigma)  # type: ignore
    if len(sizes) == 1 and np.ndim(sigma) == 1:
        per_group = [sigma]
    if len(per_group) != len(sizes):
        raise ValueError(f"sigma must be a float or one entry per group ({len(sizes)}), got "
                         f"{len(per_group)}")
    cols = []
    for (_, m), s in zip(sizes, per_group, strict=True):
        s = np.broadcast_to(np.asarray(s, dtype=float), (m,)) if np.ndim(s) == 0 else \
            np.asarray(s, dtype=float)
        if s.shape != (m,):
            raise ValueError(f"sigma must be a float or an array of shape ({m},) (px^2), got "
                             f"shape {s.shape}")
        if not np.all(np.isfinite(s) & (s > 0)):
            raise ValueError("sigma must be positive and finite (px^2); pass None to choose it "
                             "automatically")
        cols.append(s)
    return np.concatenate(cols)


# ----------------------------------------------------------------------------- stacking

def _nanmedian0(X: np.ndarray) -> np.ndarray:
    """Median over axis 0 ignoring NaN (NaN where a column has no finite value), no warnings."""
    s = np.sort(X, axis=0)
    n = np.sum(np.isfinite(X), axis=0)
    lo = np.clip((n - 1) // 2, 0, None)[None]
    hi = np.clip(n // 2, 0, X.shape[0] - 1)[None]
    med = 0.5 * (np.take_along_axis(s, lo, 0) + np.take_along_axis(s, hi, 0))[0]
    return np.where(n > 0, med, np.nan)


def _anchors(r: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Candidate points for the pair start, sorted by r: the samples, or per-pose medians.

    With repeated r (several frames per pose) each distinct r contributes the median of its
    frames, which keeps the number of pairs at ``U(U-1)/2`` for U distinct poses.
    """
    order = np.argsort(r, kind="stable")
    rs, Fs = r[order], F[order]
    ru, start, counts = np.unique(rs, return_index=True, return_counts=True)
    if ru.size == r.size:
        return rs, Fs
    group = np.repeat(np.arange(ru.size), counts)
    block = np.full((counts.max(), ru.size, F.shape[1]), np.nan)   # (frame, pose, line)
    block[np.arange(r.size) - start[group], group] = Fs
    return ru, _nanmedian0(block)


def _pad(blocks: list[np.ndarray], rows: int) -> np.ndarray:
    """Columns of each 2-D block side by side, NaN-padded to ``rows`` rows."""
    out = [np.vstack([b, np.full((rows - b.shape[0], b.shape[1]), np.nan)]) for b in blocks]
    return np.hstack(out)


def _stack(groups: Sequence[tuple[np.ndarray, np.ndarray]]) -> _Stack:
    k_max = max(r.size for r, _ in groups)
    R = _pad([np.repeat(r[:, None], F.shape[1], 1) for r, F in groups], k_max)
    F = _pad([F for _, F in groups], k_max)
    valid = np.isfinite(F) & np.isfinite(R)
    r_mean = np.array([v for r, F in groups for v in [r.mean()] * F.shape[1]])
    f_ref = np.nan_to_num(_nanmedian0(np.where(valid, F, np.nan)))
    anchors = [_anchors(r, G) for r, G in groups]
    u_max = max(a.size for a, _ in anchors)
    AR = _pad([np.repeat(a[:, None], G.shape[1], 1) for a, G in anchors], u_max) - r_mean
    AF = _pad([G for _, G in anchors], u_max) - f_ref
    return _Stack(R - r_mean, F - f_ref, valid, r_mean, f_ref, AR, AF,
                  tuple((r.size, F.shape[1]) for r, F in groups))


# ----------------------------------------------------------------------------- starts

def _pairs(u: int, max_pairs: int) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs i < j of u anchors; a deterministic subsample when there are > max_pairs."""
    i, j = np.triu_indices(u, k=1)
    if i.size > max_pairs:
        keep = np.sort(np.random.default_rng(0).choice(i.size, max_pairs, replace=False))
        i, j = i[keep], j[keep]
    return i, j


def _pair_lines(st: _Stack, pairs: tuple[np.ndarray, np.ndarray]):
    """Lines through every anchor pair: slope, icpt (P, M), |residuals| (P, U, M), ok (P, M).

    Residuals at missing anchors are returned as 0; the caller masks them with ``_anchor_ok``.
    """
    i, j = pairs
    dr = st.AR[j] - st.AR[i]
    with np.errstate(invalid="ignore", divide="ignore"):
        slope = (st.AF[j] - st.AF[i]) / dr
        ok = np.isfinite(slope) & (np.abs(dr) > 0)
    slope = np.where(ok, slope, 0.0)
    icpt = np.where(ok, st.AF[i] - slope * st.AR[i], 0.0)
    g = slope[:, None] * np.nan_to_num(st.AR)[None]      # in place below: (P, U, M) is large
    np.subtract(np.nan_to_num(st.AF)[None], g, out=g)
    g -= icpt[:, None]
    return slope, icpt, np.abs(g, out=g), ok


def _anchor_ok(st: _Stack) -> np.ndarray:
    return np.isfinite(st.AF) & np.isfinite(st.AR)


def _choose(slope, icpt, cost, ok) -> tuple[np.ndarray, np.ndarray]:
    """Per column, the candidate line of least cost (0, 0 when no candidate is usable)."""
    cost = np.where(ok, cost, np.inf)
    best = np.argmin(cost, axis=0)[None]
    found = np.isfinite(np.take_along_axis(cost, best, 0)[0])
    pick = lambda a: np.where(found, np.take_along_axis(a, best, 0)[0], 0.0)  # noqa: E731
    return pick(slope), pick(icpt)


def _gm_pair_start(st: _Stack, sigma: np.ndarray, max_pairs: int):
    """High-breakdown start: per line, the anchor-pair line with the lowest GM cost (eq. 12).

    ``cost = sum_u rho(g_u) = n_valid - sigma * sum_u 1 / (g_u^2 + sigma)`` over the valid
    anchors; n_valid and sigma are the same for every pair of a line, so the pair with the
    largest ``sum_u 1 / (g_u^2 + sigma)`` wins. Computed in place on the (P, U, M) block.
    """
    slope, icpt, g, ok = _pair_lines(st, _pairs(st.AR.shape[0], max_pairs))
    np.square(g, out=g)
    g += sigma
    np.reciprocal(g, out=g)
    score = np.einsum("pum,um->pm", g, _anchor_ok(st).astype(float))
    return _choose(slope, icpt, -score, ok)


def _lmeds_start(st: _Stack, max_pairs: int):
    """Scale-free start: per line, the anchor-pair line with the least median |g| (LMedS)."""
    slope, icpt, g, ok = _pair_lines(st, _pairs(st.AR.shape[0], max_pairs))
    valid = _anchor_ok(st)
    np.copyto(g, np.inf, where=~valid[None])
    g.sort(axis=1)
    mid = np.clip((valid.sum(axis=0) - 1) // 2, 0, None)[None, None, :]
    cost = np.take_along_axis(g, np.broadcast_to(mid, (g.shape[0], 1, g.shape[2])), 1)[:, 0]
    return _choose(slope, icpt, cost, ok)


# ----------------------------------------------------------------------------- IRLS

def _wls(Rc: np.ndarray, Fc: np.ndarray, Z: np.ndarray):
    """Closed-form weighted LS line per column from the weighted sums (eq. 18 for fixed z).

    ``[S2 S1; S1 S0] [a1 a2]^T = [T1 T0]^T`` with ``S_p = sum z r^p``, ``T_p = sum z r^p f``.
    Returns slope, intercept (M,) and a mask of columns where the system was solvable.
    """
    s0, s1, s2 = Z.sum(0), (Z * Rc).sum(0), (Z * Rc * Rc).sum(0)
    t0, t1 = (Z * Fc).sum(0), (Z * Rc * Fc).sum(0)
    det = s0 * s2 - s1 * s1
    ok = det > 1e-12 * np.maximum(s0 * s2, 1e-300)
    safe = np.where(ok, det, 1.0)
    return (s0 * t1 - s1 * t0) / safe, (s2 * t0 - s1 * t1) / safe, ok


def _irls(st: _Stack, sigma: np.ndarray, slope: np.ndarray, icpt: np.ndarray, max_iter: int):
    """The paper's IRLS (Alg. 1) from (slope, icpt): alternate z (eq. 19) and the WLS line.

    Columns stop once the fitted line moves less than 1e-7 sqrt(sigma) px over the r range and
    no weight changes by more than 1e-7. Returns slope, icpt, Z (k, M), iterations, converged.
    """
    Rc, Fc = np.where(st.valid, st.R, 0.0), np.where(st.valid, st.F, 0.0)
    span = np.max(np.abs(Rc), axis=0)
    Z = np.where(st.valid, gm_weight(Fc - slope * Rc - icpt, sigma), 0.0)
    iters = np.zeros(slope.shape, dtype=int)
    done = np.zeros(slope.shape, dtype=bool)
    for _ in range(max_iter):
        a1, a2, ok = _wls(Rc, Fc, Z)
        step = np.abs(a1 - slope) * span + np.abs(a2 - icpt)
        move = ok & ~done
        slope, icpt = np.where(move, a1, slope), np.where(move, a2, icpt)
        Zn = np.where(st.valid, gm_weight(Fc - slope * Rc - icpt, sigma), 0.0)
        dz = np.max(np.abs(Zn - Z), axis=0)
        Z = np.where(done, Z, Zn)
        iters += ~done
        done |= ~ok | ((step <= _XTOL * np.sqrt(sigma)) & (dz <= _ZTOL))
        if done.all():
            break
    converged = done & _wls(Rc, Fc, Z)[2]
    return slope, icpt, Z, iters, converged


# ----------------------------------------------------------------------------- scale

def _pooled_noise_px(G: np.ndarray, mask: np.ndarray, floor_px: float) -> float:
    """``sigma_n = 1.4826 median |g|`` over the masked residuals of all lines, floored.

    The factor ``sqrt(N / (N - 2 L))`` (N residuals, L lines) undoes the shrinkage of
    residuals by the two fitted parameters per line.
    """
    g = np.abs(G[mask])
    lines = int(np.sum(mask.any(axis=0)))
    if g.size <= 2 * lines:
        return floor_px
    est = MAD_TO_STD * float(np.median(g)) * np.sqrt(g.size / (g.size - 2 * lines))
    return max(est, floor_px)


def _residuals(st: _Stack, slope: np.ndarray, icpt: np.ndarray) -> np.ndarray:
    return np.where(st.valid, st.F - slope * st.R - icpt, np.nan)


def _auto_sigma(st: _Stack, o: _Options):
    """Automatic scale pooled over all lines: LMedS scale -> GM fit -> scale of its inliers.

    Returns (sigma (M,), noise_px, slope, icpt) where the last two are the robust fit made on
    the way, a good start for the final IRLS.
    """
    s0, i0 = _lmeds_start(st, max(1, o.max_pairs // 4))
    n0 = _pooled_noise_px(_residuals(st, s0, i0), st.valid, o.noise_floor_px)
    sigma0 = np.full(s0.shape, (o.c * n0) ** 2)
    s1, i1 = _gm_pair_start(st, sigma0, o.max_pairs)
    s1, i1, Z, _, _ = _irls(st, sigma0, s1, i1, o.max_iter)
    noise = _pooled_noise_px(_residuals(st, s1, i1), st.valid & (Z > 0.5), o.noise_floor_px)
    return np.full(s0.shape, (o.c * noise) ** 2), noise, s1, i1


# ----------------------------------------------------------------------------- assembly

def _support_test(st: _Stack, Z: np.ndarray, sigma: np.ndarray, noise_px: float,
                  converged: np.ndarray, o: _Options):
    n_valid = st.valid.sum(axis=0)
    support = Z.sum(axis=0)
    if o.method == "ls":
        expected = np.ones_like(support)
    else:
        expected = expected_inlier_weight(np.sqrt(sigma) / noise_px)
    threshold = o.support_fraction * expected * n_valid
    accepted = (support >= threshold) & (n_valid >= o.min_valid) & converged
    return n_valid, support, expected, threshold, accepted


def _ls(st: _Stack):
    """Ordinary least squares on the valid samples: slope, icpt, solvable mask (M,)."""
    return _wls(np.where(st.valid, st.R, 0.0), np.where(st.valid, st.F, 0.0),
                st.valid.astype(float))


def _fit_stack(st: _Stack, sigma: np.ndarray | None, o: _Options):
    """All lines of the stack by the chosen method; returns the per-column result arrays."""
    M = st.F.shape[1]
    if o.method == "ls":
        slope, icpt, conv = _ls(st)
        noise = _pooled_noise_px(_residuals(st, slope, icpt), st.valid, o.noise_floor_px)
        return (slope, icpt, st.valid.astype(float), np.ones(M, int), conv,
                np.full(M, np.nan), noise, "none (least squares)")
    start, noise, source = None, None, "given"
    if sigma is None:
        sigma, noise, *start = _auto_sigma(st, o)
        source = (f"auto: sigma = ({o.c:g} * {noise:.4g} px)^2, noise pooled over {M} lines, "
                  f"floor {o.noise_floor_px:g} px")
    if o.method == "gm-paper":
        start = _ls(st)[:2]
    elif start is None:
        start = _gm_pair_start(st, sigma, o.max_pairs)
    slope, icpt, Z, iters, conv = _irls(st, sigma, *start, o.max_iter)
    if noise is None:
        noise = _pooled_noise_px(_residuals(st, slope, icpt), st.valid & (Z > 0.5),
                                 o.noise_floor_px)
    return slope, icpt, Z, iters, conv, sigma, noise, source


def _split(st: _Stack, arrays, o: _Options) -> list[LineFit]:
    slope, icpt, Z, iters, conv, sigma, noise, source = arrays
    n_valid, support, expected, threshold, accepted = _support_test(st, Z, sigma, noise,
                                                                    conv, o)
    fitted = _wls(np.where(st.valid, st.R, 0.0), np.where(st.valid, st.F, 0.0), Z)[2]
    slope = np.where(fitted, slope, np.nan)    # no line through < 2 weighted distinct r
    G = _residuals(st, slope, icpt)
    intercept = icpt + st.f_ref - slope * st.r_mean
    fits, col = [], 0
    for k, m in st.sizes:
        c = slice(col, col + m)
        fits.append(LineFit(slope[c], intercept[c], Z[:k, c], G[:k, c], support[c],
                            threshold[c], expected[c], accepted[c], sigma[c], iters[c],
                            conv[c], n_valid[c], float(noise), source, o.method))
        col += m
    return fits


def fit_line_groups(groups: Sequence[tuple[np.ndarray, np.ndarray]], sigma: object = None, *,
                    method: str = "gm", c: float = GM_C_DEFAULT, noise_floor_px: float = 0.01,
                    support_fraction: float = 0.5, min_valid: int = 5, max_iter: int = 100,
                    max_pairs: int = 300) -> list[LineFit]:
    """:func:`fit_lines` for several groups ``(r_g (k_g,), F_g (k_g, m_g))`` in one pass.

    The groups (e.g. the six DOFs of a Jacobian) may differ in r and k; they are fitted
    together, and the automatic sigma is pooled over all their lines. ``sigma`` is None, a
    float (px^2) for every line, or one float / (m_g,) array per group. Returns one
    :class:`LineFit` per group, in order.
    """
    o = _options(method, c, noise_floor_px, support_fraction, min_valid, max_iter, max_pairs)
    if len(groups) == 0:
        raise ValueError("groups is empty: pass at least one (r, F) pair")
    checked = [_check_group(r, F, f"group {n}: " if len(groups) > 1 else "")
               for n, (r, F) in enumerate(groups)]
    st = _stack(checked)
    return _split(st, _fit_stack(st, _sigma_columns(sigma, st.sizes), o), o)


def fit_lines(r: np.ndarray, F: np.ndarray, sigma: float | np.ndarray | None = None, *,
              method: str = "gm", c: float = GM_C_DEFAULT, noise_floor_px: float = 0.01,
              support_fraction: float = 0.5, min_valid: int = 5, max_iter: int = 100,
              max_pairs: int = 300) -> LineFit:
    """Fit ``F[:, s] ~ slope[s] * r + intercept[s]`` for every column s (eqs. 10-19).

    Parameters
    ----------
    r : (k,) displacements along one DOF (mm or rad); values may repeat (several frames per
        pose); must be finite with at least two distinct values.
    F : (k, m) features in px at each r; NaN marks a missing measurement.
    sigma : GM scale in px^2, ``rho(g) = g^2/(g^2+sigma)``: None (automatic, pooled over the
        m lines: ``(c * sigma_n)^2`` with the estimated noise sigma_n), a float, or (m,).
    method : "gm" (GM-IRLS from the best-GM-cost pair line, the default), "gm-paper" (GM-IRLS
        from least squares, as printed in the paper; with sigma=None it gets the same
        automatic sigma) or "ls" (ordinary least squares).
    c : tuning constant for the automatic sigma (3.79: 95 % efficiency).
    noise_floor_px : floor on the estimated sigma_n (the extractor's stated precision), px.
    support_fraction : alpha of the support test ``sum z >= alpha E[z] n_valid``.
    min_valid : a line with fewer finite samples is not accepted (no exception).
    max_iter : IRLS iteration cap; a line that has not converged by then is not accepted.
    max_pairs : cap on the candidate pairs of the start; beyond it a fixed-seed subsample.

    Raises ValueError for mismatched shapes, non-finite r, fewer than two distinct r, inf in F,
    a bad sigma or an unknown method.
    """
    return fit_line_groups([(r, F)], sigma, method=method, c=c, noise_floor_px=noise_floor_px,
                           support_fraction=support_fraction, min_valid=min_valid,
                           max_iter=max_iter, max_pairs=max_pairs)[0]
