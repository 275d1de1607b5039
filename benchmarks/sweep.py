"""Random sweep of lfwd_jax against the event-located reference solver (tests/reference.py).

Run:  python benchmarks/sweep.py [seed] [groups] [out_dir] [low]     (defaults: 1, 24, sweep_results)

Devices, soils (every model, both Poisson branches, both damping formulas) and Options (dt 1e-5 ... 2e-4,
1 or 3 drops, catch or not) are drawn log-uniformly over wide ranges; every case runs lf.run, lf.run_reduced
and (per group) lf.run_reduced_many, sparse and dense, and is scored against the reference solver on s_max,
the peak buffer force, the contact duration, the permanent set and the peak plate velocity of every drop.
Cases are drawn in groups that share the soil model (and damping formula) and the Options, so that each group
compiles once. Prints the worst error per output and dt; writes out_dir/results_<seed>.json and
out_dir/flags_<seed>.txt (flagged cases with copy-pasteable snippets). About 6 minutes per seed here.

With ``low`` the drop heights are drawn over 1-30 mm instead of 0.1-1 m and the weight is never caught, so
that it lands again within the record (a flight of 2 v0 / g, 30-160 ms): the re-contacts, the bounces after
them and a re-contact in the same step as a reversal of the plate are scored against the reference too.
"""
from __future__ import annotations

import json
import math
import sys
import time
import traceback
from pathlib import Path

import jax.numpy as jnp
import numpy as np

import lfwd_jax as lf

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from params_ref import ref_params  # noqa: E402
from reference import reference_solution  # noqa: E402

SEED = int(sys.argv[1]) if len(sys.argv) > 1 else 1
N_GROUPS = int(sys.argv[2]) if len(sys.argv) > 2 else 24
OUT = Path(sys.argv[3] if len(sys.argv) > 3 else "sweep_results")
LOW = len(sys.argv) > 4 and sys.argv[4] == "low"
if len(sys.argv) > 4 and not LOW:
    sys.exit(f"sweep.py: the fourth argument must be 'low', got {sys.argv[4]!r}")
rng = np.random.default_rng(SEED)

DTS = (1e-5, 5e-5, 1e-4, 2e-4)
DURATIONS = (0.04, 0.06, 0.1)
MODELS = ("cone", "sawtooth", "nearfield", "sawtooth+nearfield", "lumped", "rigid")
TOL_REF = 1e-4     # docs/accuracy.md: s_max, Fb_max, contact within 1e-4 at dt 1e-5 and coarser down to the limit
TOL_SAME = 1e-9    # run_reduced vs run, run_reduced_many vs run_reduced
KEYS = ("s_max_mm", "Evd_MN_m2", "s_over_v_ms", "plate_velocity_max_m_s", "buffer_force_max_N",
        "soil_force_max_N", "plate_acceleration_max_m_s2", "contact_duration_s", "n_uplifts", "permanent_set_mm")


def logu(lo, hi):
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


def draw_device():
    return dict(
        drop_mass=logu(5.0, 20.0),
        guide_rod_mass=0.0 if rng.random() < 0.15 else logu(1.0, 8.0),
        plate_mass=logu(5.0, 30.0),
        plate_radius=logu(0.1, 0.225),
        drop_height=logu(1e-3, 3e-2) if LOW else logu(0.1, 1.0),
        buffer_stiffness=logu(1e5, 3e6),
        buffer_damping=0.0 if rng.random() < 0.1 else logu(10.0, 2000.0),
        buffer_precompression=0.0 if rng.random() < 0.5 else logu(1e-4, 5e-3),
    )


def draw_soil(model, r, damping):
    nu = float(rng.uniform(0.1, 0.49))
    rho = logu(1400.0, 2400.0)
    E_l = logu(5e6, 3e8)
    E_u = E_l * logu(1.0, 6.0)
    if model == "cone":
        return dict(E_dyn=E_l, poisson=nu, density=rho, damping=damping)
    if model == "sawtooth":
        return dict(E_dyn_l=E_l, E_dyn_u=E_u, poisson=nu, density=rho, damping=damping)
    K_cone = float(lf.soil.cone_stiffness(E_l, nu, r))
    K_p = K_cone * logu(0.2, 10.0)
    if model == "nearfield":
        return dict(E_dyn=E_l, K_p=K_p, poisson=nu, density=rho, damping=damping)
    if model == "sawtooth+nearfield":
        return dict(E_dyn_l=E_l, E_dyn_u=E_u, K_p=K_p, poisson=nu, density=rho, damping=damping)
    if model == "lumped":
        return dict(K=logu(1e6, 1e8), C=0.0 if rng.random() < 0.1 else logu(5e2, 1e5),
                    dM=0.0 if rng.random() < 0.3 else logu(0.5, 20.0))
    return {}


def make_soil(model, p):
    return lf.SOIL_MODELS[model](**p)


def snippet_objects(model, dev_p, soil_p, opt):
    cls = lf.SOIL_MODELS[model]
    dev = "lf.Device(" + ", ".join(f"{k}={v!r}" for k, v in dev_p.items()) + ")"
    soil = f"lf.{cls.__name__}(" + ", ".join(f"{k}={v!r}" for k, v in soil_p.items()) + ")"
    o = f"lf.Options(dt={opt.dt!r}, duration={opt.duration!r}, drops={opt.drops!r}, catch={opt.catch!r})"
    return dev, soil, o


def snippet_single(model, dev_p, soil_p, opt):
    dev, soil, o = snippet_objects(model, dev_p, soil_p, opt)
    return f"""# from the repository root: PYTHONPATH=tests python
import numpy as np, lfwd_jax as lf
from params_ref import ref_params
from reference import reference_solution
dev = {dev}
soil = {soil}
opt = {o}
lf.check_inputs(dev, soil, opt)
_, ev = lf.run(dev, soil, opt)
red = lf.run_reduced(dev, soil, opt)
T = opt.n_steps * opt.dt
ref = reference_solution(ref_params(dev, soil), np.array([0.0, T]), catch=opt.catch, duration=T)
print({{k: np.asarray(v) for k, v in ev.items()}})
print({{k: np.asarray(v) for k, v in red.items()}})
print('ref s_max', ref['s_max'], 'Fb_max', ref['Fb_max'], 'vp_max', ref['vp_max'], 't_up', ref['t_first_uplift'], 'zpl_end', ref['zpl_end'])
print('ref events', [(t, k) for t, k in ref['events'] if not k.startswith('reversal')])
"""


def snippet_many(model, devs, soils, opt, sparse):
    cls = lf.SOIL_MODELS[model]
    lines = ["# from the repository root: PYTHONPATH=tests python",
             "import numpy as np, jax.numpy as jnp, lfwd_jax as lf"]
    lines.append("devs = " + repr(devs))
    lines.append("soils = " + repr(soils))
    _, _, o = snippet_objects(model, devs[0], soils[0], opt)
    lines.append(f"opt = {o}")
    lines.append("stackd = lf.Device(**{k: jnp.asarray([d[k] for d in devs]) for k in devs[0]})")
    if soils[0]:
        lines.append(f"stat = {{k: soils[0][k] for k in soils[0] if isinstance(soils[0][k], str)}}")
        lines.append(f"stacks = lf.{cls.__name__}(**{{k: jnp.asarray([s[k] for s in soils]) for k in soils[0] if k not in stat}}, **stat)")
    else:
        lines.append(f"stacks = lf.{cls.__name__}()")
    lines.append(f"many = lf.run_reduced_many(stackd, stacks, opt, sparse={sparse})")
    lines.append(f"for i, (d, s) in enumerate(zip(devs, soils)):\n"
                 f"    red = lf.run_reduced(lf.Device(**d), lf.{cls.__name__}(**s), opt)\n"
                 f"    for k in red: print(i, k, np.asarray(many[k])[:, i], np.asarray(red[k]))")
    return "\n".join(lines) + "\n"


def rel(a, b):
    a, b = float(a), float(b)
    if math.isnan(a) and math.isnan(b):
        return 0.0
    if math.isnan(a) or math.isnan(b):
        return math.inf
    if b == 0.0:
        return 0.0 if a == 0.0 else math.inf
    return abs(a / b - 1.0)


def max_diff(x, y):
    """Largest relative difference between two evaluation dicts (drops,) arrays; nan == nan."""
    worst, where = 0.0, None
    for k in KEYS:
        a, b = np.asarray(x[k], float).ravel(), np.asarray(y[k], float).ravel()
        for i, (u, v) in enumerate(zip(a, b)):
            if (math.isnan(u) and math.isnan(v)) or u == v:
                continue
            if math.isnan(u) or math.isnan(v) or math.isinf(u) or math.isinf(v):
                d = math.inf
            else:
                d = abs(u - v) / max(abs(u), abs(v), 1e-300)
                if k == "permanent_set_mm":  # ~0 for linear soils: absolute floor 1e-12 mm
                    d = abs(u - v) / max(abs(u), abs(v), 1e-3)
            if d > worst:
                worst, where = d, (k, i, u, v)
    return worst, where


REF_CACHE = {}


def reference_figures(dev, soil, opt):
    T = opt.n_steps * opt.dt
    p = ref_params(dev, soil)
    key = (repr(sorted(p.items())), T, opt.catch)
    if key in REF_CACHE:
        return REF_CACHE[key]
    t0 = time.time()
    r = reference_solution(p, np.array([0.0, T]), catch=opt.catch, duration=T)
    rc = [t for t, k in r["events"] if k == "recontact"]
    first = r
    if rc:  # the simulator evaluates the first impact only (before the weight lands again)
        first = reference_solution(p, np.array([0.0, rc[0]]), catch=opt.catch, duration=rc[0])
    out = dict(s_max=first["s_max"], Fb_max=first["Fb_max"], vp_max=first["vp_max"],
               t_up=r["t_first_uplift"], zpl_end=r["zpl_end"],
               n_up=sum(1 for _, k in r["events"] if k.startswith("uplift")),
               recontact=rc[0] if rc else None, terminated=r["terminated_early"],
               n_events=len(r["events"]), t_ref=time.time() - t0,
               big_events=[(t, k) for t, k in r["events"] if not k.startswith("reversal")][:8])
    REF_CACHE[key] = out
    return out


def compare_ref(ev, ref, model, drop):
    e = {}
    if model != "rigid":
        e["s_max"] = rel(ev["s_max_mm"][drop] * 1e-3, ref["s_max"])
        e["Evd"] = rel(ev["Evd_MN_m2"][drop], 1.5 * float(ev["_r"]) * 0.1 / ref["s_max"])
        e["vp_max"] = rel(ev["plate_velocity_max_m_s"][drop], ref["vp_max"])
    e["Fb_max"] = rel(ev["buffer_force_max_N"][drop], ref["Fb_max"])
    e["contact"] = rel(ev["contact_duration_s"][drop], ref["t_up"])
    ps = ev["permanent_set_mm"][drop] * 1e-3
    e["perm_set_abs_m"] = abs(ps - ref["zpl_end"]) if not math.isnan(ps) else math.inf
    e["perm_set"] = e["perm_set_abs_m"] / max(abs(ref["zpl_end"]), 1e-8)  # relative, floor 1e-8 m (10 nm)
    e["_perm_tol"] = 1e-4 * abs(ref["zpl_end"]) + 1e-12  # as test_reference.py
    e["n_uplifts_ok"] = int(round(float(ev["n_uplifts"][drop]))) == ref["n_up"]
    return e


def flag_ref(e, opt):
    bad = []
    for k in ("s_max", "Evd", "vp_max", "Fb_max", "contact"):
        if k in e and not e[k] <= TOL_REF:
            bad.append(f"{k} rel err {e[k]:.3e} > {TOL_REF:g}")
    if not e["perm_set_abs_m"] <= e["_perm_tol"]:
        bad.append(f"permanent set err {e['perm_set_abs_m']:.3e} m (rel {e['perm_set']:.3e})")
    if not e["n_uplifts_ok"]:
        bad.append("n_uplifts differs from reference")
    return bad


def nonfinite(ev, ref):
    bad = []
    for k in KEYS:
        a = np.asarray(ev[k], float)
        if k == "contact_duration_s":
            if not math.isnan(ref["t_up"]):
                if not np.all(np.isfinite(a)):
                    bad.append(f"{k} non-finite {a}")
            continue
        if k in ("s_max_mm", "Evd_MN_m2", "s_over_v_ms", "plate_velocity_max_m_s") and ev.get("_rigid"):
            continue
        if not np.all(np.isfinite(a)):
            bad.append(f"{k} non-finite {a}")
    return bad


def main():
    t_start = time.time()
    cases, flags, groups_log = [], [], []
    models = [MODELS[i % len(MODELS)] for i in range(N_GROUPS)]
    rng.shuffle(models)
    for g, model in enumerate(models):
        dt = float(rng.choice(DTS))
        opt = lf.Options(dt=dt, duration=float(rng.choice(DURATIONS)), drops=int(rng.choice([1, 3])),
                         catch=False if LOW else bool(rng.random() < 0.5))
        damping = "printed" if (model not in ("lumped", "rigid") and rng.random() < 0.2) else "wolf"
        n_want = int(rng.integers(3, 10))
        members, rejected, tries = [], [], 0
        while len(members) < n_want and tries < 60:
            tries += 1
            dev_p = draw_device()
            soil_p = draw_soil(model, dev_p["plate_radius"], damping)
            if model in ("lumped", "rigid"):
                soil_p.pop("damping", None)
            try:
                dev, soil = lf.Device(**dev_p), make_soil(model, soil_p)
                lf.check_inputs(dev, soil, opt)
            except lf.ParameterError as err:
                rejected.append(str(err).split(":")[0])
                continue
            except Exception as err:  # noqa: BLE001
                flags.append(dict(group=g, kind="exception in construction/check_inputs", msg=repr(err),
                                  snippet=snippet_single(model, dev_p, soil_p, opt)))
                continue
            members.append((dev_p, soil_p, dev, soil))
        tg = time.time()
        glog = dict(group=g, model=model, damping=damping, dt=dt, duration=opt.duration, drops=opt.drops,
                    catch=opt.catch, n=len(members), rejected=len(rejected),
                    rejected_fields=sorted(set(rejected)))
        print(f"[{time.time() - t_start:7.1f}s] group {g}: {model} ({damping}) dt={dt:g} dur={opt.duration} "
              f"drops={opt.drops} catch={opt.catch} n={len(members)} rejected={len(rejected)}", flush=True)
        reds = []
        for i, (dev_p, soil_p, dev, soil) in enumerate(members):
            case = dict(group=g, idx=i, model=model, damping=damping, dt=dt, duration=opt.duration,
                        drops=opt.drops, catch=opt.catch, device=dev_p, soil=soil_p)
            snip = snippet_single(model, dev_p, soil_p, opt)
            problems = []
            try:
                series, ev = lf.run(dev, soil, opt)
                ev = {k: np.asarray(v) for k, v in ev.items()}
                for k in ("zp", "vp", "Fb", "z0"):
                    if not np.all(np.isfinite(np.asarray(series[k]))):
                        problems.append(f"series {k} non-finite")
            except Exception as err:  # noqa: BLE001
                problems.append(f"lf.run raised {err!r}")
                ev = None
            try:
                red = {k: np.asarray(v) for k, v in lf.run_reduced(dev, soil, opt).items()}
            except Exception as err:  # noqa: BLE001
                problems.append(f"lf.run_reduced raised {err!r}")
                red = None
            reds.append(red)
            try:
                ref = reference_figures(dev, soil, opt)
            except Exception as err:  # noqa: BLE001
                problems.append(f"reference raised {err!r}: {traceback.format_exc(limit=2)}")
                ref = None
            case["ref"] = ref
            if ev is not None and ref is not None:
                ev["_r"] = dev_p["plate_radius"]
                ev["_rigid"] = model == "rigid"
                problems += nonfinite(ev, ref)
                errs = [compare_ref(ev, ref, model, d) for d in range(opt.drops)]
                case["err"] = errs
                for d, e in enumerate(errs):
                    for b in flag_ref(e, opt):
                        problems.append(f"drop {d + 1}: {b}")
                case["sim"] = {k: ev[k].tolist() for k in KEYS}
                if ref["terminated"] is not None:
                    problems.append(f"reference terminated early at {ref['terminated']}")
            if ev is not None and red is not None:
                d, where = max_diff(ev, red)
                case["red_vs_run"] = d
                if not d <= TOL_SAME:
                    problems.append(f"run_reduced vs run: {d:.3e} at {where}")
            case["problems"] = problems
            cases.append(case)
            if problems:
                flags.append(dict(group=g, idx=i, kind="single", problems=problems, snippet=snip,
                                  ref=ref, sim=case.get("sim")))
                print(f"   FLAG g{g} #{i}: " + "; ".join(problems), flush=True)
        # run_reduced_many on the whole group
        if members:
            devs = [m[0] for m in members]
            soils = [m[1] for m in members]
            stackd = lf.Device(**{k: jnp.asarray([d[k] for d in devs]) for k in devs[0]})
            if model == "rigid":
                stacks = lf.Rigid()
            else:
                stat = {k: v for k, v in soils[0].items() if isinstance(v, str)}
                stacks = make_soil(model, {**{k: jnp.asarray([s[k] for s in soils]) for k in soils[0] if k not in stat}, **stat})
            for sparse in (True, False):
                try:
                    many = {k: np.asarray(v) for k, v in lf.run_reduced_many(stackd, stacks, opt, sparse=sparse).items()}
                except Exception as err:  # noqa: BLE001
                    flags.append(dict(group=g, kind=f"run_reduced_many(sparse={sparse}) raised", msg=repr(err),
                                      snippet=snippet_many(model, devs, soils, opt, sparse)))
                    print(f"   FLAG g{g} many sparse={sparse} raised {err!r}", flush=True)
                    continue
                worst = []
                for i, red in enumerate(reds):
                    if red is None:
                        continue
                    d, where = max_diff({k: many[k][:, i] for k in KEYS}, red)
                    cases[-len(members) + i][f"many_{sparse}_vs_red"] = d
                    if not d <= TOL_SAME:
                        worst.append((i, d, where))
                if worst:
                    flags.append(dict(group=g, kind=f"run_reduced_many(sparse={sparse}) vs run_reduced",
                                      problems=[f"sample {i}: {d:.3e} at {w}" for i, d, w in worst],
                                      snippet=snippet_many(model, devs, soils, opt, sparse)))
                    print(f"   FLAG g{g} many sparse={sparse}: {worst}", flush=True)
        glog["seconds"] = time.time() - tg
        groups_log.append(glog)
    total = time.time() - t_start
    # summary: worst errors per output and dt
    table = {}
    for c in cases:
        for d, e in enumerate(c.get("err", [])):
            for k, v in e.items():
                if k in ("n_uplifts_ok", "_perm_tol"):
                    continue
                key = (k, c["dt"])
                if v > table.get(key, (-1, None))[0]:
                    table[key] = (v, (c["group"], c["idx"], d + 1))
    print(f"\n{len(cases)} cases in {len(groups_log)} groups, {total:.0f} s, {len(flags)} flags")
    outs = sorted({k for k, _ in table})
    print(f"{'output':>16} " + " ".join(f"{dt:>22g}" for dt in DTS))
    for k in outs:
        row = []
        for dt in DTS:
            v = table.get((k, dt))
            row.append(f"{v[0]:9.2e} (g{v[1][0]}#{v[1][1]}d{v[1][2]})" if v else " " * 22)
        print(f"{k:>16} " + " ".join(f"{s:>22}" for s in row))
    for key in ("red_vs_run", "many_True_vs_red", "many_False_vs_red"):
        vals = [c[key] for c in cases if key in c]
        print(f"{key}: max {max(vals) if vals else float('nan'):.2e}")
    OUT.mkdir(parents=True, exist_ok=True)
    with open(OUT / f"results_{SEED}.json", "w") as f:
        json.dump(dict(cases=cases, groups=groups_log, seconds=total,
                       table={f"{k}@{dt:g}": v for (k, dt), v in table.items()}), f, default=str, indent=1)
    with open(OUT / f"flags_{SEED}.txt", "w") as f:
        for fl in flags:
            f.write(f"==== group {fl['group']} case {fl.get('idx')} : {fl['kind']}\n")
            for p in fl.get("problems", []):
                f.write(f"  - {p}\n")
            if "msg" in fl:
                f.write(f"  - {fl['msg']}\n")
            if fl.get("ref"):
                f.write(f"  ref: {fl['ref']}\n")
            if fl.get("sim"):
                f.write(f"  sim: {fl['sim']}\n")
            f.write(fl["snippet"] + "\n")


if __name__ == "__main__":
    main()
