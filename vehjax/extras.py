"""The one message for a missing optional dependency: what needs it and the extra that installs it."""

from __future__ import annotations

import contextlib


@contextlib.contextmanager
def needs_extra(extra: str, reason: str):
    """Turn an ImportError in the block into ``"{reason}: pip install 'vehjax[{extra}]'"``:
    ``needs_extra("plot", "plotting needs matplotlib")`` gives the line ``vehjax simulate --plot``
    prints. Every optional import says the same, the extra to install, in one line (a
    ModuleNotFoundError, which the CLIs print as their error)."""
    try:
        yield
    except ImportError as err:
        raise ModuleNotFoundError(f"{reason}: pip install 'vehjax[{extra}]'", name=err.name) from None
