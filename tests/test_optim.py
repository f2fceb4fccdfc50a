"""train.optim: Adam that keeps its best iterate, from a Python loop and inside ``lax.scan``."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from train.optim import adam_keep_best, keep_best_adam

TARGET = np.array([[1.0, -2.0], [0.5, 0.25], [0.0, 0.0]])
X0 = np.array([[0.0, 0.0], [0.4, 0.3], [1e-3, -1e-3]])  # the last row next to its minimum: steps overshoot it


def bowl(x):
    """A quadratic bowl per row: the cost of row b (shape (3,)) and the gradient."""
    d = x - TARGET
    return jnp.sum(d * d, axis=1), 2 * d


def test_adam_keeps_each_rows_best_iterate_and_steps_as_adam():
    """``adam_keep_best`` against Adam written out (Kingma & Ba, Algorithm 1) on a quadratic bowl
    per row; a row that starts next to its minimum, where steps of ``lr`` overshoot it, keeps its
    start."""
    lr, eps, iters = 0.3, 1e-8, 25
    with jax.enable_x64(True):  # (float64, to compare with the reference's to its rounding)
        best, costs = adam_keep_best(bowl, jnp.asarray(X0), iters, lr, eps)
    x, m, v, seen = X0.copy(), np.zeros_like(X0), np.zeros_like(X0), []
    for t in range(1, iters + 2):
        d = x - TARGET
        cost, g = np.sum(d * d, axis=1), 2 * d
        if not seen:
            best_x, best_cost = x.copy(), cost
        better = cost < best_cost
        best_x, best_cost = np.where(better[:, None], x, best_x), np.where(better, cost, best_cost)
        seen.append(cost)
        m = 0.9 * m + 0.1 * g
        v = 0.999 * v + 0.001 * g * g
        x = x - lr * (m / (1 - 0.9**t)) / (np.sqrt(v / (1 - 0.999**t)) + eps)
    assert len(costs) == iters + 1
    np.testing.assert_allclose(np.array(costs), np.array(seen), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(best, best_x, rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(np.asarray(best)[2], X0[2])  # the overshooting row: its start
    assert np.all(np.asarray(costs)[-1][:2] < np.asarray(costs)[0][:2]) and np.all(np.asarray(costs)[1:, 2] > 2e-6)


def test_the_scan_body_is_the_python_loop():
    """The same optimiser as a jitted ``lax.scan`` body (a vector cost: its shape given to
    ``init``) gives the Python loop's best iterate and costs."""
    lr, eps, iters = 0.3, 1e-8, 25
    x0 = jnp.asarray(X0, jnp.float32)
    loop_best, loop_costs = adam_keep_best(bowl, x0, iters, lr, eps)
    opt = keep_best_adam(lr, eps)

    @jax.jit
    def scanned(x0):
        def body(state, _):
            cost, g = bowl(state.x)
            return opt.step(state, cost, g), cost

        state, costs = jax.lax.scan(body, opt.init(x0, cost_shape=(3,)), None, length=iters)
        last = bowl(state.x)[0]
        return opt.offer(state, last).best_x, jnp.concatenate([costs, last[None]])

    best, costs = scanned(x0)
    np.testing.assert_allclose(best, loop_best, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(costs, np.stack(loop_costs), rtol=1e-6, atol=1e-7)


def test_a_candidate_is_kept_until_an_iterate_beats_it():
    """``init`` with a candidate (the MPC's zero plan): an iterate replaces it only where strictly
    lower; the first cost offered is not kept unconditionally then."""
    opt = keep_best_adam(0.1)
    x, fallback = jnp.ones(3), jnp.zeros(3)
    state = opt.init(x, fallback, jnp.asarray(1.0))
    state = opt.offer(state, jnp.asarray(1.0))  # a tie: the candidate stays
    np.testing.assert_array_equal(state.best_x, fallback)
    state = opt.offer(state, jnp.asarray(0.5))
    np.testing.assert_array_equal(state.best_x, x)
    assert float(state.best_cost) == 0.5
    # without a candidate the first is kept, even a non-finite one
    state = opt.offer(opt.init(x), jnp.asarray(jnp.inf))
    np.testing.assert_array_equal(state.best_x, x)
    with pytest.raises(ValueError, match="both best_x and best_cost"):
        opt.init(x, fallback)
