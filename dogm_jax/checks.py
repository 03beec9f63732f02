"""Checks at the boundary.

* Trace-time input checks (chex) for the jitted entry points: shapes are static under `jit`, so a
  wrong shape fails while tracing, with a message that names the function, the argument, the
  expected and the received shape, instead of deep inside XLA.
* Field rules of the config classes (`Rule`, `check_fields`): every field checked at construction.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import Callable

import chex
import numpy as np

from dogm_jax.errors import ConfigError


def check_shape(where: str, name: str, array, expected: tuple, hint: str = ""):
    """Raise `ValueError` (via chex) unless ``array``'s shape matches ``expected``.

    expected: a tuple of ints and None (any size), e.g. ``(None, 3)`` for ``(P, 3)`` points.
    hint: how to fix it, appended to the message.
    """
    shape = tuple(np.shape(array))
    wanted = "(" + ", ".join("*" if d is None else str(d) for d in expected) + (",)" if len(expected) == 1 else ")")
    message = f"{where}: argument {name!r} must have shape {wanted}, got {shape}" + (f"; {hint}" if hint else "")
    chex.assert_shape(array, expected, custom_message=message, exception_type=ValueError)


# ----------------------------------------------------------------------------- config fields
#
# Every config class lists a `Rule` per field and calls `check_fields` first in its
# `__post_init__`: types, ranges and choices are checked at construction, with the field named.
# Each rule carries a value it rejects (`Rule.bad`), so the tests try every field of every config.


@dataclasses.dataclass(frozen=True)
class Rule:
    """What a config field accepts: ``accepts(value)``, described as ``describe`` in errors."""

    describe: str
    accepts: Callable[[object], bool]
    bad: object  # a value the rule rejects


def _is_number(value) -> bool:
    return isinstance(value, (numbers.Real, np.floating, np.integer)) and not isinstance(value, (bool, np.bool_))


def _bounds_text(lo, hi, lo_open, hi_open) -> str:
    parts = []
    if lo is not None:
        parts.append(f"{'>' if lo_open else '>='} {lo}")
    if hi is not None:
        parts.append(f"{'<' if hi_open else '<='} {hi}")
    return " and ".join(parts)


def _within(value, lo, hi, lo_open, hi_open) -> bool:
    if lo is not None and not (value > lo if lo_open else value >= lo):
        return False
    return hi is None or (value < hi if hi_open else value <= hi)


def integer(lo=None, hi=None) -> Rule:
    """An int (not a bool) in [lo, hi]."""
    bounds = _bounds_text(lo, hi, False, False)
    return Rule(f"an integer{' ' + bounds if bounds else ''}",
                lambda v: isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_)) and _within(v, lo, hi, False, False),
                lo - 1 if lo is not None else (hi + 1 if hi is not None else "one"))


def number(lo=None, hi=None, lo_open=False, hi_open=False) -> Rule:
    """A finite real number (int or float, not a bool) within the bounds."""
    bounds = _bounds_text(lo, hi, lo_open, hi_open)
    bad = (lo - 1.0 if lo_open is False else lo) if lo is not None else (hi + 1.0 if hi is not None else float("nan"))
    return Rule(f"a finite number{' ' + bounds if bounds else ''}",
                lambda v: _is_number(v) and math.isfinite(v) and _within(v, lo, hi, lo_open, hi_open), bad)


def flag() -> Rule:
    return Rule("True or False", lambda v: isinstance(v, (bool, np.bool_)), "yes")


def text(nonempty: bool = False) -> Rule:
    return Rule("a non-empty string" if nonempty else "a string", lambda v: isinstance(v, str) and (bool(v) or not nonempty),
                "" if nonempty else 3)


def one_of(*options) -> Rule:
    return Rule(f"one of {options}", lambda v: isinstance(v, str) and v in options, "no-such-option")


def subset_of(options, nonempty: bool = True) -> Rule:
    """A tuple of distinct members of ``options``."""
    def accepts(v):
        return (isinstance(v, tuple) and (bool(v) or not nonempty) and len(set(v)) == len(v)
                and all(isinstance(x, str) and x in options for x in v))
    return Rule(f"a tuple of distinct names from {tuple(options)}{' (at least one)' if nonempty else ''}", accepts,
                ("no-such-option",))


def interval(lo=None, hi=None) -> Rule:
    """A ``(low, high)`` tuple of finite numbers, lo <= low <= high <= hi."""
    inner = number(lo, hi)
    return Rule(f"a (low, high) tuple of finite numbers with low <= high{' (' + _bounds_text(lo, hi, False, False) + ')' if lo is not None or hi is not None else ''}",
                lambda v: isinstance(v, tuple) and len(v) == 2 and all(inner.accepts(x) for x in v) and v[0] <= v[1],
                (2.0, 1.0))


def tuple_of(rule: Rule, nonempty: bool = True) -> Rule:
    return Rule(f"a {'non-empty ' if nonempty else ''}tuple of {rule.describe}s",
                lambda v: isinstance(v, tuple) and (bool(v) or not nonempty) and all(rule.accepts(x) for x in v),
                (rule.bad,))


def optional(rule: Rule) -> Rule:
    return Rule(f"None or {rule.describe}", lambda v: v is None or rule.accepts(v), rule.bad)


def instance_of(cls) -> Rule:
    return Rule(f"a {cls.__name__}", lambda v: isinstance(v, cls), "not-a-config")


FIELD_RULES: dict[type, dict[str, Rule]] = {}  # config class -> its rules (filled as configs are built)


def check_fields(config, rules: dict[str, Rule], skip_unless_concrete: tuple[str, ...] = ()):
    """Check every field of the dataclass ``config`` against its rule; raise `ConfigError`
    naming the first field that breaks it.

    skip_unless_concrete: fields that may hold traced values (a pytree's data fields inside
      `jit`): they are checked only when they hold a plain Python / NumPy value.
    """
    name = type(config).__name__
    fields = [f.name for f in dataclasses.fields(config)]
    if set(fields) != set(rules):
        raise TypeError(f"{name}: the field rules do not match its fields ({sorted(set(fields) ^ set(rules))})")
    FIELD_RULES.setdefault(type(config), rules)
    for field in fields:
        value = getattr(config, field)
        if field in skip_unless_concrete and not isinstance(value, (numbers.Number, str, np.generic, tuple, type(None))):
            continue
        if not rules[field].accepts(value):
            raise ConfigError(f"{name}.{field} must be {rules[field].describe}, got {value!r}")
