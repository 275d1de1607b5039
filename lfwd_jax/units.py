"""Units in column names: the project's CSV and JSON columns end in their unit (``plate_acceleration_m_s2``,
``s_max_mm``, ``Evd_MN_m2``). One table reads them, for labels and for the unit of a fitted channel."""
from __future__ import annotations

#: Column-name suffix -> the unit as printed, tried in this order (longer suffixes first).
SUFFIX_UNITS = (("MN_m2", "MN/m²"), ("m_s2", "m/s²"), ("m_s", "m/s"), ("mm", "mm"), ("ms", "ms"), ("N", "N"),
                ("m", "m"), ("s", "s"))


def split_unit(column: str) -> tuple[str, str, str]:
    """(quantity, suffix, unit) of a column name: ``plate_acceleration_m_s2`` -> ("plate acceleration",
    "m_s2", "m/s²"); a name without a unit suffix gives ("its words", "", "")."""
    for suffix, unit in SUFFIX_UNITS:
        if column.endswith("_" + suffix):
            return column[: -len(suffix) - 1].replace("_", " "), suffix, unit
    return column.replace("_", " "), "", ""


def axis_label(column: str) -> str:
    """A readable axis label with the unit: ``buffer_force_max_N`` -> "buffer force max [N]"."""
    quantity, _, unit = split_unit(column.replace("s_over_v", "s/v"))
    return f"{quantity} [{unit}]" if unit else quantity
