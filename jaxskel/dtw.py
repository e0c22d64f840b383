"""Local costs, dynamic time warping and the cost matrix C of the end-node matching (paper §3.2,
eqs. 2-4), jitted.

:data:`LOCAL_COSTS` holds the local costs ``c(alpha, beta)`` of eq. 3 (the paper's ``|alpha - beta|``
and others, for ablations); :func:`dtw_cost` and :func:`soft_dtw_cost` warp two sequences;
:func:`cost_matrix` and :func:`cost_matrices` warp every row of ``D`` against every template row in
one vectorised call (``C`` of eq. 4); :func:`null_costs` is the template rows' cost against zeros,
the scale of the rejection rule.
"""

from __future__ import annotations

import functools
import inspect
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from jaxskel.errors import InputError, describe_array
from jaxskel.template_graph import TemplateDescriptors

_HIGHEST = jax.lax.Precision.HIGHEST  # GPUs would otherwise multiply float32 in TF32 (~1e-3 relative)


# ------------------------------------------------------------------------------------------------
# Local costs c(alpha, beta) of eq. 3


def _abs_cost(alpha, beta, param):
    return jnp.abs(alpha - beta)


def _squared_cost(alpha, beta, param):
    return (alpha - beta) ** 2


# Below 1 micrometre a sum of two distances is zero for the relative cost (no division by zero).
_RELATIVE_FLOOR = 1e-6


def _relative_cost(alpha, beta, param):
    return jnp.abs(alpha - beta) / jnp.maximum(alpha + beta, _RELATIVE_FLOOR)


def _huber_cost(alpha, beta, param):
    residual = jnp.abs(alpha - beta)
    delta = jnp.maximum(param, 1e-9)
    return jnp.where(residual <= delta, residual**2 / (2.0 * delta), residual - 0.5 * delta)


#: Local costs by name, for configs: each is ``c(alpha, beta, param) -> cost``, elementwise.
#: ``abs`` |a-b| (the paper's), ``squared`` (a-b)^2, ``relative`` |a-b|/(a+b) (0 when both are 0),
#: ``huber`` the Huber loss divided by its ``delta = param`` (metres): (a-b)^2/(2 delta) within delta,
#: |a-b| - delta/2 beyond, so it tends to ``abs`` for large differences. Add entries to extend.
LOCAL_COSTS: dict[str, Callable] = {
    "abs": _abs_cost,
    "squared": _squared_cost,
    "relative": _relative_cost,
    "huber": _huber_cost,
}


def resolve_cost(cost: str | Callable) -> Callable:
    """The local cost as ``c(alpha, beta, param)``: a name of :data:`LOCAL_COSTS` or a callable.

    A callable may take ``(alpha, beta)`` or ``(alpha, beta, param)``; it must be elementwise and
    written with ``jax.numpy``. Pass the same callable object each time, or every call recompiles.
    """
    if isinstance(cost, str):
        if cost not in LOCAL_COSTS:
            raise InputError(f"cost: expected one of {sorted(LOCAL_COSTS)} or a callable, got {cost!r}")
        return LOCAL_COSTS[cost]
    if not callable(cost):
        raise InputError(f"cost: expected a name in {sorted(LOCAL_COSTS)} or a callable, got {type(cost).__name__}")
    try:
        n_args = len(inspect.signature(cost).parameters)
    except (TypeError, ValueError):
        n_args = 3
    if n_args == 2:
        return lambda alpha, beta, param: cost(alpha, beta)
    return cost


# ------------------------------------------------------------------------------------------------
# Dynamic time warping (eqs. 2-3)


def _min2(x, y, gamma):
    """min(x, y) (hard DTW, ``gamma`` None) or the soft minimum -gamma log(exp(-x/gamma) + exp(-y/gamma))."""
    if gamma is None:
        return jnp.minimum(x, y)
    return -gamma * jnp.logaddexp(-x / gamma, -y / gamma)


# Hard prefix minima of up to this many entries are a running minimum unrolled row by row: each
# step is one small elementwise op over the whole batch, several times faster on XLA CPU than an
# (n x n) masked reduction or a scan (min is exact, so every method gives the same bits). Soft
# minima of up to _TRIANGLE_MAX entries use the masked reduction; longer sequences a scan.
_RUNNING_MAX = 16
_TRIANGLE_MAX = 64
_UNROLL_COLUMNS = 16


def _prefix_min(v: Float[Array, A * batch], gamma) -> Float[Array, A * batch]:
    """out[i] = (soft) min of v[0..i], along the first axis (the trailing axes are a batch)."""
    n = v.shape[0]
    if gamma is None:
        if n <= _RUNNING_MAX:
            out = [v[0]]
            for i in range(1, n):
                out.append(jnp.minimum(out[-1], v[i]))
            return jnp.stack(out)
        return jax.lax.cummin(v, axis=0)
    if n <= _TRIANGLE_MAX:  # reduced along the last axis, so the sums keep their float order
        lower = jnp.arange(n)[None, :] <= jnp.arange(n)[:, None]
        last = jnp.moveaxis(v, 0, -1)[..., None, :]
        masked = jnp.where(lower.reshape((1,) * (v.ndim - 1) + (n, n)), last, jnp.inf)
        return jnp.moveaxis(-gamma * jax.nn.logsumexp(-masked / gamma, axis=-1), -1, 0)
    return -gamma * jax.lax.cumlogsumexp(-v / gamma, axis=0)


def _dtw_table(local: Float[Array, "A B *batch"], gamma) -> Float[Array, "A+1 B+1 *batch"]:
    """The whole matrix W of eqs. 2-3 for a local cost matrix ``local[i, j] = c(a_i, b_j)``.

    Column by column: with ``q_i = min(W(i-1, j-1), W(i, j-1))`` the recurrence down a column is
    ``W(i, j) = c_ij + min(q_i, W(i-1, j))``, whose solution is ``W(i, j) = P_i + min_{k<=i}(q_k -
    P_{k-1})`` with ``P`` the prefix sums of ``c_.j``: one vectorised prefix minimum per column
    instead of a cell-by-cell loop. The soft minimum (log-sum-exp) is associative too, so soft-DTW
    uses the same identity. (Differences of prefix sums cost ~1e-7 relative in float32.)

    Trailing axes of ``local`` are a batch of independent tables: the sequence axes lead so that
    every step works on contiguous rows of the whole batch (vmap would put them last, where XLA
    CPU's small strided loops are several times slower).
    """
    n_a, n_b, batch = local.shape[0], local.shape[1], local.shape[2:]
    inf = jnp.full((1,) + batch, jnp.inf, local.dtype)
    lower = (jnp.arange(n_a)[None, :] <= jnp.arange(n_a)[:, None]).astype(local.dtype)
    # P_i per column (XLA CPU cumsum is slow), as one (n_a, n_a) x (n_a, everything else) product.
    sums = jnp.matmul(lower, local.reshape(n_a, -1), precision=_HIGHEST).reshape(local.shape)
    column_0 = jnp.concatenate([jnp.zeros((1,) + batch, local.dtype), jnp.full((n_a,) + batch, jnp.inf, local.dtype)])
    column_1 = jnp.concatenate([inf, sums[:, 0]])  # W(i, 1): only the path straight down

    def column(previous, inputs):
        costs, prefix = inputs
        q = _min2(previous[:-1], previous[1:], gamma)
        current = jnp.concatenate([inf, prefix + _prefix_min(q - (prefix - costs), gamma)])
        return current, current

    if n_b <= _UNROLL_COLUMNS:  # a Python loop: no while loop in the compiled code
        columns = [column_0, column_1]
        for j in range(1, n_b):
            columns.append(column(columns[-1], (local[:, j], sums[:, j]))[0])
        return jnp.stack(columns, axis=1)
    _, rest = jax.lax.scan(column, column_1, (jnp.moveaxis(local[:, 1:], 1, 0), jnp.moveaxis(sums[:, 1:], 1, 0)))
    return jnp.moveaxis(jnp.concatenate([column_0[None], column_1[None], rest], axis=0), 0, 1)


def _dtw_value(a, b, a_len, b_len, cost_fn, cost_param, gamma):
    local = cost_fn(a[:, None], b[None, :], cost_param)
    table = _dtw_table(local, gamma)
    return table[a_len, b_len]


@functools.partial(jax.jit, static_argnames=("cost",))
def _dtw_jit(a, b, a_len, b_len, cost, cost_param, gamma):
    a, b = jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32)
    cost_param = jnp.asarray(cost_param, jnp.float32)
    gamma = None if gamma is None else jnp.asarray(gamma, jnp.float32)
    return _dtw_value(
        a, b, jnp.asarray(a_len, jnp.int32), jnp.asarray(b_len, jnp.int32), resolve_cost(cost), cost_param, gamma
    )


def dtw_cost(
    a: Float[ArrayLike, A],
    b: Float[ArrayLike, B],
    a_len: int | Int[ArrayLike, ""] | None = None,
    b_len: int | Int[ArrayLike, ""] | None = None,
    cost: str | Callable = "abs",
    cost_param: float | Float[ArrayLike, ""] = 0.05,
    gamma: float | Float[ArrayLike, ""] | None = None,
) -> Float[Array, ""]:
    """DTW matching cost ``W(a_len, b_len)`` of eqs. 2-3 (jitted).

    ``W(0,0) = 0``, ``W(i,0) = W(0,j) = inf``, ``W(i,j) = c(a_i, b_j) + min(W(i-1,j-1), W(i-1,j),
    W(i,j-1))``. ``a_len``/``b_len`` (default: the full lengths) read a shorter prefix of a padded
    sequence; entries past them are ignored. ``cost``: a name of :data:`LOCAL_COSTS` or a callable
    (see :func:`resolve_cost`); ``cost_param``: its parameter (Huber's delta, metres; default 0.05).
    ``gamma`` (default None = hard DTW): temperature of the soft minimum ``-gamma log sum exp(-x/gamma)``
    of soft-DTW (differentiable; gamma -> 0 gives the hard DTW; traced, so a sweep does not recompile).
    """
    # Arrays and Python scalars go to jit as they are: converting them here costs more than the DTW.
    a = a if hasattr(a, "shape") else np.asarray(a, np.float32)
    b = b if hasattr(b, "shape") else np.asarray(b, np.float32)
    if np.ndim(a) != 1 or np.ndim(b) != 1 or np.shape(a)[0] == 0 or np.shape(b)[0] == 0:
        raise InputError(f"a, b: expected two non-empty 1-D sequences, got {describe_array(a)} and {describe_array(b)}")
    a_len = np.shape(a)[0] if a_len is None else a_len
    b_len = np.shape(b)[0] if b_len is None else b_len
    resolve_cost(cost)  # raises a clear error for a bad name before tracing
    return _dtw_jit(a, b, a_len, b_len, cost, cost_param, gamma)


def soft_dtw_cost(
    a: Float[ArrayLike, A],
    b: Float[ArrayLike, B],
    gamma: float | Float[ArrayLike, ""],
    a_len: int | Int[ArrayLike, ""] | None = None,
    b_len: int | Int[ArrayLike, ""] | None = None,
    cost: str | Callable = "abs",
    cost_param: float | Float[ArrayLike, ""] = 0.05,
) -> Float[Array, ""]:
    """Soft-DTW: :func:`dtw_cost` with the soft minimum of temperature ``gamma`` (metres for ``abs``)."""
    return dtw_cost(a, b, a_len, b_len, cost, cost_param, gamma)


# ------------------------------------------------------------------------------------------------
# The cost matrix C (eq. 4)


def cost_matrices(
    matrices: Float[ArrayLike, "K N N"],
    count: Int[ArrayLike, ""],
    rows: Float[ArrayLike, "K 5 5"],
    cost: str | Callable,
    cost_param: ArrayLike,
    gamma: ArrayLike | None,
) -> Float[Array, "K N 5"]:
    """C of eq. 4 for a batch (traceable, not jitted itself): ``matrices`` (K, N, N), the first
    ``count`` rows and columns real, against the template ``rows`` (K, 5, 5); ``cost``,
    ``cost_param`` and ``gamma`` as in :func:`dtw_cost`. Rows past ``count`` are ``inf``."""
    cost_fn = resolve_cost(cost)
    matrices = jnp.asarray(matrices, jnp.float32)
    count = jnp.asarray(count, jnp.int32)
    cost_param = jnp.asarray(cost_param, jnp.float32)
    gamma = None if gamma is None else jnp.asarray(gamma, jnp.float32)
    # local[a, b, k, i, j] = c(D_k[i, a], D'_k[j, b]): row i of D warped against template row j.
    graph_rows = jnp.transpose(matrices, (2, 0, 1))[:, None, :, :, None]
    template_rows = jnp.transpose(rows, (2, 0, 1))[None, :, :, None, :]
    local = cost_fn(graph_rows, template_rows, cost_param)
    costs = _dtw_table(local, gamma)[count, -1]  # W(count, 5): the whole template row is matched
    real = jnp.arange(matrices.shape[1]) < count
    return jnp.where(real[None, :, None], costs, jnp.inf)


def _cost_matrix(end_matrix, count, rows, cost, cost_param, gamma):
    return cost_matrices(jnp.asarray(end_matrix, jnp.float32)[None], count, rows[None], cost, cost_param, gamma)[0]


_cost_matrix_jit = jax.jit(_cost_matrix, static_argnames=("cost",))


def cost_matrix(
    end_matrix: Float[ArrayLike, "N N"],
    count: int | Int[ArrayLike, ""],
    template: TemplateDescriptors,
    cost: str | Callable = "abs",
    cost_param: float | Float[ArrayLike, ""] = 0.05,
    gamma: float | Float[ArrayLike, ""] | None = None,
) -> Float[Array, "N 5"]:
    """C of eq. 4 (jitted, all pairs in one vectorised call): ``C[i, j] = mc(D_i, D'_j)``.

    Row ``i`` of ``end_matrix`` (``D``, its first ``count`` entries) is warped against the template
    row of ``END_JOINTS[j]`` (columns in END_JOINTS order). Rows past ``count`` are ``inf``. ``cost``,
    ``cost_param`` and ``gamma`` as in :func:`dtw_cost`.
    """
    resolve_cost(cost)
    return _cost_matrix_jit(end_matrix, count, template.rows, cost, cost_param, gamma)


def null_costs(rows: Float[ArrayLike, "5 5"], cost: str | Callable, cost_param: ArrayLike) -> Float[Array, 5]:
    """Per template joint: the summed local cost of its row of ``rows`` against zeros (traceable).

    It is the cost of matching the row to a graph collapsed to a point: the scale of the rejection
    rule (:func:`jaxskel.assign.reject`), in the units of the local cost."""
    cost_fn = resolve_cost(cost)
    return jnp.sum(cost_fn(rows, jnp.zeros_like(rows), cost_param), axis=1)
