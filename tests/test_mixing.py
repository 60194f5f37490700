"""Pumping and mixing measures and the mixer optimiser.

Checked against an independent quadrature of the flow, the rod's symmetry (zero axial flux),
incompressibility (no net outflow from a closed cylinder), piv.line_integrals of the sampled
field, finite differences of the autodiff gradients, a sweep around the optimum, and the paper's
tracer finding (slow)."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import simpson

import jaxfil
import piv

L, A_RAD, H, ETA = 72.4e-6, 2.13e-6, 11.6e-6, 1e-3
FIELD, BEND, MAG = 3.44e-3, 2.7e-21, 3.3e-8
SMALL = dict(n_radial=24, n_angular=64)  # enough at L/4 from the filament (README, Mixing)


@pytest.fixture(scope="module")
def rod(bent):
    """A perfectly straight rod along x through the axis, f = zeta_perp omega x e_y."""
    n = bent.nodes.shape[0]
    x = jnp.linspace(-0.5 * L, 0.5 * L, n)
    nodes = jnp.stack([x, jnp.zeros(n), jnp.full(n, H)], -1)
    v = bent.omega * jnp.stack([jnp.zeros(n), x, jnp.zeros(n)], -1)
    return eqx.tree_at(lambda s: (s.nodes, s.velocity, s.force_density), bent,
                       (nodes, v, bent.zeta_perp * v))


def rotated(state, angle):
    c, s = np.cos(angle), np.sin(angle)
    rot = jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return eqx.tree_at(lambda st: (st.nodes, st.velocity, st.force_density), state,
                       (state.nodes @ rot.T, state.velocity @ rot.T, state.force_density @ rot.T))


# --- axial flux --------------------------------------------------------------------------------


def test_axial_flux_matches_an_independent_quadrature(bent):
    """Composite Simpson in r (801 points) x composite Gauss-Legendre in the angle (16 panels of
    8 nodes) against the default Gauss-Legendre x trapezoid rule, disk L/8 above the filament."""
    z, radius = H + L / 8, L / 2
    q = jaxfil.axial_flux(bent, z, radius)
    r = np.linspace(0.0, radius, 801)
    x, w = np.polynomial.legendre.leggauss(8)
    edges = np.linspace(0.0, 2 * np.pi, 17)
    half = 0.5 * np.diff(edges)
    phi = (edges[:-1, None] + half[:, None] * (x[None] + 1)).ravel()
    w_phi = (half[:, None] * w[None]).ravel()
    pts = np.stack([r[:, None] * np.cos(phi), r[:, None] * np.sin(phi),
                    np.full((r.size, phi.size), z)], -1).reshape(-1, 3)
    uz = np.asarray(jax.jit(jaxfil.velocity_field)(bent, pts))[:, 2].reshape(r.size, phi.size)
    reference = simpson((uz @ w_phi) * r, x=r)
    assert abs(float(q) / reference - 1.0) < 1e-6


def test_flux_is_instantaneous_and_time_averaged_alike(bent):
    """The field turns rigidly with the filament and the disk is invariant under the turn: the
    flux is the same at every instant, so it is also the time average."""
    q = [float(jaxfil.axial_flux(rotated(bent, a), H + L / 4, L / 2)) for a in (0.0, 0.3, 1.9)]
    np.testing.assert_allclose(q, q[0], rtol=1e-9)


def test_rod_flux_vanishes_and_the_bent_filament_pumps_upward(fil, bent, rod):
    """Rod: its time-averaged forcing is an azimuthal ring, whose flow is swirl only. Bent
    filament: fluid drawn in along the plane and ejected upward, at every disk above it."""
    for z, radius in [(H + L / 8, L / 4), (H + L / 4, L / 2), (2 * H + L / 2, L)]:
        q_bent = float(jaxfil.axial_flux(bent, z, radius))
        q_rod = float(jaxfil.axial_flux(rod, z, radius))
        assert q_bent > 0
        assert abs(q_rod) < 1e-9 * q_bent
    # Far from the wall too, and a stiffer filament pumps less.
    far = jaxfil.steady_state(fil, FIELD, 3.0, 4 * L, ETA)
    assert float(jaxfil.axial_flux(far, 4 * L + L / 4, L / 2)) > 0
    stiff = jaxfil.steady_state(fil.replace(bending_modulus=1e3 * BEND), FIELD, 3.0, H, ETA)
    q_stiff = float(jaxfil.axial_flux(stiff, H + L / 4, L / 2))
    assert 0 < q_stiff < 0.5 * float(jaxfil.axial_flux(bent, H + L / 4, L / 2))


def test_no_net_outflow_from_a_closed_cylinder(bent):
    """Incompressibility: the top disk's flux returns through the side (none through the wall)."""
    top, radius = H + L / 4, 0.75 * L
    q_top = float(jaxfil.axial_flux(bent, top, radius))
    net = float(jaxfil.cylinder_outflow(bent, top, radius))
    assert abs(net) < 1e-6 * q_top


# --- line integrals ----------------------------------------------------------------------------


def test_circle_integrals_are_continuous_through_the_filament(bent):
    """The angle integral is split where the circle crosses the filament's surface (and the
    joints' bisectors inside it), so no quadrature node ever steps across the jump of the
    integrand. The exact integrals do not change when the filament is turned about the axis,
    while every crossing moves relative to the rule's fixed breakpoints: the two agree to 1e-9
    of the maximum on every circle, those through the filament and past its tips included (the
    former trapezoid rule's node steps were 1-2 %; 6e-14 measured). On circles through the
    filament's arms the values change in proportion to the step in r (Lipschitz, no jump).
    The inflow peaks near L/2. One compiled rule throughout (24 radii each time)."""
    radii = np.linspace(0.01, 1.5, 24) * L
    values = np.stack([np.asarray(v) for v in jaxfil.circle_integrals(bent, radii)])
    turned = np.stack([np.asarray(v) for v in jaxfil.circle_integrals(rotated(bent, 0.37),
                                                                      radii)])
    scale = np.abs(values).max(axis=1, keepdims=True)
    error = (np.abs(values - turned) / scale).max(axis=1)
    assert np.all(error < 1e-9), error
    steps = []
    for spacing in (1e-4 * L, 1e-5 * L):
        near = np.stack([np.asarray(v) for v in jaxfil.circle_integrals(
            bent, 0.37 * L + spacing * np.arange(24))])
        steps.append(np.abs(np.diff(near, axis=1)).max(axis=1))
    assert np.all(steps[1] < 0.2 * steps[0])
    inflow = -values[1]
    peak = radii[np.argmax(inflow)] / L
    assert inflow.max() > 0 and 0.3 < peak < 0.7


def test_circle_integrals_match_piv_line_integrals(bent):
    """Outside the filament, the same integrals of the model field sampled on a fine grid."""
    spacing = 0.4e-6
    g = np.arange(-1.3 * L, 1.3 * L + spacing / 2, spacing)
    gx, gy = np.meshgrid(g, g)
    ring = (np.hypot(gx, gy) > 0.55 * L) & (np.hypot(gx, gy) < 1.25 * L)
    pts = np.stack([gx[ring], gy[ring], np.full(ring.sum(), H)], -1)
    u = np.asarray(jax.jit(jaxfil.velocity_field)(bent, pts))
    uu, vv = np.full(gx.shape, np.nan), np.full(gx.shape, np.nan)
    uu[ring], vv[ring] = u[:, 0], u[:, 1]
    field = piv.VectorField(x=gx, y=gy, u=uu, v=vv, unit="m")
    radii = np.array([0.6, 0.8, 1.0, 1.2]) * L
    circ_piv, flux_piv = piv.line_integrals(field, radii, n_points=720, radius=0.75 * spacing)
    circ, flux = (np.asarray(v) for v in jaxfil.circle_integrals(bent, radii))
    np.testing.assert_allclose(circ, circ_piv, rtol=5e-3)
    np.testing.assert_allclose(flux, flux_piv, rtol=2e-2, atol=2e-3 * np.abs(circ).max())


# --- power, design measure, gradients ----------------------------------------------------------


def test_dissipated_power_is_torque_times_omega(rod):
    """Straight rod, perpendicular drag only: P = zeta_perp omega^2 L^3 / 12."""
    expected = float(rod.zeta_perp * rod.omega**2 * L**3 / 12)
    np.testing.assert_allclose(float(jaxfil.dissipated_power(rod)), expected, rtol=1e-9)


@pytest.mark.slow  # 5 min on the loaded 2 cores; the default suite checks autodiff vs FD below
def test_measure_gradients_match_finite_differences(fil):
    """d(axial flux)/d(frequency, height) and d(flux per power)/d(field) by autodiff through
    steady_state and the flow, against central differences."""
    def flux(f, h, b, measure="axial_flux"):
        return jaxfil.mixing_measure(fil, b, f, h, ETA, measure=measure, **SMALL)[0]

    x0 = (3.0, H, FIELD)
    g = jax.grad(flux, argnums=(0, 1, 2))(*x0)
    for i, (x, step) in enumerate(zip(x0, (1e-3 * 3.0, 1e-3 * H, 1e-3 * FIELD))):
        up = list(x0)
        dn = list(x0)
        up[i], dn[i] = x + step, x - step
        fd = (float(flux(*up)) - float(flux(*dn))) / (2 * step)
        np.testing.assert_allclose(float(g[i]), fd, rtol=1e-4)
    gp = jax.grad(flux, argnums=2)(*x0, measure="flux_per_power")
    step = 1e-3 * FIELD
    fd = (float(flux(3.0, H, FIELD + step, "flux_per_power"))
          - float(flux(3.0, H, FIELD - step, "flux_per_power"))) / (2 * step)
    np.testing.assert_allclose(float(gp), fd, rtol=1e-4)


def test_flux_of_fit_parameters_and_its_gradient():
    """The function inverse.propagate takes: parameters -> flux per frequency; its forward-mode
    Jacobian (what the delta method uses) against central differences in the parameters."""
    fil16 = jaxfil.Filament(L, A_RAD, BEND, MAG, n_segments=16)
    params = {"height": jnp.array([9e-6, 12e-6]), "bending_modulus": BEND,
              "magnetization": MAG, "angle_offset": jnp.zeros(2)}

    def fn(p):
        return jaxfil.axial_flux_of_parameters(p, fil16, FIELD, [1.0, 3.0], ETA, **SMALL)

    q = np.asarray(fn(params))
    assert q.shape == (2,) and np.all(q > 0) and q[1] > q[0]
    jac = jax.jit(jax.jacfwd(fn))(params)  # one program, not one per primitive
    for name, index in [("height", 1), ("magnetization", None)]:
        rel = 1e-4
        up, dn = dict(params), dict(params)
        value = jnp.asarray(params[name], dtype=float)
        bump = value * rel if index is None else jnp.zeros_like(value).at[index].set(
            value[index] * rel)
        up[name], dn[name] = value + bump, value - bump
        fd = (np.asarray(fn(up)) - np.asarray(fn(dn))) / 2
        j = np.asarray(jac[name])
        analytic = j * float(bump) if index is None else j[:, index] * float(bump[index])
        np.testing.assert_allclose(analytic, fd, rtol=1e-4, atol=1e-6 * np.abs(q).max())


# --- optimiser ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def design():
    # ~3 min to compile the BFGS loop through steady_state and the flow on 2 busy cores.
    fil20 = jaxfil.Filament(L, A_RAD, BEND, MAG, n_segments=20)
    first = jaxfil.optimize_mixer(fil20, FIELD, 3.0, H, ETA, variables=("frequency",),
                                  bounds={"frequency": (0.5, 20.0)}, **SMALL)
    # Another start, the same shapes: the compiled programs are reused (counted, not timed).
    before = _optimise_cache_size()
    again = jaxfil.optimize_mixer(fil20, FIELD, 2.0, H, ETA, variables=("frequency",),
                                  bounds={"frequency": (0.5, 20.0)}, **SMALL)
    return fil20, first, (before, _optimise_cache_size(), again)


def _optimise_cache_size():
    from jaxfil import _mixer_design

    return _mixer_design._optimise._cached._cache_size()


@pytest.mark.slow
def test_optimum_is_below_step_out_and_a_sweep_confirms_it(design):
    """Axial flux grows with frequency until the step-out bound: the optimum sits on that bound,
    the state there exists (below step-out), and a sweep below it never does better."""
    fil20, d, again = design
    f_opt = float(d.optimum["frequency"])
    assert bool(d.converged) and bool(d.state.converged)
    assert d.at_bound["frequency"]
    assert f_opt < float(d.state.step_out_estimate)
    np.testing.assert_allclose(f_opt, float(d.frequency_bound), rtol=1e-3)
    assert float(d.value) > float(d.start_value)
    sweep = [float(jaxfil.mixing_measure(fil20, FIELD, f, H, ETA, **SMALL)[0])
             for f in f_opt * np.array([0.8, 0.9, 0.97, 1.0])]
    assert np.all(np.diff(sweep) > 0)
    np.testing.assert_allclose(sweep[-1], float(d.value), rtol=1e-9)
    # The sensitivities: gradient pointing out of the box, elasticity d ln Q / d ln f ~ 1.5-2.
    assert float(d.gradient["frequency"]) > 0 and 1.0 < float(d.elasticity["frequency"]) < 2.5
    before, after, second = again
    assert after == before  # no recompilation for a second start
    np.testing.assert_allclose(float(second.optimum["frequency"]), f_opt, rtol=1e-3)


# --- bad input ---------------------------------------------------------------------------------


def test_bad_input(fil, bent):
    with pytest.raises(ValueError, match="radius must be positive"):
        jaxfil.axial_flux(bent, H + L / 4, 0.0)
    with pytest.raises(ValueError, match="above the wall"):
        jaxfil.axial_flux(bent, -1e-6, L / 2)
    with pytest.raises(ValueError, match="cuts through the filament"):
        jaxfil.axial_flux(bent, H + 0.5 * A_RAD, L / 2)
    with pytest.raises(ValueError, match="radii"):
        jaxfil.circle_integrals(bent, [-1e-6])
    with pytest.raises(ValueError, match="measure"):
        jaxfil.mixing_measure(fil, FIELD, 3.0, H, ETA, measure="vorticity")
    with pytest.raises(ValueError, match="step-out bound everywhere"):
        jaxfil.optimize_mixer(fil, FIELD, 3.0, H, ETA, bounds={"frequency": (9.0, 20.0)})
    with pytest.raises(ValueError, match="variables"):
        jaxfil.optimize_mixer(fil, FIELD, 3.0, H, ETA, variables=("viscosity",))
    with pytest.raises(ValueError, match="bounds must give"):
        jaxfil.optimize_mixer(fil, FIELD, 3.0, H, ETA, variables=("height",))
    with pytest.raises(ValueError, match="fixed frequency"):
        jaxfil.optimize_mixer(fil, FIELD, 3.0, H, ETA, variables=("height",),
                              bounds={"height": (3e-6, 20e-6)})


# --- tracers (slow: ~2 min alone) --------------------------------------------------------------


@pytest.mark.slow
def test_tracers_rise_near_the_bent_filament_not_near_the_rod(fil, bent):
    """The paper: near the bent filament 0 at 3 Hz a tracer rises to about L/2 in 30 rotations;
    near a straight rod it does not. Both states in one vmapped call."""
    stiff = jaxfil.steady_state(fil.replace(bending_modulus=1e5 * BEND), FIELD, 3.0, H, ETA)
    states = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), bent, stiff)
    r = np.array([0.3, 0.45]) * L
    starts = jnp.array([[rr * np.cos(p), rr * np.sin(p), H] for rr in r
                        for p in (0.5 * np.pi, 1.5 * np.pi)])
    mix = jax.vmap(lambda s: jaxfil.tracer_mixing(s, starts, H + 0.25 * L, 30, throw=False))(
        states)
    rise = np.asarray(mix.rise) / L
    assert float(mix.lifted_fraction[0]) == 1.0 and np.all(rise[0] > 0.3)
    assert float(mix.lifted_fraction[1]) == 0.0 and np.all(np.abs(rise[1]) < 0.1)
    assert np.all(np.asarray(mix.stretching_rate) > 0)
