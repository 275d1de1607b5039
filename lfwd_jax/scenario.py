"""Scenarios: TOML files (SI units) <-> Device, soil model and Options, validated with named errors.

```toml
[device]            # every key optional: defaults are the calibrated standard device
drop_height = 0.72
[soil]
model = "sawtooth+nearfield"   # cone | sawtooth | nearfield | sawtooth+nearfield | lumped | rigid
E_dyn_l = 8e7
E_dyn_u = 1.6e8
K_p = 8e7
[simulation]
dt = 1e-5
```
"""
from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

from .device import Device
from .errors import ParameterError, ScenarioError
from .soil import SOIL_MODELS
from .solver import Options

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

#: [device] keys (attribute names of Device), unit and allowed range, for messages and docs.
DEVICE_KEYS = {f.name: f for f in dataclasses.fields(Device)}

#: [soil] keys per model: (required, optional).
SOIL_KEYS = {
    "cone": (("E_dyn",), ("poisson", "density", "damping")),
    "sawtooth": (("E_dyn_l", "E_dyn_u"), ("poisson", "density", "damping")),
    "nearfield": (("E_dyn", "K_p"), ("poisson", "density", "damping")),
    "sawtooth+nearfield": (("E_dyn_l", "E_dyn_u", "K_p"), ("poisson", "density", "damping")),
    "lumped": (("K", "C"), ("dM",)),
    "rigid": ((), ()),
}

#: Allowed range of the keys a soil model requires (as checked by the models in soil.py), for messages.
REQUIRED_SOIL_RANGES = {
    "E_dyn": "> 0 Pa", "E_dyn_l": "> 0 Pa", "E_dyn_u": "> 0 Pa", "K_p": "> 0 N/m", "K": "> 0 N/m", "C": ">= 0 N s/m",
}

#: [simulation] keys (fields of Options).
SIMULATION_KEYS = ("dt", "duration", "drops", "switching", "smooth_width", "catch")

#: Sections other tools add to the same file; ``simulate`` ignores them, their own tools validate them.
OTHER_SECTIONS = ("montecarlo", "fit")

_NUMBER = (int, float)


@dataclasses.dataclass(frozen=True)
class Scenario:
    """A validated scenario: device, soil model, options, and the raw TOML sections other tools read."""

    device: Device
    soil: object
    options: Options
    extra: dict = dataclasses.field(default_factory=dict)

    def simulate(self, **overrides):
        """Run :func:`lfwd_jax.simulate` on this scenario."""
        from .api import simulate

        return simulate(self.soil, self.device, self.options, **overrides)

    def to_dict(self) -> dict:
        """The scenario as nested dicts (TOML-ready)."""
        dev = {k: float(getattr(self.device, k)) for k in DEVICE_KEYS}
        soil = {"model": self.soil.name}
        req, opt = SOIL_KEYS[self.soil.name]
        for k in req + opt:
            v = getattr(self.soil, k)
            soil[k] = v if isinstance(v, str) else float(v)
        sim = {k: getattr(self.options, k) for k in SIMULATION_KEYS if getattr(self.options, k) is not None}
        return {"device": dev, "soil": soil, "simulation": sim, **self.extra}


def _number(field: str, value, integer: bool = False):
    if isinstance(value, bool) or not isinstance(value, _NUMBER):
        kind = "an integer" if integer else "a number"
        raise ScenarioError(field, f"must be {kind}, got {value!r}")
    if integer and not isinstance(value, int):
        raise ScenarioError(field, f"must be an integer, got {value!r}")
    return value if integer else float(value)


def _section(data: dict, name: str) -> dict:
    sec = data.get(name, {})
    if not isinstance(sec, dict):
        raise ScenarioError(name, f"must be a table [{name}], got {type(sec).__name__}")
    return sec


def from_dict(data: dict) -> Scenario:
    """Build and validate a Scenario from nested dicts (as parsed from TOML)."""
    if not isinstance(data, dict):
        raise ScenarioError("scenario", "must be a table of sections")
    known = ("device", "soil", "simulation") + OTHER_SECTIONS
    for key in data:
        if key not in known:
            raise ScenarioError(key, f"unknown section or key; allowed sections: {', '.join(known)}")

    dev = _section(data, "device")
    for key in dev:
        if key not in DEVICE_KEYS:
            raise ScenarioError(f"device.{key}", f"unknown key; allowed: {', '.join(DEVICE_KEYS)}")
    try:
        device = Device(**{k: _number(f"device.{k}", v) for k, v in dev.items()})
    except ParameterError as e:
        raise ScenarioError(e.field, e.message) from None

    soil_sec = dict(_section(data, "soil"))
    if "soil" not in data or "model" not in soil_sec:
        raise ScenarioError("soil.model", f"is required; one of: {', '.join(SOIL_KEYS)}")
    model = soil_sec.pop("model")
    if model not in SOIL_KEYS:
        raise ScenarioError("soil.model", f"must be one of: {', '.join(SOIL_KEYS)}; got {model!r}")
    required, optional = SOIL_KEYS[model]
    all_soil_keys = sorted({k for r, o in SOIL_KEYS.values() for k in r + o})
    for key in soil_sec:
        if key not in required + optional:
            if key in all_soil_keys:
                allowed = ", ".join(required + optional) or "no other keys"
                raise ScenarioError(f"soil.{key}", f"does not belong to model {model!r} (it takes: {allowed})")
            raise ScenarioError(f"soil.{key}", f"unknown key; model {model!r} takes: {', '.join(required + optional) or 'no other keys'}")
    for key in required:
        if key not in soil_sec:
            raise ScenarioError(f"soil.{key}", f"is required by model {model!r}, a number {REQUIRED_SOIL_RANGES[key]}")
    kwargs = {}
    for k, v in soil_sec.items():
        if k == "damping":
            if not isinstance(v, str):
                raise ScenarioError("soil.damping", f"must be \"wolf\" or \"printed\", got {v!r}")
            kwargs[k] = v
        else:
            kwargs[k] = _number(f"soil.{k}", v)
    try:
        soil = SOIL_MODELS[model](**kwargs)
    except ParameterError as e:
        raise ScenarioError(e.field, e.message) from None

    sim = _section(data, "simulation")
    opts = {}
    for key, v in sim.items():
        if key not in SIMULATION_KEYS:
            raise ScenarioError(f"simulation.{key}", f"unknown key; allowed: {', '.join(SIMULATION_KEYS)}")
        if key == "drops":
            opts[key] = v  # Options checks it: "must be an integer in [1, 1000]"
        elif key == "switching":
            if not isinstance(v, str):
                raise ScenarioError("simulation.switching", f"must be \"masked\" or \"smooth\", got {v!r}")
            opts[key] = v
        elif key == "catch":
            if not isinstance(v, bool):
                raise ScenarioError("simulation.catch", f"must be true or false, got {v!r}")
            opts[key] = v
        else:
            opts[key] = _number(f"simulation.{key}", v)
    try:
        options = Options(**opts)
        from .api import check_inputs

        check_inputs(device, soil, options)
    except ParameterError as e:
        raise ScenarioError(e.field, e.message) from None
    extra = {k: data[k] for k in OTHER_SECTIONS if k in data}
    return Scenario(device=device, soil=soil, options=options, extra=extra)


def load(path) -> Scenario:
    """Read and validate a scenario TOML file (ScenarioError names the field, or the line of bad TOML)."""
    path = Path(path)
    if not path.exists():
        raise ScenarioError("scenario", f"file not found: {path}")
    if path.is_dir():
        raise ScenarioError("scenario", f"is a directory, not a TOML file: {path}")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise ScenarioError("scenario", f"cannot read {path}: {e}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        msg = str(e).splitlines()[0]
        raise ScenarioError("scenario", f"malformed TOML in {path.name}: {msg}") from None
    return from_dict(data)
