"""Adam that keeps its best iterate: the one gradient-descent optimiser of ``train.mpc`` and ``train.fit_gain``.

:func:`keep_best_adam` is a pure ``init`` / ``step`` / ``offer`` triple on ``optax.adam``: no
loop of its own, so it runs as the body of a ``jax.lax.scan`` (the MPC's plans, jitted whole) or
from a Python loop that logs (:func:`adam_keep_best`, the gain fit's). It keeps the best iterate
whose cost it has been offered, per leading entry of the iterate where the cost is a vector (a
cost of shape (B,) scores ``x[b]``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax.numpy as jnp

from vehjax.extras import needs_extra

with needs_extra("train", "gradient fitting needs optax"):
    import optax


class KeepBestState(NamedTuple):
    """The optimiser's state: a pytree of arrays, a ``lax.scan`` carry."""

    x: Any  # the iterate to evaluate next (an array)
    opt_state: Any  # optax.adam's
    best_x: Any  # the best iterate offered so far (x's shape)
    best_cost: Any  # its cost: a scalar, or one per leading entry of x
    count: Any  # the costs offered so far (int32; at 0 the next one is kept whatever it is)


class KeepBestAdam(NamedTuple):
    """The pure functions of :func:`keep_best_adam`.

    - ``init(x, best_x=None, best_cost=None, cost_shape=())``: the state at iterate ``x``. With a
      candidate ``best_x`` of cost ``best_cost`` (say, a fallback the result must never be worse
      than), the best so far is it; without, the first cost offered is kept whatever it is (its
      placeholder, of shape ``cost_shape`` and x's dtype, is +inf: inside ``lax.scan`` with a
      vector cost, give the cost's shape).
    - ``step(state, cost, grad)``: ``cost`` and ``grad`` evaluated at ``state.x``; keeps
      ``state.x`` where its cost is lower than the best's (strictly), then one Adam step from it.
    - ``offer(state, cost)``: the keeping alone (no step), for an iterate that is scored and not
      stepped from, such as the last.
    """

    init: Callable[..., KeepBestState]
    step: Callable[[KeepBestState, Any, Any], KeepBestState]
    offer: Callable[[KeepBestState, Any], KeepBestState]


def keep_best_adam(lr, eps: float = 1e-8, b1: float = 0.9, b2: float = 0.999) -> KeepBestAdam:
    """``optax.adam(lr, b1, b2, eps)`` that keeps the best iterate: see :class:`KeepBestAdam`.
    The iterate is one array; a cost of shape (B,) scores each ``x[b]`` on its own (each row
    keeps its own best), a scalar cost the whole of ``x``."""
    adam = optax.adam(lr, b1=b1, b2=b2, eps=eps)

    def init(x, best_x=None, best_cost=None, cost_shape=()) -> KeepBestState:
        if (best_x is None) != (best_cost is None):
            raise ValueError("keep_best_adam: a candidate needs both best_x and best_cost")
        if best_x is None:
            best_x, best_cost, count = x, jnp.full_like(x, jnp.inf, shape=cost_shape), 0
        else:
            count = 1
        return KeepBestState(x, adam.init(x), best_x, best_cost, jnp.asarray(count, jnp.int32))

    def offer(state: KeepBestState, cost) -> KeepBestState:
        better = (cost < state.best_cost) | (state.count == 0)
        best_cost = jnp.where(better, cost, state.best_cost)
        rows = better.reshape(better.shape + (1,) * (jnp.ndim(state.x) - better.ndim))
        best_x = jnp.where(rows, state.x, state.best_x)
        return state._replace(best_x=best_x, best_cost=best_cost, count=state.count + 1)

    def step(state: KeepBestState, cost, grad) -> KeepBestState:
        state = offer(state, cost)
        updates, opt_state = adam.update(grad, state.opt_state)
        return state._replace(x=optax.apply_updates(state.x, updates), opt_state=opt_state)

    return KeepBestAdam(init, step, offer)


def adam_keep_best(value_and_grad, x, iters: int, lr, eps: float, log=None):
    """:func:`keep_best_adam` from a Python loop: ``iters`` steps of size ``lr`` from ``x`` on
    ``value_and_grad(x) -> (cost, grad)``, then one more evaluation. Returns ``(best_x, costs)``:
    the best iterate seen, the final one included (per entry of a vector cost: ``cost`` of shape
    (B,) scores ``x[b]``), and each evaluation's cost (``iters + 1`` of them). ``log(i, cost,
    best)`` after evaluation i of the ``iters``, if given."""
    opt = keep_best_adam(lr, eps)
    state, costs = opt.init(x), []
    for i in range(1, iters + 1):
        cost, g = value_and_grad(state.x)
        state = opt.step(state, cost, g)
        costs.append(cost)
        if log is not None:
            log(i, cost, state.best_cost)
    cost, _ = value_and_grad(state.x)
    costs.append(cost)
    return opt.offer(state, cost).best_x, costs
