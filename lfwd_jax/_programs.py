"""Traced programs kept on disk (``jax.export``), so that a later process skips tracing and lowering too.

JAX's persistent compilation cache (:func:`lfwd_jax.enable_compilation_cache`, which the ``lfwd`` command
turns on) keeps compiled executables, but it is keyed by the lowered program: every new process first traces
the Python functions and lowers them, and only then finds the executable. For the fit of one record that is
most of a rerun (about 6 s of tracing and 1.3 s of lowering, then 2 s to load the executable); for a Monte
Carlo chunk about 1 s (the elasticities' program 3 s), for ``simulate`` 0.7 s. Where the compilation cache
is on, those programs are also kept as serialized StableHLO in ``<cache folder>/programs``: a later process
reads one back (milliseconds) and compiles it, which the compilation cache then answers. The program is the
one the direct call would trace, so the results are bit for bit the same (tests/test_programs.py).

A program file is found again only when everything that shaped the trace is the same; its name is a hash of:
the program's name and its caller's static key (the fit's settings, the Monte Carlo study); the structure,
shapes, dtypes and shardings of its arguments; the source of this package and the numbers, strings and
tuples in its modules' UPPER_CASE constants (so that an edit, or a constant changed at run time, never finds
an old program); the versions of jax and jaxlib; and JAX's x64 and matmul-precision settings. Files are
written to a temporary name and renamed into place. Anything that goes wrong (an unreadable file, a program
that cannot be exported) falls back to the direct call: the cache only ever costs or saves time.
"""
from __future__ import annotations

import hashlib
import re
import sys
from pathlib import Path

import jax

from ._io import write_atomic

#: Sub-folder of the compilation cache that holds the exported programs.
SUBDIR = "programs"

_DIR: Path | None = None
_LOADED: dict = {}  # full key -> its compiled _Lowered, for the rest of the process
_SOURCE: list = []  # the package source's hash, computed once
_CONSTANT = re.compile(r"_?[A-Z][A-Z0-9_]*$")


def enable(path) -> None:
    """Keep programs under ``path/programs`` (None: keep none)."""
    global _DIR
    _DIR = None
    if path:
        try:
            d = Path(path) / SUBDIR
            d.mkdir(parents=True, exist_ok=True)
            _DIR = d
        except OSError:
            pass  # no folder: programs are traced in every process


def _simple(v) -> bool:
    if isinstance(v, (bool, int, float, str)) or v is None:
        return True
    return isinstance(v, tuple) and all(_simple(x) for x in v)


def _fingerprint() -> str:
    """The package's source and its simple UPPER_CASE module constants, as they are now."""
    if not _SOURCE:
        h = hashlib.sha256()
        for p in sorted(Path(__file__).parent.glob("*.py")):
            h.update(p.name.encode() + b"\0" + p.read_bytes() + b"\0")
        _SOURCE.append(h.hexdigest())
    parts = [_SOURCE[0]]
    for name in sorted(m for m in sys.modules if m == "lfwd_jax" or m.startswith("lfwd_jax.")):
        mod = sys.modules[name]
        if mod is None or not hasattr(mod, "__dict__"):
            continue
        for k, v in sorted(vars(mod).items()):
            if _CONSTANT.match(k) and _simple(v):
                parts.append(f"{name}.{k}={v!r}")
    return "\n".join(parts)


def _aval(x) -> str:
    sharding = getattr(x, "sharding", None)
    return f"{jax.numpy.shape(x)}:{jax.numpy.result_type(x)}:{sharding}"


def _key(name: str, static_key: str, leaves, treedef) -> str:
    import jaxlib

    cfg = jax.config
    text = "\n".join([
        name, static_key, str(treedef), ";".join(_aval(x) for x in leaves), _fingerprint(),
        f"jax {jax.__version__} jaxlib {jaxlib.__version__} x64 {cfg.jax_enable_x64} "
        f"matmul {cfg.jax_default_matmul_precision} devices {[(d.platform, d.id) for d in jax.devices()]}",
    ])
    return hashlib.sha256(text.encode()).hexdigest()[:40]


class _Lowered:
    """A kept program lowered for its arguments: ``compile(compiler_options)`` gives a callable of the same
    arguments (and keeps it for the rest of the process)."""

    def __init__(self, key, lowered):
        self.key, self.lowered, self.program = key, lowered, None

    def compile(self, compiler_options=None):
        if self.program is None:
            compiled = self.lowered.compile(compiler_options)

            def call(*a):
                return compiled(*jax.tree.leaves(a))

            self.program, self.lowered = call, None
            _LOADED[self.key] = self
        return self.program


def lowered(name: str, fn, static_key, args: tuple):
    """``fn`` lowered for ``args`` (a tuple of pytrees of arrays, or of ``jax.ShapeDtypeStruct``) from a
    program kept on disk, or None.

    Returns an object whose ``compile(compiler_options)`` gives a callable of the same arguments (XLA's compile, which may run
    on another thread: it does not hold Python's lock), or None where programs are not kept (no compilation
    cache, a ``static_key`` of None, a program that cannot be exported, or a run over several processes,
    whose processes would each write the same file): the caller then lowers ``fn`` itself.
    ``static_key``: a string that holds everything ``fn`` closes over that shapes its trace.
    """
    if _DIR is None or static_key is None or jax.process_count() > 1:
        return None
    leaves, treedef = jax.tree.flatten(args)
    key = _key(name, static_key, leaves, treedef)
    if key in _LOADED:
        return _LOADED[key]
    path = _DIR / f"{name}-{key}.jaxexport"

    def lower(exported):
        return jax.jit(exported.call).lower(*leaves)

    try:
        program = lower(jax.export.deserialize(bytearray(path.read_bytes())))
    except Exception:  # noqa: BLE001 - no file yet, or one that cannot be read back: export it again
        program = None
    if program is None:
        def flat(*xs):
            return fn(*jax.tree.unflatten(treedef, xs))

        # a jit of array arguments is exported as it is (a nested jit may not carry compiler options); other
        # arguments are flattened, so that the program file holds no pytree of this package
        plain = hasattr(fn, "lower") and treedef == jax.tree.structure(tuple(leaves))
        try:
            exported = jax.export.export(fn if plain else jax.jit(flat))(*leaves)
            data = exported.serialize()
        except Exception:  # noqa: BLE001 - e.g. without the flatbuffers package: the direct call
            return None
        try:
            write_atomic(path, lambda tmp: tmp.write_bytes(bytes(data)))
        except OSError:
            pass  # an unwritable cache only costs time
        program = lower(exported)
    return _Lowered(key, program)


def cached(name: str, fn, static_key, args: tuple, compiler_options=None):
    """``fn`` compiled for ``args`` (a tuple of pytrees of arrays) from a program kept on disk, or None:
    :func:`lowered`, compiled. Returns a callable of the same arguments, or None where programs are not
    kept (the caller then calls ``fn`` directly)."""
    kept = lowered(name, fn, static_key, args)
    return None if kept is None else kept.compile(compiler_options)
