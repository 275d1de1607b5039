"""Shared helpers of the physics & numerics suite.

Compilation dominates the run time (a few seconds per distinct soil type / Options / keep), so the options
used by several tests are defined once here and the simulations and reference solutions are cached per
session (keyed by the repr of the frozen dataclasses, which shows every parameter).
"""
from __future__ import annotations

import os
import shutil
import sys
import tempfile
from pathlib import Path

# one BLAS thread per process (before numpy loads OpenBLAS; the xdist workers inherit it): the suite runs two
# workers on two cores, and two numpy-heavy tests side by side with OpenBLAS's default threads ran 310 and 325 s
# instead of under 25 s each in a clean-clone CI of 2026-12-24 (1225 s in all against 795 s for the same code)
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

#: LLVM's optimisation level for the suite's programs (set before JAX starts; a level in the caller's
#: XLA_FLAGS is kept). The suite is bound by XLA's compile time. At level 0 a clean-clone .ci/run took
#: 15:49 instead of 20:35 when it was introduced; on the slow host of 2026-12-21 it no longer changed the
#: fit's compile measurably (29.6 / 29.3 s against 24.5 / 28.4 s), but the Monte Carlo programs, which ask
#: for level 2 per compile unless XLA_FLAGS names a level (lfwd_jax._xla.given_in_flags), compile much
#: faster at it: the elasticities of tests/test_programs.py in 9.1 instead of 27.3 s (JAX_LOG_COMPILES).
#: It changes the machine code and with it the last bits (1e-14 relative in a Monte Carlo table):
#: tests/test_xla.py compares the numbers with XLA's defaults in a subprocess, and the suite's subprocesses
#: that must match this process bit for bit get the same flags. Users and benchmarks/ get XLA's defaults.
SUITE_OPT_LEVEL = "--xla_backend_optimization_level=0"
#: XLA's older LLVM IR fusion emitters, which compile the fit's program about a fifth faster (29 -> 23 s on
#: the slow host of 2026-12-21, one sawtooth + near-field fit, JAX_LOG_COMPILES), the fitted values the same to
#: 1e-14 (lfwd_jax.montecarlo already compiles its programs so). Given only where this jaxlib knows the flag: XLA
#: aborts the process on an unknown one, so a subprocess tries it first.
SUITE_EMITTERS = "--xla_cpu_use_fusion_emitters=false"


def _xla_knows(flag: str) -> bool:
    import subprocess

    env = dict(os.environ, XLA_FLAGS=flag)
    code = "import jax.numpy as jnp; jnp.ones(1).block_until_ready()"
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True).returncode == 0


# the xdist workers inherit the controller's XLA_FLAGS, so only the first process probes
_given = os.environ.get("XLA_FLAGS", "")
if "--xla_backend_optimization_level" not in _given:
    _suite = [SUITE_OPT_LEVEL]
    if "xla_cpu_use_fusion_emitters" not in _given and _xla_knows(SUITE_EMITTERS):
        _suite.append(SUITE_EMITTERS)
    os.environ["XLA_FLAGS"] = " ".join([_given] + _suite).strip()

import lfwd_jax as lf  # noqa: E402  (after the flags)

sys.path.insert(0, os.path.dirname(__file__))
from reference import reference_solution  # noqa: E402  (tests/reference.py, numpy/scipy only)

from params_ref import G, ref_params, system_of  # noqa: E402,F401  (re-exported for the tests)


def pytest_configure(config):
    """One persistent compilation cache for the whole run: both xdist workers, and the ``lfwd`` commands,
    notebooks and scripts that the tests start (through ``$LFWD_CACHE_DIR``), so that a program compiled by
    one of them is not compiled again by another. A cache hit returns the executable XLA built for the same
    program, so no result depends on it. The folder lies in pytest's temporary folder of this run (a new one
    each run: nothing is carried over from an earlier run); a run without xdist removes its own at the end.
    """
    workerinput = getattr(config, "workerinput", None)
    if workerinput is not None:  # an xdist worker: the run's base folder is its own folder's parent
        path = Path(config.option.basetemp).parent / "jax-compilation-cache"
    elif getattr(config.option, "numprocesses", None):
        return  # the xdist controller compiles nothing
    else:
        path = Path(tempfile.mkdtemp(prefix="lfwd_jax-test-cache-"))
        config.add_cleanup(lambda: shutil.rmtree(path, ignore_errors=True))
    os.environ["LFWD_CACHE_DIR"] = str(path)
    lf.enable_compilation_cache(str(path))


#: The slowest test files, longest first (per-test durations of .ci/run on the 2-core machine). The two
#: xdist workers take whole files in collection order (addopts: --dist loadfile --no-loadscope-reorder), so
#: these go first and the short files fill in at the end: a long file taken last left one worker idle for
#: ten minutes of a twenty-minute run.
SLOW_FILES = ("test_fit.py", "test_fit_modes.py", "test_gradients.py", "test_notebooks.py", "test_cli_fit.py",
              "test_montecarlo.py", "test_cli.py", "test_reference.py", "test_xla.py", "test_examples.py",
              "test_programs.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(SLOW_FILES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(SLOW_FILES)))  # stable: the rest keep their order
    # the tests marked slow (README.md, Quickstart) run only where asked for: by a marker expression (pytest -m
    # slow, -m "slow or not slow") or by their own node id (tests/test_programs.py::test_a_kept_fit_...)
    if not config.option.markexpr and not any("::" in str(a) for a in config.args):
        slow = [item for item in items if item.get_closest_marker("slow")]
        if slow:
            config.hook.pytest_deselected(items=slow)
            items[:] = [item for item in items if not item.get_closest_marker("slow")]

#: Options shared across the modules (each distinct one costs a compile per soil type).
OPT = lf.Options(dt=1e-5, duration=0.06, drops=1, switching="masked", catch=False)

#: Event codes of the ``event`` series, and the reference's names for them.
EVENT_CODE = {"uplift_force": 1, "uplift_stop": 2, "recontact": 3, "reversal_lu": 4, "reversal_ul": 4}

#: The standard soils of the suite (cone-family moduli of a typical base course).
E_L, E_U, K_P = 8e7, 1.6e8, 8e7


def standard_soils():
    """One instance of every soil model, by a test id."""
    return {
        "cone": lf.Cone(E_dyn=E_L),
        "sawtooth": lf.SawTooth(E_dyn_l=E_L, E_dyn_u=E_U),
        "nearfield": lf.NearField(E_dyn=E_L, K_p=K_P),
        "sawtooth+nearfield": lf.SawToothNearField(E_dyn_l=E_L, E_dyn_u=E_U, K_p=K_P),
        "lumped": lf.Lumped(K=2.0e7, C=3.0e4, dM=5.0),
        "rigid": lf.Rigid(),
    }


def time_grid(options) -> np.ndarray:
    return np.arange(options.n_steps + 1) * options.dt


_SIM_CACHE: dict = {}
_REF_CACHE: dict = {}


def simulate(soil, device=None, options=OPT):
    """lf.simulate, cached for the session (the Result is read-only by convention)."""
    device = lf.Device() if device is None else device
    key = (repr(soil), type(soil).__name__, repr(device), repr(options))
    if key not in _SIM_CACHE:
        _SIM_CACHE[key] = lf.simulate(soil, device, options)
    return _SIM_CACHE[key]


def reference(soil, device=None, options=OPT, stride=1):
    """reference_solution on every ``stride``-th point of the grid of ``options`` (single drop), cached.

    The reference's cost grows with the number of samples (one matrix exponential each), so long runs are
    compared on a sub-grid; its scalars (s_max, Fb_max, events, ...) do not depend on the sampling.
    """
    device = lf.Device() if device is None else device
    key = (repr(soil), type(soil).__name__, repr(device), options.dt, options.n_steps, options.catch, stride)
    if key not in _REF_CACHE:
        t_eval = time_grid(options)[::stride]
        _REF_CACHE[key] = reference_solution(
            ref_params(device, soil), t_eval, catch=options.catch, duration=options.n_steps * options.dt
        )
    return _REF_CACHE[key]


def events_of(series_event, dt):
    """[(t_sample, code)] of the nonzero entries of one drop's ``event`` series."""
    ev = np.asarray(series_event)
    idx = np.flatnonzero(ev)
    return [(i * dt, int(round(ev[i]))) for i in idx]


def rel_rms(x, x_ref):
    """RMS(x - x_ref) / max|x_ref| over the samples where the reference is defined."""
    x, x_ref = np.asarray(x), np.asarray(x_ref)
    ok = np.isfinite(x_ref)
    return float(np.sqrt(np.mean((x[ok] - x_ref[ok]) ** 2)) / np.max(np.abs(x_ref[ok])))


def rel(a, b) -> float:
    return abs(float(a) / float(b) - 1.0)


# ------------------------------------------------------------------------------------------------------
# cubic Hermite helpers (values and rates at both ends of a step, theta in [0, 1])


def hermite(th, x0, d0, x1, d1):
    """Cubic Hermite interpolant; d0, d1 are slopes per unit theta (rate * dt)."""
    t2 = th * th
    t3 = t2 * th
    return (2 * t3 - 3 * t2 + 1) * x0 + (t3 - 2 * t2 + th) * d0 + (3 * t2 - 2 * t3) * x1 + (t3 - t2) * d1


_GX, _GW = np.polynomial.legendre.leggauss(5)
_GX = 0.5 * (_GX + 1.0)
_GW = 0.5 * _GW


def integral_of_square(v, a, dt, theta_end=None):
    """Per-step integrals of (Hermite interpolant of v with rates a)^2 (5-point Gauss, exact for the cubic).

    With ``theta_end`` (scalar) only the single step [v[0], v[1]] is integrated, over [0, theta_end].
    """
    v, a = np.asarray(v, float), np.asarray(a, float)
    v0, v1, d0, d1 = v[:-1], v[1:], a[:-1] * dt, a[1:] * dt
    span = 1.0 if theta_end is None else float(theta_end)
    out = np.zeros(v0.shape)
    for x, w in zip(_GX, _GW):
        out = out + w * hermite(x * span, v0, d0, v1, d1) ** 2
    return out * dt * span


@pytest.fixture(scope="session")
def device():
    return lf.Device()


@pytest.fixture(scope="session")
def soils():
    return standard_soils()
