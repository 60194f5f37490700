"""One joint fit and the 1, 3, 5 Hz fit with XLA:CPU's classic emitters on ``fit_core`` (issue 16).

    python benchmarks/fit_emitters.py --emitters default|classic [--n-segments 80] [--grid 37]

Run it in fresh processes, alternating the two settings (no persistent cache: each process
compiles everything). ``inverse._fit.fit_core`` is replaced, in this process only, by a wrapper
that lowers the same pure function once per argument signature and compiles it with
``compiler_options={"xla_cpu_use_fusion_emitters": False}`` (``classic``) or XLA's defaults
(``default``: the same wrapper, so both pay the same Python overhead); every other program
(the height fit, the steady states) compiles as the library compiles it. For the whole process
instead, set ``XLA_FLAGS=--xla_cpu_use_fusion_emitters=false`` and ``--emitters default``.

Prints, for the one joint fit at 3 Hz (``benchmarks/inverse.py``'s problem) and the 1, 3, 5 Hz
fit (``vectorize=False``, the default): the first call's wall and CPU time (all threads),
of it JAX's compile events and ``fit_core``'s own lowering + XLA compile, then warm calls (new
noise; median of ``--repeat``) and the LM step counts and estimates. No assertions. Measured
(session 13, 2-core AMD EPYC, load 3-7, CPU time, each run against the default just before it):
classic on ``fit_core`` 0.77x the one fit's first call, 1.01x its warm call; the whole process
0.59x and 0.89x (README, "The classic emitters on whole fits").
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("JAXFIL_NO_CACHE", "1")
import importlib.util  # noqa: E402

# benchmarks/inverse.py's problem and compile-event listener, loaded under another name (the
# script is called like the package it imports)
_spec = importlib.util.spec_from_file_location(
    "inverse_benchmark", os.path.join(os.path.dirname(os.path.abspath(__file__)), "inverse.py"))
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)

import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import numpy as np  # noqa: E402

import jaxfil  # noqa: E402
from inverse import _fit  # noqa: E402

CLASSIC = {"xla_cpu_use_fusion_emitters": False}


def compiling_fit_core(options, spent):
    """A stand-in for ``_fit.fit_core``: one program per argument signature, compiled with
    ``options``; adds each lowering + compile's (wall, CPU, CPU of the lowering) seconds to
    ``spent``."""
    programs = {}

    def fit_core(*args):
        dynamic, static = eqx.partition(args, eqx.is_array)
        leaves, treedef = jax.tree_util.tree_flatten(dynamic)
        static_leaves, static_def = jax.tree_util.tree_flatten(static)
        key = (str(treedef), str(static_def), tuple(map(repr, static_leaves)),
               tuple((x.shape, str(x.dtype)) for x in leaves))
        if key not in programs:
            def flat(*flat_leaves):
                return _fit._fit_core(*eqx.combine(
                    jax.tree_util.tree_unflatten(treedef, flat_leaves), static))

            wall, cpu = time.perf_counter(), time.process_time()
            lowered = jax.jit(flat).lower(*leaves)
            lower_cpu = time.process_time() - cpu
            programs[key] = lowered.compile(compiler_options=options)
            spent.append((time.perf_counter() - wall, time.process_time() - cpu, lower_cpu))
        return programs[key](*leaves)

    return fit_core


def timed(fn):
    """(wall s, CPU s of all threads, JAX compile-event s, output) of one call."""
    c0, t0, k0 = time.process_time(), time.perf_counter(), bench._compile_seconds[0]
    out = jax.block_until_ready(fn())
    return (time.perf_counter() - t0, time.process_time() - c0,
            bench._compile_seconds[0] - k0, out)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--emitters", choices=("default", "classic"), required=True)
    parser.add_argument("--n-segments", type=int, default=80)
    parser.add_argument("--grid", type=int, default=37)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    n, grid = args.n_segments, args.grid
    spent = []
    _fit.fit_core = compiling_fit_core(CLASSIC if args.emitters == "classic" else None, spent)
    print(f"emitters on fit_core: {args.emitters}; XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}"
          f"; N = {n}, {grid} x {grid}; {bench.load()}", flush=True)
    start = jaxfil.Filament(bench.L, bench.RADIUS, 0.7 * bench.BENDING,
                            1.3 * bench.MAGNETIZATION, n_segments=n)

    def report(label, cases, fit):
        wall, cpu, comp, res = timed(lambda: fit(cases[0]))
        core = spent.pop() if spent else (np.nan,) * 3
        print(f"{label} first call: wall {wall:.2f} s, CPU {cpu:.2f} s; compile events "
              f"{comp:.2f} s; fit_core lower+compile wall {core[0]:.2f} s CPU {core[1]:.2f} s "
              f"(trace+lower CPU {core[2]:.2f} s); "
              f"{res.n_steps} LM steps; {bench.load()}", flush=True)
        warm = [timed(lambda: fit(cases[1])) for _ in range(args.repeat)]
        res = warm[-1][3]
        print(f"{label} warm: wall median {np.median([w[0] for w in warm]):.3f} s (min "
              f"{min(w[0] for w in warm):.3f}), CPU median {np.median([w[1] for w in warm]):.3f}"
              f" s (min {min(w[1] for w in warm):.3f}); {res.n_steps} LM steps; {bench.load()}",
              flush=True)
        print("    " + ", ".join(f"{k} {np.ravel(res.params[k])[0]:.10g}" for k in bench.FREE))

    one = [[bench.synthetic(n, grid, 3.0, seed)] for seed in (0, 1)]
    report("one fit 3 Hz", one,
           lambda d: _fit.fit(d, start, bench.FIELD, [3.0], bench.VISCOSITY, free=bench.FREE))
    three = [[bench.synthetic(n, grid, f, seed) for f in bench.HEIGHTS] for seed in (2, 3)]
    report("1,3,5 Hz fit (loop)", three,
           lambda d: _fit.fit(d, start, bench.FIELD, list(bench.HEIGHTS), bench.VISCOSITY,
                             free=bench.FREE))


if __name__ == "__main__":
    main()
