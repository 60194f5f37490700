"""frequency_sweep on one device: agreement with steady_state, continuation near step-out,
broadcasting, gradients, composition with vmap, bad input."""

import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxfil

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _sweep_worker import (  # noqa: E402
    A_REFERENCE,
    phase_lag_loss,
    single_device_reference,
    sweep_case,
)


def _steady(fil, field, frequency, height, viscosity, initial=None):
    # Arrays, not Python floats, so that steady_state's filter_jit compiles once for all values.
    return jaxfil.steady_state(fil, jnp.asarray(field), jnp.asarray(frequency),
                               jnp.asarray(height), jnp.asarray(viscosity), initial=initial,
                               throw=False)


def _continued_reference(fil, field, frequency, height, viscosity, start=5.0, step=0.05):
    """The state at ``frequency`` by fine sequential continuation with the public steady_state
    (``initial=`` the previous state), or None when the branch ends before ``frequency``."""
    state = _steady(fil, field, start, height, viscosity)
    assert bool(state.converged)
    for f in np.arange(start + step, frequency + step / 2, step):
        state = _steady(fil, field, min(f, frequency), height, viscosity, initial=state)
        if not bool(state.converged):
            return None
    return state


def _close(a, b, rel):
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return np.max(np.abs(a - b)) <= rel * max(np.max(np.abs(b)), 1e-300)


def test_sweep_matches_steady_state_and_continues_past_the_straight_rod_basin():
    fil, (field, frequencies, heights, viscosity) = sweep_case()
    sweep, _, _ = single_device_reference()
    assert sweep.phase_lag.shape == (2, 6)
    assert sweep.states.nodes.shape == (2, 6, fil.n_segments + 1, 3)
    assert sweep.states.tension.shape == (2, 6, fil.n_segments)
    np.testing.assert_array_equal(sweep.frequency, np.broadcast_to(frequencies, (2, 6)))
    np.testing.assert_array_equal(sweep.height, np.broadcast_to(heights, (2, 6)))
    n_continued = 0
    for i in range(2):
        for k in range(6):
            f, h = float(frequencies[k]), float(heights[i, 0])
            direct = _steady(fil, field, f, h, viscosity)
            # Items the sweep solved without continuation are ones steady_state solves directly.
            if not bool(sweep.continued[i, k]):
                assert bool(direct.converged)
            reference = direct if direct.converged else _continued_reference(
                fil, field, f, h, viscosity)
            if reference is None:
                assert not bool(sweep.converged[i, k])
                assert np.all(np.isnan(sweep.states.nodes[i, k]))
                assert np.isnan(sweep.phase_lag[i, k])
                continue
            assert bool(sweep.converged[i, k]), (f, h)
            n_continued += int(not bool(direct.converged))
            for name in ("nodes", "force_density", "tension", "phase_lag", "omega"):
                assert _close(getattr(sweep.states, name)[i, k], getattr(reference, name),
                              1e-9), (name, f, h)
    # The case has items only continuation reaches (7.4 and 7.6 Hz at 11.6 um with the present
    # straight-rod guess) and one above step-out (9 Hz at 11.6 um): the test exercises both.
    assert n_continued >= 1
    assert int(np.sum(~np.asarray(sweep.converged))) >= 1


def test_grad_of_phase_lags_wrt_bending_modulus_matches_finite_differences():
    _, _, grad = single_device_reference()
    eps = 1e-4 * A_REFERENCE
    fd = (phase_lag_loss(A_REFERENCE + eps) - phase_lag_loss(A_REFERENCE - eps)) / (2 * eps)
    assert np.isfinite(grad)  # the item above step-out (NaN state) does not poison it
    assert abs(grad - float(fd)) <= 1e-6 * abs(float(fd))


def test_accelerator_batching_gives_the_same_states(monkeypatch):
    # Accelerators run the batch as one vmap; CPU devices loop over the items within each device
    # (jaxfil._sweep._over_items). Force the accelerator path here, where there is no GPU.
    from jaxfil import _sweep

    _, reference, _ = single_device_reference()
    fil, args = sweep_case()
    monkeypatch.setattr(_sweep, "_item_groups", lambda mesh: None)
    sweep = jaxfil.frequency_sweep(fil, *args)
    np.testing.assert_array_equal(sweep.converged, reference["ref_converged"])
    for name in ("nodes", "tension", "phase_lag"):
        got, want = np.asarray(getattr(sweep.states, name)), reference[f"ref_{name}"]
        np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
        assert np.nanmax(np.abs(got - want)) <= 1e-12 * np.nanmax(np.abs(want)), name


def test_vmap_over_fields_with_scalar_inputs():
    fil, (_, _, _, viscosity) = sweep_case()
    fields = jnp.array([3.44e-3, 5e-3])
    sweeps = jax.vmap(lambda b: jaxfil.frequency_sweep(fil, b, 3.0, 11.6e-6, viscosity))(fields)
    assert sweeps.phase_lag.shape == (2,)
    assert sweeps.states.nodes.shape == (2, fil.n_segments + 1, 3)
    for j, b in enumerate(fields):
        reference = _steady(fil, b, 3.0, 11.6e-6, viscosity)
        assert bool(sweeps.converged[j])
        assert _close(sweeps.states.nodes[j], reference.nodes, 1e-9)
        assert _close(sweeps.phase_lag[j], reference.phase_lag, 1e-9)


@pytest.mark.parametrize("change, message", [
    (dict(heights=1e-6), "height must exceed"),
    (dict(viscosity=-1e-3), "viscosity"),
    (dict(frequencies=[1.0, np.nan]), "frequencies"),
    (dict(frequencies=[0.0, 1.0]), "non-zero"),
    (dict(frequencies=[]), "at least one"),
    (dict(continuation_steps=-1), "continuation_steps"),
    (dict(continuation_start=1.5), "continuation_start"),
])
def test_bad_input_raises_value_error(change, message):
    fil, (field, frequencies, heights, viscosity) = sweep_case()
    kwargs = dict(field=field, frequencies=frequencies, heights=heights, viscosity=viscosity)
    kwargs.update(change)
    with pytest.raises(ValueError, match=message):
        jaxfil.frequency_sweep(fil, **kwargs)


def test_batched_filament_is_refused():
    fil, args = sweep_case()
    with pytest.raises(ValueError, match="scalar parameters"):
        jaxfil.frequency_sweep(fil.replace(bending_modulus=jnp.array([1e-21, 2e-21])), *args)
