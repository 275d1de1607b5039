"""lfwd_jax: a differentiable JAX simulator of the dynamic load plate test with the Light Falling Weight
Device (LFWD), after C. Adam and D. Adam, with Wolf's cone soil model, the saw-tooth loading/unloading
stiffness and the near-field spring.

>>> import lfwd_jax as lf
>>> res = lf.simulate(lf.SawToothNearField(E_dyn_l=8e7, E_dyn_u=1.6e8, K_p=8e7))
>>> print(res.summary())  # doctest: +SKIP
"""
import os as _os
import sys as _sys

from . import _xla  # environment strings only; imports no JAX

if not _xla.backends_started(_sys.modules):
    # XLA reads XLA_FLAGS when JAX starts its first backend, so these are set only before that:
    # - time loops compiled as one function each instead of one dispatch per kernel and step (see _xla.py);
    # - the lfwd command: one XLA host device per CPU core, so that Monte Carlo runs shard over all cores
    #   (JAX otherwise gives the CPU a single device, which uses about one core).
    # Values the user already gives in XLA_FLAGS are kept.
    _flags = _xla.with_small_loop_threshold(_os.environ.get("XLA_FLAGS", ""))
    if _os.path.basename(_sys.argv[0] if _sys.argv else "") in ("lfwd", "lfwd.exe"):
        _flags = _xla.with_device_count(_flags, _os.cpu_count() or 1)
    _os.environ["XLA_FLAGS"] = _flags
elif _xla.SMALL_LOOP_KEY not in _os.environ.get("XLA_FLAGS", ""):
    import warnings as _warnings

    _warnings.warn(_xla.LATE_IMPORT, stacklevel=2)

import jax as _jax  # noqa: E402

_jax.config.update("jax_enable_x64", True)  # float64 throughout the simulator

from .api import check_inputs, enable_compilation_cache, run, run_reduced, run_reduced_many, simulate  # noqa: E402
from .device import STANDARD_DEVICE, Device  # noqa: E402
from .driven import DRIVEN_SERIES, run_driven, simulate_driven  # noqa: E402
from .errors import LFWDError, ParameterError, ScenarioError  # noqa: E402
from .evaluate import EVALUATION_KEYS, evaluate_drops, evd  # noqa: E402
from .inverse import BatchResult, FitResult, fit, fit_many  # noqa: E402
from .records import Record, RecordError, read_record, write_record  # noqa: E402
from . import montecarlo  # noqa: E402  (the module, callable: lf.montecarlo(...) runs montecarlo.montecarlo)
from .montecarlo import MonteCarloResult  # noqa: E402
from .result import Result  # noqa: E402
from .scenario import Scenario, from_dict, load  # noqa: E402
from .sensor import BandLimit, band_limit, displayed_s_max, displayed_settlement, integrate  # noqa: E402
from .soil import SOIL_MODELS, Cone, Lumped, NearField, Rigid, SawTooth, SawToothNearField, SoilCoefficients  # noqa: E402
from .solver import SERIES, Options  # noqa: E402
from .synthetic import synthetic_record  # noqa: E402
from .system import System, assemble  # noqa: E402

__version__ = "0.1.0"

__all__ = [
    "assemble", "band_limit", "BandLimit", "BatchResult", "check_inputs", "Cone", "Device", "displayed_s_max",
    "displayed_settlement", "DRIVEN_SERIES", "enable_compilation_cache", "evaluate_drops", "EVALUATION_KEYS",
    "evd", "fit", "fit_many", "FitResult", "from_dict", "integrate", "LFWDError", "load", "Lumped",
    "montecarlo", "MonteCarloResult", "NearField", "Options", "ParameterError", "read_record", "Record",
    "RecordError", "Result", "Rigid", "run", "run_driven", "run_reduced", "run_reduced_many", "SawTooth",
    "SawToothNearField",
    "Scenario", "ScenarioError", "SERIES", "simulate", "simulate_driven", "SOIL_MODELS", "SoilCoefficients",
    "STANDARD_DEVICE", "synthetic_record", "System", "write_record",
]
