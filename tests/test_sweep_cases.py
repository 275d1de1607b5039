"""Cases found by a random sweep of devices, soils and steps against the event-located reference solver
(tests/reference.py), each at a step and in a corner the suite's standard cases do not reach.

- A saw-tooth cone (no near field) with a large precompression: the node is the plate (zn = zp), also after
  the impulse correction of an uplift, so that the reversals take the right plastic offset.
- A saw-tooth reversal and the uplift 3 microseconds apart, in one step: the uplift, taken at the start of
  the next step, keeps its located time.
- An uplift at the precompression stop, where the plate's acceleration jumps: the plate velocity peaks
  at the switch, between two grid points.
- An uplift at the stop before s_max on a cone: the correction for the buffer force over the rest of the
  step includes the soil's reaction to it (second order in the tail), not only free masses.
- A reversal and then, 7-15 microseconds later in the same step, an uplift at the stop (a soft, precompressed
  buffer): the uplift taken at the start of the next step also takes back the precompression force that the
  previous step applied after its crossing.
- The weight leaves by zero force 24 us after the plate turns (lumped soil, undamped buffer), in one step
  at dt = 2e-4 s and 147 us before its end: the uplift taken at the start of the next step gets its time from the step's cubic
  extrapolated back, not from a line.
- A weight that lands again (a drop of 27 mm) on a precompressed buffer, where the contact force jumps from 0
  to k z0pre: the re-contact's correction takes the force along the flight's path, as the uplift's takes it
  along the contact's.
- A weight that lands again 13 us after the plate turns, in one step: the landing, taken at the start of the
  next step, also corrects for the contact force over the rest of the previous step.
- A weight that lands on a plate whose motion has died down (near field, 3 mm drop): the landing drives the
  node against its branch and reverses it at once, as in the reference, not a step later.
- Three drops: each starts on the loading branch, so drops after the first do not depend on the branch that
  round-off chose at the end of the previous record (run and run_reduced agree to round-off).
- An overdamped plate (lumped soil, fastest mode real): dt is limited by the decay rate, not only by the
  oscillation periods; a near-field node's fast rate, which the propagators resolve, is not.
"""
from __future__ import annotations

import numpy as np
import pytest

import lfwd_jax as lf
from conftest import ref_params, rel, system_of
from lfwd_jax.solver import mode_rates
from reference import reference_solution


def _reference(device, soil, options):
    T = options.n_steps * options.dt
    return reference_solution(ref_params(device, soil), np.array([0.0, T]), catch=options.catch, duration=T)


def test_sawtooth_cone_node_follows_the_plate_through_uplift():
    device = lf.Device(drop_mass=12.28, guide_rod_mass=7.91, plate_mass=15.63, plate_radius=0.118, drop_height=0.1275,
                       buffer_stiffness=1.0226e6, buffer_damping=20.3, buffer_precompression=0.004237)
    soil = lf.SawTooth(E_dyn_l=3.773e7, E_dyn_u=1.802e8, poisson=0.4524, density=1488.7, damping="printed")
    options = lf.Options(dt=1e-4, duration=0.06, catch=True)
    series, ev = lf.run(device, soil, options, keep=("zp", "zn", "event"))
    ref = _reference(device, soil, options)
    assert np.max(np.abs(np.asarray(series["zn"]) - np.asarray(series["zp"]))) < 1e-15  # was 2.7e-7 m
    assert rel(ev["s_max_mm"][0] * 1e-3, ref["s_max"]) < 1e-6  # was 2.0e-3
    assert rel(ev["permanent_set_mm"][0] * 1e-3, ref["zpl_end"]) < 1e-6  # was 2.0e-3
    n_rev = sum(k.startswith("rev") for _, k in ref["events"])
    assert int(np.sum(np.asarray(series["event"]) == 4)) == n_rev  # was 25 against 8


def test_uplift_in_the_step_of_a_reversal_keeps_its_time():
    device = lf.Device(drop_mass=8.76, guide_rod_mass=3.26, plate_mass=9.424, plate_radius=0.2061, drop_height=0.2389,
                       buffer_stiffness=2.598e6, buffer_damping=63.1, buffer_precompression=0.0)
    soil = lf.SawTooth(E_dyn_l=7.7739e6, E_dyn_u=1.2885e7, poisson=0.3417, density=1734.0, damping="printed")
    options = lf.Options(dt=1e-5, duration=0.02)
    ev = lf.run_reduced(device, soil, options)
    ref = _reference(device, soil, options)
    (t_rev, k_rev), (t_up, k_up) = ref["events"][:2]
    assert k_rev.startswith("rev") and k_up == "uplift_force" and t_up - t_rev < 0.5 * options.dt  # in one step
    assert rel(ev["contact_duration_s"][0], ref["t_first_uplift"]) < 1e-5  # was 1.2e-3 (the grid time)


CARRIED_STOP_DEVICE = dict(drop_mass=6.9146, guide_rod_mass=7.0673, plate_mass=12.142, plate_radius=0.14199,
                           buffer_stiffness=1.4947e6, buffer_damping=30.94, buffer_precompression=0.0021421)
CARRIED_STOP_SOIL = dict(E_dyn_l=4.4953e7, E_dyn_u=6.2043e7, K_p=1.635e7, poisson=0.13258, density=2017.3, damping="wolf")


@pytest.mark.parametrize("dt, drop_height, was", [(1e-4, 0.62, 2.1e-4), (2e-4, 0.62917, 3.0e-3)])
def test_uplift_at_the_stop_carried_to_the_next_step_takes_back_its_force(dt, drop_height, was):
    """The plate turns (a saw-tooth reversal) and 7-15 us later the weight leaves at the precompression stop,
    both in one step. The uplift is taken at the start of the next step, and the buffer force of about
    k z0pre = 3.2 kN that the previous step applied after the crossing is now removed with the tail's: the
    permanent set was ``was`` off (that impulse on the plate), and s_max was already right."""
    device = lf.Device(drop_height=drop_height, **CARRIED_STOP_DEVICE)
    soil = lf.SawToothNearField(**CARRIED_STOP_SOIL)
    options = lf.Options(dt=dt, duration=0.06, catch=True)
    ref = _reference(device, soil, options)
    (t_rev, k_rev), (t_up, k_up) = ref["events"][:2]
    assert k_rev == "reversal_lu" and k_up == "uplift_stop" and int(t_rev // dt) == int(t_up // dt)  # in one step
    _, ev = lf.run(device, soil, options)
    for e in (ev, lf.run_reduced(device, soil, options)):
        assert rel(e["permanent_set_mm"][0] * 1e-3, ref["zpl_end"]) < 3e-5
        assert rel(e["s_max_mm"][0] * 1e-3, ref["s_max"]) < 1e-6
        assert rel(e["contact_duration_s"][0], ref["t_first_uplift"]) < 1e-4


def test_uplift_carried_to_the_next_step_gets_its_time_from_the_cubic():
    """A lumped soil under an undamped buffer: the plate turns (a reversal, a no-op of the linear soil) and
    24 us later the buffer force reaches zero, at dt = 2e-4 s in the same step, 147 us before its end. The
    uplift is taken at the start of the next step; its time was the force's value there divided by its rate,
    2.4 us early (the contact duration 2.1e-4 off, 2.0e-5 at 1e-4 s). The tail after the reversal ran in the next step's mode, so two
    Newton steps on that step's cubic, extrapolated back, find it. The buffer force the previous step applied
    over those 147 us is taken back with the same cubic: with a line from the step's start (the force curves
    there) the weight's velocity after the uplift was 1.5e-6 m/s off (4.8e-8 at 1e-4 s), the plate's 1.6e-7."""
    device = lf.Device(drop_mass=10.288, guide_rod_mass=4.2, plate_mass=6.7006, plate_radius=0.17194, drop_height=0.0036015,
                       buffer_stiffness=8.2019e5, buffer_damping=0.0, buffer_precompression=0.0)
    soil = lf.Lumped(K=1.5618e6, C=4274.4, dM=18.199)
    for dt, tol, v_tol in ((2e-4, 2e-6, 2e-8), (1e-4, 1e-7, 5e-10)):
        options = lf.Options(dt=dt, duration=0.02)
        t = np.array([0.0, options.n_steps * dt])
        ref = reference_solution(ref_params(device, soil), t, catch=False, duration=t[-1])
        assert [k for _, k in ref["events"][:2]] == ["reversal_lu", "uplift_force"]
        assert len(ref["events"]) == 2  # in flight till the end of the record
        series, ev = lf.run(device, soil, options, keep=("event", "v0", "vp"))
        codes = np.asarray(series["event"])[0]
        first = int(np.nonzero(codes)[0][0])
        assert codes[first] == 4 and codes[first + 1] == 1  # the reversal's step, then the uplift at theta = 0
        assert rel(ev["contact_duration_s"][0], ref["t_first_uplift"]) < tol
        assert abs(float(series["v0"][0][-1]) - ref["v0"][-1]) < v_tol  # was 1.5e-6 (2e-4 s), 4.8e-8 (1e-4 s)
        assert abs(float(series["vp"][0][-1]) - ref["vp"][-1]) < 0.1 * v_tol  # was 1.6e-7, 5.0e-9


RECONTACT_DEVICE = dict(drop_mass=9.605, guide_rod_mass=0.0, plate_mass=8.332, plate_radius=0.1516, drop_height=0.02671,
                        buffer_stiffness=1.62e6, buffer_damping=251.9, buffer_precompression=5.101e-4)
RECONTACT_SOIL = dict(E_dyn_l=1.2714e7, E_dyn_u=1.8467e7, K_p=2.0205e6, poisson=0.1276, density=2053.6, damping="wolf")


@pytest.mark.parametrize("dt, vp_tol, was", [(1e-4, 3e-7, 2.7e-5), (2e-4, 5e-6, 1.7e-4)])
def test_recontact_on_a_precompressed_buffer_corrects_for_the_force_along_the_flight(dt, vp_tol, was):
    """The weight lands again 6.8 ms after the impact, on a buffer at its stop, so the contact force jumps to
    k z0pre + c (v0 - vp) (about 0.9 kN). The flight step omitted that force over the rest of the step; the
    error it leaves obeys e' = A_contact e + (A_contact - A_flight) y_flight, so the force to add is the
    contact force along the flight's path. The rate along the contact's (which the correction took) differs
    by the damper's c Fb (1/m + 1/M): the plate velocity after the landing was ``was`` m/s off, and the
    permanent set 1.6e-5 (dt = 1e-4 s) and 1.1e-4 (2e-4 s)."""
    device, soil = lf.Device(**RECONTACT_DEVICE), lf.SawToothNearField(**RECONTACT_SOIL)
    options = lf.Options(dt=dt, duration=0.03)
    t = np.arange(options.n_steps + 1) * dt
    ref = reference_solution(ref_params(device, soil), t, catch=False, duration=t[-1])
    assert [k for _, k in ref["events"][:4]] == ["uplift_stop", "recontact", "reversal_lu", "uplift_stop"]
    series, ev = lf.run(device, soil, options, keep=("vp", "event"))
    landed = int(np.nonzero(np.asarray(series["event"])[0] == 3)[0][0])
    assert abs(landed * dt - ref["events"][1][0]) < dt
    assert np.max(np.abs(np.asarray(series["vp"])[0, landed:] - ref["vp"][landed:])) < vp_tol
    for e in (ev, lf.run_reduced(device, soil, options)):
        assert rel(e["permanent_set_mm"][0] * 1e-3, ref["zpl_end"]) < 1e-5
        assert int(e["n_uplifts"][0]) == 2


CARRIED_LANDING_DEVICE = dict(drop_mass=14.222, guide_rod_mass=3.797, plate_mass=13.634, plate_radius=0.17348,
                              drop_height=0.0029638, buffer_stiffness=1.8773e6, buffer_damping=86.411, buffer_precompression=0.0)
CARRIED_LANDING_SOIL = dict(E_dyn_l=1.2908e7, E_dyn_u=7.1583e7, K_p=1.9411e7, poisson=0.10384, density=1975.8, damping="wolf")


@pytest.mark.parametrize("dt, v_tol", [(1e-4, 3e-8), (2e-4, 4e-7)])
def test_landing_carried_to_the_next_step_reaches_back_to_its_crossing(dt, v_tol):
    """In flight the plate turns (a saw-tooth reversal, to loading) and 13 us later the weight lands again (a 3 mm drop),
    both in one step. The landing is taken at the start of the next step, and its correction also adds the
    contact force over the part of the previous step after the crossing: without it (``back`` = 0 for the
    re-contact) the velocities after the landing were 2.5e-5 (plate) and 3.1e-5 m/s (weight) off at both
    steps, the permanent set 5.3e-5."""
    device, soil = lf.Device(**CARRIED_LANDING_DEVICE), lf.SawToothNearField(**CARRIED_LANDING_SOIL)
    options = lf.Options(dt=dt, duration=0.05)
    t = np.arange(options.n_steps + 1) * dt
    ref = reference_solution(ref_params(device, soil), t, catch=False, duration=t[-1])
    (t_rev, k_rev), (t_land, k_land) = ref["events"][-2:]
    assert k_rev == "reversal_ul" and k_land == "recontact" and int(t_rev // dt) == int(t_land // dt)  # in one step
    series, ev = lf.run(device, soil, options, keep=("v0", "vp", "event"))
    codes = np.asarray(series["event"])[0]
    landed = int(np.nonzero(codes == 3)[0][0])
    assert codes[landed - 1] == 4 and landed - 1 == int(t_land // dt) + 1  # the reversal's step, then the landing
    for key, tol in (("vp", v_tol), ("v0", v_tol)):
        assert np.max(np.abs(np.asarray(series[key])[0, landed:] - ref[key][landed:])) < tol
    assert rel(ev["permanent_set_mm"][0] * 1e-3, ref["zpl_end"]) < 1e-6


LANDING_DEVICE = dict(drop_mass=6.374, guide_rod_mass=1.2835, plate_mass=15.772, plate_radius=0.12912, drop_height=0.0029833,
                      buffer_stiffness=7.7163e5, buffer_damping=916.35, buffer_precompression=8.6212e-4)
LANDING_SOIL = dict(E_dyn_l=7.9764e7, E_dyn_u=1.8718e8, K_p=5.6537e7, poisson=0.15675, density=2046.9, damping="printed")


@pytest.mark.parametrize("dt, set_tol", [(1e-4, 1e-5), (2e-4, 1e-4)])
def test_landing_on_a_plate_at_rest_reverses_its_branch_at_once(dt, set_tol):
    """The weight lands again 39.7 ms after the impact, on a plate that has nearly come to rest on the
    unloading branch (its velocity -4.5e-10 m/s). The landing pushes it down at once, so the reference
    reverses the branch at the landing. With near field the node's acceleration follows the plate's velocity,
    which the landing has not changed yet, so the probe of the node's velocity takes the second-order term.
    The reversal was taken at the start of the next step: the rest of the landing's step ran on the stiffer
    branch, and the plate velocity after the landing was 2.2e-5 m/s off (the permanent set 1.2e-4 and 1.8e-4;
    both with the re-contact force along the contact's path, test above)."""
    device, soil = lf.Device(**LANDING_DEVICE), lf.SawToothNearField(**LANDING_SOIL)
    options = lf.Options(dt=dt, duration=0.042)
    t = np.arange(options.n_steps + 1) * dt
    ref = reference_solution(ref_params(device, soil), t, catch=False, duration=t[-1])
    assert [k for tt, k in ref["events"] if tt > 0.0395] == ["recontact", "reversal_ul"]
    series, ev = lf.run(device, soil, options, keep=("vp", "event", "branch"))
    landed = int(np.nonzero(np.asarray(series["event"])[0] == 3)[0][0])
    assert float(series["branch"][0][landed]) == 0.0  # loading from the landing on
    assert np.max(np.abs(np.asarray(series["vp"])[0, landed:] - ref["vp"][landed:])) < 1e-6
    for e in (ev, lf.run_reduced(device, soil, options)):
        assert rel(e["permanent_set_mm"][0] * 1e-3, ref["zpl_end"]) < set_tol


AP_CASES = {  # devices and soils of a random sweep whose plate acceleration peaks between grid points
    "interior_a": (dict(drop_mass=12.69, plate_mass=20.41, plate_radius=0.1615, drop_height=0.5686, buffer_stiffness=2.482e5,
                        buffer_damping=252.3, buffer_precompression=0.001371),
                   dict(E_dyn_l=9.13e7, E_dyn_u=2.227e8, K_p=8.459e7, poisson=0.1946)),
    "interior_b": (dict(drop_mass=9.052, plate_mass=17.85, plate_radius=0.1796, drop_height=0.4614, buffer_stiffness=2.586e5,
                        buffer_damping=321.6, buffer_precompression=0.000397),
                   dict(E_dyn_l=2.272e8, E_dyn_u=5.099e8, K_p=1.301e8, poisson=0.3718)),
    "first_step": (dict(drop_mass=13.05, plate_mass=18.83, plate_radius=0.131, drop_height=0.6401, buffer_stiffness=3.374e5,
                        buffer_damping=592.0, buffer_precompression=0.0007156),
                   dict(E_dyn_l=3.758e7, E_dyn_u=6.688e7, K_p=2.935e8, poisson=0.2615)),
}


@pytest.mark.parametrize("name", list(AP_CASES))
def test_peak_plate_acceleration_is_refined_inside_the_step(name):
    """The peak plate acceleration is the maximum of the cubic Hermite interpolant of ap and its rate, the
    jerk (Fb' - Fs') / M, like the other peaks, against the reference solver sampled every microsecond. The
    grid maximum it replaces was 2.1e-3 and 4.2e-3 low on the two cases whose peak falls between grid points
    (now 1.4e-6 and 3.4e-7). Where the peak comes inside the first step after the impact (0.06 ms, a stiff
    near field), no cubic over the 0.1 ms step follows it: 4.4e-4 high there (the grid maximum 2.5e-3 low)."""
    d, s = AP_CASES[name]
    device, soil = lf.Device(**d), lf.SawToothNearField(**s)
    options = lf.Options(dt=1e-4, duration=0.04)
    t = np.arange(0.0, 0.04, 1e-6)
    ref = reference_solution(ref_params(device, soil), t, duration=0.04)
    a_ref = float(np.max(ref["ap"]))
    series, ev = lf.run(device, soil, options, keep=("ap",))
    reduced = lf.run_reduced(device, soil, options)
    grid = rel(float(np.max(np.asarray(series["ap"])[0])), a_ref)
    tol = 1e-3 if name == "first_step" else 1e-5
    for e in (ev, reduced):
        err = rel(float(e["plate_acceleration_max_m_s2"][0]), a_ref)
        assert err < tol and err < grid / 5, (err, grid)


def test_plate_velocity_peaks_at_an_uplift_at_the_stop():
    device = lf.Device(drop_mass=9.494, guide_rod_mass=2.573, plate_mass=14.68, plate_radius=0.1083, drop_height=0.1928,
                       buffer_stiffness=2.5697e6, buffer_damping=69.14, buffer_precompression=0.0020724)
    soil = lf.NearField(E_dyn=1.6368e7, K_p=4.5553e6, poisson=0.4071, density=2187.5)
    options = lf.Options(dt=1e-4, duration=0.04, catch=True)
    _, ev = lf.run(device, soil, options, keep=("event",))
    reduced = lf.run_reduced(device, soil, options)
    ref = _reference(device, soil, options)
    assert ref["events"][0][1] == "uplift_stop"
    for e in (ev, reduced):
        assert rel(e["plate_velocity_max_m_s"][0], ref["vp_max"]) < 1e-6  # was 2.1e-3 (the grid maximum)


def test_later_drops_do_not_depend_on_the_final_branch():
    device = lf.Device(drop_mass=15.747410701543677, guide_rod_mass=7.371423674374427, plate_mass=10.1195877220068,
                       plate_radius=0.1843186483399394, drop_height=0.43814725235683394,
                       buffer_stiffness=671377.4225787045, buffer_damping=54.328279612375,
                       buffer_precompression=0.0004914945729222734)
    soil = lf.SawToothNearField(E_dyn_l=68477092.85115974, E_dyn_u=103702637.6688776, K_p=205108316.3775668,
                                poisson=0.15778968820707617, density=1408.3106660410945)
    options = lf.Options(dt=1e-4, duration=0.1, drops=3, catch=True)
    _, ev = lf.run(device, soil, options)
    reduced = lf.run_reduced(device, soil, options)
    for k in ("s_max_mm", "buffer_force_max_N", "plate_acceleration_max_m_s2", "permanent_set_mm"):
        np.testing.assert_allclose(np.asarray(reduced[k]), np.asarray(ev[k]), rtol=1e-12, err_msg=k)  # was 9.7e-4


def test_uplift_at_the_stop_before_s_max_includes_the_soil_reaction():
    device = lf.Device(drop_mass=11.583351000768182, guide_rod_mass=0.0, plate_mass=9.360221379653508,
                       plate_radius=0.12562316476718624, drop_height=0.218003582797029,
                       buffer_stiffness=2776808.820625811, buffer_damping=1969.9979750418663,
                       buffer_precompression=0.004421352522221647)
    soil = lf.Cone(E_dyn=46728542.69081473, poisson=0.26244270063871095, density=2319.5157583751593, damping="printed")
    options = lf.Options(dt=1e-4, duration=0.01, catch=True)
    ev = lf.run_reduced(device, soil, options)
    ref = _reference(device, soil, options)
    assert ref["events"][0][1] == "uplift_stop" and ref["t_s_max"] > ref["events"][0][0]
    assert rel(ev["s_max_mm"][0] * 1e-3, ref["s_max"]) < 3e-5  # was 3.3e-4 (free masses over the tail)


def test_overdamped_plate_dt_is_bounded_by_its_decay_rate():
    """A plate on a heavily damped lumped soil (fastest mode real, rate about C/M = 1.5e5 1/s): at
    dt * rate = 15 it gave a peak plate acceleration 22 times too large and s/v 18 % off, with no error.
    dt is now limited to 1/rate, and at that limit the figures agree with the reference."""
    device, soil = lf.Device(), lf.Lumped(K=2e7, C=3e6)
    with pytest.raises(lf.ParameterError) as info:
        lf.check_inputs(device, soil, lf.Options(dt=1e-4, duration=0.04))
    assert info.value.field == "simulation.dt" and "decaying" in str(info.value) and "\n" not in str(info.value)
    omega, real, _ = mode_rates(system_of(device, soil)[1])
    assert 1.4e5 < real < 1.6e5 and omega < 300  # the check reads the real rate, not an oscillation
    options = lf.Options(dt=1.0 / real, duration=0.04)
    lf.check_inputs(device, soil, options)  # the limit itself is allowed
    ev = lf.run_reduced(device, soil, options)
    ref = _reference(device, soil, options)
    assert rel(ev["s_max_mm"][0] * 1e-3, ref["s_max"]) < 1e-6
    assert rel(ev["plate_velocity_max_m_s"][0], ref["vp_max"]) < 1e-6
    assert rel(ev["buffer_force_max_N"][0], ref["Fb_max"]) < 1e-6
    assert rel(ev["contact_duration_s"][0], ref["t_first_uplift"]) < 1e-6


def test_near_field_node_rate_does_not_limit_dt():
    """With near field the fastest real eigenvalue is the massless node's, (K_p + K)/C, which the exact
    propagators resolve: a soft cone behind a stiff near-field spring keeps dt = 2e-4 s (node rate 1.7e4 1/s),
    and its figures there agree with the reference."""
    device, soil = lf.Device(), lf.SawToothNearField(E_dyn_l=5e6, E_dyn_u=1e7, K_p=1e8, density=1400.0)
    omega, real, fastest = mode_rates(system_of(device, soil)[1])
    options = lf.Options(dt=2e-4, duration=0.06, catch=True)
    assert fastest * options.dt > 3 and real == 0.0
    lf.check_inputs(device, soil, options)
    ev = lf.run_reduced(device, soil, options)
    ref = _reference(device, soil, options)
    assert rel(ev["s_max_mm"][0] * 1e-3, ref["s_max"]) < 1e-6
    assert rel(ev["buffer_force_max_N"][0], ref["Fb_max"]) < 1e-6
    assert rel(ev["contact_duration_s"][0], ref["t_first_uplift"]) < 2e-5


def test_near_field_uplift_at_the_stop_and_the_plate_turning_in_one_step():
    """Saw-tooth + near field, a 4.3 mm precompression, dt = 2e-4 s: the weight leaves at the stop at 2.891 ms
    and the plate turns (s_max) 0.03 ms later, in the same step; the node reverses at 3.295 ms. Three fixes,
    each checked here against the reference (the errors before them in brackets):
    - the plate velocity at the end of the uplift's step: the buffer force over the tail acting through the
      springs and the stiff node (second order, the node exact in its rate) [3.8e-4 of vp_max];
    - s_max, whose step has the switch in it: a peak on either side of the switch [1.6e-4];
    - the permanent set and the plate velocity after the reversal: the node over the rest of the step with
      the plate's acceleration, and its pull on the plate [2.5e-4 and 2.0e-4]."""
    device = lf.Device(drop_mass=9.62929273156985, guide_rod_mass=2.1287317689795846, plate_mass=7.464125314078199,
                       plate_radius=0.1097211466540242, drop_height=0.36769167083664933, buffer_stiffness=2424915.572506104,
                       buffer_damping=0.0, buffer_precompression=0.004317307121481265)
    soil = lf.SawToothNearField(E_dyn_l=89573547.62016661, E_dyn_u=237929040.0791256, K_p=19178995.861254983,
                                poisson=0.3115073355788175, density=2358.8118381332765, damping="wolf")
    options = lf.Options(dt=2e-4, duration=0.04, catch=True)
    series, ev = lf.run(device, soil, options, keep=("vp",))
    reduced = lf.run_reduced(device, soil, options)
    T = options.n_steps * options.dt
    ref = reference_solution(ref_params(device, soil), np.array([3e-3]), catch=True, duration=T)
    events = [(t, k) for t, k in ref["events"] if t < 3.4e-3]
    assert [k for _, k in events] == ["uplift_stop", "reversal_lu"] and 2.8e-3 < events[0][0] < ref["t_s_max"] < 3e-3
    assert abs(float(series["vp"][0, 15]) - ref["vp"][0]) < 3e-5 * ref["vp_max"]
    for e in (ev, reduced):
        assert rel(e["s_max_mm"][0] * 1e-3, ref["s_max"]) < 1e-5
        assert rel(e["plate_velocity_max_m_s"][0], ref["vp_max"]) < 2e-5
        assert rel(e["permanent_set_mm"][0] * 1e-3, ref["zpl_end"]) < 3e-5
