"""The assembled LFWD-soil system and its equations of motion (section 5). Each equation is written once here.

State (SI units, z positive downward, displacements from the rest position under the dead weight):
z0, v0 - drop weight (mass m); zp, vp - plate (mass M = m_s + m_p + dM, eq 9); zn - massless cone node
(equal to zp without near field); zpl - plastic offset of the current saw-tooth branch (constant between
reversals). The discrete state is contact (weight on the buffer, 1) or flight (0), and the branch:
loading (0) or unloading (1).

Contact, eqs (14), (21), (25):   m dv0/dt = m g - Fb,    Fb = k (z0 - zp) + c (v0 - vp)
                                 M dvp/dt = Fb - Fplate
Flight, eqs (18), (19), (22), (26): dv0/dt = g,          M dvp/dt = - Fplate
Cone on the plate (no near field): Fplate = K_i (zp - zpl) + C_i vp,  zn = zp
Near field (eqs 25/26, A11.2; MODEL_NOTES item 6): Fplate = K_p (zp - zn) and the massless node obeys
                                 C_i dzn/dt = K_p (zp - zn) - K_i (zn - zpl)
Rigid ground (calibration stand): zp = vp = zn = 0, and the soil force is the buffer force.

The dead weight is absent: it precompresses the soil at the reference position (MODEL_NOTES, conventions).
MODEL_NOTES item 4: z0 - zp is the total buffer compression, equal to z0pre at first touch, so the force at
touch is k z0pre + c v1.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from ._pytree import array_module, pytree_dataclass, static_field
from .constants import GRAVITY
from .device import Device
from .soil import SoilCoefficients

N_STATE = 5
N_AUG = 7  # augmented state [z0, v0, zp, vp, zn, 1, zpl]
N_DRIVEN = 9  # load-driven augmented state [z0, v0, zp, vp, zn, 1, zpl, F, dF/dt]


@pytree_dataclass
class System:
    """Device + soil, reduced to the coefficients of the equations of motion (float64, SI units).

    m [kg] drop mass; M [kg] plate + guide rod + trapped soil mass (eq 9); k [N/m], c [N s/m] buffer;
    z0pre [m] precompression; v1 [m/s] impact velocity; K_l, K_u [N/m] and C_l, C_u [N s/m] cone stiffness
    and damping on the loading/unloading branches; K_p [N/m] near-field spring.
    """

    m: float
    M: float
    k: float
    c: float
    z0pre: float
    v1: float
    K_l: float
    K_u: float
    C_l: float
    C_u: float
    K_p: float
    nearfield: bool = static_field(default=False)
    rigid: bool = static_field(default=False)

    def K(self, branch):
        """Cone stiffness K_i of the branch (0 loading, 1 unloading)."""
        if isinstance(branch, (int, float)):  # a fixed mode: no select (and no JAX op on plain numbers)
            return self.K_u if branch > 0.5 else self.K_l
        return jnp.where(branch > 0.5, self.K_u, self.K_l)

    def C(self, branch):
        """Cone damping C_i of the branch (eq 2/3 with E_dyn,i; MODEL_NOTES item 7)."""
        if isinstance(branch, (int, float)):
            return self.C_u if branch > 0.5 else self.C_l
        return jnp.where(branch > 0.5, self.C_u, self.C_l)


def assemble(device: Device, soil: SoilCoefficients) -> System:
    """Combine a Device and SoilCoefficients into a System (differentiable in both)."""
    xp = array_module(*jax.tree.leaves((device, soil)))  # numpy on plain numbers: no JAX op to compile
    f = lambda x: xp.asarray(x, dtype=xp.float64)[()]  # noqa: E731
    return System(
        m=f(device.drop_mass),
        M=f(device.guide_rod_mass) + f(device.plate_mass) + f(soil.dM),  # eq (9)
        k=f(device.buffer_stiffness),
        c=f(device.buffer_damping),
        z0pre=f(device.buffer_precompression),
        v1=device.impact_velocity,
        K_l=f(soil.K_l),
        K_u=f(soil.K_u),
        C_l=f(soil.C_l),
        C_u=f(soil.C_u),
        K_p=f(soil.K_p),
        nearfield=soil.nearfield,
        rigid=soil.rigid,
    )


def buffer_force(s: System, z0, v0, zp, vp, contact):
    """Fb [N], compression positive: k (z0 - zp) + c (v0 - vp) in contact (eq 14), 0 in flight."""
    return contact * (s.k * (z0 - zp) + s.c * (v0 - vp))


def vector_field(s: System, z0, v0, zp, vp, zn, zpl, contact, branch, one=1.0, force=None):
    """Time derivatives and forces of one mode: a dict with dz0, dv0, dzp, dvp, dzn, Fb, Fs.

    ``contact`` and ``branch`` may be 0/1 or (smooth switching) weights in [0, 1]. ``one`` multiplies the
    constant forcing (gravity), so that the mode matrices can be read off as a Jacobian. Fs is the force
    the soil takes (transmitted to the ground), positive in compression.

    ``force`` [N] (load-driven mode, :mod:`lfwd_jax.driven`): a prescribed force on the plate replaces the
    buffer force (``contact`` is then ignored) and the drop weight is not simulated (dz0 = v0, dv0 = 0).
    """
    if force is None:
        Fb = buffer_force(s, z0, v0, zp, vp, contact)
        dv0 = GRAVITY * one - Fb / s.m  # eq (14) first row; eq (18) in flight
    else:
        Fb = force
        dv0 = 0.0 * Fb
    K_i, C_i = s.K(branch), s.C(branch)
    if s.rigid:
        zero = 0.0 * zp
        return dict(dz0=v0, dv0=dv0, dzp=zero, dvp=zero, dzn=zero, Fb=Fb, Fs=Fb)
    if s.nearfield:
        Fp = s.K_p * (zp - zn)  # near-field spring, eq (25) third row
        dzn = (Fp - K_i * (zn - zpl)) / C_i  # massless node, A11.2 with K_i, C_i, z_i^pl
        return dict(dz0=v0, dv0=dv0, dzp=vp, dvp=(Fb - Fp) / s.M, dzn=dzn, Fb=Fb, Fs=Fp)
    Fs = K_i * (zp - zpl) + C_i * vp  # eqs (14), (21), (22)
    return dict(dz0=v0, dv0=dv0, dzp=vp, dvp=(Fb - Fs) / s.M, dzn=vp, Fb=Fb, Fs=Fs)


def node_acceleration(s: System, vp, vn, dvp, branch):
    """d(vn)/dt [m/s^2], the rate of the saw-tooth switching function (vn = dzn/dt)."""
    if s.rigid:
        return 0.0 * vp
    if s.nearfield:
        return (s.K_p * (vp - vn) - s.K(branch) * vn) / s.C(branch)
    return dvp


def soil_force_rate(s: System, vp, vn, dvp, branch, dFb):
    """d(Fs)/dt [N/s], the rate of the soil force of :func:`vector_field` (for the refined peak soil force).

    Cone on the plate: K_i vp + C_i dvp/dt (the branch and z_i^pl are constant between reversals); near field:
    K_p (vp - vn); rigid ground: the buffer force's rate ``dFb``.
    """
    if s.rigid:
        return dFb
    if s.nearfield:
        return s.K_p * (vp - vn)
    return s.K(branch) * vp + s.C(branch) * dvp


def mode_field(s: System, contact, branch):
    """The right-hand side y -> dy/dt (a tuple) of the augmented mode (contact, branch),
    y = [z0, v0, zp, vp, zn, 1, zpl]: :func:`vector_field` with the constant and the offset riding along."""

    def field(y):
        d = vector_field(s, *y[:5], y[6], contact, branch, one=y[5])
        return (d["dz0"], d["dv0"], d["dzp"], d["dvp"], d["dzn"], 0.0 * y[5], 0.0 * y[6])

    return field


def driven_mode_field(s: System, branch):
    """The right-hand side of the load-driven mode, y = [z0, v0, zp, vp, zn, 1, zpl, F, dF/dt] (a tuple)."""

    def field(y):
        d = vector_field(s, *y[:5], y[6], 0.0, branch, one=y[5], force=y[7])
        zero = 0.0 * y[5]
        return (d["dz0"], d["dv0"], d["dzp"], d["dvp"], d["dzn"], zero, zero, y[8], zero)

    return field


def linear_matrix(field, n: int, xp=jnp):
    """The n x n matrix of a field that is linear in y (a tuple of n entries): column j is field(e_j).

    All columns at once: each entry of y is the vector of its values over the n unit vectors (a row of the
    identity), so one evaluation of the field gives each row of the matrix. The same numbers as its
    Jacobian (the terms a Jacobian-vector product adds are exact zeros and ones), at a fraction of the
    tracing: ``jax.jacfwd`` traced the field as a JVP under a vmap, 0.35 s of a Monte Carlo program's trace
    for the four modes. ``xp=numpy`` for a system with plain float leaves: no JAX operation at all (what the
    checks before compiling use, :func:`lfwd_jax.solver.numeric_mode_matrices`)."""
    eye = xp.eye(n)
    return xp.stack([xp.broadcast_to(row, (n,)) for row in field(tuple(eye))])


def mode_matrix(s: System, contact, branch):
    """The 7 x 7 matrix Abar of dy/dt = Abar y, y = [z0, v0, zp, vp, zn, 1, zpl], for one mode.

    Read off from :func:`vector_field` (exact: the field is linear in y), column by column.
    """
    return linear_matrix(mode_field(s, contact, branch), N_AUG)


def driven_mode_matrix(s: System, branch):
    """The 9 x 9 matrix of the load-driven mode, y = [z0, v0, zp, vp, zn, 1, zpl, F, dF/dt].

    The prescribed plate force F [N] rides along with its constant slope dF/dt (F piecewise linear), so the
    exact propagator of a step covers the forcing too. Read off from :func:`vector_field` with ``force=F``
    (:func:`linear_matrix`); the weight's rows are zero.
    """
    return linear_matrix(driven_mode_field(s, branch), N_DRIVEN)


def reversal_offset(s: System, branch, z_y, zpl):
    """Plastic offset of the new branch at a reversal at node position z_y [m], eqs (6)/(7).

    Loading -> unloading (branch 0 -> 1): z_u^pl = (1 - K_l/K_u) z_y + (K_l/K_u) z_l^pl, and the reverse with
    l and u exchanged. Both keep the spring force K_i (z_y - z_i^pl) continuous, eq (5) (MODEL_NOTES item 3).
    """
    ratio = s.K(branch) / s.K(1.0 - branch)
    return (1.0 - ratio) * z_y + ratio * zpl
