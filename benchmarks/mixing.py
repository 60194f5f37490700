"""Mixing: one axial flux, a vmapped 64-point frequency sweep of it, and the optimisation.

    python benchmarks/mixing.py [--n-segments 40] [--repeat 5]

The paper's filament 0 (L = 72.4 um, a = 2.13 um, A = 2.7e-21 J m, M = 3.3e-8 A m,
mu0 H = 3.44 mT, eta = 1e-3 Pa s, h = 11.6 um). The disk is L/4 above the filament, radius L/2,
default rule (32 x 256 nodes).

- ``axial_flux`` of one 3 Hz state (jitted): first call (compile) and warm; the steady state
  itself beside it, the flux's peer in any design loop;
- ``mixing_measure`` (steady state + flux) vmapped over 64 frequencies 0.5 ... 6.5 Hz: first
  call and warm, and the warm time per item against one unbatched ``mixing_measure`` (ratio);
- ``optimize_mixer`` over the frequency in (0.5, 20) Hz: first call (compile + run) and a second
  call (warm), with the BFGS steps.

Wall-clock times on this machine (named in the output), medians over ``--repeat`` calls; no
assertions. Other processes on a shared machine inflate the absolute times.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from _common import machine  # noqa: E402

import jaxfil  # noqa: E402

L, RADIUS, BENDING, MAGNETIZATION = 72.4e-6, 2.13e-6, 2.7e-21, 3.3e-8
FIELD, VISCOSITY, HEIGHT = 3.44e-3, 1e-3, 11.6e-6


def timed(fn, *args):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return time.perf_counter() - t0, out


def first_and_warm(fn, *args, repeat):
    first, out = timed(fn, *args)
    warm = float(np.median([timed(fn, *args)[0] for _ in range(repeat)]))
    return first, warm, out


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n-segments", type=int, default=40)
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    print(machine(jax=jax.__version__))
    fil = jaxfil.Filament(L, RADIUS, BENDING, MAGNETIZATION, n_segments=args.n_segments)
    print(f"filament 0, N = {args.n_segments}, h = {HEIGHT} m, disk L/4 above, radius L/2")

    solve = jax.jit(lambda f: jaxfil.steady_state(fil, FIELD, f, HEIGHT, VISCOSITY, throw=False))
    state = solve(3.0)
    flux = jax.jit(lambda s: jaxfil.axial_flux(s, s.height + 0.25 * L, 0.5 * L))
    first, warm, q = first_and_warm(flux, state, repeat=args.repeat)
    s_first, s_warm, _ = first_and_warm(solve, 3.1, repeat=args.repeat)
    print(f"axial_flux: first {first:.2f} s, warm {1e3 * warm:.1f} ms (Q = {float(q):.4e} m^3/s);"
          f" steady_state beside it: warm {1e3 * s_warm:.1f} ms, flux / state = "
          f"{warm / s_warm:.2f}")

    def measure(f):
        return jaxfil.mixing_measure(fil, FIELD, f, HEIGHT, VISCOSITY, throw=False)[0]

    one = jax.jit(measure)
    sweep = jax.jit(jax.vmap(measure))
    freqs = jnp.linspace(0.5, 6.5, 64)
    o_first, o_warm, _ = first_and_warm(one, 3.0, repeat=args.repeat)
    v_first, v_warm, qs = first_and_warm(sweep, freqs, repeat=args.repeat)
    print(f"mixing_measure, one: first {o_first:.2f} s, warm {1e3 * o_warm:.1f} ms")
    print(f"64-point vmapped sweep: first {v_first:.2f} s, warm {v_warm:.2f} s = "
          f"{1e3 * v_warm / 64:.1f} ms per item, {v_warm / (64 * o_warm):.2f}x one unbatched call "
          f"per item (Q from {float(qs[0]):.3e} to {float(qs[-1]):.3e} m^3/s)")

    kwargs = dict(variables=("frequency",), bounds={"frequency": (0.5, 20.0)})
    t0 = time.perf_counter()
    design = jaxfil.optimize_mixer(fil, FIELD, 3.0, HEIGHT, VISCOSITY, **kwargs)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    design = jaxfil.optimize_mixer(fil, FIELD, 3.0, HEIGHT, VISCOSITY, **kwargs)
    second = time.perf_counter() - t0
    print(f"optimize_mixer (frequency): first {first:.1f} s, second {second:.1f} s, "
          f"{int(design.n_steps)} BFGS steps; optimum f = {float(design.optimum['frequency']):.3f}"
          f" Hz (step-out bound {float(design.frequency_bound):.3f} Hz), Q = "
          f"{float(design.value):.4e} m^3/s, d ln Q / d ln f = "
          f"{float(design.elasticity['frequency']):.2f}")


if __name__ == "__main__":
    main()
