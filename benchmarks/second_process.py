"""Compile once per machine (issue 16, item 1): a first and a second `jaxfil demo --quick` and
`jaxfil fit`, each in a new process, with one fresh cache folder per pair.

    python benchmarks/second_process.py [--only fit|demo] [--averages A1.h5 A2.h5 ...]
                                        [--compare OTHER_TREE]

Without ``--averages`` the fit pair fits the averages the first demo wrote (N = 32, as the
demo). Prints the wall time of each run, the load average before it and the second's share of
the first. A second run loads the compiled programs (JAX's persistent cache) and the exported
programs (``jaxfil._cache.exported_jit``: the joint fit's ``fit_core``, the height fit's
``height_core`` and chi-square scan, the eager ``steady_state`` and the app's flow) that the
first stored. ``--compare /work/main`` runs the same pairs with another source tree too,
interleaved (first runs of both, then second runs of both), so that both meet the same load.

Measured (2-core Xeon @ 2.00GHz, session 8, ``--compare`` with main 92086f1, interleaved):
a second `jaxfil fit` of the full demo's three averages (N = 32) at load 3.8-4.4: 25.4 s after
176.2 s (main 29.1 s after 139.3 s); the second `jaxfil demo --quick`: README, speed table.
"""

from __future__ import annotations

import argparse
import glob
import os
import subprocess
import sys
import tempfile
import time

import jax
from _common import machine

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _timed(args, cache, root):
    env = dict(os.environ, JAXFIL_CACHE_DIR=cache, OPENBLAS_NUM_THREADS="1",
               PYTHONPATH=root + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env.pop("JAXFIL_NO_CACHE", None)
    load = os.getloadavg()[0]
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "jaxfil.app.cli", *args], env=env, check=True,
                   stdout=subprocess.DEVNULL, cwd=root)
    return time.perf_counter() - start, load


def _pairs(name, make_args, work, roots):
    """First runs of every tree, then second runs (interleaved: the same load for each)."""
    times = {root: [] for root in roots}
    for k in (1, 2):
        for j, root in enumerate(roots):
            cache = os.path.join(work, f"cache_{name.split()[0]}_{j}")
            wall, load = _timed(make_args(k, j), cache, root)
            times[root].append(wall)
            print(f"{name} [{root}] run {k}: {wall:.1f} s (load average before {load:.1f})",
                  flush=True)
    for root, (first, second) in times.items():
        print(f"{name} [{root}]: second / first = {second / first:.0%}", flush=True)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", choices=("fit", "demo"))
    parser.add_argument("--averages", nargs="*", help="average_*.h5 files for the fit pair")
    parser.add_argument("--n-segments", type=int, default=32)
    parser.add_argument("--compare", help="another source tree, run interleaved with this one")
    args = parser.parse_args()
    print(machine(jax=jax.__version__))
    roots = [ROOT] + ([os.path.abspath(args.compare)] if args.compare else [])
    with tempfile.TemporaryDirectory(prefix="jaxfil_second_") as work:
        if args.only != "fit" or not args.averages:
            _pairs("demo --quick", lambda k, j: ["demo", "--quick", "--no-progress", "--out",
                                                 os.path.join(work, f"demo{k}_{j}")],
                   work, roots)
        if args.only != "demo":
            averages = [os.path.abspath(a) for a in args.averages or sorted(glob.glob(
                os.path.join(work, "demo1_0", "average_*.h5")))]
            _pairs("fit", lambda k, j: ["fit", *averages, "--n-segments", str(args.n_segments),
                                        "--out", os.path.join(work, f"fit{k}_{j}.h5")],
                   work, roots)


if __name__ == "__main__":
    main()
