"""Field schedules: the amplitude mu0 H(t) (T) and the phase phi(t) (rad) of the rotating field.

The field is B(t) = amplitude(t) (cos phi(t), sin phi(t), 0), with phi(t) = phase0 + integral of
2 pi frequency(t') dt' from 0 to t. :func:`jaxfil.simulate` takes a :class:`FieldSchedule` in place
of a constant field and frequency.

The phase is exact, in closed form, not a further ODE state: for the piecewise schedules the
constructors build (switch-off, start-up, amplitude steps, any piecewise-constant frequency) the
integral of a piecewise-constant frequency is piecewise linear, and a general schedule
(:meth:`FieldSchedule.from_functions`) gives its phase function itself. Why not an ODE state:
the phase would enter the stiff solver's Jacobian and its error control, and under ``jacfwd``
its tangent would be batched with the node tangents, defeating the structured (coloured)
Jacobian of :mod:`jaxfil._dynamics` (about twice the cost per Newton linearisation); and the
closed form is exact rather than accurate to the solver's tolerance.

Schedules are equinox modules, so their numbers (levels, switching times, ramp durations) are
pytree leaves: ``jax.grad`` / ``jax.jacfwd`` of a simulation with respect to them work. A step
(ramp duration 0) is not differentiable in its time (its derivative is a Dirac pulse); give the
switch a ramp (the coils' L/R time, say) to differentiate with respect to the switching time.
"""

from __future__ import annotations

import abc
from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._checks import check_plausible_field, is_traced


def _ramp_fraction(t, start, duration):
    """0 before ``start``, 1 after ``start + duration``, linear in between (a step for 0)."""
    safe = jnp.where(duration > 0, duration, 1.0)
    linear = jnp.clip((t - start) / safe, 0.0, 1.0)
    return jnp.where(duration > 0, linear, jnp.where(t >= start, 1.0, 0.0))


class FieldSchedule(eqx.Module):
    """A rotating field whose amplitude and frequency are functions of time (abstract).

    Subclasses define :meth:`amplitude` (T) and :meth:`phase` (rad) of a scalar time t (s);
    :meth:`frequency` (Hz) is d phase / dt / (2 pi). Build one with the constructors:
    :meth:`constant`, :meth:`switch_off`, :meth:`start_up`, :meth:`amplitude_step`,
    :meth:`piecewise`, :meth:`from_functions`.
    """

    @abc.abstractmethod
    def amplitude(self, t):
        """mu0 H at time t (T)."""

    @abc.abstractmethod
    def phase(self, t):
        """Angle of the field from +x at time t (rad), counter-clockwise seen from +z."""

    def frequency(self, t):
        """Rotation frequency at time t (Hz), counter-clockwise positive."""
        return jax.grad(self.phase)(jnp.asarray(t, dtype=float)) / (2.0 * jnp.pi)

    def peaks(self, t_end):
        """(largest |amplitude| (T), largest |frequency| (Hz)) over [0, t_end]: scales for the
        solver's tolerances (not differentiated); sampled at 257 times unless overridden."""
        ts = jnp.linspace(0.0, t_end, 257)
        amp = jax.vmap(self.amplitude)(ts)
        freq = jax.vmap(self.frequency)(ts)
        return jnp.max(jnp.abs(amp)), jnp.max(jnp.abs(freq))

    def jumps(self):
        """Times (s) where amplitude or frequency jump or kink, for the step-size controller
        (the solver steps onto them instead of locating them by rejected steps); None if none."""
        return None

    def check(self, where: str = "") -> None:
        """Eager checks of a concrete schedule (plausible units); no-op under tracing."""

    # ------------------------------------------------------------------ constructors
    @staticmethod
    def constant(field, frequency, phase0=0.0) -> "PiecewiseField":
        """A field of constant amplitude ``field`` (T) rotating at ``frequency`` (Hz)."""
        return FieldSchedule.piecewise(field, frequency, phase0=phase0)

    @staticmethod
    def switch_off(field, frequency, t_off, ramp=0.0, phase0=0.0) -> "PiecewiseField":
        """The field (``field`` T at ``frequency`` Hz) switched off at ``t_off`` (s), falling
        linearly to zero over ``ramp`` (s; 0 = a step). The relaxation measurement of A."""
        return FieldSchedule.piecewise([field, 0.0], frequency, amplitude_times=[t_off],
                                       ramps=[ramp], phase0=phase0)

    @staticmethod
    def start_up(field, frequency, t_on=0.0, ramp=0.0) -> "PiecewiseField":
        """Zero field until ``t_on`` (s), then ``field`` (T) rotating at ``frequency`` (Hz),
        reached linearly over ``ramp`` (s). The phase is zero at ``t_on``: the field starts along
        +x, along the default straight initial filament (the start-up from rest)."""
        t_on = jnp.asarray(t_on, dtype=float)
        phase0 = -2.0 * jnp.pi * jnp.asarray(frequency, dtype=float) * t_on
        return FieldSchedule.piecewise([0.0, field], frequency, amplitude_times=[t_on],
                                       ramps=[ramp], phase0=phase0)

    @staticmethod
    def amplitude_step(field_before, field_after, frequency, t_step, ramp=0.0,
                       phase0=0.0) -> "PiecewiseField":
        """Amplitude ``field_before`` (T) until ``t_step`` (s), then ``field_after`` (T) (linear
        over ``ramp`` s), at a constant ``frequency`` (Hz)."""
        return FieldSchedule.piecewise([field_before, field_after], frequency,
                                       amplitude_times=[t_step], ramps=[ramp], phase0=phase0)

    @staticmethod
    def piecewise(amplitudes, frequencies, *, amplitude_times=(), ramps=None,
                  frequency_times=(), phase0=0.0) -> "PiecewiseField":
        """Piecewise amplitude and piecewise-constant frequency.

        **Arguments:**
        - `amplitudes`: (K+1,) T, the levels; level k+1 is reached from level k by a linear ramp
          starting at ``amplitude_times[k]`` (s) and lasting ``ramps[k]`` (s; default 0, steps).
        - `frequencies`: (J+1,) Hz, frequency j+1 from ``frequency_times[j]`` (s) on.
        - `phase0`: field angle at t = 0 (rad).
        """
        amplitudes = jnp.atleast_1d(jnp.asarray(amplitudes, dtype=float))
        frequencies = jnp.atleast_1d(jnp.asarray(frequencies, dtype=float))
        amplitude_times = jnp.asarray(amplitude_times, dtype=float).reshape(-1)
        frequency_times = jnp.asarray(frequency_times, dtype=float).reshape(-1)
        ramps = (jnp.zeros_like(amplitude_times) if ramps is None
                 else jnp.asarray(ramps, dtype=float).reshape(-1))
        for name, levels, times in (("amplitudes", amplitudes, amplitude_times),
                                    ("frequencies", frequencies, frequency_times)):
            if levels.ndim != 1 or levels.shape[0] != times.shape[0] + 1:
                raise ValueError(f"{name} must have one more entry than its switching times, got "
                                 f"{levels.shape[0]} levels and {times.shape[0]} times")
        if ramps.shape != amplitude_times.shape:
            raise ValueError(f"ramps must have one entry per amplitude time, got {ramps.shape[0]} "
                             f"for {amplitude_times.shape[0]}")
        out = PiecewiseField(amplitudes, amplitude_times, ramps, frequencies, frequency_times,
                             jnp.asarray(phase0, dtype=float))
        out.check("FieldSchedule.piecewise: ")
        return out

    @staticmethod
    def from_functions(amplitude: Callable, phase: Callable) -> "FunctionField":
        """A general schedule from functions of time: ``amplitude(t)`` (T) and ``phase(t)`` (rad,
        the integral of 2 pi f from 0 to t, given in closed form so that it is exact), each
        mapping a scalar time (s) to a scalar, written with ``jax.numpy`` (they are traced)."""
        out = FunctionField(amplitude, phase)
        out.check("FieldSchedule.from_functions: ")
        return out


class PiecewiseField(FieldSchedule):
    """Piecewise-linear amplitude (steps and ramps) and piecewise-constant frequency.

    **Fields:** `amplitudes` (K+1,) T; `amplitude_times` (K,) s; `ramps` (K,) s; `frequencies`
    (J+1,) Hz; `frequency_times` (J,) s; `phase0` rad. See :meth:`FieldSchedule.piecewise`.
    """

    amplitudes: Float[Array, " k1"]
    amplitude_times: Float[Array, " k"]
    ramps: Float[Array, " k"]
    frequencies: Float[Array, " j1"]
    frequency_times: Float[Array, " j"]
    phase0: Float[Array, ""]

    def amplitude(self, t):
        steps = jnp.diff(self.amplitudes)
        return self.amplitudes[0] + jnp.sum(
            steps * _ramp_fraction(t, self.amplitude_times, self.ramps))

    def phase(self, t):
        # Exact integral of the piecewise-constant frequency (continuous in t and in the times).
        steps = jnp.diff(self.frequencies)
        turns = self.frequencies[0] * t + jnp.sum(
            steps * jnp.maximum(t - self.frequency_times, 0.0))
        return self.phase0 + 2.0 * jnp.pi * turns

    def frequency(self, t):
        steps = jnp.diff(self.frequencies)
        return self.frequencies[0] + jnp.sum(
            steps * jnp.where(t >= self.frequency_times, 1.0, 0.0))

    def peaks(self, t_end):
        return jnp.max(jnp.abs(self.amplitudes)), jnp.max(jnp.abs(self.frequencies))

    def jumps(self):
        times = jnp.concatenate([self.amplitude_times, self.amplitude_times + self.ramps,
                                 self.frequency_times])
        return None if times.shape[0] == 0 else jnp.sort(times)

    def check(self, where: str = "") -> None:
        check_plausible_field(self.amplitudes, where)
        leaves = (self.amplitudes, self.amplitude_times, self.ramps, self.frequencies,
                  self.frequency_times, self.phase0)
        if is_traced(*leaves):
            return
        for name, v in zip(("amplitudes", "amplitude_times", "ramps", "frequencies",
                            "frequency_times", "phase0"), leaves):
            if not np.all(np.isfinite(np.asarray(v))):
                raise ValueError(f"{where}{name} must be finite, got {np.asarray(v)}")
        if np.any(np.asarray(self.ramps) < 0):
            raise ValueError(f"{where}ramps must be non-negative (s), got {np.asarray(self.ramps)}")
        for name, times in (("amplitude_times", self.amplitude_times),
                            ("frequency_times", self.frequency_times)):
            if np.any(np.diff(np.asarray(times)) < 0):
                raise ValueError(f"{where}{name} must be non-decreasing, got {np.asarray(times)}")


class FunctionField(FieldSchedule):
    """A schedule given by two functions of time (see :meth:`FieldSchedule.from_functions`)."""

    amplitude_fn: Callable = eqx.field(static=True)
    phase_fn: Callable = eqx.field(static=True)

    def amplitude(self, t):
        return jnp.asarray(self.amplitude_fn(t), dtype=float)

    def phase(self, t):
        return jnp.asarray(self.phase_fn(t), dtype=float)

    def check(self, where: str = "") -> None:
        for name, fn in (("amplitude", self.amplitude_fn), ("phase", self.phase_fn)):
            if not callable(fn):
                raise TypeError(f"{where}{name} must be a function of time t (s) -> scalar, got "
                                f"{type(fn).__name__} {fn!r}")
            try:
                out = jax.eval_shape(fn, jax.ShapeDtypeStruct((), jnp.float64))
            except Exception as err:  # the message of why it cannot be called with a time
                raise TypeError(f"{where}{name} must be a function of one scalar time t (s), "
                                f"written with jax.numpy; calling it with a traced scalar "
                                f"failed: {err}") from err
            shape = getattr(out, "shape", None)
            if shape != ():
                raise TypeError(f"{where}{name}(t) must return a scalar for a scalar time t, got "
                                f"{'shape ' + str(shape) if shape is not None else repr(out)}")


def as_schedule(field, frequency, where: str = "simulate: ") -> FieldSchedule:
    """The schedule of ``simulate``'s (field, frequency) arguments: a :class:`FieldSchedule`
    as it is (then frequency must be None), numbers as a constant field."""
    if isinstance(field, FieldSchedule):
        if frequency is not None:
            raise ValueError(f"{where}the frequency is part of the FieldSchedule; pass "
                             "frequency=None with a schedule")
        field.check(where)
        return field
    if callable(field) or callable(frequency):
        raise TypeError(f"{where}field and frequency must be numbers (T, Hz) or field a "
                        "jaxfil.FieldSchedule; for functions of time use "
                        "FieldSchedule.from_functions(amplitude, phase)")
    if frequency is None:
        raise ValueError(f"{where}give the frequency (Hz) with a constant field")
    check_plausible_field(field, where)
    field = jnp.asarray(field, dtype=float)
    frequency = jnp.asarray(frequency, dtype=float)
    if field.shape != () or frequency.shape != ():
        raise ValueError(f"{where}field and frequency must be scalars (use a FieldSchedule for "
                         f"time-dependent ones), got shapes {field.shape} and {frequency.shape}")
    return PiecewiseField(field[None], jnp.zeros(0), jnp.zeros(0), frequency[None], jnp.zeros(0),
                          jnp.asarray(0.0))
