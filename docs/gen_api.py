"""Generate docs/api.md from the docstrings of lfwd_jax's public objects.

Run:  python docs/gen_api.py          (writes docs/api.md)
      python docs/gen_api.py --check  (exit 1 if docs/api.md is out of date)
"""
from __future__ import annotations

import dataclasses
import inspect
import sys
from pathlib import Path

import lfwd_jax as lf

OUT = Path(__file__).with_name("api.md")

SECTIONS = (
    ("Simulation", ("simulate", "run", "run_reduced", "run_reduced_many", "check_inputs", "Options", "Result", "enable_compilation_cache")),
    ("Monte Carlo", ("montecarlo", "MonteCarloResult")),
    ("Device", ("Device", "STANDARD_DEVICE")),
    ("Soil models", ("Cone", "SawTooth", "NearField", "SawToothNearField", "Lumped", "Rigid", "SoilCoefficients", "SOIL_MODELS")),
    ("Scenarios", ("Scenario", "load", "from_dict")),
    ("Back-calculation", ("fit", "fit_many", "FitResult", "BatchResult", "synthetic_record")),
    ("Records", ("Record", "read_record", "write_record", "RecordError")),
    ("Equations and evaluation", ("System", "assemble", "evaluate_drops", "evd", "EVALUATION_KEYS", "SERIES")),
    ("Load-driven mode", ("simulate_driven", "run_driven", "DRIVEN_SERIES")),
    ("Measuring chain", ("BandLimit", "band_limit", "integrate", "displayed_settlement", "displayed_s_max")),
    ("Errors", ("LFWDError", "ParameterError", "ScenarioError")),
)


def _signature(obj) -> str:
    try:
        return str(inspect.signature(obj))
    except (TypeError, ValueError):
        return ""


def _entry(name: str) -> str:
    obj = getattr(lf, name)
    if inspect.ismodule(obj):  # a callable module (lf.montecarlo): document what calling it runs
        obj = type(obj).__call__
    lines = []
    if inspect.isclass(obj):
        lines.append(f"### `lfwd_jax.{name}{_signature(obj)}`\n")
        lines.append(inspect.cleandoc(obj.__doc__ or "(no docstring)") + "\n")
        if dataclasses.is_dataclass(obj):
            fields = [f for f in dataclasses.fields(obj)]
            if fields:
                lines.append("| field | default |\n|---|---|")
                for f in fields:
                    default = "required" if f.default is dataclasses.MISSING else repr(f.default)
                    lines.append(f"| `{f.name}` | `{default}` |")
                lines.append("")
        own = {}  # the class's own members and those it inherits from lfwd_jax classes (output mixins)
        for klass in reversed(obj.__mro__):
            if klass.__module__.startswith("lfwd_jax"):
                own.update(vars(klass))
        for mname, member in sorted(own.items()):
            if mname.startswith("_") or not (inspect.isfunction(member) or isinstance(member, property)):
                continue
            doc = inspect.getdoc(member)
            if not doc:
                continue
            sig = "" if isinstance(member, property) else _signature(member)
            lines.append(f"- `{name}.{mname}{sig}`: " + doc.splitlines()[0])
        lines.append("")
    elif callable(obj):
        lines.append(f"### `lfwd_jax.{name}{_signature(obj)}`\n")
        lines.append(inspect.cleandoc(obj.__doc__ or "(no docstring)") + "\n")
    else:
        shown = repr(obj) if not isinstance(obj, dict) else "{" + ", ".join(repr(k) for k in obj) + "}"
        lines.append(f"### `lfwd_jax.{name}`\n\n`{shown}`\n")
    return "\n".join(lines)


def render() -> str:
    parts = [
        "# API reference\n",
        "Generated from the docstrings by `python docs/gen_api.py`; do not edit by hand. "
        "All quantities are SI units; z is positive downward.\n",
    ]
    for title, names in SECTIONS:
        parts.append(f"## {title}\n")
        parts.extend(_entry(n) for n in names)
    missing = sorted(set(lf.__all__) - {n for _, ns in SECTIONS for n in ns})
    if missing:
        raise SystemExit(f"gen_api: public names not placed in a section: {missing}")
    return "\n".join(parts).rstrip() + "\n"


def main() -> int:
    text = render()
    if "--check" in sys.argv:
        if not OUT.exists() or OUT.read_text() != text:
            print("docs/api.md is out of date: run python docs/gen_api.py", file=sys.stderr)
            return 1
        return 0
    tmp = OUT.with_suffix(".md.tmp")
    tmp.write_text(text)
    tmp.replace(OUT)
    print(f"wrote {OUT}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
