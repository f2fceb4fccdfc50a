"""Adam that keeps its best iterate: the gradient-descent loop of ``train.fit_gain``."""

from __future__ import annotations

import jax.numpy as jnp

from vehjax.extras import needs_extra

with needs_extra("train", "gradient fitting needs optax"):
    import optax


def adam_keep_best(value_and_grad, x, iters: int, lr, eps: float, log=None):
    """``iters`` steps of ``optax.adam`` (β = 0.9, 0.999) of size ``lr`` from ``x`` on
    ``value_and_grad(x) -> (cost, grad)``, then one more evaluation. Returns ``(best_x, costs)``:
    the best iterate seen, the final one included (per entry of a vector cost: ``cost`` of shape
    (B,) scores ``x[b]``), and each evaluation's cost (``iters + 1`` of them). ``log(i, cost,
    best)`` after evaluation i of the ``iters``, if given."""
    adam = optax.adam(lr, b1=0.9, b2=0.999, eps=eps)
    state = adam.init(x)
    best_x, best, costs = x, None, []
    for i in range(1, iters + 2):
        cost, g = value_and_grad(x)
        better = jnp.ones_like(cost, bool) if best is None else cost < best
        best = cost if best is None else jnp.where(better, cost, best)
        best_x = jnp.where(better.reshape(better.shape + (1,) * (x.ndim - better.ndim)), x, best_x)
        costs.append(cost)
        if i > iters:
            break
        if log is not None:
            log(i, cost, best)
        step, state = adam.update(g, state)
        x = optax.apply_updates(x, step)
    return best_x, costs
