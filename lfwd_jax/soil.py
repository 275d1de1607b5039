"""Soil models (section 4): Wolf's cone, the saw-tooth loading/unloading model and the near-field spring.

Each model is a small pytree of its physical parameters. ``coefficients(plate_radius)`` turns it into the
:class:`SoilCoefficients` the equations of motion use: cone stiffness K_i and damping C_i for the loading
(i = l) and unloading (i = u) branches, the trapped mass dM and the near-field spring K_p.

E_dyn is the constrained (P-wave) modulus, E_dyn = rho c_p^2, not the test result Evd. The cone formulas
follow J. P. Wolf (the paper's refs [5, 6]); where the printed equations differ, see MODEL_NOTES.md items
1 and 2 and ``docs/departures.md``.
"""
from __future__ import annotations

import numpy as np

from ._pytree import array_module, check, pytree_dataclass, static_field
from .errors import ParameterError

#: Damping formulas accepted for the branch nu <= 1/3.
DAMPING_FORMULAS = ("wolf", "printed")


def cone_stiffness(E_dyn, nu, r):
    """Static stiffness K [N/m] of the vertical cone, eq (1): K = 2 r E_dyn (1 - 2 nu) / (1 - nu)^2.

    With G = E_dyn (1 - 2 nu) / (2 (1 - nu)) this is K = 4 G r / (1 - nu), the rigid disk on a half-space.
    E_dyn [Pa], nu [-], r [m].
    """
    return 2.0 * r * E_dyn * (1.0 - 2.0 * nu) / (1.0 - nu) ** 2


def cone_damping(E_dyn, nu, rho, r, formula: str = "wolf"):
    """Radiation damping C [N s/m] of the cone, eqs (2) and (3).

    The branch is chosen by nu (MODEL_NOTES item 1; the ranges printed after eq (1) are swapped):
      nu <= 1/3: C = rho c_p pi r^2 = sqrt(rho E_dyn) pi r^2 (Wolf). The printed eq (2) has
                 sqrt(2 rho E_dyn) pi r^2, larger by sqrt(2) and discontinuous at nu = 1/3 (item 2);
                 ``formula="printed"`` selects it.
      1/3 < nu < 1/2: eq (3), C = sqrt(2 rho E_dyn (1 - 2 nu)/(1 - nu)) pi r^2 = 2 rho c_s pi r^2.
    E_dyn [Pa], rho [kg/m^3], r [m].
    """
    if formula not in DAMPING_FORMULAS:
        raise ParameterError("soil.damping", f"must be one of {', '.join(DAMPING_FORMULAS)}, got {formula!r}")
    xp = array_module(E_dyn, nu, rho, r)  # numpy on plain numbers: no JAX op to compile
    area = np.pi * r**2
    factor_low = 2.0 if formula == "printed" else 1.0
    c_low = xp.sqrt(factor_low * rho * E_dyn) * area  # eq (2), Wolf's value unless "printed"
    c_high = xp.sqrt(2.0 * rho * E_dyn * (1.0 - 2.0 * nu) / (1.0 - nu)) * area  # eq (3)
    return xp.where(nu <= 1.0 / 3.0, c_low, c_high)[()]


def trapped_mass(nu, rho, r):
    """Trapped soil mass dM [kg], eq (4): 2.4 pi (nu - 1/3) rho r^3 for 1/3 < nu < 1/2, else 0 (eq 4b)."""
    xp = array_module(nu, rho, r)
    return xp.where(nu > 1.0 / 3.0, 2.4 * np.pi * (nu - 1.0 / 3.0) * rho * r**3, 0.0)[()]


@pytree_dataclass
class SoilCoefficients:
    """What the equations of motion need from a soil model (SI units).

    K: (K_l, K_u) [N/m]; C: (C_l, C_u) [N s/m]; dM: trapped mass [kg] moving with the plate; K_p: near-field
    spring [N/m] (0 and ignored unless ``nearfield``); ``rigid``: the plate does not move (calibration stand).
    """

    K_l: float
    K_u: float
    C_l: float
    C_u: float
    dM: float
    K_p: float
    nearfield: bool = static_field(default=False)
    rigid: bool = static_field(default=False)


def _check_cone_params(nu, rho, damping):
    check("soil.poisson", nu, ge=0.0, lt=0.5)
    check("soil.density", rho, gt=0, le=1e5, unit="kg/m^3")
    if damping not in DAMPING_FORMULAS:
        raise ParameterError("soil.damping", f"must be one of {', '.join(DAMPING_FORMULAS)}, got {damping!r}")


def _cone_soil(E_l, E_u, nu, rho, r, damping, K_p=None) -> SoilCoefficients:
    """SoilCoefficients of a cone (eqs 1-4) with branch moduli E_l, E_u, optionally behind a near field."""
    K_l, C_l = cone_stiffness(E_l, nu, r), cone_damping(E_l, nu, rho, r, damping)
    K_u, C_u = cone_stiffness(E_u, nu, r), cone_damping(E_u, nu, rho, r, damping)
    dM = trapped_mass(nu, rho, r)
    if K_p is None:
        return SoilCoefficients(K_l, K_u, C_l, C_u, dM, 0.0)
    return SoilCoefficients(K_l, K_u, C_l, C_u, dM, K_p, nearfield=True)


def _check_soil(soil, moduli):
    """Validate the moduli (> 0 Pa), K_p (> 0 N/m) when present, and the cone's nu, rho and damping."""
    for name in moduli:
        check(f"soil.{name}", getattr(soil, name), gt=0, unit="Pa")
    if hasattr(soil, "K_p"):
        check("soil.K_p", soil.K_p, gt=0, unit="N/m")
    _check_cone_params(soil.poisson, soil.density, soil.damping)


@pytree_dataclass
class Cone:
    """Wolf's cone on a homogeneous elastic half-space (section 4.1, eqs 1-4).

    E_dyn [Pa] constrained modulus, poisson nu [-] in [0, 0.5), density rho [kg/m^3].
    ``damping="printed"`` uses the printed eq (2) instead of Wolf's value for nu <= 1/3.
    """

    E_dyn: float
    poisson: float = 0.3
    density: float = 2000.0
    damping: str = static_field(default="wolf")
    name = "cone"

    def __post_init__(self):
        _check_soil(self, ("E_dyn",))

    def coefficients(self, r) -> SoilCoefficients:
        return _cone_soil(self.E_dyn, self.E_dyn, self.poisson, self.density, r, self.damping)


@pytree_dataclass
class SawTooth:
    """Cone with direction-dependent moduli E_dyn_l (loading) and E_dyn_u (unloading), section 4.2.

    K_i and C_i follow E_dyn,i through eqs (1)-(3) (MODEL_NOTES item 7); plastic offsets keep the spring
    force continuous at every reversal, eqs (5)-(7).
    """

    E_dyn_l: float
    E_dyn_u: float
    poisson: float = 0.3
    density: float = 2000.0
    damping: str = static_field(default="wolf")
    name = "sawtooth"

    def __post_init__(self):
        _check_soil(self, ("E_dyn_l", "E_dyn_u"))

    def coefficients(self, r) -> SoilCoefficients:
        return _cone_soil(self.E_dyn_l, self.E_dyn_u, self.poisson, self.density, r, self.damping)


@pytree_dataclass
class NearField:
    """Cone in series with the near-field spring K_p [N/m] through a massless cone node (section 4.3)."""

    E_dyn: float
    K_p: float
    poisson: float = 0.3
    density: float = 2000.0
    damping: str = static_field(default="wolf")
    name = "nearfield"

    def __post_init__(self):
        _check_soil(self, ("E_dyn",))

    def coefficients(self, r) -> SoilCoefficients:
        return _cone_soil(self.E_dyn, self.E_dyn, self.poisson, self.density, r, self.damping, self.K_p)


@pytree_dataclass
class SawToothNearField:
    """The saw-tooth cone (E_dyn_l, E_dyn_u) in series with the near-field spring K_p (sections 4.2 + 4.3)."""

    E_dyn_l: float
    E_dyn_u: float
    K_p: float
    poisson: float = 0.3
    density: float = 2000.0
    damping: str = static_field(default="wolf")
    name = "sawtooth+nearfield"

    def __post_init__(self):
        _check_soil(self, ("E_dyn_l", "E_dyn_u"))

    def coefficients(self, r) -> SoilCoefficients:
        return _cone_soil(self.E_dyn_l, self.E_dyn_u, self.poisson, self.density, r, self.damping, self.K_p)


@pytree_dataclass
class Lumped:
    """A soil given directly by its lumped spring K [N/m], dashpot C [N s/m] and added mass dM [kg]."""

    K: float
    C: float
    dM: float = 0.0
    name = "lumped"

    def __post_init__(self):
        check("soil.K", self.K, gt=0, unit="N/m")
        check("soil.C", self.C, ge=0, unit="N s/m")
        check("soil.dM", self.dM, ge=0, unit="kg")

    def coefficients(self, r) -> SoilCoefficients:
        return SoilCoefficients(self.K, self.K, self.C, self.C, self.dM, 0.0)


@pytree_dataclass
class Rigid:
    """Rigid ground: the calibration stand. The plate does not move; soil force = buffer force."""

    name = "rigid"

    def coefficients(self, r) -> SoilCoefficients:
        return SoilCoefficients(1.0, 1.0, 0.0, 0.0, 0.0, 0.0, rigid=True)  # K, C unused when rigid


#: Soil models by their scenario name.
SOIL_MODELS = {
    cls.name: cls for cls in (Cone, SawTooth, NearField, SawToothNearField, Lumped, Rigid)
}
