"""A pytree of arrays in one ``.npz``, each array keyed by its path in the tree.

:func:`save` writes every leaf under :func:`jax.tree_util.keystr` of its path (``['state'].actor[0][0]``,
``['state'].actor_opt.inner_state[1][0].mu[0][1]``: the field names of NamedTuples, dict keys and
sequence indices), in the tree's order, and ``extra`` (JSON) under ``extra``, atomically.
:func:`load` reads it back into the structure of ``like`` and refuses, in one line naming the
field, a file whose fields are not ``like``'s: one renamed, missing or added, the fields in another
order, or an array of another shape or dtype. A file of the positional format of before
(``leaf0``, ``leaf1``, …) is refused as an older vehjax's.
"""

from __future__ import annotations

import json
import re
import zipfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .common import atomic_save

EXTRA = "extra"  # the entry holding the JSON


def fields(tree) -> list[tuple[str, object]]:
    """``(path, leaf)`` of every leaf of ``tree``, in its order; the path as :func:`jax.tree_util.keystr` writes it."""
    return [(jax.tree_util.keystr(p), leaf) for p, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]]


def save(path: Path, tree, extra: dict) -> None:
    """``tree``'s arrays keyed by path and ``extra`` (JSON) in the ``.npz`` ``path``, written atomically."""
    arrays = {name: np.asarray(x) for name, x in fields(tree)}
    if EXTRA in arrays:
        raise ValueError(f"a tree path may not be {EXTRA!r}")

    def write(tmp):
        with open(tmp, "wb") as f:
            np.savez(f, **{EXTRA: np.asarray(json.dumps(extra))}, **arrays)

    atomic_save(write, path)


def _check(path: Path, stored: list[str], data, like) -> None:
    """A one-line ValueError where the stored fields are not those of ``like`` (names, order, shapes)."""
    expected = fields(like)
    names = [name for name, _ in expected]
    added, missing = [n for n in stored if n not in names], [n for n in names if n not in stored]
    why = "written by another version of the trainer's state"
    if added and missing:
        raise ValueError(f"{path}: its field {added[0]} is not this trainer's (which has {missing[0]} instead): {why}")
    if added or missing:
        raise ValueError(
            f"{path}: field {added[0]} is not in this trainer's state: {why}"
            if added
            else f"{path}: no field {missing[0]}, which this trainer's state has: {why}"
        )
    for name, theirs in zip(stored, names):
        if name != theirs:
            raise ValueError(f"{path}: field {name} stands where this trainer's state has {theirs}: {why}")
    for name, leaf in expected:
        got = data[name]
        if (got.shape, got.dtype) != (tuple(leaf.shape), np.dtype(leaf.dtype)):
            raise ValueError(
                f"{path}: field {name} is {got.dtype}{list(got.shape)}, this trainer's state has "
                f"{np.dtype(leaf.dtype)}{list(leaf.shape)}: {why}"
            )


def load(path: Path, like):
    """``(tree, extra)`` of :func:`save`'s file ``path``, ``tree`` in the structure of ``like`` (a
    tree of arrays or of their shapes, :func:`jax.eval_shape`'s); a one-line ValueError where the
    file's fields are not ``like``'s (module docstring)."""
    try:
        data = np.load(path)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as err:
        raise ValueError(f"{path}: not a checkpoint ({type(err).__name__}: {err})") from None
    if not isinstance(data, np.lib.npyio.NpzFile):
        raise ValueError(f"{path}: not a checkpoint (one array, not an .npz of them)")
    with data:
        stored = [k for k in data.files if k != EXTRA]
        if any(re.fullmatch(r"leaf\d+", k) for k in stored):
            raise ValueError(
                f"{path}: written by an older vehjax: its arrays are stored by position (leaf0, leaf1, …), "
                "not by field, so they cannot be matched to this trainer's state; train the run again"
            )
        if EXTRA not in data.files:
            raise ValueError(f"{path}: not a checkpoint (no {EXTRA!r} entry)")
        _check(path, stored, data, like)
        leaves = [jnp.asarray(data[name]) for name, _ in fields(like)]
        extra = json.loads(str(data[EXTRA]))
    return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(like), leaves), extra
