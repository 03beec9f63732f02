"""Trace-time input checks (chex) for the jitted entry points: shapes are static under `jit`, so
a wrong shape fails while tracing, with a message that names the function, the argument, the
expected and the received shape, instead of deep inside XLA."""

from __future__ import annotations

import chex
import numpy as np


def check_shape(where: str, name: str, array, expected: tuple, hint: str = ""):
    """Raise (chex's `AssertionError`) unless ``array``'s shape matches ``expected``.

    expected: a tuple of ints and None (any size), e.g. ``(None, 3)`` for ``(P, 3)`` points.
    hint: how to fix it, appended to the message.
    """
    shape = tuple(np.shape(array))
    wanted = "(" + ", ".join("*" if d is None else str(d) for d in expected) + (",)" if len(expected) == 1 else ")")
    message = f"{where}: argument {name!r} must have shape {wanted}, got {shape}" + (f"; {hint}" if hint else "")
    chex.assert_shape(array, expected, custom_message=message)
