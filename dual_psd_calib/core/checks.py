"""Validation of configuration values: one-line InputErrors naming the value."""

from __future__ import annotations

import math

import numpy as np

from ..errors import InputError


def real(name: str, value) -> float:
    """``value`` as a finite float, or InputError."""
    if isinstance(value, bool):
        raise InputError(f"{name} must be a number, got {value!r}")
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(out):
        raise InputError(f"{name} must be finite, got {value!r}")
    return out


def positive(name: str, value) -> float:
    out = real(name, value)
    if out <= 0.0:
        raise InputError(f"{name} must be > 0, got {value!r}")
    return out


def non_negative(name: str, value) -> float:
    out = real(name, value)
    if out < 0.0:
        raise InputError(f"{name} must be >= 0, got {value!r}")
    return out


def vector(name: str, value, n: int | None = None) -> np.ndarray:
    """``value`` as a 1-D array of finite floats (length n if given), or InputError."""
    try:
        v = np.array(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a list of numbers") from None
    if n is not None and v.shape != (n,):
        raise InputError(f"{name} must have {n} values, has {v.size}")
    if not np.isfinite(v).all():
        raise InputError(f"{name} has a non-finite value")
    return v


def plain_name(name: str, value) -> str:
    """``value`` as a name that can be part of a file name: non-empty, printable, no path separator."""
    text = str(value).strip() if isinstance(value, str) else ""
    if not text or text in (".", "..") or "/" in text or "\\" in text or not text.isprintable() or len(text) > 100:
        raise InputError(f"{name} must be a plain name (printable, no '/', at most 100 characters), got {value!r}")
    return text
