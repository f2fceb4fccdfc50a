"""JAX's persistent compilation cache, for vehjax's entry points: a second process compiles nothing
it compiled before (``gym.make("CabRide-v0")`` and its first step: about 12 s, then about 4 s;
``vehjax`` commands alike; docs/performance.md, "Start-up").

The entry points call :func:`enable` (the ``vehjax`` command, the CabRide environments when made,
``python -m train`` and its tools); importing vehjax changes no JAX configuration. The directory
is ``$VEHJAX_CACHE_DIR``, else ``$XDG_CACHE_HOME/vehjax/jax``, else ``~/.cache/vehjax/jax``;
``VEHJAX_COMPILE_CACHE=0`` turns it off, and a cache directory already configured
(``jax_compilation_cache_dir``, or ``JAX_COMPILATION_CACHE_DIR``) is kept as it is. Entries are
keyed by the computation, the JAX version and the device: a stale entry is never used. JAX
writes an entry in place, so a process reading one that another is still writing warns and
compiles afresh (the test suite runs with the cache off). Delete the directory to reclaim its
space.
"""

from __future__ import annotations

import os
from pathlib import Path

OFF = ("0", "off", "false", "no")


def directory() -> Path:
    """Where :func:`enable` puts the cache (the module docstring's rule)."""
    if os.environ.get("VEHJAX_CACHE_DIR"):
        return Path(os.environ["VEHJAX_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "vehjax" / "jax"


def enable() -> Path | None:
    """Turn on JAX's persistent compilation cache (every compiled computation, however quick to
    compile) in :func:`directory`, unless ``VEHJAX_COMPILE_CACHE`` is off or a cache directory is
    configured already; the directory in use, or None when off or not writable. Call it before
    the first compilation: JAX opens its cache then."""
    import jax

    if os.environ.get("VEHJAX_COMPILE_CACHE", "1").strip().lower() in OFF:
        return None
    configured = jax.config.jax_compilation_cache_dir
    if configured:
        return Path(configured)
    path = directory()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:  # a read-only home: run without it
        return None
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    return path
