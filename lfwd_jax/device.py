"""The Light Falling Weight Device: drop weight, guide rod, load plate and Kelvin-Voigt buffer (section 3).

Notation of the paper (Figure 2): drop mass m, guide-rod mass m_s, plate mass m_p, plate radius r, drop
height h0, buffer spring k and dashpot c, precompression z_0pre. The buffer stiffness and damping of the
standard device are not printed in the paper; they are fitted by ``calibration/fit_buffer.py`` to a
published calibration record on rigid ground and stored in ``lfwd_jax/data/standard_device.json``.
"""
from __future__ import annotations

import json
from importlib import resources

import numpy as np

from ._pytree import array_module, check, pytree_dataclass
from .constants import GRAVITY

_DEFAULTS_FILE = "standard_device.json"


def _load_defaults() -> dict:
    text = resources.files("lfwd_jax").joinpath("data").joinpath(_DEFAULTS_FILE).read_text()
    return json.loads(text)


STANDARD_DEVICE_DATA = _load_defaults()
_D = STANDARD_DEVICE_DATA["device"]


@pytree_dataclass
class Device:
    """Parameters of the falling-weight device, SI units.

    Attributes:
        drop_mass: m [kg], the falling weight.
        guide_rod_mass: m_s [kg], rests on the plate (moves with it, eq 9).
        plate_mass: m_p [kg], the load plate.
        plate_radius: r [m].
        drop_height: h0 [m], free fall of the weight down to the buffer's top plate.
        buffer_stiffness: k [N/m] of the Kelvin-Voigt buffer.
        buffer_damping: c [N s/m] of the buffer.
        buffer_precompression: z_0pre [m] of the buffer spring (0 for none).
    """

    drop_mass: float = _D["drop_mass"]
    guide_rod_mass: float = _D["guide_rod_mass"]
    plate_mass: float = _D["plate_mass"]
    plate_radius: float = _D["plate_radius"]
    drop_height: float = _D["drop_height"]
    buffer_stiffness: float = _D["buffer_stiffness"]
    buffer_damping: float = _D["buffer_damping"]
    buffer_precompression: float = _D["buffer_precompression"]

    def __post_init__(self):
        check("device.drop_mass", self.drop_mass, gt=0, unit="kg")
        check("device.guide_rod_mass", self.guide_rod_mass, ge=0, unit="kg")
        check("device.plate_mass", self.plate_mass, gt=0, unit="kg")
        check("device.plate_radius", self.plate_radius, gt=0, le=2.0, unit="m")
        check("device.drop_height", self.drop_height, gt=0, le=10.0, unit="m")
        check("device.buffer_stiffness", self.buffer_stiffness, gt=0, unit="N/m")
        check("device.buffer_damping", self.buffer_damping, ge=0, unit="N s/m")
        check("device.buffer_precompression", self.buffer_precompression, ge=0, lt=0.1, unit="m")

    @property
    def impact_velocity(self):
        """v1 = sqrt(2 g h0) [m/s], the weight's velocity at first impact (eqs 11, 13)."""
        xp = array_module(self.drop_height)  # numpy on plain numbers: no JAX op to compile
        return xp.sqrt(2.0 * GRAVITY * xp.asarray(self.drop_height))[()]

    @property
    def plate_area(self):
        """pi r^2 [m^2]."""
        return np.pi * array_module(self.plate_radius).asarray(self.plate_radius) ** 2


#: The standard 10 kg / 300 mm device with the calibrated buffer.
STANDARD_DEVICE = Device()
