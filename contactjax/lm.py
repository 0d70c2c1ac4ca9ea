"""Levenberg–Marquardt for one small nonlinear least-squares problem, in JAX.

Write the single problem, batch it with ``jax.vmap``: under ``vmap`` the
``while_loop`` runs until the slowest lane stops and finished lanes keep their
state, so every lane has its own damping and iteration count. Jacobians come
from ``jax.jacfwd`` unless the caller gives one in closed form; the condition number is that of the column-normalised
Jacobian's singular values (invariant to the parameters' units).
"""

from __future__ import annotations

from typing import Any, Callable

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

#: Status codes of :class:`LMResult`.
CONVERGED, MAX_ITERATIONS, NONFINITE, STALLED = 0, 1, 2, 3
#: Default stopping tolerances (relative step, relative cost decrease, gradient
#: infinity norm) and initial relative damping of :func:`levenberg_marquardt`.
XTOL, FTOL, GTOL, LAMBDA0 = 1e-10, 1e-12, 1e-14, 1e-3


class LMResult(eqx.Module):
    """Solution of one least-squares problem.

    **Fields:**
    - `x`: (P,) parameters at the solution.
    - `cost`: ``0.5 * sum(r**2)`` at ``x`` (units of the residuals squared).
    - `residuals`: (M,) residual vector at ``x``.
    - `jac`: (M, P) Jacobian at ``x``.
    - `iterations`: number of LM iterations taken.
    - `status`: ``CONVERGED`` (0), ``MAX_ITERATIONS`` (1), ``NONFINITE`` (2) or
      ``STALLED`` (3, damping grew without a successful step).
    - `cond`: condition number of the column-normalised Jacobian (``inf`` when
      rank deficient).
    """

    x: Float[Array, " P"]
    cost: Float[Array, ""]
    residuals: Float[Array, " M"]
    jac: Float[Array, "M P"]
    iterations: Int[Array, ""]
    status: Int[Array, ""]
    cond: Float[Array, ""]


#: most columns for which :func:`condition_number` takes the singular values of a
#: window-sized Jacobian (at most 512 rows) from :func:`jacobi_singular_values`; its sweeps
JACOBI_MAX_P, JACOBI_SWEEPS = 8, 6


def condition_number(jac: Float[Array, "M P"]) -> Float[Array, ""]:
    """Condition number (largest / smallest singular value) of ``jac`` with unit-norm columns.

    A zero column or a rank-deficient Jacobian gives ``inf``. The singular values come
    from :func:`jacobi_singular_values` for window-sized Jacobians (at most 512 rows
    and ``JACOBI_MAX_P`` columns), else from LAPACK's SVD (after a QR when tall).
    """
    m, p = jac.shape
    norms = jnp.linalg.norm(jac, axis=0)
    ok = norms > 0
    js = jac / jnp.where(ok, norms, 1.0)
    # tall Jacobians (pooled fits) go through QR first: the singular values of the small
    # (P, P) factor are those of ``js``, and LAPACK's SVD of a tall (M, P) matrix takes
    # M x M scratch space on the CPU (60 GB for the pooled fit of a 2e5-sample trial).
    # Window-sized problems skip LAPACK: under vmap on the CPU it is a loop of tiny calls
    # (~20 % of the face window fits), and batched QR coincided with XLA CPU executions
    # that never completed (see benchmarks/README.md). The same arithmetic with the windows
    # laid out problem-last ran faster still (3.0 against 4.9 ms for a trial's face windows)
    # but rounded differently with one thread than with two (XLA splits large loops across
    # its threads), so a batch's result files depended on how many processes ran it.
    if m > 512:
        s = jnp.linalg.svd(jnp.linalg.qr(js, mode="r"), compute_uv=False)
    elif p <= JACOBI_MAX_P:
        s = jacobi_singular_values(js)
    else:
        s = jnp.linalg.svd(js, compute_uv=False)
    smax, smin = jnp.max(s), jnp.min(s)
    # fewer rows than columns: the missing singular values are zero
    good = (m >= p) & jnp.all(ok) & (smin > smax * 1e-15) & jnp.all(jnp.isfinite(s))
    return jnp.where(good, smax / jnp.where(good, smin, 1.0), jnp.inf)


def jacobi_singular_values(a: Float[Array, "M P"], sweeps: int = JACOBI_SWEEPS) -> Float[Array, " P"]:
    """Singular values of a small ``a``, unordered: Householder's triangular factor (when
    ``M > P``), then one-sided (Hestenes) Jacobi.

    Each sweep rotates every pair of columns to be orthogonal; the singular values
    are then the columns' norms. Elementwise code over the (static, small) number
    of columns, so it vectorises where a LAPACK SVD is one call per problem.
    Convergence is quadratic: for up to 8 columns of a matrix with unit-norm
    columns, 6 sweeps agree with LAPACK's SVD to ``eps * cond`` relative (the
    rounding of either; tested in ``tests/test_lm.py``). Non-finite input gives
    non-finite output.
    """
    p = a.shape[1]
    cols = [a[:, i] for i in range(p)]
    if a.shape[0] > p:
        cols = _householder_cols(cols)
    pairs = [(i, j) for i in range(p) for j in range(i + 1, p)]

    def sweep(_, cols):
        cols = list(cols)
        for i, j in pairs:
            x, y = cols[i], cols[j]
            al, be, ga = jnp.sum(x * x), jnp.sum(y * y), jnp.sum(x * y)
            rotate = ga != 0
            zeta = (be - al) / (2.0 * jnp.where(rotate, ga, 1.0))
            # the smaller root of t^2 + 2 zeta t - 1 = 0: the rotation by at most 45 degrees
            t = jnp.where(zeta == 0, 1.0, jnp.sign(zeta) / (jnp.abs(zeta) + jnp.sqrt(1.0 + zeta * zeta)))
            t = jnp.where(rotate, t, 0.0)
            c = 1.0 / jnp.sqrt(1.0 + t * t)
            sn = c * t
            cols[i], cols[j] = c * x - sn * y, sn * x + c * y
        return tuple(cols)

    cols = jax.lax.fori_loop(0, sweeps, sweep, tuple(cols))
    return jnp.stack([jnp.sqrt(jnp.sum(c * c)) for c in cols])


def householder_r(a: Float[Array, "M P"]) -> Float[Array, "P P"]:
    """The (P, P) triangular factor ``R`` of ``a = Q R`` (M >= P) by Householder reflections,
    elementwise (its singular values are ``a``'s; the rows' signs are not normalised)."""
    return jnp.stack(_householder_cols([a[:, i] for i in range(a.shape[1])]), axis=1)


def _householder_cols(cols):
    """:func:`householder_r` on the list of ``a``'s (M,) columns; returns R's (P,) columns."""
    m, p = cols[0].shape[0], len(cols)
    rows = jnp.arange(m)
    cols = list(cols)
    for k in range(p):
        x = jnp.where(rows >= k, cols[k], 0.0)
        norm = jnp.sqrt(jnp.sum(x * x))
        alpha = jnp.where(x[k] >= 0, -norm, norm)
        v = x.at[k].add(-alpha)
        vv = jnp.sum(v * v)
        beta = jnp.where(vv > 0, 2.0 / jnp.where(vv > 0, vv, 1.0), 0.0)
        for j in range(k, p):
            cols[j] = cols[j] - v * (beta * jnp.sum(v * cols[j]))
    return [c[:p] for c in cols]


#: rows of a Jacobian up to which :func:`gram` is one matrix product
GRAM_ROWS = 2048


def gram(j: Float[Array, "M P"]) -> Float[Array, "P P"]:
    """``J^T J``, with the same value whatever the number of CPU threads.

    XLA's CPU backend splits the long contraction of a tall ``J^T J`` (from ~8,000 rows by
    8 columns, ~100,000 by 1) across its threads, so its last bits depended on how many
    cores the process had: a trial analysed in a process pinned to one core (``batch
    --processes 2``) came out differently from the same trial in a process with two
    (``benchmarks/README.md``, session 22). Up to ``GRAM_ROWS`` rows this is ``j.T @ j``;
    above, the rows are taken in chunks of ``GRAM_ROWS`` (each chunk's product in one
    piece), whose products are then added pairwise in a fixed order.
    """
    m = j.shape[0]
    if m <= GRAM_ROWS:
        return j.T @ j
    c = m // GRAM_ROWS
    head = j[: c * GRAM_ROWS].reshape(c, GRAM_ROWS, j.shape[1])
    parts = jnp.einsum("cmp,cmq->cpq", head, head)
    if c * GRAM_ROWS < m:
        tail = j[c * GRAM_ROWS :]
        parts = jnp.concatenate([parts, (tail.T @ tail)[None]])
    while parts.shape[0] > 1:  # a fixed tree of elementwise adds
        h = parts.shape[0] // 2
        pair = parts[:h] + parts[h : 2 * h]
        parts = jnp.concatenate([pair, parts[2 * h :]]) if parts.shape[0] % 2 else pair
    return parts[0]


def solve_small(a: Float[Array, "P P"], b: Float[Array, " P"], rank_rtol: float | None = None) -> Float[Array, " P"]:
    """``a^{-1} b`` by Gaussian elimination unrolled over the (static, small) size.

    For the damped normal equations of LM (symmetric, positive definite for
    Gauss-Newton). Elementwise code instead of a LAPACK call per problem, which
    under ``vmap`` on CPU is a loop of tiny calls. A zero pivot gives non-finite
    output, which LM treats as a rejected step. Sizes above 8 use
    ``jnp.linalg.solve``.

    ``rank_rtol``: for a symmetric positive semi-definite ``a`` (normal equations), treat it
    as singular when a pivot is at most ``rank_rtol`` times its diagonal entry before the
    elimination (what is left of that column once the earlier ones are projected out is
    then rounding noise): every entry of the answer is NaN. Without it (``None``) only an
    exact zero pivot gives non-finite output, and a pivot at rounding level gives finite
    noise, whichever way the rounding of ``a`` fell.
    """
    p = a.shape[0]
    if p > 8:
        if rank_rtol is not None:
            raise ValueError("solve_small: rank_rtol needs at most 8 unknowns")
        return jnp.linalg.solve(a, b)
    m = [[a[i, k] for k in range(p)] + [b[i]] for i in range(p)]
    singular = False
    for k in range(p):
        if rank_rtol is not None:
            singular = singular | ~(m[k][k] > rank_rtol * a[k, k])
        inv = 1.0 / m[k][k]
        for i in range(k + 1, p):
            f = m[i][k] * inv
            m[i] = [m[i][c] - f * m[k][c] if c > k else m[i][c] for c in range(p + 1)]
    x = [None] * p
    for i in reversed(range(p)):
        acc = m[i][p]
        for c in range(i + 1, p):
            acc = acc - m[i][c] * x[c]
        x[i] = acc / m[i][i]
    out = jnp.stack(x)
    return out if rank_rtol is None else jnp.where(singular, jnp.nan, out)


def levenberg_marquardt(
    fn: Callable[[Float[Array, " P"], Any], Float[Array, " M"]],
    x0: Float[Array, " P"],
    args: Any = None,
    *,
    max_iter: int = 50,
    xtol: float = XTOL,
    ftol: float = FTOL,
    gtol: float = GTOL,
    lambda0: float = LAMBDA0,
    hessian: str = "gauss-newton",
    jac: Callable[[Float[Array, " P"], Any], Float[Array, "M P"]] | None = None,
    free: Bool[Array, " P"] | None = None,
) -> LMResult:
    """Minimise ``0.5 * |fn(x, args)|^2`` from ``x0`` by Levenberg–Marquardt.

    Marquardt's diagonal scaling (running maximum of ``diag(J^T J)``, as MINPACK)
    and Nielsen's damping update. Masked residuals should be returned as zeros
    by ``fn``. ``max_iter`` is static: a fixed budget, so a batch of problems
    has a bounded cost.

    **Arguments:**
    - `fn`: residual function ``(x, args) -> (M,)``.
    - `x0`: (P,) initial parameters.
    - `args`: any pytree passed through to ``fn``.
    - `max_iter`, `xtol`, `ftol`, `gtol`: iteration budget and stopping tolerances
      (relative step, relative cost decrease, infinity norm of the gradient).
    - `lambda0`: initial damping relative to the scaled Hessian.
    - `hessian`: ``"gauss-newton"`` (``J^T J``, the classic LM) or ``"exact"``
      (``J^T J + sum_i r_i grad^2 r_i``, second derivatives by ``jax.jacfwd``):
      a damped Newton method that converges quadratically on large-residual
      problems, where the residuals' curvature matters and Gauss-Newton crawls
      (small P only: the second derivatives cost M P^2). An indefinite Hessian
      is handled by the damping: steps whose quadratic model predicts no
      decrease are rejected and the damping grows.
    - `jac`: the Jacobian ``(x, args) -> (M, P)`` of ``fn`` in closed form; default
      ``jax.jacfwd(fn)``. Worth it where the residuals are cheap and forward-mode
      autodiff's P tangent passes are most of an iteration (the face model:
      :func:`contactjax.estimate.face_jacobian`).
    - `free`: (P,) bool, the parameters to fit (default all); the others stay at ``x0``.
      Their rows and columns of ``J^T J`` and ``J^T r`` are zeroed (with the exact Hessian,
      their Jacobian columns), so the damped normal equations decouple and their steps are
      exactly zero, and the relative-step test measures only the free
      ones: the iterations of the fit of the free parameters alone, with the mask an
      array rather than a static choice, so one compiled program serves every subset.
      The result's ``jac`` has the zero columns (``cond`` is then ``inf``).

    **Returns:** an :class:`LMResult`; never raises for a bad problem (status says).
    """
    start, body, finish = _lm_parts(fn, args, xtol, ftol, gtol, lambda0, hessian, jac, free)
    out = jax.lax.while_loop(lambda s: s["first"] | ((s["it"] < max_iter) & (~s["done"])), body, start(x0))
    return finish(out)


def step_outcome(cost, cost_new, pred, finite, small_step, grad_new_max, lam, nu, ftol, gtol, eps, first=False):
    """What one LM iteration decides about its trial step, elementwise (one problem, or every
    lane of :mod:`contactjax.lmlanes` at once): Nielsen's gain-ratio test and damping update
    and the stopping tests, written once for both.

    ``cost`` and ``cost_new``: half the sum of squared residuals at the current point and the
    trial point; ``pred``: the model's predicted decrease; ``finite``: whether the step and
    ``cost_new`` are finite; ``small_step``: whether the step is below the ``xtol`` test;
    ``grad_new_max``: the largest ``|J^T r|`` entry at the trial point; ``lam``, ``nu``: the
    damping and its growth factor; ``eps``: the parameters' machine epsilon; ``first``: the
    loop's first pass, which evaluates the start (a zero step): always taken, the damping
    kept, converged when the gradient there is already below ``gtol``, never stalled.
    **Returns:** ``(accept, lam, nu, converged, stalled)``, the damping pair already updated
    for the next iteration (shrunk on acceptance, grown by ``nu`` otherwise).
    """
    actual = cost - cost_new
    rho = jnp.where(pred > 0, actual / jnp.where(pred > 0, pred, 1.0), -1.0)
    accept = finite & (rho > 1e-4)
    lam_acc = lam * jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
    small_dec = actual <= ftol * cost
    small_grad = grad_new_max <= gtol
    converged = accept & (small_step | small_dec | small_grad)
    # a rejected step whose predicted decrease is below the cost's rounding
    # error means we are at the minimum to working precision (MINPACK's test;
    # |pred|: with an exact, indefinite Hessian a negative pred is a bad step)
    lost_in_rounding = (~accept) & finite & (jnp.abs(pred) <= 64 * eps * cost)
    converged = converged | lost_in_rounding
    stalled = (~accept) & (~lost_in_rounding) & ((lam * nu > 1e16) | small_step)
    lam_next = jnp.where(accept, lam_acc, lam * nu)
    nu_next = jnp.where(accept, 2.0, nu * 2.0)
    return (
        accept | first,
        jnp.where(first, lam, lam_next),
        jnp.where(first, nu, nu_next),
        jnp.where(first, small_grad, converged),
        stalled & ~jnp.asarray(first),
    )


def _lm_parts(fn, args, xtol, ftol, gtol, lambda0, hessian, jac, free):
    """``(start(x0) -> state, body(state) -> state, finish(state) -> LMResult)`` of one problem.

    `levenberg_marquardt` is ``finish(while_loop(first or (it < max_iter and not done), body,
    start(x0)))``. ``start`` evaluates nothing: the loop's first pass (``first``) evaluates
    the residuals and the model at ``x0`` with the body's own code (a zero step, accepted,
    not counted as an iteration), so the residual and Jacobian functions appear in the
    compiled loop once rather than also before it: a pooled joint fit's program has 3,379
    StableHLO lines instead of 5,748 and compiles in 3.5 s instead of 4.4 s.
    """
    if hessian not in ("gauss-newton", "exact"):
        raise ValueError(f"hessian must be 'gauss-newton' or 'exact', got {hessian!r}")
    jac_fn = jax.jacfwd(fn) if jac is None else jac
    if free is not None:
        free = jnp.asarray(free, bool)
    jac_masked = jac_fn if free is None else (lambda x, a: jnp.where(free, jac_fn(x, a), 0.0))
    hess_fn = jax.jacfwd(jac_masked) if hessian == "exact" else None  # second derivatives: exact only
    # Gauss-Newton with `free`: the iterations use the whole Jacobian and zero the held rows
    # and columns of J^T J and J^T r (P x P: the same sums, without an M x P masked copy)
    mask_late = free is not None and hessian == "gauss-newton"
    jac_iter = jac_fn if mask_late else jac_masked

    def xnorm(x):
        return jnp.linalg.norm(x if free is None else jnp.where(free, x, 0.0))

    def model(x, r, j):
        """(model Hessian, gradient, diag(J^T J)) at ``x`` of the free parameters."""
        jtj = gram(j)
        a = jtj
        if hessian == "exact":
            a = a + jnp.einsum("m,mpq->pq", r, hess_fn(x, args))
        g = j.T @ r
        scale = jnp.diag(jtj)
        if mask_late:
            a = jnp.where(free[:, None] & free[None, :], a, 0.0)
            g, scale = jnp.where(free, g, 0.0), jnp.where(free, scale, 0.0)
        return a, g, scale

    def start(x0):
        x0 = jnp.asarray(x0)
        if not jnp.issubdtype(x0.dtype, jnp.floating):
            x0 = x0.astype(float)
        r0 = jax.eval_shape(lambda x: fn(x, args), x0)
        p = x0.shape[0]
        zero = jnp.zeros((), x0.dtype)
        return dict(
            x=x0,
            r=jnp.zeros(r0.shape, r0.dtype),
            a=jnp.zeros((p, p), x0.dtype),
            g=jnp.zeros((p,), x0.dtype),
            cost=zero,
            lam=jnp.asarray(lambda0, x0.dtype),
            nu=jnp.asarray(2.0, x0.dtype),
            scale=jnp.zeros((p,), x0.dtype),
            it=jnp.asarray(0),
            done=jnp.asarray(False),
            status=jnp.asarray(CONVERGED),
            first=jnp.asarray(True),
        )

    def body(state):
        x, r, a, g, cost, lam, nu, scale = (
            state[k] for k in ("x", "r", "a", "g", "cost", "lam", "nu", "scale")
        )
        first = state["first"]  # the pass that evaluates x0: a zero step, taken
        dscale = jnp.where(scale > 0, scale, 1.0)
        dx = jnp.where(first, 0.0, solve_small(a + lam * jnp.diag(dscale), -g))
        x_new = jnp.where(first, x, x + dx)
        r_new = fn(x_new, args)
        cost_new = 0.5 * jnp.dot(r_new, r_new)
        pred = -(jnp.dot(g, dx) + 0.5 * dx @ a @ dx)
        finite = jnp.isfinite(cost_new) & jnp.all(jnp.isfinite(dx))
        # derivatives at the trial point only: a rejected step keeps (a, g) of x
        a_new, g_new, scale_new = model(x_new, r_new, jac_iter(x_new, args))
        small_step = jnp.linalg.norm(dx) <= xtol * (xnorm(x) + xtol)
        grad_max = jnp.max(jnp.abs(g_new))
        accept, lam_next, nu_next, converged, stalled = step_outcome(
            cost, cost_new, pred, finite, small_step, grad_max, lam, nu, ftol, gtol,
            jnp.finfo(x.dtype).eps, first,
        )
        status = jnp.where(converged, CONVERGED, jnp.where(stalled, STALLED, MAX_ITERATIONS))
        return dict(
            x=jnp.where(accept, x_new, x),
            r=jnp.where(accept, r_new, r),
            a=jnp.where(accept, a_new, a),
            g=jnp.where(accept, g_new, g),
            cost=jnp.where(accept, cost_new, cost),
            lam=lam_next,
            nu=nu_next,
            scale=jnp.where(first, scale_new, jnp.where(accept, jnp.maximum(scale, scale_new), scale)),
            it=state["it"] + jnp.where(first, 0, 1),
            done=converged | stalled,
            status=jnp.where(first, CONVERGED, status),
            first=jnp.zeros_like(first),
        )

    def finish(out):
        # the Jacobian at the solution, evaluated once here rather than carried (and
        # selected, M x P) through every iteration
        jac_x = jac_masked(out["x"], args)
        return lm_result(out["x"], out["cost"], out["r"], jac_x, out["it"], out["status"])

    return start, body, finish


def lm_result(x, cost, residuals, jac, iterations, status) -> LMResult:
    """The :class:`LMResult` of an LM run that stopped at ``x`` (P,) with ``cost``, ``residuals``
    (M,) and ``jac`` (M, P) there, after ``iterations`` with the loop's ``status``: non-finite
    values give ``NONFINITE``, and a stall with a tiny gradient counts as converged."""
    finite = jnp.isfinite(cost) & jnp.all(jnp.isfinite(x))
    status = jnp.where(
        ~finite,
        NONFINITE,
        jnp.where(
            (status == STALLED) & (jnp.max(jnp.abs(jac.T @ residuals)) <= 1e-8 * (1.0 + cost)),
            CONVERGED,
            status,
        ),
    )
    return LMResult(
        x=x, cost=cost, residuals=residuals, jac=jac, iterations=iterations, status=status,
        cond=condition_number(jac),
    )


def gauss_newton_covariance(
    result: LMResult, n_active: Int[Array, ""] | int
) -> tuple[Float[Array, "P P"], Float[Array, ""]]:
    """Parameter covariance ``s^2 (J^T J)^{-1}`` with ``s^2 = 2 cost / (m - P)``.

    **Returns:** ``(covariance (P, P), s)`` where ``s`` is the residual standard
    deviation estimate (units of the residuals).
    """
    p = result.x.shape[0]
    dof = jnp.maximum(jnp.asarray(n_active) - p, 1)
    s2 = 2.0 * result.cost / dof
    jtj = gram(result.jac)
    cov = s2 * jnp.linalg.pinv(jtj)
    return cov, jnp.sqrt(s2)
