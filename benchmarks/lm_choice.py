"""Which Levenberg-Marquardt the fits use, and the default ``vectorize``: measured side by side.

    python benchmarks/lm_choice.py [--n-segments 80] [--grid 25] [--variants hand,optimistix,...]
                                   [--frequencies 3] [--vectorize both]

Each variant runs in its own fresh Python process (so that no compiled program is shared), one
after another, on the same synthetic data (``benchmarks/inverse.py``'s ``synthetic``: filament 0,
0.3 % noise, h, A, M free from 30 % off). Variants of the LM inside ``inverse.fit``:

- ``hand``: the hand-written LM in one ``lax.while_loop`` that the fits used from commit 4648807
  to 925d9ed (``lm_solve`` of ``inverse/_lsq.py`` at ``--hand-revision``, loaded from git);
- ``optimistix``: :func:`inverse._lsq.lm_solve`, ``optimistix.LevenbergMarquardt`` with the
  residuals, Jacobian and aux at the end taken from the solver's state (model traced once);
- ``optimistix-refinish``: :func:`inverse._lsq.lm_solve_reference`, the same solver with a second
  forward-mode pass for the final Jacobian (model traced twice; the version before issue 16).

All of them use ``jaxfil._steady.differentiable_at`` (one Newton solve per field). For each: the
first call's time and, of it, JAX's compilation time (trace + lowering + XLA, ``jax.monitoring``),
then the median of 3 warm calls alternating two noise draws, with the LM step counts. The load
average is printed with every row: on a shared machine compare only rows of the same run.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
_here = os.path.dirname(os.path.abspath(__file__))

VARIANTS = {"hand": "lm_solve", "optimistix": "lm_solve",
            "optimistix-refinish": "lm_solve_reference"}


def _previous_lsq(revision):
    """``inverse/_lsq.py`` as it was at ``revision`` (git), imported as a module."""
    import types
    source = subprocess.run(["git", "show", f"{revision}:inverse/_lsq.py"], capture_output=True,
                            text=True, check=True, cwd=os.path.dirname(_here)).stdout
    module = types.ModuleType("_lsq_previous")
    exec(compile(source, f"{revision}:inverse/_lsq.py", "exec"), module.__dict__)
    return module


def one(variant, n, grid, frequencies, vectorize, hand_revision):
    """Run one variant in this process; print a JSON line with its figures."""
    sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _here]
    sys.path.insert(0, os.path.dirname(_here))
    sys.path.append(_here)
    import importlib.util

    import numpy as np

    import inverse
    import jaxfil
    from inverse import _lsq
    spec = importlib.util.spec_from_file_location("_inverse_bench",
                                                  os.path.join(_here, "inverse.py"))
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    source = _previous_lsq(hand_revision) if variant == "hand" else _lsq
    _lsq.lm_solve = getattr(source, VARIANTS[variant])  # what _lsq.solve calls
    start = jaxfil.Filament(bench.L, bench.RADIUS, 0.7 * bench.BENDING, 1.3 * bench.MAGNETIZATION,
                            n_segments=n)
    data = [[bench.synthetic(n, grid, f, seed) for f in frequencies] for seed in (0, 1)]

    def run(k):
        return inverse.fit(data[k], start, bench.FIELD, list(frequencies), bench.VISCOSITY,
                           free=bench.FREE, vectorize=vectorize)

    load0 = os.getloadavg()[0]
    t_first, t_compile, n_programs, res = bench.timed_split(run, 0)
    warm, steps = [], [int(res.n_steps)]
    for k in (1, 0, 1):
        t, r = bench.timed(run, k)
        warm.append(t)
        steps.append(int(r.n_steps))
    print(json.dumps(dict(
        variant=variant, vectorize=vectorize, first=t_first, compile=t_compile,
        programs=n_programs, warm=float(np.median(warm)), warm_all=warm, steps=steps,
        load=[load0, os.getloadavg()[0]],
        params={k: np.ravel(v).tolist() for k, v in res.params.items() if k in bench.FREE},
        converged=bool(res.converged))), flush=True)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--n-segments", type=int, default=80)
    parser.add_argument("--grid", type=int, default=25)
    parser.add_argument("--variants", default="hand,optimistix,optimistix-refinish")
    parser.add_argument("--frequencies", default="3")
    parser.add_argument("--vectorize", choices=("true", "false", "both"), default="true")
    parser.add_argument("--hand-revision", default="925d9ed")
    parser.add_argument("--one", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    freqs = [float(f) for f in args.frequencies.split(",")]
    if args.one is not None:
        variant, vec = args.one.split(":")
        return one(variant, args.n_segments, args.grid, freqs, vec == "True", args.hand_revision)
    sys.path.append(_here)
    from _common import machine
    print(f"machine: {machine()}")
    print(f"N = {args.n_segments}, grid {args.grid} x {args.grid}, frequencies {freqs}")
    vecs = {"true": [True], "false": [False], "both": [True, False]}[args.vectorize]
    for variant in args.variants.split(","):
        for vec in vecs:
            out = subprocess.run(
                [sys.executable, __file__, "--one", f"{variant}:{vec}", "--n-segments",
                 str(args.n_segments), "--grid", str(args.grid), "--frequencies",
                 args.frequencies, "--hand-revision", args.hand_revision],
                capture_output=True, text=True, check=False)
            line = [x for x in out.stdout.splitlines() if x.startswith("{")]
            if not line:
                print(f"{variant} vectorize={vec}: failed\n{out.stderr[-2000:]}")
                continue
            r = json.loads(line[-1])
            print(f"  {variant:<20s} vectorize={vec!s:<5s} first {r['first']:7.1f} s (compile "
                  f"{r['compile']:6.1f} s, {r['programs']} programs), warm {r['warm']:6.2f} s "
                  f"{[round(w, 2) for w in r['warm_all']]}, steps {r['steps']}, load "
                  f"{r['load'][0]:.1f}-{r['load'][1]:.1f}", flush=True)
            print(f"    params {r['params']} converged={r['converged']}", flush=True)


if __name__ == "__main__":
    main()
