"""Frozen dataclasses that are JAX pytrees.

Fields are data (leaves) unless declared with ``static_field()``. Unflattening bypasses ``__init__`` so that
validation in ``__post_init__`` runs only when a user builds an object, never when JAX rebuilds one from
tracers, gradients (which may be negative) or ``in_axes`` markers.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from .errors import ParameterError


def static_field(**kwargs):
    """A dataclass field that is pytree metadata (hashable, part of the jit cache key)."""
    return dataclasses.field(metadata={"static": True}, **kwargs)


def pytree_dataclass(cls):
    """Make ``cls`` a frozen dataclass registered as a pytree (data fields are leaves)."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    fields = dataclasses.fields(cls)
    data = tuple(f.name for f in fields if not f.metadata.get("static", False))
    meta = tuple(f.name for f in fields if f.metadata.get("static", False))

    def flatten_with_keys(obj):
        children = tuple((jax.tree_util.GetAttrKey(n), getattr(obj, n)) for n in data)
        return children, tuple(getattr(obj, n) for n in meta)

    def flatten(obj):
        return tuple(getattr(obj, n) for n in data), tuple(getattr(obj, n) for n in meta)

    def unflatten(aux, children):
        obj = object.__new__(cls)
        for n, v in zip(data, children):
            object.__setattr__(obj, n, v)
        for n, v in zip(meta, aux):
            object.__setattr__(obj, n, v)
        return obj

    jax.tree_util.register_pytree_with_keys(cls, flatten_with_keys, unflatten, flatten)
    cls._data_fields = data
    cls._meta_fields = meta
    return cls


def array_module(*values):
    """``jax.numpy`` where any of ``values`` is a JAX array or tracer, else ``numpy``.

    The formulas of the models (the cone's coefficients, the impact velocity, the assembled System) are
    written once and run on both: traced inside ``jit``/``grad``/``vmap``, and on plain numbers when a model is
    built and checked. On plain numbers every JAX operation would be dispatched on its own, and XLA compiles
    each kind on its first use in a process (0.01-0.05 s apiece: about 0.3 s of a cold ``lf.montecarlo`` or
    ``lf.simulate`` went to seven of them); numpy gives the same IEEE results without any of that."""
    return jnp if any(isinstance(v, jax.Array) for v in values) else np


def concrete(value):
    """``value`` as a float numpy array, or None when it is abstract (a tracer) or not numeric."""
    if value is None or isinstance(value, jax.core.Tracer):
        return None
    try:
        return np.asarray(value, dtype=float)
    except Exception:  # noqa: BLE001 - anything not convertible is simply not checked
        return None


def check(field: str, value, *, gt=None, ge=None, lt=None, le=None, unit: str = "") -> None:
    """Raise ParameterError unless every element of a concrete ``value`` lies in the range; a value that is
    not a real number or array of them (a string, None, a complex number, a bool) is an error too, where it
    would only fail later inside the simulation. Tracers (inside jit/vmap/grad) are not checked."""
    if isinstance(value, jax.core.Tracer):
        return
    parts = []
    if gt is not None:
        parts.append(f"> {gt:g}")
    if ge is not None:
        parts.append(f">= {ge:g}")
    if lt is not None:
        parts.append(f"< {lt:g}")
    if le is not None:
        parts.append(f"<= {le:g}")
    rng = " and ".join(parts) + (f" {unit}" if unit else "")
    arr = None
    if not isinstance(value, (str, bytes, bool, np.bool_)) and not np.iscomplexobj(value):
        arr = concrete(value)
    if arr is None or arr.dtype == bool:
        raise ParameterError(field, f"must be a number ({rng}), got {value!r}")
    if arr.size == 0:
        raise ParameterError(field, f"must be a number ({rng}), got an empty array")
    shown = f"{arr.item():g}" if arr.size == 1 else (
        f"array with min {np.nanmin(arr):g}, max {np.nanmax(arr):g}" if np.isfinite(arr).any() else "array")
    if not np.all(np.isfinite(arr)):
        shown += " holding nan or inf" if arr.size > 1 else ""
        raise ParameterError(field, f"must be a finite number ({rng}), got {shown}")
    ok = np.ones(arr.shape, bool)
    if gt is not None:
        ok &= arr > gt
    if ge is not None:
        ok &= arr >= ge
    if lt is not None:
        ok &= arr < lt
    if le is not None:
        ok &= arr <= le
    if not np.all(ok):
        raise ParameterError(field, f"must be {rng}, got {shown}")
