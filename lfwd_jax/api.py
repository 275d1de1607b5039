"""What users call: ``simulate`` (validated, returns a Result) and ``run`` (pure, for jit/vmap/grad)."""
from __future__ import annotations

from functools import partial

import jax
import numpy as np

from . import _programs
from .device import Device
from .errors import ParameterError
from .evaluate import evaluate_drops, running_figures, running_fold, s_max_figures
from .soil import SOIL_MODELS
from .solver import PEAKS, SERIES, Options, check_resolution, reduce_system, simulate_system
from .system import assemble


def _soil_types():
    return tuple(SOIL_MODELS.values())


@partial(jax.jit, static_argnames=("keep",))
def _run(device: Device, soil, options: Options, keep: tuple):
    system = assemble(device, soil.coefficients(device.plate_radius))
    need = tuple(dict.fromkeys(tuple(keep) + tuple(x for pair in PEAKS for x in pair) + ("contact", "event")
                               + tuple(f"{x}_event" for x, _ in PEAKS)))
    series, info = simulate_system(system, options, keep=need)
    evaluation = evaluate_drops(series, info, options.dt, device.plate_radius)
    return {k: series[k] for k in keep}, evaluation


def _series_names(keep) -> tuple:
    """``keep`` as the tuple of series names the jitted program takes (a static argument must be hashable, so
    a list or a single name is converted here), each checked against ``SERIES``."""
    names = (keep,) if isinstance(keep, str) else keep
    try:
        names = tuple(names)
    except TypeError:
        raise ParameterError("keep", f"expected series names from {', '.join(SERIES)}, got {keep!r}") from None
    for k in names:
        if k not in SERIES:
            raise ParameterError("keep", f"unknown series {k!r}; allowed: {', '.join(SERIES)}")
    return names


def run(device: Device, soil, options: Options, keep=SERIES):
    """Pure, differentiable simulation: ``(series, evaluation)`` as dicts of (drops, ...) arrays.

    No validation beyond what the pytrees did when they were built; use :func:`simulate` for checked input.
    Works under ``jax.jit``, under ``jax.vmap`` over batched Device/soil leaves and under
    ``jax.grad``/``jax.jacfwd`` (it is a jitted program; ``keep``, the series to return, is static: a tuple,
    a list or one name from ``lfwd_jax.solver.SERIES``).
    """
    return _run(device, soil, options, keep=_series_names(keep))


@jax.jit
def run_reduced(device: Device, soil, options: Options):
    """The evaluation of :func:`run` without any time series (for Monte Carlo): a dict of (drops,) arrays.

    The same step and the same peak refinement as :func:`run`, folded into running maxima inside the scan,
    so memory does not grow with the record length. Pure: use under ``jax.jit``/``vmap``/``jacfwd``.
    """
    system = assemble(device, soil.coefficients(device.plate_radius))
    init, update, _ = running_fold(options.dt)
    acc, info = reduce_system(system, options, init, update)
    return running_figures(acc, info, device.plate_radius)


@partial(jax.jit, static_argnames=("sparse", "s_max_only"))
def run_reduced_many(device: Device, soil, options: Options, sparse: bool = True, steps=None, s_max_only: bool = False,
                     tables=None):
    """:func:`run_reduced` for B samples at once: Device and soil leaves of shape (B,) (or scalars), no vmap.

    The B drops advance together in one scan. At each step every sample takes a short step, and only the
    samples with a switch or a peak in it run the event code (switch location, peak refinement),
    ``lfwd_jax.solver.EVENT_GROUP`` at a time (one vector: 8 with AVX-512, else 4):
    :func:`lfwd_jax.solver.reduce_system`'s sparse mode. Each sample's figures are those of
    :func:`run_reduced` (to round-off) and do not depend on the other samples of the batch. This is what
    ``lf.montecarlo`` runs, in batches of 128. Returns a dict of (drops, B) arrays.

    Derivatives: forward mode (``jax.jvp``, ``jacfwd``), which the Monte Carlo elasticities use (tested
    against finite differences). Reverse mode (``jax.grad``) through the sparse scan raises JAX's error for
    a ``while_loop`` (the loop over the groups of loud samples); for gradients use :func:`run_reduced`
    (under ``vmap`` for many samples); ``sparse=False`` works too but compiles slowly (98 s for two
    samples of a 20 ms record here). Under ``vmap`` it still works but loses the short path: batch the
    leaves instead.

    ``sparse=False``: every step runs the event code for all samples (what suits a GPU); the propagators are
    still computed batched (:func:`lfwd_jax.solver.propagators_many`). ``tables``: those propagators, (B, 4,
    5, 7), where the caller computed them (``lf.montecarlo`` does, in a program of its own); the same
    numbers to round-off.

    ``s_max_only``: only ``s_max_mm``, ``Evd_MN_m2`` and ``s_max_step``, the step of the record after which
    s_max is reached (int); the other peaks are not refined, so fewer steps take the event code. ``steps``
    (an integer, may be traced): end the records after that many steps, which leaves s_max, Evd and their
    derivatives as they are where ``steps`` is at least every sample's s_max_step (this is how the Monte
    Carlo elasticities skip the rest of the record, :func:`lfwd_jax.evaluate.with_peak_step`).
    """
    device, system = batched_system(device, soil)
    init, update, quiet = running_fold(options.dt, sparse=sparse, s_max_only=s_max_only)
    acc, info = reduce_system(system, options, init, update, quiet=quiet, steps=steps, tables=tables)
    if s_max_only:
        return {**s_max_figures(acc["s"], device.plate_radius), "s_max_step": acc["n_s"]}
    return running_figures(acc, info, device.plate_radius)


def batched_system(device: Device, soil):
    """``(device, system)`` for B samples: the Device and the assembled System with every leaf of shape (B,),
    constants included, from Device and soil leaves of shape (B,) or scalars (what :func:`run_reduced_many`
    and :func:`lfwd_jax.solver.propagators_many` take)."""
    leaves = jax.tree.leaves((device, soil))
    batch = np.broadcast_shapes(*[np.shape(x) for x in leaves])
    if len(batch) != 1:
        raise ParameterError("device/soil", f"run_reduced_many needs leaves of shape (B,) or scalars, got shape {batch}")
    widen = lambda x: jax.numpy.broadcast_to(jax.numpy.asarray(x, jax.numpy.float64), batch)  # noqa: E731
    device, soil = jax.tree.map(widen, (device, soil))
    return device, jax.tree.map(widen, assemble(device, soil.coefficients(device.plate_radius)))


def enable_compilation_cache(path=None):
    """Keep compiled programs in JAX's persistent compilation cache, so that a later process that runs the same
    kind of simulation, fit or Monte Carlo skips most of the compilation (the ``lfwd`` command does this).
    The programs of :func:`simulate`, the fit and Monte Carlo are also kept as exported (traced and lowered)
    programs in its ``programs`` sub-folder, so that such a process skips tracing them as well
    (:mod:`lfwd_jax._programs`).

    path: the cache folder; default ``$LFWD_CACHE_DIR``, else ``$XDG_CACHE_HOME/lfwd_jax``, else
    ``~/.cache/lfwd_jax``. An empty ``LFWD_CACHE_DIR`` (or ``path=""``) switches it off. Returns the folder
    used, or None when there is none (a folder that cannot be created only costs time, it is no error).
    Call it before the first simulation of the process.
    """
    import os

    if path is None:
        path = os.environ.get("LFWD_CACHE_DIR")
        if path is None:
            path = os.path.join(os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "lfwd_jax")
    _programs.enable(None)
    if not path:
        return None
    try:
        os.makedirs(path, exist_ok=True)
        jax.config.update("jax_compilation_cache_dir", str(path))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.1)  # the small checks too, not eager ops
    except Exception:  # noqa: BLE001
        return None
    _programs.enable(path)  # the traced programs too (lfwd_jax/_programs.py)
    return str(path)


def check_inputs(device: Device, soil, options: Options) -> None:
    """The checks that need concrete numbers: types, and dt against the stiffest mode (ParameterError)."""
    if not isinstance(device, Device):
        raise ParameterError("device", f"must be a lfwd_jax.Device, got {type(device).__name__}")
    if not isinstance(soil, _soil_types()):
        names = ", ".join(SOIL_MODELS)
        raise ParameterError("soil", f"must be one of the soil models ({names}), got {type(soil).__name__}")
    if not isinstance(options, Options):
        raise ParameterError("simulation", f"must be lfwd_jax.Options, got {type(options).__name__}")
    check_resolution(assemble(device, soil.coefficients(device.plate_radius)), options)


def simulate(soil, device: Device | None = None, options: Options | None = None, **option_overrides):
    """Simulate the load plate test and return a :class:`~lfwd_jax.result.Result`.

    >>> import lfwd_jax as lf
    >>> res = lf.simulate(lf.SawToothNearField(E_dyn_l=8e7, E_dyn_u=1.6e8, K_p=8e7), drops=6)
    >>> round(float(res.evaluation["s_max_mm"][0]), 3) > 0
    True

    ``option_overrides`` (dt, duration, drops, switching, smooth_width, catch) update ``options``.
    Raises ParameterError for input out of range, including a dt too coarse for the stiffest mode.
    """
    from .result import Result

    device = Device() if device is None else device
    options = Options() if options is None else options
    if option_overrides:
        options = options.replace(**option_overrides)
    check_inputs(device, soil, options)
    args = (device, soil, options)  # the options are static: they are in the arguments' tree structure
    series, evaluation = (_programs.cached("simulate", run, "run", args) or run)(*args)
    series = {k: np.asarray(v) for k, v in series.items()}
    evaluation = {k: np.asarray(v) for k, v in evaluation.items()}
    return Result(device=device, soil=soil, options=options, series=series, evaluation=evaluation)
