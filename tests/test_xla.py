"""The XLA settings made at import (lfwd_jax/_xla.py): how they merge with the user's XLA_FLAGS, when they
are applied, and that they change only the speed, not the numbers."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np

from lfwd_jax import _xla

ROOT = Path(__file__).resolve().parents[1]
OPTION = f"{_xla.SMALL_LOOP_KEY}={_xla.SMALL_LOOP_BYTES}"


def test_threshold_is_added_to_empty_and_to_other_flags():
    assert _xla.with_small_loop_threshold("") == f"--xla_backend_extra_options={OPTION}"
    flags = _xla.with_small_loop_threshold("--xla_force_host_platform_device_count=4")
    assert flags == f"--xla_force_host_platform_device_count=4 --xla_backend_extra_options={OPTION}"


def test_threshold_merges_into_given_extra_options():
    flags = "--xla_cpu_enable_fast_math=false --xla_backend_extra_options=xla_cpu_disable_loop_unrolling=true --foo=1"
    merged = _xla.with_small_loop_threshold(flags)
    assert merged == ("--xla_cpu_enable_fast_math=false "
                      f"--xla_backend_extra_options=xla_cpu_disable_loop_unrolling=true,{OPTION} --foo=1")
    assert merged.count("--xla_backend_extra_options") == 1


def test_a_threshold_the_user_gives_is_kept():
    flags = f"--xla_backend_extra_options={_xla.SMALL_LOOP_KEY}=1024"
    assert _xla.with_small_loop_threshold(flags) == flags


def test_device_count_only_when_not_given():
    assert _xla.with_device_count("", 2) == "--xla_force_host_platform_device_count=2"
    given = "--xla_force_host_platform_device_count=4"
    assert _xla.with_device_count(given, 2) == given


def test_per_compile_options_leave_what_the_flags_set():
    options = {"xla_backend_optimization_level": 2, "xla_cpu_use_fusion_emitters": False, "xla_cpu_prefer_vector_width": 512}
    flags = "--xla_backend_optimization_level=0 --xla_force_host_platform_device_count=4"
    assert _xla.given_in_flags(options, flags) == {"xla_cpu_use_fusion_emitters": False, "xla_cpu_prefer_vector_width": 512}
    assert _xla.given_in_flags(options, "") == options
    # a key named only inside the backend's extra options is not an XLA flag of that name
    assert _xla.given_in_flags(options, f"--xla_backend_extra_options={OPTION}") == options
    # this suite sets the LLVM level in XLA_FLAGS (tests/conftest.py): the Monte Carlo programs follow it
    montecarlo = sys.modules["lfwd_jax.montecarlo"]
    assert "xla_backend_optimization_level" not in (montecarlo._cpu_compiler_options() or {})


def test_backends_started():
    assert not _xla.backends_started({})
    jax.numpy.ones(1).block_until_ready()  # a backend now exists
    assert _xla.backends_started(sys.modules)


def _python(code, xla_flags=None):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    env.pop("XLA_FLAGS", None)
    if xla_flags is not None:
        env["XLA_FLAGS"] = xla_flags
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout.strip().splitlines()[-1]


def test_import_sets_the_flag_only_before_jax_starts():
    seen = _python("import os, lfwd_jax; print(os.environ.get('XLA_FLAGS', ''))")
    assert seen == f"--xla_backend_extra_options={OPTION}"
    # a backend already started: XLA no longer reads the flags, so they are left alone
    late = ("import os, warnings, jax.numpy as jnp; jnp.ones(2).block_until_ready()\n"
            "with warnings.catch_warnings(record=True) as w:\n"
            "    warnings.simplefilter('always'); import lfwd_jax\n"
            "print(repr(os.environ.get('XLA_FLAGS')), [str(x.message).split(',')[0] for x in w])")
    assert _python(late) == "None ['lfwd_jax was imported after JAX started']"
    # ... but no warning when the user gave the threshold: then the choice is theirs
    given = f"--xla_backend_extra_options={_xla.SMALL_LOOP_KEY}=1024"
    quiet = late.replace("import os,", "import os; os.environ['XLA_FLAGS'] = %r; import" % given)
    assert _python(quiet) == f"{given!r} []"


#: s_max of a 40 ms run and its gradient; run here and, with XLA's default threshold, in a subprocess.
FIGURES = """
import jax, lfwd_jax as lf
opt = lf.Options(dt=1e-4, duration=0.04)
def s_max(E):
    soil = lf.SawToothNearField(E_dyn_l=E, E_dyn_u=2.0 * E, K_p=E)
    return lf.run(lf.Device(), soil, opt, keep=("zp",))[1]["s_max_mm"][0]
# one program for both (the primal of the jvp is s_max's own evaluation): each process compiles it once
figures = [float(x) for x in jax.jit(lambda E: jax.jvp(s_max, (E,), (1.0,)))(8e7)]
"""


def test_same_numbers_as_with_xla_default_threshold():
    """The whole-loop compilation is an execution strategy: s_max and its derivative (forward mode, as the
    fit takes it; reverse mode is tests/test_gradients.py's) equal XLA's default
    (threshold 1024 bytes, one dispatch per kernel) to round-off. The subprocess also runs at XLA's default
    optimisation level, which the suite lowers for its compile time (tests/conftest.py): that is an
    execution strategy too."""
    default = json.loads(_python(FIGURES + "import json; print(json.dumps(figures))",
                                 f"--xla_backend_extra_options={_xla.SMALL_LOOP_KEY}=1024"))
    here: dict = {}
    exec(FIGURES, here)
    assert OPTION in os.environ["XLA_FLAGS"]
    assert "--xla_backend_optimization_level" in os.environ["XLA_FLAGS"]  # the suite's level (conftest.py)
    np.testing.assert_allclose(here["figures"], default, rtol=1e-12)


def test_building_models_compiles_nothing():
    """Building and checking a scenario runs its scalar formulas in numpy (``_pytree.array_module``): on plain
    numbers each JAX operation would be compiled by XLA on its first use, about 0.04 s apiece in every fresh
    process (seven of them cost a cold lf.montecarlo 0.25 s). The same values as the traced formulas."""
    code = (
        "import jax, lfwd_jax as lf\n"
        "sc = lf.from_dict({'soil': {'model': 'sawtooth+nearfield', 'E_dyn_l': 8e7, 'E_dyn_u': 1.6e8, 'K_p': 8e7, "
        "'poisson': 0.4}, 'device': {'drop_height': 0.5}})\n"
        "for soil in (sc.soil, lf.Cone(E_dyn=5e7, poisson=0.2), lf.Lumped(K=3e7, C=1e5)):\n"
        "    s = lf.assemble(sc.device, soil.coefficients(sc.device.plate_radius))\n"
        "    lf.check_inputs(sc.device, soil, lf.Options())\n"
        "print('BUILT')\n"
    )
    env = {**os.environ, "JAX_LOG_COMPILES": "1"}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT)
    assert proc.returncode == 0 and "BUILT" in proc.stdout, proc.stderr
    assert "Compiling" not in proc.stderr, proc.stderr

    import jax.numpy as jnp

    import lfwd_jax as lf

    device, soil = lf.Device(drop_height=0.5), lf.SawToothNearField(E_dyn_l=8e7, E_dyn_u=1.6e8, K_p=8e7, poisson=0.4)
    plain = lf.assemble(device, soil.coefficients(device.plate_radius))
    traced = jax.jit(lambda d, s: lf.assemble(d, s.coefficients(0.15)))(
        jax.tree.map(jnp.asarray, device), jax.tree.map(jnp.asarray, soil))
    for a, b in zip(jax.tree.leaves(plain), jax.tree.leaves(traced)):
        assert float(a) == float(b)
