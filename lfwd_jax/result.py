"""The result of a simulation: time series and evaluation per drop, with summary, export and plots."""
from __future__ import annotations

import csv
import dataclasses
import math

import numpy as np

from ._io import CsvOutput, JsonOutput, json_number
from .constants import GRAVITY
from .errors import ParameterError
from .evaluate import EVALUATION_KEYS, evd

#: CSV columns after time_s: (column name, function of the series of one drop).
CSV_COLUMNS = (
    ("plate_displacement_m", lambda s: s["zp"]),
    ("plate_velocity_m_s", lambda s: s["vp"]),
    ("plate_acceleration_m_s2", lambda s: s["ap"]),
    ("weight_displacement_m", lambda s: s["z0"]),
    ("weight_velocity_m_s", lambda s: s["v0"]),
    ("node_displacement_m", lambda s: s["zn"]),
    ("buffer_force_N", lambda s: s["Fb"]),
    ("soil_force_N", lambda s: s["Fs"]),
    ("in_contact", lambda s: s["weight"]),  # the contact flag; with smooth switching its weight in [0, 1]
    ("loading_branch", lambda s: 1.0 - s["branch"]),  # 1 on the loading branch, 0 unloading
    ("plastic_offset_m", lambda s: s["zpl"]),
)

#: Keys of the JSON summary (first drop, and each entry of "drops").
SUMMARY_KEYS = ("s_max_mm", "Evd_MN_m2", "s_over_v_ms", "buffer_force_max_N", "contact_duration_s")


#: s_max [mm] of a first drop outside this range is reported as implausible (unit slip, wrong device).
S_MAX_PLAUSIBLE_MM = (0.02, 20.0)

#: More uplifts than this in a drop, with a precompression above the weight's own compression m g / k of the
#: buffer, are a weight bouncing on the stop: warned (a random sweep of 1-30 mm drops: 6-952 uplifts in
#: 0.1 s, whose count and the permanent set after them depend on dt).
BOUNCES_WARNED = 3


def _fields(obj) -> dict:
    """The numeric fields of a device or soil pytree, as JSON-safe floats (the inputs of a run)."""
    out = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if isinstance(v, (bool, str)) or v is None:
            continue
        try:
            out[f.name] = json_number(v)
        except (TypeError, ValueError):
            continue
    return out


def _check_drop(i, drops: int) -> None:
    if isinstance(i, bool) or not isinstance(i, (int, np.integer)) or not 0 <= i < drops:
        raise ParameterError("drop", f"must be an integer in [0, {drops - 1}] (the run has {drops} drop(s)), got {i!r}")


def _drops(numbers) -> str:
    """``1, 2, 3`` (or ``1-6`` for a whole run of consecutive drops)."""
    if len(numbers) > 2 and numbers == list(range(numbers[0], numbers[-1] + 1)):
        return f"{numbers[0]}-{numbers[-1]}"
    return ", ".join(map(str, numbers))


@dataclasses.dataclass(frozen=True)
class Result(JsonOutput, CsvOutput):
    """What :func:`lfwd_jax.simulate` returns.

    series: dict of (drops, n_steps + 1) numpy arrays (SI units; z positive downward; displacements from
    the plate's rest position at the start of each drop; time from each drop's first impact), keyed by the
    model's symbols (``lfwd_jax.SERIES``): zp, vp, ap plate displacement [m], velocity [m/s], acceleration
    [m/s^2]; jerk its rate [m/s^3]; z0, v0 weight; zn, vn cone node; Fb buffer force [N]; dFb its rate [N/s]; Fs soil
    force [N]; dFs its rate [N/s]; contact, weight (contact flag or weight); branch (0 loading, 1 unloading); zpl plastic
    offset [m]; event (code of the switch in the step); zp_event, vp_event, Fb_event, Fs_event, ap_event (the largest zp, vp, Fb, Fs, ap
    inside the step when a switch falls in it, on either side of the switch; the value at the grid point where
    none).
    :meth:`column` gives them by their CSV names (``res.column("plate_acceleration_m_s2")``).
    evaluation: dict of (drops,) arrays, keys in ``lfwd_jax.evaluate.EVALUATION_KEYS``.
    """

    device: object
    soil: object
    options: object
    series: dict
    evaluation: dict

    def column(self, name: str) -> np.ndarray:
        """A series by its CSV column name (e.g. ``"plate_acceleration_m_s2"``), (drops, n_steps + 1)."""
        columns = dict(CSV_COLUMNS)
        if name not in columns:
            raise KeyError(f"{name!r}: CSV columns are {', '.join(columns)}")
        return np.asarray(columns[name](self.series))

    @property
    def time(self) -> np.ndarray:
        """Sample times [s] of one drop, from its first impact."""
        return np.arange(self.options.n_steps + 1) * self.options.dt

    @property
    def drops(self) -> int:
        return self.options.drops

    def drop(self, i: int) -> dict:
        """The evaluation of drop ``i`` (from 0) as a dict of floats."""
        _check_drop(i, self.drops)
        return {k: float(self.evaluation[k][i]) for k in EVALUATION_KEYS}

    def test_evaluation(self, preload: int = 3, measuring: int = 3):
        """Device-style result of the standard sequence: Evd from the mean s_max of the measuring drops.

        Returns None when the run has fewer than ``preload + measuring`` drops. On a soil that does not settle
        (rigid: s_mean = 0) Evd is inf and s/v nan, as for each drop (None in the JSON summary).
        """
        if self.drops < preload + measuring:
            return None
        s = self.evaluation["s_max_mm"][preload : preload + measuring]
        s_mean = float(np.mean(s))
        sv = float(np.mean(self.evaluation["s_over_v_ms"][preload : preload + measuring]))
        return {
            "preload_drops": preload,
            "measuring_drops": measuring,
            "s_mean_mm": s_mean,
            "Evd_MN_m2": float(evd(np.float64(s_mean * 1e-3), float(self.device.plate_radius))) / 1e6
            if s_mean != 0 else math.inf,
            "s_over_v_ms": sv,
        }

    def summary_dict(self) -> dict:
        """The JSON summary: the first drop's figures at top level and a "drops" list."""
        drops = [{k: json_number(self.evaluation[k][i]) for k in EVALUATION_KEYS} for i in range(self.drops)]
        out = {k: drops[0][k] for k in SUMMARY_KEYS}
        out["drops"] = drops
        test = self.test_evaluation()
        if test is not None:
            out["test"] = {k: json_number(v) if isinstance(v, float) else v for k, v in test.items()}
        out["soil_model"] = self.soil.name
        out["soil"] = _fields(self.soil)
        out["device"] = _fields(self.device)
        out["warnings"] = self.warnings
        out["dt_s"] = self.options.dt
        out["duration_s"] = self.options.duration
        out["switching"] = self.options.switching
        return out

    def summary(self) -> str:
        """A readable table of the evaluation per drop."""
        head = f"{'drop':>4} {'s_max [mm]':>11} {'Evd [MN/m2]':>12} {'s/v [ms]':>9} {'Fb_max [kN]':>12} {'contact [ms]':>13} {'set [mm]':>9}"
        lines = [f"lfwd_jax result: soil {self.soil.name}, {self.drops} drop(s), dt = {self.options.dt:g} s", head]
        for i in range(self.drops):
            e = self.drop(i)
            lines.append(
                f"{i + 1:>4} {e['s_max_mm']:>11.4f} {e['Evd_MN_m2']:>12.2f} {e['s_over_v_ms']:>9.3f} "
                f"{e['buffer_force_max_N'] / 1e3:>12.3f} {e['contact_duration_s'] * 1e3:>13.3f} {e['permanent_set_mm']:>9.4f}"
            )
        test = self.test_evaluation()
        if test is not None:
            lines.append(
                f"test ({test['preload_drops']} + {test['measuring_drops']} drops): s = {test['s_mean_mm']:.4f} mm, "
                f"Evd = {test['Evd_MN_m2']:.2f} MN/m2, s/v = {test['s_over_v_ms']:.3f} ms"
            )
        s = np.asarray(self.evaluation["s_max_mm"], float)
        if self.drops > 1 and s[0] > 0 and np.all(np.abs(s / s[0] - 1) < 1e-6):  # alike as printed
            lines.append("(every drop alike: each starts at rest on the plastic offset the last one left, and the "
                         "model has no hardening; see docs/model.md, Drop sequences)")
        lines += [f"warning: {w}" for w in self.warnings]
        return "\n".join(lines)

    @property
    def warnings(self) -> list:
        """Plausibility warnings: values that suggest a unit slip or an unusual soil, and a record too short
        for its figures (the run itself is valid)."""
        out = []
        s = float(self.evaluation["s_max_mm"][0])
        slip = self.soil.name != "rigid" and math.isfinite(s) and not S_MAX_PLAUSIBLE_MM[0] <= s <= S_MAX_PLAUSIBLE_MM[1]
        zp = self.series.get("zp")  # a run may keep other series only
        cut = []
        if zp is not None and self.soil.name != "rigid":
            zp = np.asarray(zp, float).reshape(self.drops, -1)
            cut = [i + 1 for i in range(self.drops) if zp[i, -1] > 0 and zp[i, -1] >= (1 - 1e-9) * zp[i].max()]
            if cut and not slip:  # a unit slip explains a long settlement: its line says so
                out.append(f"the settlement still grows at the end of the record in drop(s) {_drops(cut)} "
                           f"(duration {self.options.duration:g} s): s_max, Evd and s/v are those of the last "
                           "sample, not of the peak; increase simulation.duration")
        n_up = np.asarray(self.evaluation["n_uplifts"], float)
        no_up = [i + 1 for i in range(self.drops) if n_up[i] < 0.5]
        if no_up and not slip:
            out.append(f"the weight did not lift off within the record in drop(s) {_drops(no_up)} (duration "
                       f"{self.options.duration:g} s): contact time and permanent set are not those of a whole "
                       "impact; increase simulation.duration")
        dev = self.device
        rest = float(dev.drop_mass) * GRAVITY / float(dev.buffer_stiffness)  # the buffer's compression under the weight
        bounced = [i + 1 for i in range(self.drops) if n_up[i] > BOUNCES_WARNED + 0.5]
        if bounced and not self.options.catch and float(dev.buffer_precompression) > rest:
            out.append(f"the weight bounced on the buffer's stop in drop(s) {_drops(bounced)} ({int(n_up.max())} uplifts): "
                       f"its precompression {float(dev.buffer_precompression):.4g} m exceeds the compression under "
                       f"its weight m g / k = {rest:.4g} m, so it cannot come to rest on the buffer and the model "
                       "bounces without end; the count of uplifts and the permanent set after the landings depend "
                       "on dt (docs/accuracy.md); the first impact's figures do not")
        if slip:
            sinking = (f" (the plate still sinks at the end of the record in drop(s) {_drops(cut)}: s_max is that "
                       "of the last sample)") if cut else ""
            out.append(f"s_max = {s:.4g} mm is far outside the range of a load plate test "
                       f"({S_MAX_PLAUSIBLE_MM[0]:g}-{S_MAX_PLAUSIBLE_MM[1]:g} mm): moduli are in Pa (8e7, not 80) and "
                       f"stiffnesses in N/m{sinking}")
        El, Eu = getattr(self.soil, "E_dyn_l", None), getattr(self.soil, "E_dyn_u", None)
        if El is not None and Eu is not None and float(Eu) < float(El):
            out.append(f"E_dyn_u = {float(Eu):.4g} Pa < E_dyn_l = {float(El):.4g} Pa: the unloading branch is softer "
                       "than the loading one, so the plate heaves back (negative permanent set); the paper's soils "
                       "have E_dyn_u >= E_dyn_l")
        return out

    def __repr__(self) -> str:  # notebooks show the summary
        return self.summary()

    def table(self) -> tuple[list[str], np.ndarray]:
        """(column names, rows) of the CSV export; a ``drop`` column leads when drops > 1.

        ``plate_displacement_m`` is measured from the plate's rest position at the start of each drop (what
        the device records); ``plate_displacement_total_m`` from its rest position before the first drop,
        i.e. with the permanent set of the earlier drops added.
        """
        names = ["time_s"] + [c[0] for c in CSV_COLUMNS] + ["plate_displacement_total_m"]
        t = self.time
        blocks = []
        rest = np.concatenate([[0.0], np.cumsum(self.evaluation["permanent_set_mm"])[:-1] * 1e-3])
        for i in range(self.drops):
            one = {k: v[i] for k, v in self.series.items()}
            cols = [t] + [f(one) for _, f in CSV_COLUMNS] + [one["zp"] + rest[i]]
            block = np.column_stack(cols)
            if self.drops > 1:
                block = np.column_stack([np.full(len(t), i + 1), block])
            blocks.append(block)
        if self.drops > 1:
            names = ["drop"] + names
        return names, np.vstack(blocks)

    def write_csv_to(self, path) -> None:
        """Write the time series to ``path`` as it is (see :meth:`to_csv` for the atomic write)."""
        names, rows = self.table()
        int_cols = {"drop", "loading_branch"} | ({"in_contact"} if self.options.switching == "masked" else set())
        with open(path, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(names)
            fmt = [(lambda v: str(int(round(v)))) if n in int_cols else (lambda v: repr(float(v))) for n in names]
            for row in rows:
                w.writerow([f(v) for f, v in zip(fmt, row)])

    def plot(self, path=None, drop: int = 0):
        """Waveforms and the soil's force-displacement loop; saved to ``path`` if given. Returns the figure."""
        from .plotting import plot_result

        _check_drop(drop, self.drops)
        return plot_result(self, path=path, drop=drop)
