"""Monte Carlo studies: sample scenario parameters, simulate every sample, keep only the evaluation figures.

```toml
[montecarlo]
samples = 100000
seed = 1
chunk_size = 65536
[montecarlo.vary.soil]
E_dyn_l = { dist = "lognormal", median = 8e7, cov = 0.25 }
K_p = { dist = "uniform", low = 4e7, high = 2e8 }
[montecarlo.correlation]
names = ["soil.E_dyn_l", "soil.K_p"]
matrix = [[1.0, 0.5], [0.5, 1.0]]
```

How it works
- Sampling. Sample i draws its standard normals from ``jax.random.fold_in(PRNGKey(seed), i)``, so its
  values do not depend on the chunk size or on the device count. Correlation is a Gaussian copula: the
  normals are multiplied by the Cholesky factor of the given correlation matrix, then each is mapped to its
  marginal (uniform and truncated normal through the normal CDF).
- Simulation. :func:`lfwd_jax.api.run_reduced_many`: the solver's own step in one scan for a block of
  samples, keeping the evaluation figures as running maxima (no time series), one drop of
  ``montecarlo.duration`` at ``montecarlo.dt``. On CPU devices only the samples with a switch or a peak in a
  step run the event code there (``reduce_system``'s sparse mode). The propagators are exact between
  switches and switches are located inside the step, so a coarse dt costs little accuracy
  (docs/montecarlo.md).
- Chunks. Samples are processed ``chunk_size`` at a time (the last chunk is padded, so one program serves
  all chunks); each chunk is sharded over ``jax.devices()`` on the sample axis (a small study's programs run
  on the first device, :func:`_devices`). :func:`run_chunks` writes
  each finished chunk to a parts directory, from which an interrupted run resumes.
"""
from __future__ import annotations

import dataclasses
import hashlib
import inspect
import json
import math
import os
import shutil
import sys
import types
from collections.abc import Iterable
from functools import lru_cache, partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import ndtr, ndtri

from . import _programs, _xla
from ._io import CsvOutput, JsonOutput, commit_outputs, json_number, write_atomic
from .errors import ParameterError, ScenarioError
from .evaluate import EVALUATION_KEYS
from .result import S_MAX_PLAUSIBLE_MM
from .solver import Options

#: Distributions and their canonical parameters: what a sample is drawn from (:meth:`Distribution.transform`)
#: and what the summary and the resume fingerprint show.
DISTRIBUTIONS = {
    "normal": ("mean", "std"),
    "lognormal": ("median", "cov"),
    "uniform": ("low", "high"),
    "truncnormal": ("mean", "std", "low", "high"),
}

#: The parameters a scenario may give for each distribution: one of these sets, exactly (the first is the
#: canonical one). The others are converted (:meth:`Distribution.parse`): a normal's ``cov`` is std / |mean|;
#: a lognormal's ``mean`` and ``std`` (or ``cov``) are those of the variable itself, ``mu`` and ``sigma``
#: those of its logarithm; a truncated normal may leave out one of its bounds (no truncation on that side).
PARAMETRIZATIONS = {
    "normal": (("mean", "std"), ("mean", "cov")),
    "lognormal": (("median", "cov"), ("mean", "cov"), ("mean", "std"), ("mu", "sigma")),
    "uniform": (("low", "high"),),
    "truncnormal": (("mean", "std", "low", "high"), ("mean", "std", "low"), ("mean", "std", "high"),
                    ("mean", "cov", "low", "high"), ("mean", "cov", "low"), ("mean", "cov", "high")),
}

#: Other names of parameters, for every distribution (``sd = 1e7`` is ``std = 1e7``), and for the normal and
#: the truncated normal (``mu`` and ``sigma``: their mean and std; a lognormal's are those of its logarithm).
KEY_ALIASES = {"sd": "std", "min": "low", "max": "high"}
NORMAL_KEY_ALIASES = {"mu": "mean", "sigma": "std"}

#: Other names of the distributions (scipy.stats' among them).
DIST_ALIASES = {"gaussian": "normal", "lognorm": "lognormal", "log-normal": "lognormal",
                "truncnorm": "truncnormal", "truncated_normal": "truncnormal", "truncated-normal": "truncnormal"}

#: How each distribution's parameters may be given, in words (the error messages).
_TAKES = {
    "normal": "mean and std (or mu and sigma), or mean and cov",
    "lognormal": "median and cov, mean and cov, mean and std, or mu and sigma",
    "uniform": "low and high",
    "truncnormal": "mean and std (or mu and sigma, or mean and cov), with low, high or both",
}

#: The figures of every sample, in the order of the CSV columns after the varied parameters.
OUTPUT_KEYS = ("s_max_mm", "Evd_MN_m2", "s_over_v_ms", "buffer_force_max_N") + tuple(
    k for k in EVALUATION_KEYS if k not in ("s_max_mm", "Evd_MN_m2", "s_over_v_ms", "buffer_force_max_N")
)

#: Keys of the [montecarlo] section.
SECTION_KEYS = ("vary", "correlation", "samples", "seed", "chunk_size", "dt", "duration")

DEFAULT_SAMPLES = 1000
DEFAULT_CHUNK = 65536
DEFAULT_DT = 1e-4
DEFAULT_DURATION = 0.04
PERCENTILES = (1, 5, 25, 50, 75, 95, 99)
ELASTICITY_PREFIX = "dlnEvd_dln_"  # the columns of the per-sample elasticities' CSV (--elasticities-csv)
MAX_KEPT_SERIES = 100  # full time series are for looking at a few samples, not for storing the study
#: Sample i draws from fold_in(key, i), which takes i modulo 2^32: more samples would repeat the first ones.
MAX_SAMPLES = 2**32
MAX_SEED = 2**63 - 1  # PRNGKey takes a 64-bit seed
#: A lognormal's cov below this keeps sigma = sqrt(ln(1 + cov^2)) < 26 (as for its mu/sigma form).
MAX_LOGNORMAL_COV = 1e146


# ----------------------------------------------------------------------------------------------------------
# distributions


def _num(field, value):
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(float(value)):
        raise ScenarioError(field, f"must be a finite number, got {value!r}")
    return float(value)


@dataclasses.dataclass(frozen=True)
class Distribution:
    """A marginal distribution: ``kind`` (a key of DISTRIBUTIONS) and its parameters as floats."""

    kind: str
    params: tuple

    @classmethod
    def parse(cls, field: str, spec) -> "Distribution":
        """Validate ``{dist = ..., <params>}`` (any of the kind's PARAMETRIZATIONS, its name or one of
        DIST_ALIASES) and convert it to the canonical parameters; ScenarioError names ``field.<key>``."""
        if not isinstance(spec, dict):
            raise ScenarioError(field, f"must be a table like {{ dist = \"normal\", mean = ..., std = ... }}, got {spec!r}")
        if "dist" not in spec:
            raise ScenarioError(f"{field}.dist", f"is required; one of: {', '.join(DISTRIBUTIONS)}")
        given_kind = spec["dist"]
        kind = DIST_ALIASES.get(given_kind, given_kind) if isinstance(given_kind, str) else None
        if kind not in DISTRIBUTIONS:
            raise ScenarioError(f"{field}.dist", f"must be one of: {', '.join(DISTRIBUTIONS)}; got {given_kind!r}")
        takes = f"(dist {kind!r} takes {_TAKES[kind]})"
        # the keys as this kind names them (KEY_ALIASES), and the user's name of each, for the messages
        aliases = {**KEY_ALIASES, **(NORMAL_KEY_ALIASES if kind in ("normal", "truncnormal") else {})}
        named = {}
        for key in spec:
            if key == "dist":
                continue
            canon = aliases.get(key, key)
            if canon in named:
                raise ScenarioError(f"{field}.{key}", f"is the same parameter as {named[canon]} {takes}")
            named[canon] = key
        given = list(named)
        name = lambda k: named.get(k, k)  # noqa: E731
        choices = PARAMETRIZATIONS[kind]
        known = {k for keys in choices for k in keys}
        for key in given:
            if key not in known:
                raise ScenarioError(f"{field}.{name(key)}", f"unknown key {takes}")
        # the parametrization the keys come closest to: most keys in common, then fewest missing
        keys = max(choices, key=lambda c: (len(set(c) & set(given)), -len(set(c) - set(given))))
        for key in given:
            if key not in keys:
                raise ScenarioError(f"{field}.{name(key)}",
                                    f"cannot be given with {' and '.join(name(k) for k in keys if k in given)} {takes}")
        for key in keys:
            if key not in given:
                raise ScenarioError(f"{field}.{key}", f"is required {takes}")
        p = {k: _num(f"{field}.{name(k)}", spec[name(k)]) for k in keys}

        def positive(*names):
            for k in names:
                if k in p and not p[k] > 0:
                    raise ScenarioError(f"{field}.{name(k)}", f"must be > 0, got {p[k]:g}")

        positive("std", "cov", "sigma")
        if "cov" in p and kind in ("normal", "truncnormal"):  # std = cov |mean|
            if p["mean"] == 0:
                raise ScenarioError(f"{field}.{name('mean')}", "must not be 0 where cov is given (std = cov |mean|)")
            p["std"] = p.pop("cov") * abs(p["mean"])
        if kind == "lognormal":
            positive("median", "mean")
            if "mu" in p:  # the logarithm's mean and std: median exp(mu), cov sqrt(exp(sigma^2) - 1)
                if not -700.0 < p["mu"] < 700.0:
                    raise ScenarioError(f"{field}.mu",
                                        f"must be in (-700, 700) (exp(mu) is the median), got {p['mu']:g}")
                if not p["sigma"] < 26.0:
                    raise ScenarioError(f"{field}.sigma",
                                        f"must be < 26 (cov = sqrt(exp(sigma^2) - 1)), got {p['sigma']:g}")
                p = {"median": math.exp(p["mu"]), "cov": math.sqrt(math.expm1(p["sigma"] ** 2))}
            else:
                spread = "cov" if "cov" in p else "std"
                cov = p["cov"] if "cov" in p else p["std"] / p["mean"]
                if not cov < MAX_LOGNORMAL_COV:  # beyond, cov^2 overflows (and sigma > 26)
                    raise ScenarioError(f"{field}.{name(spread)}", f"gives cov = {cov:g}: must be < "
                                        f"{MAX_LOGNORMAL_COV:g} (sigma of the logarithm < 26)")
                if "mean" in p:  # the variable's own mean and std or cov: median = mean / sqrt(1 + cov^2)
                    p = {"median": p["mean"] / math.sqrt(1.0 + cov * cov), "cov": cov}
        if kind in ("uniform", "truncnormal"):
            lo, hi = p.setdefault("low", -math.inf), p.setdefault("high", math.inf)
            if not hi > lo:
                raise ScenarioError(f"{field}.{name('high')}", f"must be > {name('low')} = {lo:g}, got {hi:g}")
        dist = cls(kind, tuple(p[k] for k in DISTRIBUTIONS[kind]))
        if kind == "truncnormal" and not dist._truncation()[2] > 1e-300:
            side = name("low") if p["low"] > p["mean"] else name("high")
            raise ScenarioError(f"{field}.{side}", f"leaves the normal no probability in float64: [low, high] = "
                                f"[{p['low']:g}, {p['high']:g}] lies more than about 37 std = {37 * p['std']:g} "
                                f"from mean = {p['mean']:g}")
        return dist

    def _truncation(self):
        """A truncated normal's (sign, Phi(a), Phi(b) - Phi(a)) for its standardised bounds a < b, taken on
        the side of the mean where the normal CDF is accurate: sign -1 where the interval lies above the
        mean, whose mirror image [-b, -a] is then used (Phi(a) near 1 would lose the upper tail)."""
        mean, std, low, high = self.params
        a, b = (low - mean) / std, (high - mean) / std
        sign = 1.0
        if a > 0:
            sign, a, b = -1.0, -b, -a
        Phi = lambda t: 0.5 * math.erfc(-t / math.sqrt(2.0))  # noqa: E731 - the normal CDF
        return sign, Phi(a), Phi(b) - Phi(a)

    def transform(self, z):
        """The quantile of a standard normal z under this distribution (jax, elementwise)."""
        p = dict(zip(DISTRIBUTIONS[self.kind], self.params))
        if self.kind == "normal":
            return p["mean"] + p["std"] * z
        if self.kind == "lognormal":
            sigma = math.sqrt(math.log1p(p["cov"] ** 2))  # cov of a lognormal: sqrt(exp(sigma^2) - 1)
            return p["median"] * jnp.exp(sigma * z)
        if self.kind == "uniform":
            return p["low"] + (p["high"] - p["low"]) * ndtr(z)
        # truncnormal: the inverse CDF of the truncated normal, mean + std ndtri(Phi(a) + (Phi(b) - Phi(a)) Phi(z)),
        # mirrored where the interval lies above the mean (then z -> -z keeps the samples' order)
        sign, Fa, mass = self._truncation()
        x = p["mean"] + sign * p["std"] * ndtri(Fa + mass * ndtr(sign * z))
        return jnp.clip(x, p["low"], p["high"])

    def describe(self) -> str:
        """``lognormal(median=8e+07, cov=0.25)``: each parameter as "%g" where that is exact, else in full
        (the study's fingerprint holds it: two studies that differ in the 7th digit must not share chunks)."""
        def num(v):
            short = f"{v:g}"
            return short if float(short) == v else repr(float(v))

        return f"{self.kind}(" + ", ".join(f"{k}={num(v)}" for k, v in zip(DISTRIBUTIONS[self.kind], self.params)) + ")"


# ----------------------------------------------------------------------------------------------------------
# the study


def _varied_fields(scenario):
    """{section: tuple of numeric fields that can vary} for this scenario's device and soil model."""
    from .scenario import DEVICE_KEYS, SOIL_KEYS

    req, opt = SOIL_KEYS[scenario.soil.name]
    return {"device": tuple(DEVICE_KEYS), "soil": tuple(k for k in req + opt if k != "damping")}


@dataclasses.dataclass(frozen=True)
class Study:
    """A validated Monte Carlo study of one scenario (see :func:`study`)."""

    scenario: object
    names: tuple  # ("soil.E_dyn_l", ...)
    dists: tuple
    cholesky: np.ndarray | None
    samples: int
    seed: int
    chunk_size: int
    options: Options
    #: where options.dt came from: "scenario" (montecarlo.dt or the dt argument), "default" (DEFAULT_DT), or
    #: "refined" (the default was too coarse for the sampled box; :func:`check_samples` chose DEFAULT_DT / k)
    dt_source: str = "scenario"

    @property
    def columns(self) -> tuple:
        """CSV column of each varied parameter: the key, or section.key where two sections share it."""
        keys = [n.split(".", 1)[1] for n in self.names]
        return tuple(k if keys.count(k) == 1 else n for k, n in zip(keys, self.names))

    def fingerprint(self) -> str:
        """A hash of everything that determines the samples' results (for resuming)."""
        data = dict(
            scenario=self.scenario.to_dict(), names=self.names, dists=[d.describe() for d in self.dists],
            cholesky=None if self.cholesky is None else self.cholesky.tolist(), seed=self.seed,
            options=repr(self.options), outputs=OUTPUT_KEYS,
        )
        return hashlib.sha256(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()


def _int(field, value, lo, hi=None):
    allowed = f"an integer >= {lo}" if hi is None else f"an integer in [{lo}, {hi}]"
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ScenarioError(field, f"must be {allowed}, got {value!r}")
    if value < lo or (hi is not None and value > hi):
        raise ScenarioError(field, f"must be {allowed}, got {value}")
    return int(value)


def study(scenario, samples=None, seed=None, vary=None, correlation=None, chunk_size=None, dt=None,
          duration=None) -> Study:
    """Validate the ``[montecarlo]`` section of ``scenario`` (arguments given here override it)."""
    sec = scenario.extra.get("montecarlo", {})
    if not isinstance(sec, dict):
        raise ScenarioError("montecarlo", f"must be a table [montecarlo], got {sec!r}")
    sec = dict(sec)
    for key in sec:
        if key not in SECTION_KEYS:
            raise ScenarioError(f"montecarlo.{key}", f"unknown key; allowed: {', '.join(SECTION_KEYS)}")
    over = dict(vary=vary, correlation=correlation, samples=samples, seed=seed, chunk_size=chunk_size, dt=dt,
                duration=duration)
    sec.update({k: v for k, v in over.items() if v is not None})
    n = _int("montecarlo.samples", sec.get("samples", DEFAULT_SAMPLES), 1, MAX_SAMPLES)
    sd = _int("montecarlo.seed", sec.get("seed", 0), 0, MAX_SEED)
    cs = _int("montecarlo.chunk_size", sec.get("chunk_size", DEFAULT_CHUNK), 1)
    vary = sec.get("vary")
    if not isinstance(vary, dict) or not vary:
        raise ScenarioError("montecarlo.vary", "is required: a table of [montecarlo.vary.device] / [montecarlo.vary.soil] fields")
    fields = _varied_fields(scenario)
    names, dists = [], []
    for section, entries in vary.items():
        if section not in fields:
            raise ScenarioError(f"montecarlo.vary.{section}", "unknown section; allowed: device, soil")
        if not isinstance(entries, dict):
            raise ScenarioError(f"montecarlo.vary.{section}", f"must be a table of fields, got {entries!r}")
        for key, spec in entries.items():
            field = f"montecarlo.vary.{section}.{key}"
            if key not in fields[section]:
                what = f"soil model {scenario.soil.name!r}" if section == "soil" else "the device"
                raise ScenarioError(field, f"is not a field of {what} (it has: {', '.join(fields[section]) or 'none'})")
            names.append(f"{section}.{key}")
            dists.append(Distribution.parse(field, spec))
    if not names:
        raise ScenarioError("montecarlo.vary", "varies no field: give at least one, e.g. [montecarlo.vary.soil] "
                            "E_dyn_l = { dist = \"lognormal\", median = 8e7, cov = 0.25 }")
    L = _cholesky(sec.get("correlation"), names)
    try:
        options = Options(dt=_num("montecarlo.dt", sec.get("dt", DEFAULT_DT)),
                          duration=_num("montecarlo.duration", sec.get("duration", DEFAULT_DURATION)),
                          catch=scenario.options.catch, squarings=scenario.options.squarings)
    except ParameterError as e:
        raise ScenarioError(e.field.replace("simulation.", "montecarlo."), e.message) from None
    return Study(scenario, tuple(names), tuple(dists), L, n, sd, cs, options,
                 dt_source="scenario" if "dt" in sec else "default")


def _cholesky(corr, names):
    """Lower Cholesky factor of the full correlation matrix (identity where not given), or None."""
    if corr is None:
        return None
    f = "montecarlo.correlation"
    if not isinstance(corr, dict) or set(corr) - {"names", "matrix"} or "names" not in corr or "matrix" not in corr:
        raise ScenarioError(f, "must be a table { names = [\"soil.E_dyn_l\", ...], matrix = [[...], ...] }")
    cn = corr["names"]
    if not isinstance(cn, list) or not all(isinstance(x, str) for x in cn):
        raise ScenarioError(f"{f}.names", f"must be a list of distinct varied fields, got {cn!r}")
    resolved = []
    for x in cn:  # "soil.E_dyn_l", or "E_dyn_l" where one section alone varies that key (the CSV column)
        match = [x] if x in names else [n for n in names if n.split(".", 1)[1] == x]
        if len(match) != 1:
            why = "names two varied fields: give its section" if match else "is not a varied field"
            raise ScenarioError(f"{f}.names", f"{x!r} {why} (varied: {', '.join(names)})")
        resolved.append(match[0])
    if len(set(resolved)) != len(resolved):
        raise ScenarioError(f"{f}.names", f"must be a list of distinct varied fields, got {cn!r}")
    cn = resolved
    rows = corr["matrix"]
    if not (isinstance(rows, list) and all(isinstance(r, list) for r in rows)
            and all(isinstance(x, (int, float)) and not isinstance(x, bool) for r in rows for x in r)):
        raise ScenarioError(f"{f}.matrix", f"must be a square matrix of numbers (a list of rows), got {rows!r}")
    try:
        R = np.array(rows, dtype=float)
    except ValueError:  # ragged rows
        raise ScenarioError(f"{f}.matrix", f"must be a square matrix of numbers (a list of rows), got {rows!r}") from None
    k = len(cn)
    if R.shape != (k, k):
        raise ScenarioError(f"{f}.matrix", f"must be {k} x {k} (one row per name), got shape {R.shape}")
    if not np.all(np.isfinite(R)) or not np.allclose(R, R.T, rtol=0, atol=1e-12) or not np.allclose(np.diag(R), 1.0):
        raise ScenarioError(f"{f}.matrix", "must be symmetric with ones on the diagonal")
    if np.any(np.abs(R) > 1):
        raise ScenarioError(f"{f}.matrix", "entries must lie in [-1, 1]")
    full = np.eye(len(names))
    idx = [names.index(x) for x in cn]
    full[np.ix_(idx, idx)] = R
    try:
        L = np.linalg.cholesky(full)
    except np.linalg.LinAlgError:
        raise ScenarioError(f"{f}.matrix", "is not positive definite") from None
    if np.min(np.diag(L)) < 1e-8:
        raise ScenarioError(f"{f}.matrix", "is not positive definite (numerically singular)")
    return L


# ----------------------------------------------------------------------------------------------------------
# per sample (pure jax)


def _parameters(st: Study, i):
    """The varied parameter values of sample ``i`` (jax, shape (d,))."""
    key = jax.random.fold_in(jax.random.PRNGKey(st.seed), i)
    z = jax.random.normal(key, (len(st.names),), dtype=jnp.float64)
    if st.cholesky is not None:
        z = jnp.asarray(st.cholesky) @ z
    return jnp.stack([d.transform(z[j]) for j, d in enumerate(st.dists)])


def _models(st: Study, theta, names=None):
    """(device, soil) of the scenario with the fields ``names`` (default: the varied ones) set to theta."""
    names = st.names if names is None else names
    dev, soil = {}, {}
    for j, n in enumerate(names):
        section, key = n.split(".", 1)
        (dev if section == "device" else soil)[key] = theta[j]
    device = dataclasses.replace(st.scenario.device, **dev) if dev else st.scenario.device
    soil_m = dataclasses.replace(st.scenario.soil, **soil) if soil else st.scenario.soil
    return device, soil_m


def _scenario_value(st: Study, name: str) -> float:
    """The scenario's value of the dotted field ``name`` (``soil.K_p``, ``device.drop_height``)."""
    section, _, key = name.partition(".")
    return float(getattr(st.scenario.device if section == "device" else st.scenario.soil, key))


def _figures_many(st: Study, thetas, names=None, steps=None, s_max_only=False, tables=None):
    """The figures of a batch of samples, thetas (B, d): one scan for all of them
    (:func:`lfwd_jax.api.run_reduced_many`, with its ``steps``, ``s_max_only`` and ``tables``; its sparse
    event path on CPU devices). A dict of (B,) arrays."""
    from .api import run_reduced_many

    device, soil = _models(st, [thetas[:, j] for j in range(thetas.shape[1])], names)
    ev = run_reduced_many(device, soil, st.options, sparse=_on_cpu(), steps=steps, s_max_only=s_max_only,
                          tables=tables)
    return {k: v[0] for k, v in ev.items()}


def _key(st: Study):
    return (st.names, st.dists, None if st.cholesky is None else st.cholesky.tobytes(), st.seed, repr(st.options),
            repr(st.scenario.device), repr(st.scenario.soil), type(st.scenario.soil).__name__)


_PROGRAMS: dict = {}


def _devices(quick: bool = False) -> list:
    """The devices that a program's samples are sharded over: ``jax.devices()``, or for the programs of a
    small study on CPU devices (``quick``, :data:`QUICK_SAMPLES`) this process's first one alone: they
    compile faster for one device (0.1-0.4 s of a first call of about 3 s, docs/performance.md "Small
    studies also run on one device"), and their run is short. The device count changes no number. In a
    run over several processes (``jax.distributed.initialize``) ``jax.devices()`` holds every process's
    devices and each process computes its own shards; a small study is computed whole by every process."""
    if quick and _on_cpu():
        return jax.local_devices()[:1]
    return jax.devices()


def _lead() -> bool:
    """True in the process that writes the outputs: the only one, or process 0 of a run over several."""
    return jax.process_index() == 0


def _fetch(x) -> np.ndarray:
    """A (sharded) array's values in this process: gathered from every process's shards where it spans
    devices of other processes (a run over several, ``jax.distributed.initialize``)."""
    if getattr(x, "is_fully_addressable", True):
        return np.asarray(x)
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(x, tiled=True))


def _from_lead(x):
    """Process 0's value of the numpy array ``x`` in every process (itself where there is one process):
    what process 0 read from disk, so that every process runs the same chunks."""
    if jax.process_count() == 1:
        return x
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.broadcast_one_to_all(x))


def _mesh(quick: bool = False):
    from jax.sharding import Mesh

    return Mesh(np.array(_devices(quick)), ("samples",))


#: Samples per vectorised pass on a CPU device: each device runs its share of the chunk as a loop over
#: blocks of exactly this many samples (the share padded to whole blocks), so that the step's arrays stay in
#: the core's cache and every sample is computed by the same program whatever the device count and chunk
#: size (bit for bit: XLA compiles the time loop whole, see lfwd_jax/_xla.py, and its code depends on the
#: array shape). Measured on the 2-core AMD EPYC with AVX-512 (in-process A/B, 8192 samples, one device,
#: median of 7): 38,347 / 41,206 / 42,723 sims/s at 64 / 96 / 128 and dt = 1e-4 s, 58,828 / 63,123 / 64,033 at
#: 2e-4 s, 38,073 at 256; wider blocks fill the groups of the event code better (docs/montecarlo.md). On the
#: AVX2 host with groups of 4 (2026-12-22; run_chunks of 16384 samples, 2 devices, both versions in one
#: process, 6 alternated runs): 70,735 sims/s median at 128 against 64,585 at 256, the tables the same.
CPU_BATCH = 128


def _on_cpu() -> bool:
    """True when every JAX device is a CPU (blocks of CPU_BATCH samples, the sparse event path)."""
    return all(d.platform == "cpu" for d in jax.devices())


def _in_blocks(fn, xs):
    """fn of a batch (arrays with a leading sample axis) evaluated as a lax.map over blocks of exactly
    CPU_BATCH samples (padded with copies of the last sample, which are dropped)."""
    n = xs[0].shape[0]
    blocks = -(-n // CPU_BATCH)
    pad = blocks * CPU_BATCH - n

    def split(x):
        if pad:
            x = jnp.concatenate([x, jnp.broadcast_to(x[-1:], (pad,) + x.shape[1:])])
        return x.reshape((blocks, CPU_BATCH) + x.shape[1:])

    parts = tuple(split(x) for x in xs)

    def block(b):
        b = _outside_whole_loops(b)
        return fn(*(p[b] for p in parts))

    out = jax.lax.map(block, jnp.arange(blocks))
    return jax.tree.map(lambda y: y.reshape((blocks * CPU_BATCH,) + y.shape[2:])[:n], out)


def _outside_whole_loops(i):
    """The integer ``i``, passed through a sort (a no-op for its value).

    XLA's CPU backend compiles a while loop whose body holds no sort as one function (:mod:`lfwd_jax._xla`,
    docs/performance.md). That is what makes the time loop fast, but for the loop over blocks around it
    it only costs compile time: the whole nest compiled as one function took 21 s instead of 4.3 s (the
    chunk program, 16 blocks, the same speed). A sort in the block loop's body keeps that loop apart.
    """
    return jnp.sort(jnp.stack([i, i]))[0]


#: XLA options of the Monte Carlo programs on CPU devices: XLA's LLVM IR fusion emitters instead of its
#: newer MLIR ones (default since about JAX 0.5), LLVM's -O2 instead of XLA's default -O3 (backend
#: optimization level 3), and vectors of 512 bits where the CPU has them (AVX-512; XLA's default prefers 256,
#: a CPU without them is unaffected). The first two compile the large time loop of ``run_reduced_many``
#: faster, and its code is no slower; the third makes it faster. Measured in docs/performance.md. The same
#: arithmetic: the table is bit for bit the same with and without.
#: An option that ``XLA_FLAGS`` sets is left to the flag (a per-compile option would override it).
CPU_COMPILER_OPTIONS = {"xla_cpu_use_fusion_emitters": False, "xla_backend_optimization_level": 2,
                        "xla_cpu_prefer_vector_width": 512}


def _known(options) -> bool:
    try:
        jax.jit(lambda x: x + 1.0, compiler_options=options).lower(1.0).compile()
    except Exception:  # noqa: BLE001 - an unknown option
        return False
    return True


@lru_cache(maxsize=None)
def _cpu_compiler_options():
    """The CPU_COMPILER_OPTIONS that this jaxlib knows (probe compiles, once) and that ``XLA_FLAGS`` does not
    set (the user's value is kept, :func:`lfwd_jax._xla.given_in_flags`), or None for XLA's defaults."""
    wanted = _xla.given_in_flags(CPU_COMPILER_OPTIONS, os.environ.get("XLA_FLAGS", ""))
    if not wanted:
        return None
    if _known(wanted):
        return wanted
    known = {k: v for k, v in wanted.items() if _known({k: v})}
    return known or None


#: Studies (and elasticity calls) of at most this many samples compile their programs at LLVM's level 0
#: instead of CPU_COMPILER_OPTIONS' level 2 ("quick"): XLA's compile is most of a small study's first call,
#: and level 0 compiles it in about 60 % of the time while its code runs about 9x slower, which costs less
#: than the compile saves up to about this many samples (docs/performance.md, "Small studies compile quick").
#: The numbers differ from level 2's in the last bits (1e-14 relative), so a study of at most QUICK_SAMPLES
#: samples and a larger one with the same seed agree to round-off, not bit for bit; the chunk size and the
#: device count still change nothing. A level named in XLA_FLAGS is used instead, for every study.
QUICK_SAMPLES = 4096


def _quick(samples: int) -> bool:
    return samples <= QUICK_SAMPLES


def _compiler_options(quick: bool = False):
    """The compiler options of this package's Monte Carlo programs on the current devices (None: XLA's);
    ``quick``: a small study's (LLVM level 0, see :data:`QUICK_SAMPLES`)."""
    options = _cpu_compiler_options() if _on_cpu() else None
    if quick and options is not None and "xla_backend_optimization_level" in options:
        options = {**options, "xla_backend_optimization_level": 0}
    return options


def _batched(fn, n_args=1, quick=False):
    """jit of ``fn``, a function of a batch of samples (arrays with a leading sample axis); on CPU devices a
    loop over CPU_BATCH-sample blocks, run by every device on its own shard (shard_map) when there are
    several. Elsewhere the whole sharded batch in one call. Compiled by :func:`_compiling`, which gives the
    compile :func:`_compiler_options`."""
    def local(*xs):
        return _in_blocks(fn, xs)

    if _on_cpu():
        if len(_devices(quick)) == 1:
            return jax.jit(local)
        from jax.sharding import PartitionSpec

        spec = PartitionSpec("samples")
        return jax.jit(jax.shard_map(local, mesh=_mesh(quick), in_specs=(spec,) * n_args, out_specs=spec,
                                     check_vma=False))
    return jax.jit(fn)


def _chunk_programs(st: Study):
    """The two jit programs of a chunk, the sample axis sharded over the devices of :func:`_devices`:
    ``draw``, sample indices i -> (theta_i, the propagators of sample i's four modes), and ``simulate``,
    (theta, propagators) -> figures. One program would do, but as two XLA compiles them at once on two
    cores (:func:`compile_ahead`). The numbers are those of one program to round-off (XLA compiles the
    propagators' loops in another context: up to 5e-15 relative, tests/test_montecarlo.py), and still the
    same whatever the chunk size and device count."""
    key = ("chunk", _quick(st.samples)) + _key(st)
    if key not in _PROGRAMS:
        from .api import batched_system
        from .solver import propagators_many

        def draw(i):
            theta = jax.vmap(lambda k: _parameters(st, k))(i)
            device, soil = _models(st, [theta[:, j] for j in range(theta.shape[1])])
            return theta, propagators_many(batched_system(device, soil)[1], st.options)

        def simulate(theta, tables):
            f = _figures_many(st, theta, tables=tables)
            return jnp.stack([f[k] for k in OUTPUT_KEYS], axis=1)

        quick = _quick(st.samples)
        _PROGRAMS[key] = (_batched(draw, quick=quick), _batched(simulate, n_args=2, quick=quick))
    return _PROGRAMS[key]


def _padded(n: int, quick: bool = False) -> int:
    nd = len(_devices(quick))
    return -(-n // nd) * nd


def _sharding(quick: bool = False):
    """The sharding of a program's sample axis: the one device of :func:`_devices`, or split over them."""
    from jax.sharding import NamedSharding, PartitionSpec, SingleDeviceSharding

    devices = _devices(quick)
    if len(devices) == 1:
        return SingleDeviceSharding(devices[0])
    return NamedSharding(_mesh(quick), PartitionSpec("samples"))


def _put(x, quick: bool = False):
    """x on the devices of :func:`_devices`, sharded on its first axis."""
    return jax.device_put(x, _sharding(quick))


def _spec(shape, dtype, quick: bool = False):
    """The argument of that shape and dtype, placed as :func:`_put` places it (what a program is lowered for)."""
    return jax.ShapeDtypeStruct(shape, dtype, sharding=_sharding(quick))


def _width(st: Study) -> int:
    """Samples per program call: the chunk size (at most the sample count), padded to the device count."""
    return _padded(min(st.chunk_size, st.samples), _quick(st.samples))


def _compiled_key(st: Study) -> tuple:
    quick = _quick(st.samples)
    return ("compiled", _width(st), len(_devices(quick)), quick) + _key(st)


_BACKGROUND: list = []  # the threads that compile ahead, started on first use


def _compiling(name: str, prog, key: tuple, args: tuple, quick: bool):
    """``prog`` lowered for ``args`` here (or its kept program read back, :mod:`lfwd_jax._programs`) and
    compiled on a background thread with :func:`_compiler_options` (their probe compile, once, there too):
    a Future, kept in _PROGRAMS under ``key`` for the rest of the process (:func:`_compiled_result` waits
    for it). XLA compiles without holding Python's lock, so the caller traces the next program or checks
    the samples meanwhile, and two compiles run at once on two cores (docs/performance.md, "The first call").
    """
    if key not in _PROGRAMS:
        if not _BACKGROUND:
            from concurrent.futures import ThreadPoolExecutor

            _BACKGROUND.append(ThreadPoolExecutor(max_workers=2, thread_name_prefix="lfwd-compile"))
        kept = _programs.lowered(name, prog, repr(key), args)
        low = kept if kept is not None else prog.lower(*args)
        _PROGRAMS[key] = _BACKGROUND[0].submit(lambda: low.compile(_compiler_options(quick)))
    return _PROGRAMS[key]


def _compiled_result(key: tuple):
    """The compiled program of :func:`_compiling`'s ``key``, waited for; a compile that failed raises here
    and is dropped, so that the next call compiles again."""
    try:
        return _PROGRAMS[key].result()
    except BaseException:
        _PROGRAMS.pop(key, None)
        raise


def compile_ahead(st: Study) -> None:
    """Start compiling the two chunk programs of ``st`` (:func:`_chunk_programs`) on background threads.

    The simulation program, the larger, is lowered first (its arguments' shapes are known without the draw
    program) and compiles while the draw program is lowered and compiled on the other core and while the
    caller checks the samples (:func:`check_samples`); :func:`compiled_chunk` waits for both. A cold first
    call of a small study took 0.5-0.7 s less than with one program compiled after the checks
    (docs/performance.md, "The first call"). A no-op where the programs are compiled or being compiled.
    """
    from .solver import propagators_many_shape

    quick, width, key = _quick(st.samples), _width(st), _compiled_key(st)
    draw, simulate = _chunk_programs(st)
    drawn = tuple(_spec(shape, jnp.float64, quick) for shape in ((width, len(st.names)), propagators_many_shape(width)))
    _compiling("montecarlo", simulate, key + ("simulate",), drawn, quick)
    _compiling("montecarlo_draw", draw, key + ("draw",), (_spec((width,), jnp.int64, quick),), quick)


def compiled_chunk(st: Study):
    """The compiled chunk program, indices -> (theta, figures), so that compilation is timed apart: the two
    programs of :func:`_chunk_programs`, compiled ahead of time (:func:`compile_ahead`; this waits for them)."""
    compile_ahead(st)
    key, sharding = _compiled_key(st), _sharding(_quick(st.samples))
    simulate, draw = _compiled_result(key + ("simulate",)), _compiled_result(key + ("draw",))

    def chunk(x):
        theta, tables = jax.device_put(draw(x), sharding)  # (a no-op where they are there already)
        return theta, simulate(theta, tables)

    return chunk


def simulate_chunk(st: Study, start: int, size: int) -> np.ndarray:
    """Rows (size, d + len(OUTPUT_KEYS)) of samples start .. start + size - 1 (chunk_size-padded program)."""
    idx = np.arange(start, start + _width(st), dtype=np.int64)
    theta, out = compiled_chunk(st)(_put(idx, _quick(st.samples)))
    return np.concatenate([_fetch(theta), _fetch(out)], axis=1)[:size]


def _parameter_program(st: Study):
    """jit of sample indices -> their parameters (what :func:`check_samples` bounds; compiled quick: the
    simulation's programs draw their own)."""
    key = ("params",) + _key(st)
    if key not in _PROGRAMS:
        _PROGRAMS[key] = jax.jit(jax.vmap(lambda i: _parameters(st, i)), compiler_options=_compiler_options(quick=True))
    return _PROGRAMS[key]


def check_samples(st: Study) -> Study:
    """Check every sample's parameters against the model's ranges before anything is simulated or written.

    The samples are drawn (cheap) chunk by chunk and passed through the Device/soil validation; a value out
    of range raises a ScenarioError naming ``montecarlo.vary.<section>.<key>``. dt is checked against the
    stiffest oscillation and the fastest decay at the corners of the sampled box (:func:`_corners`). A small
    study whose chunk programs are compiling (:func:`compile_ahead`) is drawn by the chunks' draw program.

    Returns the study, with its dt refined where the scenario gives none and the default is too coarse for
    some corner (:func:`_refined_dt`); a dt the user gave is checked, never changed.
    """
    lo = np.full(len(st.names), np.inf)
    hi = np.full(len(st.names), -np.inf)
    if _quick(st.samples) and _compiled_key(st) + ("draw",) in _PROGRAMS:
        # the chunks' own draw program, which compile_ahead compiles anyway: a small study's checks then
        # compile nothing of their own (its first call is mostly compiles), and bound the values it simulates
        draw = _compiled_result(_compiled_key(st) + ("draw",))

        def prog(i):
            return _fetch(draw(_put(i, True))[0])
    else:
        prog = _parameter_program(st)

    width = _width(st)
    for start in range(0, st.samples, width):
        size = min(width, st.samples - start)
        theta = np.asarray(prog(np.arange(start, start + width, dtype=np.int64)))[:size]
        lo, hi = np.minimum(lo, theta.min(0)), np.maximum(hi, theta.max(0))
    _validate_fields(st, lo, hi)
    checks = _corner_checks(st, lo, hi)
    if st.dt_source == "default":
        st = _refined_dt(st, checks)
        if st.dt_source == "refined":
            checks = _corner_checks(st, lo, hi)
    _check_dt(checks)
    return st


#: Up to this many varied parameters every corner of the sampled box is checked for dt (2^d corners).
ALL_CORNERS = 10


def _corners(lo, hi):
    """Corners of the box [lo, hi] at which dt is checked: all 2^d of them for d <= ALL_CORNERS (the stiffest
    oscillation and the fastest decay need, e.g., a large K or C with a small mass, which neither the
    all-low nor the all-high corner has); beyond, those two and the ones that differ from them in one
    parameter."""
    d = len(lo)
    if d <= ALL_CORNERS:
        return [np.where([(i >> j) & 1 for j in range(d)], hi, lo) for i in range(2**d)]
    flips = [np.where(np.arange(d) == j, b, a) for a, b in ((lo, hi), (hi, lo)) for j in range(d)]
    return [lo, hi] + flips


def _validate_fields(st, lo, hi):
    """Every varied field at its lowest and highest sample (the others at their lowest) through the model's
    validation; a value out of range raises a ScenarioError naming ``montecarlo.vary.<section>.<key>``."""
    for j, n in enumerate(st.names):
        for v in (lo[j], hi[j]):
            theta = np.array([lo[i] if i != j else v for i in range(len(st.names))])
            theta[j] = v
            try:
                device, soil = _models(st, [float(x) for x in theta])
                dataclasses.replace(device)  # runs the checks of __post_init__ on concrete values
                dataclasses.replace(soil)
            except ParameterError as e:
                hint = ""
                if st.dists[j].kind == "normal":  # unbounded: the more samples, the further its tails reach
                    hint = "; a normal reaches any value with enough samples: bound it (truncnormal) or use a lognormal"
                raise ScenarioError(f"montecarlo.vary.{n}",
                                    f"samples reach {v:g}, outside the model's range: {e.message}{hint}") from None


def _corner_checks(st, lo, hi) -> list:
    """``(limit, error)`` of :func:`lfwd_jax.solver.resolution_check` at every corner of :func:`_corners`."""
    from .solver import resolution_check
    from .system import assemble

    out = []
    for corner in _corners(lo, hi):
        device, soil = _models(st, [float(x) for x in corner])
        out.append(resolution_check(assemble(device, soil.coefficients(device.plate_radius)), st.options))
    return out


def _refined_dt(st, checks) -> Study:
    """The study at the largest DEFAULT_DT / k (k = 1, 2, 3, ...) that every corner accepts.

    Used where the scenario gives no dt: a stiff soil or device (a period under 2 ms, a near field beyond
    what the propagators resolve at 1e-4 s) then runs at a finer step instead of failing on a dt the user
    never chose. A whole fraction of the default keeps the default duration a whole number of steps."""
    limit = min(lim for lim, _ in checks)
    if all(err is None for _, err in checks) or not np.isfinite(limit) or limit <= 0:
        return st
    k = max(2, math.ceil(st.options.dt / limit * (1 - 1e-12)))
    try:
        options = dataclasses.replace(st.options, dt=st.options.dt / k)
    except ParameterError as e:  # beyond 5e6 steps per drop: the default cannot be refined that far
        raise ScenarioError("montecarlo.dt", f"the stiffest samples need dt <= {limit:.3g} s, where "
                            f"{e.message}; set montecarlo.duration or bound the varied fields") from None
    return dataclasses.replace(st, options=options, dt_source="refined")


def _check_dt(checks) -> None:
    """Raise the error of the corner with the smallest dt limit, if any corner rejects the study's dt."""
    # every corner is checked, and a failure reports the corner with the smallest dt limit: its error names
    # the dt that every corner accepts (reporting the first corner that failed named its own, larger limit,
    # and a rerun at it failed again)
    failed = [(limit, error) for limit, error in checks if error is not None]
    if failed:
        e = min(failed, key=lambda f: f[0])[1]
        field = "montecarlo.dt" if e.field == "simulation.dt" else e.field
        raise ScenarioError(field, f"{e.message} (at the extreme samples)") from None


# ----------------------------------------------------------------------------------------------------------
# running a study in chunks


MANIFEST = "manifest.json"


def parts_dir(output) -> Path:
    """The directory beside ``output`` that holds the finished chunks of a run (``SAMPLES.csv.parts``)."""
    p = Path(output)
    return p.with_name(p.name + ".parts")


def finished_chunks(parts: Path) -> list:
    """The chunk files of a run's ``parts`` folder (:func:`parts_dir`), in order; none where it is missing."""
    return sorted(parts.glob("chunk_*.npy")) if parts.is_dir() else []


def run_chunks(st: Study, parts: Path | None = None, resume: bool = False, progress: bool = False):
    """Simulate all samples chunk by chunk; returns the (N, d + outputs) table and the sims/s achieved.

    With ``parts``, each finished chunk is written there (atomically, ``chunk_000000.npy`` ...) beside a
    manifest of the run; with ``resume`` the chunks already there are reused (the manifest must match; a
    chunk file that cannot be read or has another shape is simulated again). A run that stops (an error,
    Ctrl-C) before its first chunk is on disk leaves no ``parts`` folder, and no folder it created for it.
    """
    import time

    from ._io import missing_parents

    n_chunks = -(-st.samples // st.chunk_size)
    width = len(st.columns) + len(OUTPUT_KEYS)
    manifest = dict(fingerprint=st.fingerprint(), seed=st.seed, samples=st.samples, chunk_size=st.chunk_size,
                    columns=list(st.columns) + list(OUTPUT_KEYS))
    done = {}
    lead = _lead()  # in a run over several processes only process 0 reads and writes the parts
    if parts is not None:
        parts = Path(parts)
        foreign = False
        if lead and parts.exists() and resume:
            try:
                old = json.loads((parts / MANIFEST).read_text())
            except (OSError, ValueError):
                old = None
            foreign = old != manifest
            if not foreign:
                for k in range(n_chunks):
                    f = parts / f"chunk_{k:06d}.npy"
                    if f.exists():
                        try:  # written atomically, so only damage or another program changes one
                            rows = np.load(f)
                        except (OSError, ValueError, EOFError):
                            continue
                        if rows.shape == (min(st.chunk_size, st.samples - k * st.chunk_size), width) \
                                and rows.dtype == np.float64:
                            done[k] = rows
        if _from_lead(np.array([int(foreign)], np.int32))[0]:
            raise ScenarioError("--resume", f"the parts in {parts} belong to a different run "
                                "(scenario, seed, samples or chunk size differ); rerun without --resume")
        created = missing_parents(parts) if lead else []
        if lead:
            if parts.exists() and not resume:
                shutil.rmtree(parts)
            parts.mkdir(parents=True, exist_ok=True)
            write_atomic(parts / MANIFEST, lambda t: Path(t).write_text(json.dumps(manifest, indent=1)))
        # every process runs the chunks process 0 has not found, in step (one process: done as it is)
        found = _from_lead(np.array([int(k in done) for k in range(n_chunks)], np.int32))
        done = {k: _from_lead(done[k] if lead else np.zeros((min(st.chunk_size, st.samples - k * st.chunk_size), width)))
                for k in np.flatnonzero(found).tolist()}
    bar = _progress(st.samples, progress and lead)
    bar.update(sum(len(v) for v in done.values()))
    blocks, t_sim, n_sim = [], 0.0, 0
    try:  # the bar is closed (its line ended) also when the run is interrupted
        if len(done) < n_chunks:
            compiled_chunk(st)
        for k in range(n_chunks):
            start = k * st.chunk_size
            size = min(st.chunk_size, st.samples - start)
            if k in done:
                blocks.append(done[k])
                continue
            t0 = time.perf_counter()
            rows = simulate_chunk(st, start, size)
            t_sim += time.perf_counter() - t0
            n_sim += size
            if parts is not None and lead:
                write_atomic(parts / f"chunk_{k:06d}.npy", lambda t, rows=rows: _save_npy(t, rows))
            blocks.append(rows)
            bar.update(size)
    except BaseException:
        if parts is not None and lead and not finished_chunks(parts):  # nothing to resume: no trace
            shutil.rmtree(parts, ignore_errors=True)
            for d in reversed(created):
                try:
                    d.rmdir()
                except OSError:
                    pass
        raise
    finally:
        bar.close()
    table = np.concatenate(blocks, axis=0)
    return table, (n_sim / t_sim if t_sim > 0 else None)


def _save_npy(path, rows):
    with open(path, "wb") as fh:
        np.save(fh, rows)


def _progress(total, enabled):
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm is a dependency; without it there is simply no bar
        enabled = False
    if not enabled:
        class _Null:
            def update(self, n):
                pass

            def close(self):
                pass

        return _Null()
    return tqdm(total=total, unit="sim", unit_scale=True, file=sys.stderr, dynamic_ncols=True)


# ----------------------------------------------------------------------------------------------------------
# result


@dataclasses.dataclass
class MonteCarloResult(JsonOutput, CsvOutput):
    """What :func:`montecarlo` returns.

    table: dict of (N,) numpy arrays: one per varied parameter (named as the CSV columns), then the figures
    ``OUTPUT_KEYS``. series: {sample index: Result} for the samples in ``keep_series``. throughput: sims/s.
    """

    study: Study
    table: dict
    throughput: float | None = None
    series: dict = dataclasses.field(default_factory=dict)
    _elasticities: dict | None = None

    @property
    def columns(self) -> tuple:
        return tuple(self.table)

    @property
    def count(self) -> int:
        return int(len(next(iter(self.table.values()))))

    def summary_dict(self) -> dict:
        """Count, throughput, and for every output its mean, std, the standard error of the mean (``sem``,
        std / sqrt(n) with n - 1 in the std) and percentiles (nan-aware); the step ``dt_s`` and where it came
        from, ``dt_source`` (see :class:`Study`)."""
        out = {"count": self.count, "throughput_sims_per_s": self.throughput, "seed": self.study.seed,
               "dt_s": self.study.options.dt, "dt_source": self.study.dt_source,
               "duration_s": self.study.options.duration,
               "varied": {c: d.describe() for c, d in zip(self.study.columns, self.study.dists)}, "outputs": {}}
        for k in OUTPUT_KEYS:
            x = np.asarray(self.table[k], float)
            ok = np.isfinite(x)
            entry = {"mean": json_number(np.mean(x[ok])) if ok.any() else None,
                     "std": json_number(np.std(x[ok])) if ok.any() else None, "n_finite": int(ok.sum()),
                     # the standard error of the mean: how far the mean of this many samples may be off
                     "sem": json_number(np.std(x[ok], ddof=1) / math.sqrt(ok.sum())) if ok.sum() > 1 else None}
            for q in PERCENTILES:
                entry[f"p{q}"] = json_number(np.percentile(x[ok], q)) if ok.any() else None
            out["outputs"][k] = entry
        n_up = np.asarray(self.table["n_uplifts"])
        out["no_uplift_within_duration"] = int(np.sum(n_up < 0.5))
        out["warnings"] = self.warnings
        if self._elasticities is not None:
            out["elasticities"] = elasticity_summary(self._elasticities)
        return out

    def summary(self) -> str:
        """A readable table of the outputs' statistics."""
        d = self.summary_dict()
        rate = f", {d['throughput_sims_per_s']:,.0f} sims/s" if d["throughput_sims_per_s"] else ""
        how = f" (the default {DEFAULT_DT:g} s refined for the stiffest samples)" if d["dt_source"] == "refined" else ""
        lines = [f"lfwd_jax Monte Carlo: {d['count']} samples, seed {d['seed']}, dt = {d['dt_s']:g} s{how}{rate}",
                 "varied: " + ", ".join(f"{k} ~ {v}" for k, v in d["varied"].items()),
                 f"{'output':<28} {'mean':>12} {'std':>12} {'p5':>12} {'p50':>12} {'p95':>12}"]
        for k in OUTPUT_KEYS:
            e = d["outputs"][k]
            vals = [e[x] for x in ("mean", "std", "p5", "p50", "p95")]
            lines.append(f"{k:<28} " + " ".join(f"{v:>12.5g}" if v is not None else f"{'nan':>12}" for v in vals))
        lines += [f"warning: {w}" for w in d["warnings"]]
        if self._elasticities is not None:
            lines.append(format_elasticities(d["elasticities"]))
        return "\n".join(lines)

    def _values(self, name: str):
        """The (N,) values of the dotted field ``name`` over the samples: its column where it is varied, else
        the scenario's value; None where the scenario has no such field."""
        if name in self.study.names:
            return np.asarray(self.table[self.study.columns[self.study.names.index(name)]], float)
        section, _, key = name.partition(".")
        if not hasattr(self.study.scenario.device if section == "device" else self.study.scenario.soil, key):
            return None
        return np.full(self.count, _scenario_value(self.study, name))

    @property
    def warnings(self) -> list:
        """Plausibility warnings, each with the count of samples it concerns (as :attr:`Result.warnings` for
        one run): no uplift within the duration, an s_max far outside a load plate test's range (a unit slip),
        and E_dyn_u < E_dyn_l (the plate heaves back). The samples themselves are valid runs."""
        out, n = [], self.count
        no_up = int(np.sum(np.asarray(self.table["n_uplifts"]) < 0.5))
        if no_up:
            out.append(f"{no_up} of {n} samples did not lift off within {self.study.options.duration:g} s "
                       "(contact_duration_s is nan): increase montecarlo.duration")
        s = np.asarray(self.table["s_max_mm"], float)
        lo, hi = S_MAX_PLAUSIBLE_MM
        far = int(np.sum(np.isfinite(s) & ((s < lo) | (s > hi))))
        if far:
            out.append(f"{far} of {n} samples have s_max outside the range of a load plate test ({lo:g}-{hi:g} mm): "
                       "moduli are in Pa (8e7, not 80) and stiffnesses in N/m")
        El, Eu = self._values("soil.E_dyn_l"), self._values("soil.E_dyn_u")
        if El is not None and Eu is not None:
            soft = int(np.sum(Eu < El))
            if soft:
                out.append(f"{soft} of {n} samples have E_dyn_u < E_dyn_l: their unloading branch is softer than "
                           "the loading one, so the plate heaves back (negative permanent set); the paper's soils "
                           "have E_dyn_u >= E_dyn_l (vary both, correlated, to keep them in order)")
        return out

    def __repr__(self) -> str:
        return self.summary()

    def write_csv_to(self, path) -> None:
        """Write the samples table to ``path`` as it is (:func:`_write_columns`)."""
        _write_columns(path, self.table)

    def plot(self, path=None, keys=("s_max_mm", "Evd_MN_m2", "s_over_v_ms", "buffer_force_max_N")):
        """Histograms of the outputs; saved to ``path`` if given. Returns the figure."""
        from .plotting import plt, save
        from .units import axis_label

        fig, axes = plt.subplots(1, len(keys), figsize=(3.2 * len(keys), 2.8), constrained_layout=True)
        for ax, k in zip(np.atleast_1d(axes), keys):
            x = np.asarray(self.table[k], float)
            ax.hist(x[np.isfinite(x)], bins=min(60, max(10, self.count // 20)), color="tab:blue", alpha=0.8)
            ax.set_xlabel(axis_label(k))
        np.atleast_1d(axes)[0].set_ylabel("samples")
        fig.suptitle(f"Monte Carlo, {self.count} samples")
        if path is not None:
            save(fig, path)
        return fig

    def elasticities(self, samples: int | None = None, wrt=None, chunk_size: int = 1024) -> dict:
        """Per-sample elasticities d ln Evd / d ln theta (jacfwd), for the first ``samples`` samples.

        ``wrt``: dotted fields (``soil.K_p``, ``device.drop_height``), default the varied ones; any numeric
        device or soil field of the scenario may be named, and ``"all"`` names the varied ones and every other
        field with a positive value. Returns {column: (n,) array}; also kept for :meth:`summary_dict` and
        :meth:`tornado`.
        """
        self._elasticities = elasticities(self.study, samples=samples, wrt=wrt, chunk_size=chunk_size)
        return self._elasticities

    def tornado(self, path=None, elasticities=None):
        """Tornado plot of the elasticities: mean bar, 5-95 % range, sorted by |mean|. Returns the figure."""
        e = elasticities if elasticities is not None else self._elasticities
        if e is None:
            e = self.elasticities()
        return tornado_plot(e, path=path)

    def write_elasticities_csv_to(self, path, elasticities=None) -> None:
        """Write the per-sample elasticities (those of :meth:`elasticities`, computed for every sample if
        there are none yet) to ``path``: a column ``sample`` (the row of the samples table, from 0), then
        ``dlnEvd_dln_<column>`` per parameter (``%.17g``)."""
        e = elasticities if elasticities is not None else self._elasticities
        if e is None:
            e = self.elasticities()
        n = len(next(iter(e.values())))
        # + 0.0: an elasticity that is exactly zero (Evd does not depend on E_dyn_u) is written 0, not -0
        _write_columns(path, {"sample": np.arange(n), **{ELASTICITY_PREFIX + k: np.asarray(v, float) + 0.0
                                                          for k, v in e.items()}})


def _write_columns(path, columns: dict) -> None:
    """Write ``columns`` ({name: (N,) array}) to ``path`` as CSV, a header and one row per sample (``%.17g``:
    round-trips float64, and writes integers as integers)."""
    rows = np.column_stack([np.asarray(v, float) for v in columns.values()])
    with open(path, "w", newline="") as fh:
        fh.write(",".join(columns) + "\n")
        np.savetxt(fh, rows, fmt="%.17g", delimiter=",")


def montecarlo(scenario, samples=None, seed=None, vary=None, correlation=None, chunk_size=None, keep_series=(),
               dt=None, duration=None, progress: bool = False) -> MonteCarloResult:
    """Run a Monte Carlo study of ``scenario`` (a Scenario, or a path to a TOML file).

    >>> import lfwd_jax as lf
    >>> scen = lf.from_dict({"soil": {"model": "cone", "E_dyn": 8e7}})
    >>> mc = lf.montecarlo(scen, samples=8, vary={"soil": {"E_dyn": {"dist": "lognormal", "median": 8e7, "cov": 0.2}}})
    >>> mc.count
    8

    ``vary``/``correlation``/``samples``/``seed``/``chunk_size``/``dt``/``duration`` override the scenario's
    ``[montecarlo]`` section. ``keep_series``: sample indices whose full time series are kept
    (``.series[i]``, a Result from :func:`lfwd_jax.simulate` at the study's dt and duration).
    """
    from .scenario import Scenario, load

    if not isinstance(scenario, Scenario):
        scenario = load(scenario)
    st = study(scenario, samples=samples, seed=seed, vary=vary, correlation=correlation, chunk_size=chunk_size,
               dt=dt, duration=duration)
    keep = check_keep_series(st, keep_series)
    compile_ahead(st)  # overlaps the checks
    st = check_samples(st)  # may refine a default dt
    rows, rate = run_chunks(st, progress=progress)
    return _result(st, rows, rate, keep)


def check_keep_series(st: Study, keep_series, field: str = "keep_series") -> tuple:
    """The sample indices whose time series are kept, checked: at most MAX_KEPT_SERIES, each in [0, N - 1]."""
    if isinstance(keep_series, (str, bytes)) or not isinstance(keep_series, Iterable):
        raise ParameterError(field, f"must be a sequence of sample indices, such as (0, 17); got {keep_series!r}")
    keep = tuple(keep_series)
    if len(keep) > MAX_KEPT_SERIES:
        raise ParameterError(field, f"at most {MAX_KEPT_SERIES} samples' time series are kept, got {len(keep)}")
    for i in keep:
        if isinstance(i, bool) or not isinstance(i, (int, np.integer)) or not 0 <= i < st.samples:
            raise ParameterError(field, f"must hold sample indices in [0, {st.samples - 1}], got {i!r}")
    return tuple(dict.fromkeys(int(i) for i in keep))  # once each, in the order given


def _result(st: Study, rows, rate, keep=()):
    """The result of the study's table ``rows``, with the full simulations of the samples in ``keep``."""
    names = list(st.columns) + list(OUTPUT_KEYS)
    series = {i: series_of(st, rows[i, : len(st.names)]) for i in keep}
    return MonteCarloResult(st, {k: rows[:, j].copy() for j, k in enumerate(names)}, rate, series)


def series_of(st: Study, theta):
    """The full simulation (a Result) of one sample with parameters ``theta``, at the study's options."""
    from .api import simulate

    device, soil = _models(st, [float(x) for x in theta])
    device, soil = dataclasses.replace(device), dataclasses.replace(soil)
    return simulate(soil, device, st.options)


def series_dir_for(output) -> Path:
    """Where ``lfwd montecarlo --series`` puts the kept time series by default: ``OUTPUT_series/`` beside
    the samples table (``out/samples.csv`` -> ``out/samples_series/``)."""
    p = Path(output)
    return p.with_name(f"{p.stem}_series")


def run_to_files(st: Study, output, json_path=None, plot_path=None, resume=False, progress=False,
                 elasticity_samples: int = 0, tornado_path=None, keep_series=(), series_dir=None,
                 elasticity_wrt=None, elasticities_path=None) -> MonteCarloResult:
    """What ``lfwd montecarlo`` does: chunks to ``OUTPUT.parts``, then all outputs at once, atomically.

    ``keep_series``: sample indices (rows of the table, from 0) whose full time series are also written,
    each as ``sample_<i>.csv`` in ``series_dir`` (default :func:`series_dir_for`), in the format of
    ``lfwd simulate -o``. ``elasticity_wrt``: the fields of the elasticities (:func:`check_wrt`).
    ``elasticities_path``: also write the per-sample elasticities there
    (:meth:`MonteCarloResult.write_elasticities_csv_to`). The elasticities are computed where any of
    ``elasticity_samples``, ``tornado_path`` or ``elasticities_path`` asks for them (for every sample unless
    ``elasticity_samples`` limits them).
    """
    keep = check_keep_series(st, keep_series, field="--series")
    wrt = check_wrt(st, elasticity_wrt, field="--wrt")
    want_elasticities = bool(elasticity_samples or tornado_path or elasticities_path)
    if want_elasticities:
        _check_settles(st, "--elasticities" if elasticity_samples else "--tornado" if tornado_path else
                       "--elasticities-csv")
    if not resume:
        compile_ahead(st)  # overlaps the checks (a resumed run may have every chunk already)
    st = check_samples(st)  # may refine a default dt
    if want_elasticities:  # their programs compile while the chunks run
        compile_elasticities_ahead(st, samples=elasticity_samples or None, wrt=wrt)
    parts = parts_dir(output)
    rows, rate = run_chunks(st, parts=parts, resume=resume, progress=progress)
    res = _result(st, rows, rate, keep)
    if want_elasticities:
        res.elasticities(samples=elasticity_samples or None, wrt=wrt)
    if not _lead():  # a run over several processes: process 0 writes the outputs
        return res
    writers = [(output, res.write_csv_to)]
    if json_path:
        writers.append((json_path, res.write_json_to))
    if plot_path:
        from .plotting import figure_writer

        writers.append((plot_path, figure_writer(res.plot(), plot_path)))
    if tornado_path:
        from .plotting import figure_writer

        writers.append((tornado_path, figure_writer(res.tornado(), tornado_path)))
    if elasticities_path:
        writers.append((elasticities_path, res.write_elasticities_csv_to))
    if res.series:
        folder = Path(series_dir) if series_dir is not None else series_dir_for(output)
        writers += [(folder / f"sample_{i}.csv", r.write_csv_to) for i, r in res.series.items()]
    commit_outputs(writers)
    shutil.rmtree(parts, ignore_errors=True)
    return res


# ----------------------------------------------------------------------------------------------------------
# elasticities


def _peak_step_program(st: Study, quick=False):
    """jit of sample indices i -> the step of each sample's record after which its s_max is reached."""
    key = ("peak step", quick) + _key(st)
    if key not in _PROGRAMS:

        def batch(i):
            theta = jax.vmap(lambda k: _parameters(st, k))(i)
            return _figures_many(st, theta, s_max_only=True)["s_max_step"]

        _PROGRAMS[key] = _batched(batch, quick=quick)
    return _PROGRAMS[key]


def _elasticity_program(st: Study, wrt, quick=False):
    key = ("elast", wrt, quick) + _key(st)
    if key not in _PROGRAMS:
        extra = tuple(n for n in wrt if n not in st.names)
        base = {n: _scenario_value(st, n) for n in extra}

        names = st.names + extra
        cols = jnp.asarray([names.index(n) for n in wrt])

        def batch(i, j, stop):
            """Elasticities of samples i with respect to wrt[j]: one forward-mode tangent (jvp) per pair, the
            pairs of a block in one scan (a jacfwd would carry all tangents of every sample; XLA compiles
            that ~4x slower). The scan ends after the largest of the pairs' ``stop``, the steps after which
            their s_max is reached: the rest of the record changes neither Evd nor its derivatives."""
            theta = jax.vmap(lambda k: _parameters(st, k))(i)
            full = jnp.concatenate([theta, jnp.broadcast_to(jnp.asarray([base[n] for n in extra], jnp.float64),
                                                            (theta.shape[0], len(extra)))], axis=1)
            steps = jnp.max(stop)

            def log_evd(log_x):
                return jnp.log(_figures_many(st, jnp.exp(log_x), names, steps=steps, s_max_only=True)["Evd_MN_m2"])

            direction = (jnp.arange(len(names))[None, :] == cols[j][:, None]).astype(jnp.float64)
            return jax.jvp(log_evd, (jnp.log(full),), (direction,))[1]  # d ln Evd / d ln x

        _PROGRAMS[key] = _batched(batch, n_args=3, quick=quick)
    return _PROGRAMS[key]


def _balanced_order(stop, devices: int):
    """An order of the pairs by their ``stop`` (stable) dealt round-robin to the devices' shards: each block
    of a shard then holds pairs of about the same length, and every shard gets the same mix of lengths."""
    order = np.argsort(stop, kind="stable")
    return np.concatenate([order[d::devices] for d in range(devices)])


def check_wrt(st: Study, wrt=None, field: str = "wrt") -> tuple:
    """The dotted fields of the elasticities, checked: ``None`` for the varied ones, ``"all"`` for the varied
    ones and every other numeric device and soil field of the scenario with a positive value, or a sequence
    of fields (each a numeric device or soil field; one that is not varied must be positive)."""
    fields = _varied_fields(st.scenario)
    value = partial(_scenario_value, st)
    if wrt is None:
        return st.names
    if isinstance(wrt, str):
        if wrt != "all":
            raise ParameterError(field, f"must be 'all' or a list of fields such as soil.K_p, got {wrt!r}")
        others = tuple(f"{sec}.{k}" for sec, keys in fields.items() for k in keys)
        return st.names + tuple(n for n in others if n not in st.names and value(n) > 0)
    if not isinstance(wrt, Iterable):
        raise ParameterError(field, f"must be 'all' or a list of fields such as soil.K_p, got {wrt!r}")
    # a bare key (K_p, as in the CSV) stands for the one section that has it
    owners = lambda k: [f"{sec}.{k}" for sec, keys in fields.items() if k in keys]  # noqa: E731
    wrt = tuple(owners(n)[0] if isinstance(n, str) and "." not in n and len(owners(n)) == 1 else n for n in wrt)
    if not wrt:
        raise ParameterError(field, "names no field")
    twice = sorted({n for n in wrt if wrt.count(n) > 1})
    if twice:
        raise ParameterError(field, f"names {', '.join(map(str, twice))} more than once")
    for n in wrt:
        sec, _, key = str(n).partition(".")
        if sec not in fields or key not in fields[sec]:
            raise ParameterError(field, f"{n!r} is not a numeric field of this scenario's device or soil "
                                        f"(device.<key> or soil.<key>; soil: {', '.join(fields['soil'])})")
        if n not in st.names and not value(n) > 0:
            raise ParameterError(field, f"{n!r} is {value(n):g}: an elasticity needs a positive value")
    return wrt


def _check_settles(st: Study, field: str) -> None:
    """Elasticities of Evd need a finite Evd: not on a rigid soil."""
    if st.scenario.soil.name == "rigid":
        raise ParameterError(field, "a rigid soil does not settle (s_max = 0): its Evd is infinite and has no "
                                    "elasticities")


def _elasticity_count(st: Study, samples) -> int:
    if samples is not None and (isinstance(samples, bool) or not isinstance(samples, (int, np.integer)) or samples < 1):
        raise ParameterError("samples", f"must be an integer >= 1 (or None: every sample), got {samples!r}")
    return st.samples if samples is None else min(int(samples), st.samples)


def _elasticity_compiles(st: Study, n: int, wrt: tuple, chunk_size: int):
    """Start compiling the two elasticity programs for the first ``n`` samples (:func:`_compiling`; the jvp
    program, the larger, first, so that the peak-step program is lowered and compiled meanwhile). Returns
    their keys and the layout (quick, devices, samples per call, and the widths of the two programs)."""
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, (int, np.integer)) or chunk_size < 1:
        raise ParameterError("chunk_size", f"must be an integer >= 1 (samples per call), got {chunk_size!r}")
    quick = _quick(n)
    devices = len(_devices(quick))
    per_call = min(chunk_size, n)
    width_s = _padded(per_call, quick)  # samples per call of the peak-step program
    width = _padded(per_call * len(wrt), quick)  # pairs (sample, parameter) per call of the elasticity program
    pair = _spec((width,), jnp.int64, quick)
    key = ("compiled elasticities", wrt, width, devices, quick) + _key(st)
    _compiling("elasticities", _elasticity_program(st, wrt, quick), key, (pair, pair, _spec((width,), jnp.int32, quick)),
               quick)
    key_s = ("compiled peak step", width_s, devices, quick) + _key(st)
    _compiling("peak_step", _peak_step_program(st, quick), key_s, (_spec((width_s,), jnp.int64, quick),), quick)
    return key, key_s, (quick, devices, per_call, width_s, width)


def compile_elasticities_ahead(st: Study, samples=None, wrt=None, chunk_size: int = 1024) -> None:
    """Start compiling the programs of :func:`elasticities` with the same arguments, so that they compile
    while the study's chunks run (``lfwd montecarlo --elasticities``)."""
    _elasticity_compiles(st, _elasticity_count(st, samples), check_wrt(st, wrt), chunk_size)


def elasticities(st: Study, samples=None, wrt=None, chunk_size: int = 1024) -> dict:
    """d ln Evd / d ln theta per sample (forward mode, vmapped) for the first ``samples`` samples, with
    respect to the fields ``wrt`` (:func:`check_wrt`: default the varied ones, ``"all"`` every positive one).

    Two programs: the first finds each sample's s_max step (a forward run of the whole record, no
    derivatives), the second runs one jvp per (sample, parameter) pair over the record up to the latest of
    those steps in its block of pairs (pairs sorted by it), which gives the derivatives of the whole record
    bit for bit (:func:`lfwd_jax.evaluate.with_peak_step`): the peak comes about a quarter into a 40 ms
    record.
    Only fields with positive values can be differentiated logarithmically (a zero precompression cannot).
    """
    wrt = check_wrt(st, wrt)
    _check_settles(st, "elasticities")
    n = _elasticity_count(st, samples)
    key, key_s, (quick, devices, per_call, width_s, width) = _elasticity_compiles(st, n, wrt, chunk_size)
    d = len(wrt)
    peaks, prog = _compiled_result(key_s), _compiled_result(key)
    out = []
    for first in range(0, n, per_call):
        size = min(per_call, n - first)
        steps = _fetch(peaks(_put(np.arange(first, first + width_s, dtype=np.int64), quick)))[:size]
        k = np.arange(width, dtype=np.int64)
        i, j = first + k // d, k % d
        stop = np.zeros(width, dtype=np.int32)  # the padding pairs (dropped) stop at once
        stop[:size * d] = np.repeat(steps, d)
        order = _balanced_order(stop, devices)
        e = np.empty(width)
        e[order] = _fetch(prog(*(_put(x[order], quick) for x in (i, j, stop))))
        out.append(e[:size * d])
    e = np.concatenate(out).reshape(n, d)
    cols = [n_.split(".", 1)[1] if [w.split(".", 1)[1] for w in wrt].count(n_.split(".", 1)[1]) == 1 else n_ for n_ in wrt]
    return {c: e[:, j] for j, c in enumerate(cols)}


def elasticity_summary(e: dict) -> dict:
    """{parameter: {mean, std, p5, p50, p95, n}} of per-sample elasticities (the finite ones, ``n`` of them;
    None where there are none)."""
    out = {}
    for k, v in e.items():
        v = np.asarray(v, float)
        v = v[np.isfinite(v)]
        stat = lambda f: json_number(f(v)) if v.size else None  # noqa: E731
        out[k] = {"mean": stat(np.mean), "std": stat(np.std), "p5": stat(lambda x: np.percentile(x, 5)),
                  "p50": stat(lambda x: np.percentile(x, 50)), "p95": stat(lambda x: np.percentile(x, 95)),
                  "n": int(v.size)}
    return out


def format_elasticities(summary: dict) -> str:
    lines = [f"{'d ln Evd / d ln':<28} {'mean':>10} {'p5':>10} {'p50':>10} {'p95':>10}"]
    num = lambda x: f"{x:>10.4f}" if x is not None else f"{'n/a':>10}"  # noqa: E731 - no finite elasticity
    for k, s in sorted(summary.items(), key=lambda kv: -abs(kv[1]["mean"] or 0.0)):
        lines.append(f"{k:<28} {num(s['mean'])} {num(s['p5'])} {num(s['p50'])} {num(s['p95'])}")
    return "\n".join(lines)


def tornado_plot(e: dict, path=None):
    """Horizontal bars of the mean elasticity per parameter with its 5-95 % range, largest |mean| on top."""
    from .plotting import plt, save

    s = elasticity_summary(e)
    keys = sorted(s, key=lambda k: abs(s[k]["mean"] or 0.0))
    fig, ax = plt.subplots(figsize=(6, 0.5 * len(keys) + 1.5), constrained_layout=True)
    y = np.arange(len(keys))
    stat = lambda q: np.array([np.nan if s[k][q] is None else s[k][q] for k in keys], float)  # noqa: E731
    means = stat("mean")
    lo, hi = means - stat("p5"), stat("p95") - means
    ax.barh(y, means, color=np.where(means >= 0, "tab:blue", "tab:red"), alpha=0.8)
    ax.errorbar(means, y, xerr=[lo, hi], fmt="none", ecolor="k", capsize=3, lw=1)
    ax.axvline(0.0, color="k", lw=0.8)
    ax.set_yticks(y, keys)
    ax.set_xlabel("elasticity d ln Evd / d ln theta (bar: mean, whisker: 5-95 %)")
    if path is not None:
        save(fig, path)
    return fig


# ----------------------------------------------------------------------------------------------------------
# the module is callable


class _CallableModule(types.ModuleType):
    """``lfwd_jax.montecarlo`` is this module, and calling it runs :func:`montecarlo`: ``lf.montecarlo(scen,
    samples=...)`` as before, while ``import lfwd_jax.montecarlo as mc`` and ``lf.montecarlo.study`` give the
    module (the function of the same name used to shadow it: ``import lfwd_jax.montecarlo as mc`` bound the
    function, and ``mc.CPU_BATCH`` failed)."""

    __call__ = staticmethod(montecarlo)


__signature__ = inspect.signature(montecarlo)  # inspect.signature(lf.montecarlo) is the function's
sys.modules[__name__].__class__ = _CallableModule
