"""The filament: parameters, discrete elastic + magnetic energy, anisotropic mobility.

Discretisation: the centre line y(l), l in [-L/2, L/2], by N + 1 nodes joined by N segments of
equal length ds = L/N (kept fixed by the inextensibility constraint). Bending energy
``A/2 * sum_i |x_{i+1} - 2 x_i + x_{i-1}|^2 / ds^3`` over the interior nodes; its gradient gives the
finite-difference bending force with the free-end conditions F = 0, y'' = 0 built in. The magnetic
energy ``-mu0 M H . (y(L/2) - y(-L/2))`` of a filament magnetised along its tangent acts only
through the end nodes: forces ``+mu0 M H`` at l = +L/2 and ``-mu0 M H`` at l = -L/2.

The private functions work in the model's units (lengths / L, forces / (A / L^2), drag / zeta_perp);
the public API is SI throughout.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._checks import check, check_plausible_length, is_traced

_PARAMETERS = ("length", "radius", "bending_modulus", "magnetization")


class Filament(eqx.Module):
    """A flexible ferromagnetic filament.

    **Arguments:**
    - `length`: L (m).
    - `radius`: a (m), the hydrodynamic radius.
    - `bending_modulus`: A (J m).
    - `magnetization`: M, magnetic moment per unit length (A m).
    - `n_segments`: N, number of segments of the discretised centre line (static).
    """

    length: Float[Array, ""]
    radius: Float[Array, ""]
    bending_modulus: Float[Array, ""]
    magnetization: Float[Array, ""]
    n_segments: int = eqx.field(static=True, default=80)

    def __init__(self, length, radius, bending_modulus, magnetization, n_segments: int = 80):
        if isinstance(n_segments, bool) or int(n_segments) != n_segments or n_segments < 2:
            raise ValueError(f"n_segments must be an integer >= 2 (segments of the discretised "
                             f"centre line; 80 is the default), got {n_segments!r}")
        self.n_segments = int(n_segments)
        values = [jnp.asarray(v, dtype=float) for v in (length, radius, bending_modulus,
                                                         magnetization)]
        if not is_traced(values):
            units = ("m", "m", "J m", "A m")
            for name, v, unit in zip(_PARAMETERS, values, units):
                if not bool(jnp.all(jnp.isfinite(v))) or bool(jnp.any(v <= 0)):
                    raise ValueError(f"Filament {name} must be positive and finite ({unit}), "
                                     f"got {v}")
            check_plausible_length("length", values[0], "Filament: ")
            check_plausible_length("radius", values[1], "Filament: ")
            if bool(jnp.any(values[1] * 2 >= values[0])):
                raise ValueError(f"Filament radius ({values[1]} m) must be much smaller than its "
                                 f"length ({values[0]} m): radius is the hydrodynamic (bead) "
                                 "radius a, length the full length L, both in metres")
        self.length, self.radius, self.bending_modulus, self.magnetization = values

    def replace(self, **changes) -> Filament:
        """A copy with some parameters changed (e.g. ``fil.replace(bending_modulus=...)``)."""
        args = dict(length=self.length, radius=self.radius, bending_modulus=self.bending_modulus,
                    magnetization=self.magnetization, n_segments=self.n_segments)
        args.update(changes)
        return Filament(**args)


def node_weights(n_segments: int, ds) -> Float[Array, " nodes"]:
    """Arc length attributed to each node: ds inside, ds/2 at the two ends."""
    w = jnp.full(n_segments + 1, ds)
    return w.at[0].set(ds / 2).at[-1].set(ds / 2)


def segment_tangents(x: Float[Array, "nodes dim"]) -> Float[Array, "segments dim"]:
    """Unit tangents of the segments."""
    d = x[1:] - x[:-1]
    return d / jnp.linalg.norm(d, axis=-1, keepdims=True)


def node_tangents(x: Float[Array, "nodes dim"]) -> Float[Array, "nodes dim"]:
    """Unit tangents at the nodes: the segment tangent at the ends, the bisector inside."""
    t = segment_tangents(x)
    inner = t[1:] + t[:-1]
    inner = inner / jnp.linalg.norm(inner, axis=-1, keepdims=True)
    return jnp.concatenate([t[:1], inner, t[-1:]], axis=0)


def bending_energy(x: Float[Array, "nodes dim"], ds) -> Float[Array, ""]:
    """Discrete bending energy in units of A / L when x is in units of L."""
    second = x[2:] - 2 * x[1:-1] + x[:-2]
    return 0.5 * jnp.sum(second**2) / ds**3


def magnetic_energy(x: Float[Array, "nodes dim"], cm, field_direction) -> Float[Array, ""]:
    """Energy -mu0 M H . (y(L/2) - y(-L/2)) in units of A/L; ``cm = mu0 M H L^2 / A``."""
    return -cm * jnp.dot(field_direction, x[-1] - x[0])


def nodal_forces(x, ds, cm, field_direction):
    """Elastic + magnetic force on every node (units A / L^2)."""
    energy = lambda y: bending_energy(y, ds) + magnetic_energy(y, cm, field_direction)
    return -jax.grad(energy)(x)


def resistance(tangents, v, ratio):
    """Drag force density of a node moving at v: ratio * v_par + v_perp (units zeta_perp)."""
    par = jnp.sum(tangents * v, axis=-1, keepdims=True) * tangents
    return ratio * par + (v - par)


def mobility(tangents, f, ratio):
    """Velocity under force density f: f_par / ratio + f_perp (inverse of :func:`resistance`)."""
    par = jnp.sum(tangents * f, axis=-1, keepdims=True) * tangents
    return par / ratio + (f - par)


def inextensible_projection(nodes, forces, weights, zeta_par, zeta_perp, extension_rate=None):
    """Velocities of an inextensible filament under nodal forces, and its tension.

    The unconstrained resistive-force-theory velocities are projected onto the inextensible motions
    in the mobility metric (Nedelec & Foethke 2007): ``v = M (F + C^T T) / w`` with the segment
    tensions T chosen so that no segment changes length, ``t_k . (v_{k+1} - v_k) = 0``. The
    constraint couples neighbouring segments only, so T solves a symmetric tridiagonal system (O(N)).
    An optional ``extension_rate`` e_k prescribes ``t_k . (v_{k+1} - v_k) = e_k`` instead (the time
    integrator uses it to pull segments that drifted off length back, Baumgarte-style).

    **Arguments:**
    - `nodes`: (N+1, d) node positions.
    - `forces`: (N+1, d) forces on the nodes (not per length).
    - `weights`: (N+1,) arc length per node.
    - `zeta_par`, `zeta_perp`: drag coefficients per unit length.
    - `extension_rate`: optional (N,) prescribed rates of change of the segment lengths; default 0.

    Any consistent units: SI in gives m/s and N out.

    **Returns:** ``(velocities (N+1, d), tension (N,))``; tension > 0 means the segment is pulled.
    """
    ratio = zeta_par / zeta_perp
    tau = node_tangents(nodes)
    t = segment_tangents(nodes)
    w = weights[:, None]

    def move(f):  # velocity of every node under nodal forces f
        return mobility(tau, f / w, ratio) / zeta_perp

    v0 = move(forces)
    # Velocity response of node i to a unit force along direction e is M_i e / w_i; the constraint
    # force of segment k is -T_k t_k on node k+1 and +T_k t_k on node k.
    m_next = move(jnp.concatenate([jnp.zeros_like(t[:1]), t], axis=0))[1:]  # M_{k+1} t_k / w
    m_here = move(jnp.concatenate([t, jnp.zeros_like(t[:1])], axis=0))[:-1]  # M_k t_k / w
    diag = -jnp.sum(t * (m_next + m_here), axis=-1)
    # Off-diagonals: coefficient of T_{k+1} in row k is t_k . M_{k+1} t_{k+1} / w_{k+1}.
    m_next_of_next = mobility(tau[1:-1], t[1:] / w[1:-1], ratio) / zeta_perp
    off = jnp.sum(t[:-1] * m_next_of_next, axis=-1)
    upper = jnp.concatenate([off, jnp.zeros(1)])
    lower = jnp.concatenate([jnp.zeros(1), off])
    rhs = -jnp.sum(t * (v0[1:] - v0[:-1]), axis=-1)
    if extension_rate is not None:
        rhs = rhs + extension_rate
    tension = jax.lax.linalg.tridiagonal_solve(lower, diag, upper, rhs[:, None])[:, 0]
    constraint = jnp.zeros_like(forces)
    constraint = constraint.at[1:].add(-tension[:, None] * t).at[:-1].add(tension[:, None] * t)
    return move(forces + constraint), tension


def check_drag_pair(drag):
    """Validate an explicit ``drag=(zeta_par, zeta_perp)`` override."""
    zpar, zperp = (jnp.asarray(d, dtype=float) for d in drag)
    zpar = check(zpar, (zpar <= 0) | (zperp <= 0), "drag=(zeta_par, zeta_perp) must be positive")
    return zpar, zperp
