"""Monte Carlo throughput: ours (blocks of 128, sharded over jax.devices()) against scipy and diffrax, in one run.

All three simulate the same full saw-tooth + near-field model (standard device) over 40 ms records for the
same sampled parameters (E_dyn_l, E_dyn_u lognormal, K_p uniform), and are scored against the event-located
reference solver (tests/reference.py) on s_max.

- ours: ``lfwd_jax.montecarlo`` chunk program (run_reduced_many: the solver's step for a block of 128
  samples in one scan, the event code only for the samples with a switch or a peak in the step, figures as
  running maxima, no series), dt = 1e-4 s (the default of lf.montecarlo), and 2e-4, 5e-4, 1e-3 s (``--dt``): the
  propagators are exact between switches, so a coarser step loses little accuracy (the tables below);
- scipy: ``solve_ivp`` with located terminal events, phase by phase, sample by sample
  (benchmarks/scipy_baseline.py), at the loosest rtol in 1e-3 ... 1e-10 that gets s_max within 1e-3;
- diffrax (optional; skipped if not installed): Tsit5 + PID step control with diffrax Events (uplift,
  saw-tooth reversal, plate-velocity zero = the s_max peak) located by Newton, phase by phase in a
  ``lax.while_loop``, vmapped; the vector field is lfwd_jax.system.vector_field (the same equations). Its
  tolerance is chosen like scipy's.

Also printed: the first call of lf.montecarlo including compilation, the cost of the elasticities (all
three, the program that finds the s_max steps included) relative to the forward run, and the FLOP rate against the CPU's peak: the floating-point operations per
sample-step that run (the quiet step counted in the optimised HLO of the time loop, plus the full step's
count for the share of samples that run it, measured on the samples' series), times the steps and the
measured rate; and where a sample's time goes: what it pays once (parameters, propagators, figures) and
per step, from the chunk program run over two record lengths.

Ours shards over jax.devices(); this script asks XLA for one host device per core (as the lfwd command
does), and times diffrax both on one device and sharded the same way, reporting its faster layout.

Run:  python benchmarks/montecarlo.py [--samples 65536] [--scipy 20] [--diffrax 256] [--dt 1e-4,2e-4,5e-4,1e-3]
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

# ours shards the samples over jax.devices(): one XLA host device per core, as the lfwd command does (set
# XLA_FLAGS=--xla_force_host_platform_device_count=1 to measure a single device)
if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={os.cpu_count()}".strip()

import jax  # noqa: E402
import jax.numpy as jnp
import numpy as np

import lfwd_jax as lf
from lfwd_jax.montecarlo import CPU_BATCH, OUTPUT_KEYS, _models, check_samples, compiled_chunk, elasticities, run_chunks, study
from scipy_baseline import simulate_scipy

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from params_ref import ref_params  # noqa: E402
from reference import reference_solution  # noqa: E402

SCENARIO = {
    "soil": {"model": "sawtooth+nearfield", "E_dyn_l": 8e7, "E_dyn_u": 1.6e8, "K_p": 8e7},
    "montecarlo": {"seed": 1, "vary": {"soil": {
        "E_dyn_l": {"dist": "lognormal", "median": 8e7, "cov": 0.25},
        "E_dyn_u": {"dist": "lognormal", "median": 1.6e8, "cov": 0.25},
        "K_p": {"dist": "uniform", "low": 4e7, "high": 2e8},
    }}},
}
DURATION = 0.04
TOLS = (1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8, 1e-9, 1e-10)


def models_of(st, theta):
    import dataclasses

    d, s = _models(st, [float(x) for x in theta])
    return dataclasses.replace(d), dataclasses.replace(s)


def scipy_params(st, theta):
    device, soil = models_of(st, theta)
    p = ref_params(device, soil)
    return p


#: Outputs of the samples table that the reference solver gives too: column -> (reference key, factor to the
#: column's unit); s/v is formed from s_max and vp_max.
REFERENCE_OUTPUTS = {
    "s_max_mm": ("s_max", 1e3),
    "s_over_v_ms": (None, 1e3),
    "buffer_force_max_N": ("Fb_max", 1.0),
    "plate_velocity_max_m_s": ("vp_max", 1.0),
    "contact_duration_s": ("t_first_uplift", 1.0),
    "permanent_set_mm": ("zpl_end", 1e3),
}


def reference_outputs(st, thetas):
    """The reference solver's values of REFERENCE_OUTPUTS for each sample, in the table's units."""
    out = {k: [] for k in REFERENCE_OUTPUTS}
    for th in thetas:
        device, soil = models_of(st, th)
        r = reference_solution(ref_params(device, soil), np.linspace(0, DURATION, 41), duration=DURATION)
        for k, (key, f) in REFERENCE_OUTPUTS.items():
            out[k].append(r["s_max"] / r["vp_max"] * f if key is None else r[key] * f)
    return {k: np.array(v) for k, v in out.items()}


# ------------------------------------------------------------------------------------------------ ours


def ours(args, st_base):
    rows = []
    for dt in args.dt:
        st = study(st_base.scenario, samples=args.samples, chunk_size=args.samples, dt=dt, duration=DURATION)
        t0 = time.perf_counter()
        compiled_chunk(st)
        t_compile = time.perf_counter() - t0
        run_chunks(st)  # warm
        rates = []
        for _ in range(3):  # the host's speed drifts within seconds: the median of three
            t0 = time.perf_counter()
            table, _ = run_chunks(st)
            rates.append(args.samples / (time.perf_counter() - t0))
        cols = dict(zip(st.columns + OUTPUT_KEYS, table.T))
        try:  # lf.montecarlo checks dt against the stiffest mode at the corners of the box; this timing does not
            check_samples(st)
            accepted = True
        except lf.ParameterError:
            accepted = False
        rows.append(dict(dt=dt, rate=float(np.median(rates)), rates=rates, compile=t_compile,
                         smax=cols["s_max_mm"] * 1e-3, cols=cols, st=st, accepted=accepted))
    return rows


ARITHMETIC = ("add", "subtract", "multiply", "divide", "negate", "exponential", "sqrt", "power", "log")
OTHER_VECTOR = ("select", "compare", "minimum", "maximum", "and", "or", "not", "clamp", "abs", "floor")


def loop_ops(txt, n_steps, lanes):
    """(floating-point operations, all vector operations) per sample and step in the time loop of the
    optimised HLO text ``txt``: the instructions of the loop's body (fusions included, nested loops and
    branches not) that act elementwise on ``lanes`` samples, each counted once per sample."""
    import re

    blocks, cur = {}, None
    for line in txt.split("\n"):
        m = re.match(r"^(ENTRY )?(%[\w.\-]+) ", line)
        if m and line.rstrip().endswith("{"):
            cur = m.group(2)
            blocks[cur] = []
        elif cur:
            blocks[cur].append(line)
    body = None
    for lines in blocks.values():
        for line in lines:
            if " while(" in line and f'"known_trip_count":{{"n":"{n_steps}"}}' in line:
                body = re.search(r"body=(%[\w.\-]+)", line).group(1)
    if body is None:
        return float("nan"), float("nan")

    def count(name, seen=()):
        flops = vec = 0
        for line in blocks.get(name, []):
            m = re.search(r"= \S+ ([\w\-]+)\(", line)
            called = re.search(r"calls=(%[\w.\-]+)", line)
            if called and called.group(1) not in seen:
                f, v = count(called.group(1), seen + (called.group(1),))
                flops, vec = flops + f, vec + v
            if not m or f"[{lanes}]" not in line.split("=")[1].split(" ")[1]:
                continue
            op = m.group(1)
            flops += op in ARITHMETIC
            vec += op in ARITHMETIC or op in OTHER_VECTOR
        return flops, vec

    return count(body)


def step_ops(st, batch=1024):
    """Operations per sample and step of the solver's full step (event code included): counted in the
    vmapped ``run_reduced``, whose time loop runs it for every sample at every step."""
    from lfwd_jax.api import run_reduced
    from lfwd_jax.montecarlo import _models

    opt = lf.Options(dt=st.options.dt, duration=st.options.duration)
    theta = np.asarray(run_chunks(study(st.scenario, samples=batch))[0][:, : len(st.names)])

    def one(th):
        device, soil = _models(st, list(th))
        return run_reduced(device, soil, opt)["s_max_mm"]

    return loop_ops(jax.jit(jax.vmap(one)).lower(jnp.asarray(theta)).compile().as_text(), opt.n_steps, batch)


def sparse_work(st, full, blocks=8):
    """Operations per sample and step that the Monte Carlo program executes: its quiet step for all samples
    (counted in its own time loop) plus the full step (``full``, per sample) for the groups of EVENT_GROUP
    samples that run it. How many groups run is measured on ``blocks`` blocks of the study's samples: a
    sample runs the full step where its series (``lf.run``) has a switch, or a peak of zp, vp, Fb, Fs or ap that
    may raise its running maximum before the first re-contact (the tests of ``solver._quiet_step`` and
    ``evaluate.running_quiet``). Returns (flops, vector ops, groups per block and step). The accumulator
    (which holds refined peaks) is at least the grid's running maximum, so the count of groups is an upper
    bound, by little."""
    from lfwd_jax.api import run_reduced_many
    from lfwd_jax.montecarlo import CPU_BATCH, _models
    from lfwd_jax.solver import EVENT_GROUP

    opt = lf.Options(dt=st.options.dt, duration=st.options.duration)
    n = blocks * CPU_BATCH
    theta = np.asarray(run_chunks(study(st.scenario, samples=n))[0][:, : len(st.names)])

    def many(th):
        device, soil = _models(st, [th[:, j] for j in range(th.shape[1])])
        return run_reduced_many(device, soil, opt)["s_max_mm"]

    txt = jax.jit(many).lower(jnp.asarray(theta[:CPU_BATCH])).compile().as_text()
    quiet = loop_ops(txt, opt.n_steps, CPU_BATCH)

    def series(th):
        device, soil = _models(st, list(th))
        return lf.run(device, soil, opt, keep=("event", "zp", "vp", "ap", "jerk", "Fb", "dFb", "Fs", "dFs"))[0]

    s = {k: np.asarray(v)[:, 0] for k, v in jax.jit(jax.vmap(series))(jnp.asarray(theta)).items()}
    # evaluate.running_quiet itself, on all steps at once, with the grid's running maximum for the accumulator
    from lfwd_jax.evaluate import running_quiet

    r0 = {k: v[:, :-1] for k, v in s.items()}
    r1 = {k: v[:, 1:] for k, v in s.items()}
    acc = {k: np.maximum.accumulate(s[x], axis=1)[:, :-1]
           for k, x in (("s", "zp"), ("v", "vp"), ("Fb", "Fb"), ("Fs", "Fs"), ("a", "ap"))}
    acc["first"] = np.cumsum(s["event"] == 3, axis=1)[:, :-1] == 0
    loud = (s["event"][:, 1:] != 0) | ~np.asarray(running_quiet(acc, r0, r1, opt.dt))
    count = loud.reshape(blocks, CPU_BATCH, -1).sum(axis=1)
    groups = float(np.mean(np.ceil(count / EVENT_GROUP)))
    share = groups * EVENT_GROUP / CPU_BATCH
    return quiet[0] + share * full[0], quiet[1] + share * full[1], groups


def time_split(st_base, samples, dt=1e-4, short=0.004, reps=3):
    """Where a sample's time goes at dt: the study run over two record lengths (``short`` and DURATION), so
    that time = fixed + steps x per step; the fixed part is paid once per sample (its parameters, the four
    modes' propagators, the figures). Also the propagators of one block of CPU_BATCH samples alone, on one
    core. Returns (fixed, per step, propagators), in seconds per sample and core (wall time per sample
    times the device count)."""
    from lfwd_jax.api import batched_system
    from lfwd_jax.montecarlo import _compiler_options, _parameters
    from lfwd_jax.solver import propagators_many

    per = []
    for duration in (short, DURATION):
        st = study(st_base.scenario, samples=samples, chunk_size=samples, dt=dt, duration=duration)
        compiled_chunk(st)
        run_chunks(st)
        best = np.inf
        for _ in range(reps):
            t0 = time.perf_counter()
            run_chunks(st)
            best = min(best, time.perf_counter() - t0)
        per.append(best / samples * len(jax.devices()))
    steps = [int(round(d / dt)) for d in (short, DURATION)]
    step = (per[1] - per[0]) / (steps[1] - steps[0])
    fixed = per[0] - steps[0] * step

    st = study(st_base.scenario, samples=CPU_BATCH, chunk_size=CPU_BATCH, dt=dt, duration=DURATION)
    theta = jax.vmap(lambda k: _parameters(st, k))(jnp.arange(CPU_BATCH))
    _, system = batched_system(*_models(st, [theta[:, j] for j in range(theta.shape[1])]))
    prop = jax.jit(lambda s: propagators_many(s, st.options), compiler_options=_compiler_options()).lower(system).compile()
    jax.block_until_ready(prop(system))
    best = np.inf
    for _ in range(20):
        t0 = time.perf_counter()
        jax.block_until_ready(prop(system))
        best = min(best, time.perf_counter() - t0)
    return fixed, step, best / CPU_BATCH


def peak_flops():
    """(cores, GHz, dp flops/cycle/core, peak) from lscpu (AVX-512 FMA: 32, AVX2 FMA: 16)."""
    try:
        info = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
    except OSError:
        return None
    cores = os.cpu_count() or 1
    ghz = None
    for line in info.splitlines():
        if line.startswith("CPU max MHz:"):
            ghz = float(line.split(":")[1]) / 1e3
        if ghz is None and line.startswith("BogoMIPS:"):
            ghz = float(line.split(":")[1]) / 2e3  # BogoMIPS = 2 x clock on x86
    per_cycle = 32 if "avx512f" in info else 16 if "fma" in info else 8
    return cores, ghz, per_cycle, cores * ghz * 1e9 * per_cycle


# ------------------------------------------------------------------------------------------------ scipy


def scipy_run(st, thetas, s_ref, n):
    """Loosest rtol (atol = 1e-4 rtol) at which every one of the n samples runs and the first ones (those
    with a reference) get s_max within 1e-3; returns (rtol, sims/s of that pass, s_max)."""
    for tol in TOLS:
        t0 = time.perf_counter()
        try:
            smax = np.array([simulate_scipy(scipy_params(st, th), duration=DURATION, rtol=tol, atol=tol * 1e-4)[0]
                             for th in thetas[:n]])
        except ValueError:  # solve_ivp's event location can fail at loose tolerances (brentq: no sign change)
            continue
        rate = n / (time.perf_counter() - t0)
        m = min(n, len(s_ref))
        if np.max(np.abs(smax[:m] / s_ref[:m] - 1)) < 1e-3:
            return tol, rate, smax
    return None, float("nan"), np.full(n, np.nan)


# ------------------------------------------------------------------------------------------------ diffrax


def diffrax_program(st, rtol, max_phases=10):
    import diffrax as dfx
    import optimistix as optx

    from lfwd_jax.system import assemble, reversal_offset, vector_field

    keys = ("dz0", "dv0", "dzp", "dvp", "dzn")

    def one(theta):
        device, soil = _models(st, theta)
        s = assemble(device, soil.coefficients(device.plate_radius))

        def field(t, y, a):
            contact, branch, zpl = a
            d = vector_field(s, y[0], y[1], y[2], y[3], y[4], zpl, contact, branch)
            return jnp.stack([d[k] for k in keys])

        def uplift(t, y, args, **kw):
            return jnp.where(args[0] > 0.5, s.k * (y[0] - y[2]) + s.c * (y[1] - y[3]), 1.0)

        def reversal(t, y, args, **kw):
            return (1.0 - 2.0 * args[1]) * field(t, y, args)[4] + 1e-30

        def peak(t, y, args, **kw):  # plate velocity through zero from above: the first maximum of zp
            return y[3] + 1e-12

        # the peak first: where two events fall in one step diffrax reports the first in this list that fired
        event = dfx.Event([peak, uplift, reversal], root_finder=optx.Newton(rtol=1e-10, atol=1e-14))

        def body(c):
            t, y, contact, branch, zpl, smax, k = c
            sol = dfx.diffeqsolve(
                dfx.ODETerm(field), dfx.Tsit5(), t, DURATION, 1e-5, y, args=(contact, branch, zpl),
                stepsize_controller=dfx.PIDController(rtol=rtol, atol=rtol * 1e-4), event=event,
                saveat=dfx.SaveAt(t1=True), max_steps=4096, throw=False,
            )
            t1, y1 = sol.ts[-1], sol.ys[-1]
            m_peak, m_up, m_rev = sol.event_mask
            smax = jnp.where(m_peak, jnp.maximum(smax, y1[2]), smax)
            zpl_new = jnp.where(m_rev, reversal_offset(s, branch, y1[4], zpl), zpl)
            branch_new = jnp.where(m_rev, 1.0 - branch, branch)
            contact_new = jnp.where(m_up, 0.0, contact)
            # after the peak, start the next phase just past it so that it does not fire again at once
            return (t1 + 1e-12, y1, contact_new, branch_new, zpl_new, smax, k + 1)

        y0 = jnp.array([s.z0pre, s.v1, 0.0, 0.0, 0.0])
        c0 = (jnp.asarray(0.0), y0, 1.0, 0.0, 0.0, jnp.asarray(0.0), 0)
        out = jax.lax.while_loop(lambda c: (c[0] < DURATION) & (c[6] < max_phases), body, c0)
        return out[5]

    return jax.jit(jax.vmap(one))


def diffrax_run(st, thetas, s_ref, n):
    if n < 1:  # --diffrax 0: not run
        return None
    try:
        import diffrax  # noqa: F401
    except ImportError:
        return None
    th = jnp.asarray(thetas[:n])
    chosen = None
    m = min(n, len(s_ref))
    for tol in TOLS:
        f = diffrax_program(st, tol)
        got = np.asarray(f(th[:m]))
        if np.max(np.abs(got / s_ref[:m] - 1)) < 1e-3:
            chosen = tol
            break
    if chosen is None:
        return dict(tol=None)
    f = diffrax_program(st, chosen)
    t0 = time.perf_counter()
    f(th).block_until_ready()
    t_first = time.perf_counter() - t0
    # on one device, and sharded over all devices like ours; the faster one is reported
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    ndev = len(jax.devices())
    layouts = {1: th}
    if ndev > 1:
        k = n // ndev * ndev
        layouts[ndev] = jax.device_put(th[:k], NamedSharding(Mesh(np.array(jax.devices()), ("s",)), PartitionSpec("s")))
    rate, devices = 0.0, 1
    for nd, x in layouts.items():
        f(x).block_until_ready()
        t0 = time.perf_counter()
        out = np.asarray(f(x).block_until_ready())
        r = len(x) / (time.perf_counter() - t0)
        if nd == 1:
            smax = out
        if r > rate:
            rate, devices = r, nd
    return dict(tol=chosen, rate=rate, smax=smax, first=t_first, devices=devices)


# ------------------------------------------------------------------------------------------------ main


FIRST_CALL = """
import time; t0 = time.perf_counter()
import lfwd_jax as lf
if {cache!r}:
    lf.enable_compilation_cache({cache!r})
scen = lf.from_dict({scen!r})
mc = lf.montecarlo(scen, samples=1000)
print(time.perf_counter() - t0, mc.count)
"""


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=65536)
    ap.add_argument("--scipy", type=int, default=20)
    ap.add_argument("--diffrax", type=int, default=256)
    ap.add_argument("--reference", type=int, default=8, help="samples scored against the reference solver")
    ap.add_argument("--dt", default="1e-4,2e-4,5e-4,1e-3",
                    help="our time steps, comma-separated; the first is the default of lf.montecarlo (1e-4 s)")
    args = ap.parse_args()
    args.dt = [float(x) for x in args.dt.split(",")]
    print(f"devices: {jax.devices()}; load: {os.getloadavg()}")
    st = study(lf.from_dict(SCENARIO), samples=args.samples)
    n_ref = args.reference
    ours_rows = ours(args, st)
    for r in ours_rows:
        print(f"ours dt = {r['dt']:g}: {r['rate']:,.0f} sims/s (median of {', '.join(f'{x:,.0f}' for x in r['rates'])}; "
              f"compile {r['compile']:.2f} s)", flush=True)
    thetas = np.asarray(run_chunks(study(st.scenario, samples=max(n_ref, args.scipy, args.diffrax)))[0][:, :3])
    ref = reference_outputs(st, thetas[:n_ref])
    s_ref = ref["s_max_mm"] * 1e-3

    # first call (fresh process): import + trace + compile + 1000 samples, without a persistent compilation
    # cache, and again in a second process once a fresh cache has been filled (what a rerun of the lfwd command sees)
    def fresh_process(cache_dir):
        code = FIRST_CALL.format(scen=SCENARIO, cache=cache_dir)
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
        return float(out.stdout.split()[0]) if out.returncode == 0 else float("nan")

    import tempfile

    colds = [fresh_process("") for _ in range(3)]  # the host's speed drifts: the median of three
    first_call = float(np.median(colds))
    with tempfile.TemporaryDirectory() as cache:
        fresh_process(cache)
        first_cached = fresh_process(cache)

    # elasticities (3 parameters by jvp) against the forward run, per sample
    # (more samples than montecarlo.QUICK_SAMPLES: the programs of a large study, compiled at LLVM level 2)
    n_el = min(8192, args.samples)
    st_el = study(st.scenario, samples=n_el, chunk_size=n_el, dt=1e-4, duration=DURATION)
    elasticities(st_el)  # compile (the default chunk of 1024 samples), and a first run
    compiled_chunk(st_el)
    run_chunks(st_el)
    ratios = []
    for _ in range(5):  # alternated, so that a change of the machine's load hits both alike
        t0 = time.perf_counter()
        elasticities(st_el)
        t_grad = time.perf_counter() - t0
        t0 = time.perf_counter()
        run_chunks(st_el)
        ratios.append(t_grad / (time.perf_counter() - t0))

    print(f"first call {first_call:.2f} s; elasticities / forward {np.median(ratios):.2f} (median of 5, "
          f"{min(ratios):.2f}-{max(ratios):.2f})", flush=True)
    sc_tol, sc_rate, sc_smax = scipy_run(st, thetas, s_ref, args.scipy)
    print(f"scipy rtol {sc_tol}: {sc_rate:.1f} sims/s", flush=True)
    dx = diffrax_run(st, thetas, s_ref, args.diffrax)

    def acc(smax):
        m = min(len(smax), n_ref)
        return np.max(np.abs(np.asarray(smax[:m]) / s_ref[:m] - 1))

    print(f"load after: {os.getloadavg()}")
    print(f"\n40 ms records, saw-tooth + near field, {args.samples} samples (ours), max |s_max / reference - 1| "
          f"over the first {n_ref} samples\n")
    print("| method | setting | sims/s | vs scipy | max rel. error of s_max |")
    print("|---|---|---|---|---|")
    for r in ours_rows:
        beyond = "" if r["accepted"] else " (beyond lf.montecarlo's dt check)"
        print(f"| lfwd_jax (blocks of {CPU_BATCH}, sparse events, {len(jax.devices())} device(s)) | dt = {r['dt']:g} s{beyond} | {r['rate']:,.0f} | "
              f"{r['rate'] / sc_rate:,.0f}x | {acc(r['smax']):.1e} |")
    if dx is None:
        print("| diffrax | not installed, or --diffrax 0 | - | - | - |")
    elif dx["tol"] is None:
        print("| diffrax | no tolerance reached 1e-3 | - | - | - |")
    else:
        print(f"| diffrax Tsit5 + Events (vmapped, {args.diffrax}, {dx['devices']} device(s)) | rtol = {dx['tol']:g} | {dx['rate']:,.0f} | "
              f"{dx['rate'] / sc_rate:,.1f}x | {acc(dx['smax']):.1e} |")
    print(f"| scipy solve_ivp LSODA + events (one by one, {args.scipy}) | rtol = {sc_tol} | {sc_rate:,.1f} | 1x | "
          f"{acc(sc_smax):.1e} |")
    if dx is not None and dx.get("tol") is not None:
        print(f"\nours / diffrax: {ours_rows[0]['rate'] / dx['rate']:.1f}x at dt = {ours_rows[0]['dt']:g} s "
              f"(diffrax first call incl. compile {dx['first']:.1f} s)")
    print(f"first call of lf.montecarlo (fresh process: import + trace + compile + 1000 samples): {first_call:.2f} s "
          f"(median of {', '.join(f'{c:.2f}' for c in colds)}) "
          f"without a compilation cache, {first_cached:.2f} s with a filled persistent cache")
    print(f"\nours against the reference solver, max |value / reference - 1| over the first {n_ref} samples:\n")
    print("| dt | " + " | ".join(REFERENCE_OUTPUTS) + " |")
    print("|---|" + "---|" * len(REFERENCE_OUTPUTS))
    for r in ours_rows:
        errs = [np.max(np.abs(r["cols"][k][:n_ref] / ref[k] - 1)) for k in REFERENCE_OUTPUTS]
        print(f"| {r['dt']:g} s | " + " | ".join(f"{e:.1e}" for e in errs) + " |")
    # the criterion scipy and diffrax are held to (s_max within 1e-3), and a stricter one for every figure above
    for label, ok in (("s_max within 1e-3 (the baselines' criterion)", lambda r: acc(r["smax"]) <= 1e-3),
                      ("every figure above within 1e-3", lambda r: max(
                          np.max(np.abs(r["cols"][k][:n_ref] / ref[k] - 1)) for k in REFERENCE_OUTPUTS) <= 1e-3)):
        met = [r for r in ours_rows if ok(r)]
        if met:
            best = max(met, key=lambda r: r["dt"])
            print(f"coarsest of our dt with {label}: {best['dt']:g} s, {best['rate']:,.0f} sims/s")
    print(f"compile of the chunk program: {ours_rows[0]['compile']:.2f} s (dt = {ours_rows[0]['dt']:g} s)")
    grad = float(np.median(ratios))
    print(f"elasticities of 3 parameters (s_max steps + one jvp per parameter up to them) / forward, per sample: "
          f"{grad:.2f} ({grad / 3:.2f} per parameter; median of 5 alternated runs)")
    fixed, step, prop = time_split(st, min(args.samples, 8192))
    print(f"time per sample and core at dt = 1e-4 s: {fixed * 1e6:.1f} us once (parameters, propagators, figures; the "
          f"propagators of a block alone {prop * 1e6:.1f} us per sample) + {step * 1e9:.0f} ns per step x 400 steps")
    full = step_ops(ours_rows[0]["st"])
    print(f"full step (event code): {full[0]:,.0f} flops and {full[1]:,.0f} vector operations per sample-step "
          f"(optimised HLO of the time loop of the vmapped run_reduced)")
    pk = peak_flops()
    for r in ours_rows:
        flops, vec, groups = sparse_work(r["st"], full)
        steps = int(round(DURATION / r["dt"]))
        rate_flops = r["rate"] * flops * steps
        line = (f"dt = {r['dt']:g}: {groups:.2f} groups of the full step per block and step; executed "
                f"{flops:,.0f} flops and {vec:,.0f} vector operations per sample-step x {steps} steps -> "
                f"{rate_flops / 1e9:.1f} GFLOP/s")
        if pk:
            line += (f" = {100 * rate_flops / pk[3]:.1f} % of peak ({pk[0]} cores x {pk[1]:.2f} GHz x {pk[2]} "
                     f"flops/cycle = {pk[3] / 1e9:.0f} GFLOP/s)")
        print(line)


if __name__ == "__main__":
    main()
