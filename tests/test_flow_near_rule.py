"""The static choice of the flow's rule for the segments nearest to a point (issue 16).

``velocity_field`` integrates the segments next to a point in closed form when the filament is
thinner than 1.5 segment lengths and by order-6 Gauss-Legendre otherwise. Decided at run time
(under ``jit`` with ``closed_form_near=None``) both rules are compiled; eagerly, and in the fits,
the choice is made on the host (``jaxfil._flow.uses_closed_form_near``) and only one is compiled.
Checked: the host's choice is the run-time one, gives the same field as the run-time branch, and
matters (the other rule is measurably off for a thin filament).
"""

import numpy as np
import pytest

import jaxfil
from jaxfil._flow import filament_flow, uses_closed_form_near

L, A_RAD, H, ETA = 72.4e-6, 2.13e-6, 11.6e-6, 1e-3
FIELD, BEND, MAG = 3.44e-3, 2.7e-21, 3.3e-8


def test_the_rule_is_the_thickness_against_the_segment_length():
    # 1.5 segment lengths: 5.43 um at N = 20, 1.36 um at N = 80 (radius 2.13 um)
    assert uses_closed_form_near(A_RAD, L, 20)
    assert not uses_closed_form_near(A_RAD, L, 80)
    assert uses_closed_form_near(1.5 * L / 80 * 0.999, L, 80)
    assert not uses_closed_form_near(1.5 * L / 80 * 1.001, L, 80)


@pytest.mark.parametrize("n_segments", [20, 80])
def test_host_choice_matches_the_run_time_choice(n_segments):
    fil = jaxfil.Filament(L, A_RAD, BEND, MAG, n_segments=n_segments)
    st = jaxfil.steady_state(fil, FIELD, 2.0, H, ETA)
    nodes = np.asarray(st.nodes)
    normal = np.array([0.0, 1.0, 0.0])
    g = np.linspace(-0.9 * L, 0.9 * L, 7)
    gx, gy = np.meshgrid(g, g)
    pts = np.concatenate([np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, H)], -1),
                          nodes[::2] + 1.05 * A_RAD * normal])
    args = (pts, st.nodes, st.force_density, st.velocity, A_RAD, ETA, True)
    run_time = np.asarray(filament_flow(*args))  # both rules compiled, lax.cond picks
    host = np.asarray(jaxfil.velocity_field(st, pts))  # eager: the host's choice, one rule
    scale = np.abs(run_time).max()
    assert np.abs(host - run_time).max() < 1e-10 * scale  # far above round-off on any CPU
    if uses_closed_form_near(A_RAD, L, n_segments):
        # (N = 80's agreement with the closed form: tests/test_flow.py) The choice matters: the
        # other rule (order 6 next to the point) is not good enough for a thin filament.
        exact = np.asarray(filament_flow(*args, exact=True))
        assert np.abs(host - exact).max() < 1e-9 * scale
        other = np.asarray(filament_flow(*args, closest=False))
        assert np.abs(other - exact).max() > 1e-8 * scale
