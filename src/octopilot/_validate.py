"""Conversion and checking of user input at the public boundary (one place for all of it)."""

from __future__ import annotations

import numpy as np

from .errors import InputError

__all__ = ["as_point", "as_points", "as_bounds", "as_radius", "as_positive", "parse_floats",
           "rng_from_seed"]


def as_point(value: object, name: str = "point") -> np.ndarray:
    """Return ``value`` as a finite ``(3,) float64`` array or raise :class:`InputError`."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} must be 3 numbers x,y,z, got {value!r}") from exc
    if arr.shape != (3,):
        raise InputError(f"{name} must have 3 coordinates x,y,z, got shape {arr.shape}: {value!r}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name} must be finite, got {arr.tolist()}")
    return arr


def as_points(value: object, name: str = "points") -> np.ndarray:
    """Return ``value`` as a finite C-contiguous ``(n, 3) float64`` array."""
    try:
        arr = np.ascontiguousarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} must be an (n, 3) array of numbers") from exc
    if arr.ndim == 1 and arr.shape == (3,):
        arr = arr.reshape(1, 3)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise InputError(f"{name} must have shape (n, 3), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name} must be finite (found NaN or inf)")
    return arr


def as_bounds(value: object, name: str = "bounds") -> np.ndarray:
    """Return bounds as a ``(2, 3)`` array ``[[xmin, ymin, zmin], [xmax, ymax, zmax]]``.

    Accepts ``(xmin, xmax, ymin, ymax, zmin, zmax)`` (the CLI order) or a ``(2, 3)`` array.
    """
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} must be 6 numbers xmin,xmax,ymin,ymax,zmin,zmax") from exc
    if arr.shape == (6,):
        arr = arr.reshape(3, 2).T.copy()
    if arr.shape != (2, 3):
        raise InputError(
            f"{name} must be 6 numbers xmin,xmax,ymin,ymax,zmin,zmax, got shape {arr.shape}"
        )
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name} must be finite, got {arr.T.ravel().tolist()}")
    if np.any(arr[0] >= arr[1]):
        axis = "xyz"[int(np.argmax(arr[0] >= arr[1]))]
        raise InputError(
            f"{name}: {axis}min must be < {axis}max, got {axis}min={arr[0]['xyz'.index(axis)]:g} "
            f"{axis}max={arr[1]['xyz'.index(axis)]:g}"
        )
    return arr


def as_radius(value: object, name: str = "radius") -> float:
    """Return a finite radius > 0 as float."""
    return as_positive(value, name)


def as_positive(value: object, name: str) -> float:
    """Return a finite number > 0 as float (radii, resolutions, steps, times)."""
    try:
        v = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} must be a number, got {value!r}") from exc
    if not np.isfinite(v) or v <= 0:
        raise InputError(f"{name} must be > 0 and finite, got {v:g}")
    return v


def parse_floats(text: str, count: int, name: str) -> list[float]:
    """Parse ``"1,2,3"`` into ``count`` finite floats (CLI helper)."""
    parts = [p for p in text.replace(" ", "").split(",") if p != ""]
    if len(parts) != count:
        raise InputError(
            f"{name} needs {count} comma-separated numbers, got {len(parts)}: {text!r}")
    try:
        vals = [float(p) for p in parts]
    except ValueError as exc:
        raise InputError(f"{name} must be numbers, got {text!r}") from exc
    if not all(np.isfinite(vals)):
        raise InputError(f"{name} must be finite, got {text!r}")
    return vals


def rng_from_seed(seed: int | np.random.Generator | None) -> np.random.Generator:
    """The one place randomness is normalised: an int seed, a Generator, or None (fresh entropy)."""
    if isinstance(seed, np.random.Generator):
        return seed
    if seed is not None and (not isinstance(seed, int | np.integer) or seed < 0):
        raise InputError(f"seed must be a non-negative integer, got {seed!r}")
    return np.random.default_rng(seed)


