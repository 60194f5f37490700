"""Compile and warm time of the flow, its forward-mode Jacobian and a loss gradient (issue 16).

    python benchmarks/flow_compile.py [--n-segments 80] [--grid 37] [--repeat 10]

Filament 0 at 3 Hz (N = 80: thicker than 1.5 segment lengths, so the nearest segments take the
order-6 rule). A function of 3 parameters moves the nodes and force densities of the steady state
along fixed random directions and returns ``velocity_field`` on the grid in the plane z = h; for
it, its ``jax.jacfwd`` (3 tangents, what an LM step of a fit computes) and the reverse-mode
gradient of a squared-field loss: lowering and XLA compile time, warm wall and CPU time (both
cores; medians and minima of ``--repeat``). Three variants, all in this process:

- ``run-time rule``: ``closed_form_near=None`` under ``jit`` (both rules for the nearest segments
  compiled, ``lax.cond`` picks: how every traced call compiled before issue 16's item 2);
- ``host rule``: ``closed_form_near=False`` (what eager calls and the fits now compile);
- ``host rule, sum tangents``: the same with the tangents of the Gauss-Legendre sums summed by
  ``jnp.sum`` (the previous rule) instead of products with ones.

No assertions; on a shared machine compare rows of one run only.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from _common import machine  # noqa: E402

import jaxfil  # noqa: E402
import jaxfil._quadrature as quadrature  # noqa: E402

L, RADIUS, BENDING, MAGNETIZATION = 72.4e-6, 2.13e-6, 2.7e-21, 3.3e-8
FIELD, VISCOSITY, HEIGHT, FREQUENCY = 3.44e-3, 1e-3, 11.6e-6, 3.0


def warm(fn, *args, repeat):
    jax.block_until_ready(fn(*args))
    wall, cpu = [], []
    for _ in range(repeat):
        c0, t0 = time.process_time(), time.perf_counter()
        jax.block_until_ready(fn(*args))
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return (f"warm {np.median(wall) * 1e3:7.1f} ms (min {np.min(wall) * 1e3:6.1f}), CPU "
            f"{np.median(cpu) * 1e3:7.1f} ms")


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--n-segments", type=int, default=80)
    parser.add_argument("--grid", type=int, default=37)
    parser.add_argument("--repeat", type=int, default=10)
    args = parser.parse_args()
    print(f"machine: {machine(jax=jax.__version__)}")
    fil = jaxfil.Filament(L, RADIUS, BENDING, MAGNETIZATION, n_segments=args.n_segments)
    st = jaxfil.steady_state(fil, FIELD, FREQUENCY, HEIGHT, VISCOSITY)
    g = np.linspace(-L, L, args.grid)
    gx, gy = np.meshgrid(g, g)
    pts = jnp.asarray(np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, HEIGHT)], -1))
    rng = np.random.default_rng(0)
    dirs = jnp.asarray(rng.normal(size=(3,) + st.nodes.shape)) * 1e-7
    fdirs = jnp.asarray(rng.normal(size=(3,) + st.nodes.shape)) * 1e-3
    theta = jnp.zeros(3)
    sum_rule = quadrature._sum_sources.jvp  # the current rule, restored after the last variant

    def sum_tangents(primals, tangents):
        return quadrature._sum_sources(*primals), tuple(jnp.sum(t, axis=-1) for t in tangents)

    for label, near, tangents in (("run-time rule", None, None), ("host rule", False, None),
                                  ("host rule, sum tangents", False, sum_tangents)):
        if tangents is not None:
            quadrature._sum_sources.defjvp(tangents)

        def field(theta, st, pts, near=near):
            nodes = st.nodes.at[:, :2].add(jnp.einsum("k,knd->nd", theta, dirs)[:, :2])
            force = st.force_density + jnp.einsum("k,knd->nd", theta, fdirs) * st.force_density
            s = eqx.tree_at(lambda s: (s.nodes, s.force_density), st, (nodes, force))
            return jaxfil.velocity_field(s, pts, closed_form_near=near).ravel()

        for name, fn in (("flow", field), ("jacfwd (3 tangents)", jax.jacfwd(field)),
                         ("grad of the squared field", jax.grad(
                             lambda t, s, p: jnp.sum(field(t, s, p) ** 2)))):
            t0 = time.perf_counter()
            lowered = jax.jit(fn).lower(theta, st, pts)
            t1 = time.perf_counter()
            compiled = lowered.compile()
            t2 = time.perf_counter()
            print(f"  {label:<24s} {name:<27s} lower {t1 - t0:5.2f} s, compile {t2 - t1:6.2f} s, "
                  f"{warm(compiled, theta, st, pts, repeat=args.repeat)}, load "
                  f"{os.getloadavg()[0]:.1f}", flush=True)
    quadrature._sum_sources.defjvp(sum_rule)


if __name__ == "__main__":
    main()
