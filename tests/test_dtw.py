"""Local costs, DTW, soft-DTW and the cost matrix (dtw.py, eqs. 2-4) against a NumPy DTW, dtaidistance
and finite differences.

The synthetic body graphs and the references are those of test_match.py.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
from test_match import DTW_ATOL, DTW_RTOL, FD_STEP, FD_TOL, adult_template, dtw_reference

COST_REFERENCES = {
    "abs": lambda x, y: abs(x - y),
    "squared": lambda x, y: (x - y) ** 2,
    "relative": lambda x, y: abs(x - y) / max(x + y, 1e-6),
    "huber": lambda x, y, d=0.05: (x - y) ** 2 / (2 * d) if abs(x - y) <= d else abs(x - y) - d / 2,
}


@pytest.mark.parametrize("cost", sorted(COST_REFERENCES))
@pytest.mark.parametrize("seed", range(3))
def test_dtw_equals_numpy_reference(cost, seed):
    from jaxskel import dtw

    rng = np.random.default_rng(seed)
    for n, m in [(1, 1), (1, 5), (7, 5), (16, 5), (3, 11), (23, 17), (80, 70)]:
        a, b = rng.uniform(0, 2.5, n), rng.uniform(0, 2.5, m)
        a[rng.integers(0, n)] = 0.0  # a row of D holds its own zero
        want = dtw_reference(a, b, COST_REFERENCES[cost])
        got = float(dtw.dtw_cost(a, b, cost=cost))
        np.testing.assert_allclose(got, want, rtol=DTW_RTOL, atol=DTW_ATOL)


def test_dtw_reads_a_padded_prefix():
    from jaxskel import dtw

    rng = np.random.default_rng(7)
    a, b = rng.uniform(0, 2, 16), rng.uniform(0, 2, 5)
    for n in (1, 4, 9, 16):
        padded = np.concatenate([a[:n], rng.uniform(-5, 5, 16 - n)])
        np.testing.assert_allclose(
            float(dtw.dtw_cost(padded, b, a_len=n)), dtw_reference(a[:n], b), rtol=DTW_RTOL, atol=DTW_ATOL
        )
        np.testing.assert_allclose(
            float(dtw.dtw_cost(padded, b, a_len=n, b_len=3)), dtw_reference(a[:n], b[:3]), rtol=DTW_RTOL, atol=DTW_ATOL
        )
    assert np.isinf(float(dtw.dtw_cost(a, b, a_len=0)))


@pytest.mark.parametrize("seed", range(3))
def test_dtw_equals_dtaidistance(seed):
    """dtaidistance runs the same recurrence (no window, no psi relaxation, no penalty). Its
    default inner distance is the squared difference and it returns the square root of W; with
    ``inner_dist='euclidean'`` (for 1-D series: |a - b|) it returns W itself, the paper's cost."""
    from dtaidistance import dtw as dtai

    from jaxskel import dtw

    rng = np.random.default_rng(seed)
    for n, m in [(5, 5), (9, 5), (16, 5), (4, 13), (31, 22)]:
        a, b = rng.uniform(0, 2.5, n), rng.uniform(0, 2.5, m)
        np.testing.assert_allclose(
            float(dtw.dtw_cost(a, b, cost="abs")),
            dtai.distance(a, b, inner_dist="euclidean"),
            rtol=DTW_RTOL,
            atol=DTW_ATOL,
        )
        np.testing.assert_allclose(
            float(dtw.dtw_cost(a, b, cost="squared")), dtai.distance(a, b) ** 2, rtol=DTW_RTOL, atol=DTW_ATOL
        )
        np.testing.assert_allclose(
            float(dtw.dtw_cost(a, b, cost="abs")),
            dtai.distance_fast(a, b, inner_dist="euclidean"),
            rtol=DTW_RTOL,
            atol=DTW_ATOL,
        )


def test_user_costs_and_registry():

    from jaxskel import dtw

    rng = np.random.default_rng(3)
    a, b = rng.uniform(0, 2, 9), rng.uniform(0, 2, 5)
    two_args = lambda x, y: jnp.abs(x - y) ** 1.5  # noqa: E731
    np.testing.assert_allclose(
        float(dtw.dtw_cost(a, b, cost=two_args)),
        dtw_reference(a, b, lambda x, y: abs(x - y) ** 1.5),
        rtol=DTW_RTOL,
        atol=DTW_ATOL,
    )
    three_args = lambda x, y, p: p * jnp.abs(x - y)  # noqa: E731
    np.testing.assert_allclose(
        float(dtw.dtw_cost(a, b, cost=three_args, cost_param=3.0)),
        3.0 * dtw_reference(a, b),
        rtol=DTW_RTOL,
        atol=DTW_ATOL,
    )
    assert set(dtw.LOCAL_COSTS) >= {"abs", "squared", "relative", "huber"}
    assert float(dtw.LOCAL_COSTS["relative"](jnp.float32(0), jnp.float32(0), 0.0)) == 0.0  # safe at 0


def test_cost_matrix_is_eq4_row_by_row():
    from jaxskel import dtw, template_graph

    rng = np.random.default_rng(4)
    td = template_graph.template_descriptors(adult_template())
    end_matrix = rng.uniform(0, 2.5, (16, 16))
    for count in (1, 5, 8, 16):
        costs = np.asarray(dtw.cost_matrix(end_matrix, count, td, cost="huber", cost_param=0.1))
        for i in range(count):
            for j in range(5):
                want = dtw_reference(
                    end_matrix[i, :count], np.asarray(td.rows)[j], lambda x, y: COST_REFERENCES["huber"](x, y, 0.1)
                )
                np.testing.assert_allclose(costs[i, j], want, rtol=DTW_RTOL, atol=DTW_ATOL)
        assert np.all(np.isinf(costs[count:]))


def test_soft_dtw_tends_to_hard_dtw():
    from jaxskel import dtw

    rng = np.random.default_rng(5)
    for n, m in [(5, 5), (16, 5), (12, 19)]:
        a, b = rng.uniform(0, 2.5, n), rng.uniform(0, 2.5, m)
        hard = float(dtw.dtw_cost(a, b))
        for gamma in (0.1, 0.01, 1e-3, 1e-4):
            soft = float(dtw.soft_dtw_cost(a, b, gamma))
            assert hard - gamma * np.log(3) * (n + m) - DTW_ATOL <= soft <= hard + DTW_ATOL
        np.testing.assert_allclose(
            float(dtw.soft_dtw_cost(a, b, 1e-4)), hard, atol=1e-4 * np.log(3) * (n + m) + DTW_ATOL
        )


def test_soft_dtw_gradient_matches_finite_differences():
    import jax

    from jaxskel import dtw, template_graph

    rng = np.random.default_rng(6)
    td = template_graph.template_descriptors(adult_template())
    count = 7
    weights = jnp.asarray(rng.uniform(0.5, 1.5, (16, 5)), jnp.float32)
    real = (np.arange(16) < count)[:, None]

    def objective(end_matrix):
        costs = dtw.cost_matrix(end_matrix, count, td, gamma=0.1)
        return jnp.sum(jnp.where(real, costs, 0.0) * weights)

    end_matrix = rng.uniform(0.2, 2.5, (16, 16)).astype(np.float32)
    grad = np.asarray(jax.grad(objective)(jnp.asarray(end_matrix)))
    assert np.all(np.isfinite(grad)) and np.all(grad[:, count:] == 0) and np.all(grad[count:] == 0)
    for i, j in [(0, 0), (1, 3), (3, 1), (6, 6), (2, 5), (5, 0)]:
        step = np.zeros_like(end_matrix)
        step[i, j] = FD_STEP
        fd = (float(objective(end_matrix + step)) - float(objective(end_matrix - step))) / (2 * FD_STEP)
        np.testing.assert_allclose(grad[i, j], fd, atol=FD_TOL, rtol=FD_TOL)


def test_gamma_and_cost_param_are_traced():
    from jaxskel import dtw, template_graph

    td = template_graph.template_descriptors(adult_template())
    end_matrix = np.random.default_rng(0).uniform(0, 2, (16, 16))
    dtw.cost_matrix(end_matrix, 6, td, gamma=0.1, cost="huber", cost_param=0.05)
    before = dtw._cost_matrix_jit._cache_size()
    dtw.cost_matrix(end_matrix, 9, td, gamma=0.02, cost="huber", cost_param=0.2)
    assert dtw._cost_matrix_jit._cache_size() == before
