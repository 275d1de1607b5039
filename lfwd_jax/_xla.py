"""The XLA settings lfwd_jax makes before JAX starts: environment strings only, no JAX import here.

XLA reads ``XLA_FLAGS`` once, when JAX creates its first backend, so ``lfwd_jax/__init__.py`` applies
:func:`with_small_loop_threshold` (and, for the ``lfwd`` command, :func:`with_device_count`) only while no
backend exists yet (:func:`backends_started`); after that it would change nothing in this process.

Small-loop threshold. XLA's CPU runtime runs a program as a sequence of "thunks", one per fused kernel,
with a dispatch cost for each. A ``lax.scan`` over time steps then pays that cost for every kernel of every
step: about 130 kernels for a forward-mode step and 48 for a plain one, which made a single simulation or
a single record's fit bound by dispatch rather than by arithmetic. XLA compiles a while loop whose cost
analysis counts fewer bytes than ``xla_cpu_small_while_loop_byte_threshold`` (default 1024) into one
function instead (SmallWhileLoopHoistingPass). lfwd_jax raises the threshold so that its time loops are
compiled that way. Measured on the project's 2-core development machine (docs/performance.md): one 40 ms
run 1.6 -> 0.5 ms, its forward-mode derivative 7 -> 1.2 ms, one record's fit 149 -> 27 ms; wide vmapped
batches, already bound by arithmetic, gain little (Monte Carlo therefore runs in narrow blocks of 128 samples).
The results are the same to round-off (tests/test_xla.py compares them with XLA's default).

A threshold the user gives in ``XLA_FLAGS`` is kept: to restore XLA's default, set
``XLA_FLAGS=--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=1024``. XLA ignores keys of
``xla_backend_extra_options`` that start with ``xla_`` and that it does not know, so older jaxlibs are
unaffected.
"""
from __future__ import annotations

import re

#: The backend option and its value: larger than any loop's byte count, so every time loop is compiled whole.
SMALL_LOOP_KEY = "xla_cpu_small_while_loop_byte_threshold"
SMALL_LOOP_BYTES = 1 << 40

#: The warning when lfwd_jax is imported after JAX has started a backend without the setting.
LATE_IMPORT = (
    "lfwd_jax was imported after JAX started, so XLA runs its time loops kernel by kernel (3-6x slower single "
    "runs and fits); import lfwd_jax before running other JAX code, or see docs/performance.md"
)

_EXTRA = re.compile(r"--xla_backend_extra_options=(\S*)")


def with_small_loop_threshold(flags: str) -> str:
    """``flags`` (an XLA_FLAGS string) with :data:`SMALL_LOOP_KEY` added to its backend extra options,
    unless it already sets it."""
    if SMALL_LOOP_KEY in flags:
        return flags
    option = f"{SMALL_LOOP_KEY}={SMALL_LOOP_BYTES}"
    match = _EXTRA.search(flags)
    if match is None:
        return f"{flags} --xla_backend_extra_options={option}".strip()
    given = match.group(1)
    merged = f"--xla_backend_extra_options={given},{option}" if given else f"--xla_backend_extra_options={option}"
    return flags[: match.start()] + merged + flags[match.end():]


def with_device_count(flags: str, count: int) -> str:
    """``flags`` with one XLA host device per CPU core (``count``), unless it already sets a device count."""
    if "xla_force_host_platform_device_count" in flags:
        return flags
    return f"{flags} --xla_force_host_platform_device_count={count}".strip()


def given_in_flags(options: dict, flags: str) -> dict:
    """``options`` (per-compile XLA options) without those that ``flags`` (an XLA_FLAGS string) sets: a
    per-compile option overrides the flag, and a value the user gives in XLA_FLAGS is theirs to keep (the
    test suite, for one, lowers the LLVM level of every program this way, tests/conftest.py)."""
    named = set(re.findall(r"--(xla_[a-z0-9_]+)=", flags))
    return {k: v for k, v in options.items() if k not in named}


def backends_started(modules) -> bool:
    """Whether JAX (in ``modules``, i.e. ``sys.modules``) has already created a backend, after which XLA no
    longer reads XLA_FLAGS. True when it cannot tell."""
    if "jax" not in modules:
        return False
    bridge = modules.get("jax._src.xla_bridge")
    try:
        return bool(bridge.backends_are_initialized())
    except AttributeError:  # the private module moved: assume the worst, change nothing
        return True
