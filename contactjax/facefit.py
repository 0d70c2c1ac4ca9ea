"""Batched, converged face fit (model 2) by variable projection and exact Newton steps.

The face gap ``r_i = n.p_i + L n.a_i - d - R sqrt(1 - (n.a_i)^2)`` is linear in
``(d, R, L)`` for a fixed normal ``n``, so those are solved exactly (variable
projection) and only the two angles of ``n`` are iterated. The windows' cost
surface over ``n`` is a broad, flat valley with shallow local minima, so the fit
scans a cap of candidate normals, starts from the best few, and takes damped
Newton steps with the *exact* Hessian of the projected cost (Gauss-Newton crawls
in the curved valley), all in closed form:

- the Hessian of ``f(n) = min_c F(n, c)`` is the Schur complement of the full
  (angles, R, L) Hessian ``J^T J + sum_i r_i grad^2 r_i`` with ``d`` eliminated by
  centring; first and second derivatives of ``r_i`` are written out by hand;
- the angle chart is re-centred on the current normal every step, so
  ``dn/dbeta_k = e_k`` and ``d^2 n/dbeta_k dbeta_l = -delta_kl n``;
- no LAPACK call per window: 2x2 solves in closed form, the condition number from
  the eigenvalues of the 5x5 column-normalised ``J^T J`` by unrolled Jacobi sweeps.

Arrays are laid out samples-first with the windows as the last (contiguous)
axis, so every elementwise operation runs across windows in SIMD lanes and the
sums over a window's samples are vector adds. A fixed iteration count
(``fori_loop``) instead of a ``while_loop`` with per-lane stopping: under ``vmap``
the latter costs the slowest lane's count anyway, plus the bookkeeping.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from .chunking import map_blocks
from .lmlanes import pad_lanes

#: Candidate normals of the initial scan and the cap's half-angle (deg) around ``-mean(a)``.
GRID_POINTS, GRID_DEG = 128, 30.0
#: Newton starts (the best grid normals that are local minima of the scan) and iterations per
#: start: on 995 true face-contact windows of bench_estimator, 3 starts reached the best known
#: minimum on 97.6 %, 6 on 99.2 %, 8 on 99.5 %; 16 iterations left 4 of them unconverged, 20 none.
STARTS, ITERS = 8, 20
#: After PRUNE[0] iterations only the PRUNE[1] lowest starts of each window go on (1.6x faster;
#: the same 990 of 995 windows reach the best known minimum).
PRUNE = (10, 3)
#: Initial trust radius (rad) of the Newton steps: about the grid spacing.
RADIUS0 = 0.05


def _dot3(v, x):
    """``v . x`` for v (3, ...) broadcast against x (3, M, ...)."""
    return v[0] * x[0] + v[1] * x[1] + v[2] * x[2]


def _tangent_basis(n):
    """(e1, e2) for unit normals n (3, B): same construction as ``geometry.tangent_basis``."""
    an = jnp.abs(n)
    k0 = (an[0] <= an[1]) & (an[0] <= an[2])
    k1 = (~k0) & (an[1] <= an[2])
    h = jnp.stack([k0, k1, (~k0) & (~k1)]).astype(n.dtype)
    hn = jnp.sum(h * n, axis=0)
    e1 = h - hn * n
    e1 = e1 / jnp.sqrt(jnp.sum(e1 * e1, axis=0))
    e2 = jnp.stack(
        [n[1] * e1[2] - n[2] * e1[1], n[2] * e1[0] - n[0] * e1[2], n[0] * e1[1] - n[1] * e1[0]]
    )
    return e1, e2


def _unit(v):
    return v / jnp.sqrt(jnp.sum(v * v, axis=0))


class _Data:
    """Window data, samples first: P, A (3, M, B) centred/masked, w (M, B), cnt (B,)."""

    def __init__(self, P, A, w):
        self.P, self.A, self.w = P, A, w
        self.cnt = jnp.maximum(jnp.sum(w, axis=0), 1.0)

    def wmean(self, x):
        return jnp.sum(x * self.w, axis=0) / self.cnt


def _linear(D: _Data, n, refine: bool = True):
    """Exact (R, L) and residuals for normals n (3, B); d by centring.

    Normal equations of the centred 2-column problem, the residual recomputed
    explicitly (a parameter error along the ill-conditioned direction changes the
    cost only to second order) and one step of iterative refinement.
    """
    w = D.w
    y = _dot3(n[:, None], D.P)
    u = _dot3(n[:, None], D.A)
    q = 1.0 - u * u
    pos = q > 1e-30
    s = jnp.where(pos, jnp.sqrt(jnp.where(pos, q, 1.0)), 0.0)
    ym, um, sm = D.wmean(y), D.wmean(u), D.wmean(s)
    yc, uc, sc = (y - ym) * w, (u - um) * w, (s - sm) * w
    suu, sss, sus = jnp.sum(uc * uc, 0), jnp.sum(sc * sc, 0), jnp.sum(uc * sc, 0)
    syu, sys_ = jnp.sum(yc * uc, 0), jnp.sum(yc * sc, 0)
    det = suu * sss - sus * sus
    okd = det > 1e-26 * suu * sss + 1e-300
    idet = jnp.where(okd, 1.0 / jnp.where(okd, det, 1.0), 0.0)
    # r = yc + L uc - R sc;  [suu -sus; -sus sss] [L; R] = [-syu; sys]
    L = (sus * sys_ - sss * syu) * idet
    R = (suu * sys_ - sus * syu) * idet
    # a rank-deficient window: L alone (R = 0), as the Gram-Schmidt projection does
    L = jnp.where(okd, L, jnp.where(suu > 0, -syu / jnp.where(suu > 0, suu, 1.0), 0.0))
    r = yc + L * uc - R * sc
    if refine:
        bu, bs = jnp.sum(uc * r, 0), jnp.sum(sc * r, 0)
        # gradient of 0.5|r|^2 in (L, R): (bu, -bs); Newton correction with the same matrix
        dL = -(sss * bu - sus * bs) * idet
        dR = -(sus * bu - suu * bs) * idet
        L, R = L + dL, R + dR
        r = yc + L * uc - R * sc
    f = 0.5 * jnp.sum(r * r, 0)
    d = ym + L * um - R * sm
    return dict(n=n, y=y, u=u, s=s, uc=uc, sc=sc, r=r, f=f, L=L, R=R, d=d, suu=suu, sss=sss, sus=sus)


def _newton_model(D: _Data, st):
    """Gradient (2, B) and exact Schur-complement Hessian (3 entries, B) of the projected cost."""
    w = D.w
    n, u, s, r, L, R = st["n"], st["u"], st["s"], st["r"], st["L"], st["R"]
    e1, e2 = _tangent_basis(n)
    al1, al2 = _dot3(e1[:, None], D.A), _dot3(e2[:, None], D.A)
    pe1, pe2 = _dot3(e1[:, None], D.P), _dot3(e2[:, None], D.P)
    pos = s > 1e-15
    inv_s = jnp.where(pos, 1.0 / jnp.where(pos, s, 1.0), 0.0)
    ratio = u * inv_s
    kap = L + R * ratio
    j1, j2 = (pe1 + kap * al1) * w, (pe2 + kap * al2) * w
    g1, g2 = jnp.sum(r * j1, 0), jnp.sum(r * j2, 0)
    j1c, j2c = j1 - D.wmean(j1) * w, j2 - D.wmean(j2) * w
    uc, sc = st["uc"], st["sc"]
    # second derivatives: d2r/db_k db_l = R/s^3 al_k al_l - delta_kl (g.n); d2r/db_k dR = (u/s) al_k; d2r/db_k dL = al_k
    c3 = r * R * inv_s * inv_s * inv_s
    gn = r * (st["y"] + kap * u)
    h11 = jnp.sum(j1c * j1c + c3 * al1 * al1 - gn, 0)
    h12 = jnp.sum(j1c * j2c + c3 * al1 * al2, 0)
    h22 = jnp.sum(j2c * j2c + c3 * al2 * al2 - gn, 0)
    rr = r * ratio
    b1R = jnp.sum(-j1c * sc + rr * al1, 0)
    b2R = jnp.sum(-j2c * sc + rr * al2, 0)
    b1L = jnp.sum(j1c * uc + r * al1, 0)
    b2L = jnp.sum(j2c * uc + r * al2, 0)
    gn11, gn22 = jnp.sum(j1c * j1c, 0), jnp.sum(j2c * j2c, 0)
    # Schur complement over (R, L): H_cc = [[sss, -sus], [-sus, suu]]
    suu, sss, sus = st["suu"], st["sss"], st["sus"]
    det = suu * sss - sus * sus
    okd = det > 1e-26 * suu * sss + 1e-300
    idet = jnp.where(okd, 1.0 / jnp.where(okd, det, 1.0), 0.0)
    # inv(H_cc) = [[suu, sus], [sus, sss]] / det
    def quad(aR, aL, bR, bL):
        return (aR * (suu * bR + sus * bL) + aL * (sus * bR + sss * bL)) * idet

    s11 = h11 - quad(b1R, b1L, b1R, b1L)
    s12 = h12 - quad(b1R, b1L, b2R, b2L)
    s22 = h22 - quad(b2R, b2L, b2R, b2L)
    mu = 0.5 * (gn11 + gn22) + 1e-300
    return dict(g1=g1, g2=g2, h11=s11, h12=s12, h22=s22, mu=mu, e1=e1, e2=e2)


def _step(n, e1, e2, d1, d2):
    return _unit(n + d1 * e1 + d2 * e2)


def _select(ok, a, b):
    return jax.tree_util.tree_map(lambda x, y: jnp.where(ok, x, y), a, b)


def _newton(D: _Data, n0, iters: int, radius0: float, carry=None):
    """Trust-region exact-Newton iterations on the projected cost from normals n0 (3, B).

    The 2x2 Hessian is diagonalised in closed form; negative curvature is shifted to
    a small positive value, and the step is clipped to the trust radius (rad), which
    doubles after a good step and shrinks 4x after a poor one.
    """
    keep = ("n", "f", "L", "R", "d")
    if carry is None:
        st = _linear(D, n0)
        md = _newton_model(D, st)
        one = jnp.ones_like(st["f"])
        carry = dict({k: st[k] for k in keep}, **md, rad=radius0 * one, acc=jnp.zeros(st["f"].shape, jnp.int32))

    def body(_, c):
        h11, h12, h22, g1, g2 = c["h11"], c["h12"], c["h22"], c["g1"], c["g2"]
        # eigen-decomposition of [[h11, h12], [h12, h22]]
        tr, df = 0.5 * (h11 + h22), 0.5 * (h11 - h22)
        rt = jnp.sqrt(df * df + h12 * h12)
        l1, l2 = tr + rt, tr - rt  # l1 >= l2
        ang = 0.5 * jnp.arctan2(h12, df)
        v1, v2 = (jnp.cos(ang), jnp.sin(ang)), (-jnp.sin(ang), jnp.cos(ang))
        floor = 1e-8 * jnp.maximum(jnp.abs(l1), 1e-300)
        q1, q2 = jnp.maximum(jnp.abs(l1), floor), jnp.maximum(jnp.abs(l2), floor)
        # Newton along positive curvature; along negative curvature, downhill by |l| (then clipped)
        c1 = -(g1 * v1[0] + g2 * v1[1]) / q1
        c2 = -(g1 * v2[0] + g2 * v2[1]) / q2
        d1, d2 = c1 * v1[0] + c2 * v2[0], c1 * v1[1] + c2 * v2[1]
        nrm = jnp.sqrt(d1 * d1 + d2 * d2)
        sc = jnp.minimum(1.0, c["rad"] / jnp.maximum(nrm, 1e-300))
        d1, d2, nrm = d1 * sc, d2 * sc, nrm * sc
        pred = -(g1 * d1 + g2 * d2) - 0.5 * (h11 * d1 * d1 + 2 * h12 * d1 * d2 + h22 * d2 * d2)
        n_new = _step(c["n"], c["e1"], c["e2"], d1, d2)
        st = _linear(D, n_new)
        md = _newton_model(D, st)
        actual = c["f"] - st["f"]
        rho = jnp.where(pred > 0, actual / jnp.where(pred > 0, pred, 1.0), -1.0)
        ok = (pred > 0) & jnp.isfinite(st["f"]) & (rho > 1e-4)
        new = dict({k: st[k] for k in keep}, **md)
        out = _select(ok, new, {k: c[k] for k in new})
        grow = (rho > 0.75) & (nrm > 0.9 * c["rad"])
        out["rad"] = jnp.where(rho < 0.25, 0.25 * nrm, jnp.where(grow, 2.0 * c["rad"], c["rad"]))
        out["rad"] = jnp.clip(out["rad"], 1e-12, 1.0)
        out["acc"] = c["acc"] + ok.astype(jnp.int32)
        return out

    return jax.lax.fori_loop(0, iters, body, carry)


def _cap_tables(n_points: int, max_deg: float):
    k = np.arange(n_points)
    cos_t = 1.0 - (1.0 - np.cos(np.deg2rad(max_deg))) * k / max(n_points - 1, 1)
    sin_t = np.sqrt(np.maximum(1.0 - cos_t * cos_t, 0.0))
    phi = k * np.pi * (3.0 - np.sqrt(5.0))
    return cos_t, sin_t * np.cos(phi), sin_t * np.sin(phi)


def _cap_neighbours(n_points: int, max_deg: float, k: int = 6) -> np.ndarray:
    """(G, k) indices of each cap point's k nearest neighbours (the cap is the same in every frame)."""
    ct, c1, c2 = _cap_tables(n_points, max_deg)
    x = np.stack([ct, c1, c2], axis=1)
    d2 = np.sum((x[:, None] - x[None]) ** 2, axis=-1)
    np.fill_diagonal(d2, np.inf)
    return np.argsort(d2, axis=1)[:, :k]


def _grid_costs(D: _Data, nc, n_points: int, max_deg: float):
    """Projected cost (G, B) of the Fibonacci cap of normals around nc (3, B) (same cap as
    ``estimate.cap_normals``), and the normals' coefficients in (nc, e1, e2)."""
    e1, e2 = _tangent_basis(nc)
    ct, c1, c2 = (jnp.asarray(t) for t in _cap_tables(n_points, max_deg))

    def one(_, coef):
        n = coef[0] * nc + coef[1] * e1 + coef[2] * e2
        return None, _linear(D, n, refine=False)["f"]

    _, f = jax.lax.scan(one, None, jnp.stack([ct, c1, c2], axis=1))
    return f, (ct, c1, c2), (e1, e2)


def _jacobi_eig5(g):
    """Eigenvalues of symmetric 5x5 matrices g[i][j] (lists of (B,) arrays) by 6 cyclic Jacobi sweeps."""
    a = [[g[i][j] for j in range(5)] for i in range(5)]
    for _ in range(6):
        for p in range(4):
            for q in range(p + 1, 5):
                apq = a[p][q]
                nz = jnp.abs(apq) > 1e-300
                theta = (a[q][q] - a[p][p]) / (2.0 * jnp.where(nz, apq, 1.0))
                t = jnp.sign(theta) / (jnp.abs(theta) + jnp.sqrt(theta * theta + 1.0))
                t = jnp.where(theta == 0, 1.0, t)
                t = jnp.where(nz, t, 0.0)
                c = 1.0 / jnp.sqrt(t * t + 1.0)
                s = t * c
                app, aqq = a[p][p] - t * apq, a[q][q] + t * apq
                for k in range(5):
                    if k in (p, q):
                        continue
                    akp, akq = a[k][p], a[k][q]
                    nkp, nkq = c * akp - s * akq, s * akp + c * akq
                    a[k][p] = a[p][k] = nkp
                    a[k][q] = a[q][k] = nkq
                a[p][p], a[q][q] = app, aqq
                a[p][q] = a[q][p] = jnp.zeros_like(apq)
    return [a[i][i] for i in range(5)]


def _face_jacobian_cond(D: _Data, st, pbar):
    """Condition number of the column-normalised 5-parameter Jacobian [dbeta1, dbeta2, d, R, L].

    From the eigenvalues of the normalised Gram matrix (entries in [-1, 1]): accurate
    to ~1e-15 / lambda_min relative, so values above ~1e6 are reported as ``inf``.
    """
    w = D.w
    md = _newton_model(D, st)
    e1, e2 = md["e1"], md["e2"]
    u, s, L, R = st["u"], st["s"], st["L"], st["R"]
    pos = s > 1e-15
    ratio = jnp.where(pos, u / jnp.where(pos, s, 1.0), 0.0)
    kap = L + R * ratio
    # world-frame points (p = centred + pbar), as jax.jacfwd of estimate.face_residuals
    cols = [
        (_dot3(e1[:, None], D.P) + _dot3(e1, pbar) + kap * _dot3(e1[:, None], D.A)) * w,
        (_dot3(e2[:, None], D.P) + _dot3(e2, pbar) + kap * _dot3(e2[:, None], D.A)) * w,
        -w,
        -s * w,
        u * w,
    ]
    g = [[None] * 5 for _ in range(5)]
    for i in range(5):
        for j in range(i, 5):
            g[i][j] = g[j][i] = jnp.sum(cols[i] * cols[j], 0)
    dn = [jnp.sqrt(g[i][i]) for i in range(5)]
    ok = jnp.all(jnp.stack([x > 0 for x in dn]), axis=0)
    inv = [jnp.where(x > 0, 1.0 / jnp.where(x > 0, x, 1.0), 0.0) for x in dn]
    gn = [[g[i][j] * inv[i] * inv[j] for j in range(5)] for i in range(5)]
    ev = jnp.stack(_jacobi_eig5(gn))
    lmax, lmin = jnp.max(ev, 0), jnp.min(ev, 0)
    good = ok & (lmin > 1e-12 * lmax) & jnp.isfinite(lmax)
    return jnp.where(good, jnp.sqrt(lmax / jnp.where(good, lmin, 1.0)), jnp.inf), md


def _window_data(p, rot, mask):
    """Windows (W, M, ...) as lanes: centred, masked ``_Data``, the centroids pbar (3, W)
    and the cap centres ``-mean(a)`` (3, W) of the normal scan."""
    w = mask.T.astype(p.dtype)  # (M, W)
    a = jnp.moveaxis(rot[..., 2], -1, 0).transpose(0, 2, 1)  # (3, M, W)
    P = jnp.moveaxis(p, -1, 0).transpose(0, 2, 1)
    cnt = jnp.maximum(jnp.sum(w, 0), 1.0)
    pbar = jnp.sum(P * w, axis=1) / cnt  # (3, W)
    P = jnp.where(w > 0, P - pbar[:, None], 0.0)
    A = jnp.where(w > 0, a, 0.0)
    am = jnp.sum(A, axis=1)
    nc = -am / jnp.sqrt(jnp.maximum(jnp.sum(am * am, 0), 1e-300))
    nc = jnp.where(jnp.sum(am * am, 0) > 0, nc, jnp.array([0.0, 0.0, 1.0], p.dtype)[:, None])
    return _Data(P, A, w), pbar, nc


def _scan_starts(D: _Data, nc, grid_points: int, grid_deg: float, starts: int, local_minima: bool):
    """The ``starts`` best normals (3, S, W) of the cap scan, local minima of it first."""
    f, (ct, c1, c2), (e1, e2) = _grid_costs(D, nc, grid_points, grid_deg)
    f = jnp.where(jnp.isfinite(f), f, jnp.inf)
    if local_minima:
        # starts in distinct basins: grid points no worse than their cap neighbours first
        nb = jnp.asarray(_cap_neighbours(grid_points, grid_deg))
        is_min = jnp.all(f[:, None, :] <= f[nb], axis=1)
        fmax = jnp.max(jnp.where(jnp.isfinite(f), f, 0.0), axis=0)
        f = f / jnp.maximum(fmax, 1e-300) + jnp.where(is_min, 0.0, 2.0)
    picks = []
    for _ in range(starts):
        k = jnp.argmin(f, axis=0)
        picks.append(k)
        f = jnp.where(jnp.arange(grid_points)[:, None] == k[None, :], jnp.inf, f)
    kk = jnp.stack(picks)  # (S, W)
    return ct[kk][None] * nc[:, None] + c1[kk][None] * e1[:, None] + c2[kk][None] * e2[:, None]


def start_normals(
    p: Float[Array, "W M 3"],
    rot: Float[Array, "W M 3 3"],
    mask: Bool[Array, "W M"],
    *,
    grid_points: int = GRID_POINTS,
    grid_deg: float = GRID_DEG,
    starts: int = STARTS,
    local_minima: bool = True,
    chunk: int = 128,
) -> Float[Array, "W S 3"]:
    """The start normals :func:`fit_face_batch` takes from its cap scan, per window:
    the ``starts`` best of ``grid_points`` unit normals within ``grid_deg`` (deg) of
    ``-mean(a)``, local minima of the scan first. (For benchmarks: other solvers can
    be given the same starts.)"""

    def block(p, rot, mask):
        D, _, nc = _window_data(p, rot, mask)
        return jnp.transpose(_scan_starts(D, nc, grid_points, grid_deg, starts, local_minima), (2, 1, 0))

    return map_blocks(block, (p, rot, mask), chunk)


def fit_face_batch(
    p: Float[Array, "W M 3"],
    rot: Float[Array, "W M 3 3"],
    mask: Bool[Array, "W M"],
    *,
    grid_points: int = GRID_POINTS,
    grid_deg: float = GRID_DEG,
    starts: int = STARTS,
    iters: int = ITERS,
    radius0: float = RADIUS0,
    local_minima: bool = True,
    chunk: int = 128,
    prune: tuple[int, int] | None = PRUNE,
):
    """Fit model 2 (free plane, R, L) to every window; see the module docstring.

    Windows are processed ``chunk`` at a time (``lax.map``) so that the working set
    of a Newton iteration stays in cache.

    **Returns:** dict of (W,) / (W, 3) arrays: ``n`` fitted unit normals, ``d``, ``R``,
    ``L`` (m), ``cost`` (0.5 sum r^2, m^2), ``cond`` (column-normalised Jacobian),
    ``accepted`` (accepted Newton steps of the kept start), ``converged`` (bool: positive
    definite Hessian and Newton decrement below 1e-10 of the cost), ``finite`` (bool).
    """
    kw = dict(grid_points=grid_points, grid_deg=grid_deg, starts=starts, iters=iters, radius0=radius0,
              local_minima=local_minima, prune=prune)
    return map_blocks(lambda *a: _fit_face_lanes(*a, **kw), (p, rot, mask), chunk)


#: bytes of a cache line: :func:`_odd_line_pad` pads the Newton phase's lanes to an odd number
#: of them per row
CACHE_LINE = 64


def _odd_line_pad(lanes: int, itemsize: int) -> int:
    """Lanes to add to ``lanes`` so that one row of them (one sample of every lane) spans an
    odd number of whole cache lines.

    Each sum over a window's samples reads its (M, lanes) operands a column of M rows at a
    time; with rows a multiple of 4 kB apart (1,024 lanes of float64: 8 starts of 128
    windows) those rows fall in the same few sets of the L1 cache and evict each other, and
    compiled without YNNPACK (:mod:`contactjax.determinism`) the fit ran 3.5x slower
    (0.87 against 0.25 s on 1,500 windows, one core; ``benchmarks/README.md``, session 26).
    With an odd number of lines the rows spread over all the sets. Whole lines are also
    whole SIMD vectors.
    """
    per_line = max(1, CACHE_LINE // itemsize)
    n_lines = -(-lanes // per_line)
    return (n_lines + (1 - n_lines % 2)) * per_line - lanes


def _fit_face_lanes(
    p: Float[Array, "W M 3"],
    rot: Float[Array, "W M 3 3"],
    mask: Bool[Array, "W M"],
    *,
    grid_points: int = GRID_POINTS,
    grid_deg: float = GRID_DEG,
    starts: int = STARTS,
    iters: int = ITERS,
    radius0: float = RADIUS0,
    local_minima: bool = True,
    prune: tuple[int, int] | None = None,
):
    """:func:`fit_face_batch` on one chunk of windows, all lanes at once."""
    W, M = mask.shape
    D, pbar, nc = _window_data(p, rot, mask)
    P, A, w = D.P, D.A, D.w
    n0 = _scan_starts(D, nc, grid_points, grid_deg, starts, local_minima)  # (3, S, W)

    def newton(S, n_start, iters, carry=None):
        """``_newton`` on S starts of every window (lanes ``s W + w``), on lanes padded by
        :func:`_odd_line_pad` (copies of the last lane, cropped from the result)."""
        pad = _odd_line_pad(S * W, p.dtype.itemsize)
        data = _Data(
            pad_lanes(jnp.broadcast_to(P[:, :, None], (3, M, S, W)).reshape(3, M, S * W), pad),
            pad_lanes(jnp.broadcast_to(A[:, :, None], (3, M, S, W)).reshape(3, M, S * W), pad),
            pad_lanes(jnp.broadcast_to(w[:, None], (M, S, W)).reshape(M, S * W), pad),
        )
        if n_start is not None:
            n_start = pad_lanes(n_start.reshape(3, S * W), pad)
        if carry is not None:
            carry = jax.tree_util.tree_map(lambda x: pad_lanes(x, pad), carry)
        out = _newton(data, n_start, iters, radius0, carry=carry)
        return jax.tree_util.tree_map(lambda x: x[..., : S * W], out)

    S = starts
    if prune is None:
        out = newton(S, n0, iters)
    else:
        # all starts for a few iterations, then only the best ``keep`` of each window
        it_a, keep = prune
        out = newton(S, n0, it_a)
        fS = out["f"].reshape(S, W)
        fS = jnp.where(jnp.isfinite(fS), fS, jnp.inf)
        sel = []
        for _ in range(keep):
            k = jnp.argmin(fS, axis=0)
            sel.append(k)
            fS = jnp.where(jnp.arange(S)[:, None] == k[None, :], jnp.inf, fS)
        sel = jnp.stack(sel)  # (keep, W)

        def gather(x, sel=sel):
            x = x.reshape(x.shape[:-1] + (S, W))
            idx = jnp.broadcast_to(sel, x.shape[:-2] + sel.shape)
            return jnp.take_along_axis(x, idx, axis=-2).reshape(x.shape[:-2] + (keep * W,))

        carry = jax.tree_util.tree_map(gather, out)
        S = keep
        out = newton(S, None, iters - it_a, carry=carry)
    fS = out["f"].reshape(S, W)
    best = jnp.argmin(jnp.where(jnp.isfinite(fS), fS, jnp.inf), axis=0)

    def pick(x):  # (..., S * W) -> (..., W): the kept start of each window
        x = x.reshape(x.shape[:-1] + (S, W))
        return jnp.take_along_axis(x, jnp.broadcast_to(best, x.shape[:-2] + (1, W)), axis=-2)[..., 0, :]

    n = pick(out["n"])
    st = _linear(D, n)
    cond, md = _face_jacobian_cond(D, st, pbar)
    # converged: the Hessian is positive definite and a full Newton step would lower the
    # cost by less than 1e-10 of it (far below the 1e-6 the benchmark resolves)
    h11, h12, h22, g1, g2 = md["h11"], md["h12"], md["h22"], md["g1"], md["g2"]
    det = h11 * h22 - h12 * h12
    pd = (h11 > 0) & (det > 0)
    dec = 0.5 * (h22 * g1 * g1 - 2 * h12 * g1 * g2 + h11 * g2 * g2) / jnp.where(pd, det, 1.0)
    finite = jnp.isfinite(st["f"]) & jnp.all(jnp.isfinite(n), axis=0) & jnp.isfinite(st["R"]) & jnp.isfinite(st["L"])
    converged = pd & (dec <= 1e-10 * st["f"] + 1e-30)
    d = st["d"] + _dot3(n, pbar)
    return dict(n=n.T, d=d, R=st["R"], L=st["L"], cost=st["f"], cond=cond, accepted=pick(out["acc"]),
                converged=converged, finite=finite)
