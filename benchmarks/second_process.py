"""Compile once per machine (issue 16, item 1): a first and a second `jaxfil demo --quick` and
`jaxfil fit`, each in a new process, with one fresh cache folder per pair.

    python benchmarks/second_process.py [--only fit|demo] [--averages A1.h5 A2.h5 ...]

Without ``--averages`` the fit pair fits the averages the first demo wrote (N = 32, as the
demo). Prints the wall time of each run, the load average before it and the second's share of
the first. A second run loads the compiled programs (JAX's persistent cache) and the joint fit's
exported program (``jaxfil._cache.exported_jit``) that the first stored.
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


def _timed(args, cache):
    env = dict(os.environ, JAXFIL_CACHE_DIR=cache, OPENBLAS_NUM_THREADS="1",
               PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env.pop("JAXFIL_NO_CACHE", None)
    load = os.getloadavg()[0]
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "jaxfil.app.cli", *args], env=env, check=True,
                   stdout=subprocess.DEVNULL)
    return time.perf_counter() - start, load


def _pair(name, make_args, work):
    cache = os.path.join(work, f"cache_{name}")
    times = []
    for k in (1, 2):
        wall, load = _timed(make_args(k), cache)
        times.append(wall)
        print(f"{name} run {k}: {wall:.1f} s (load average before {load:.1f})", flush=True)
    print(f"{name}: second / first = {times[1] / times[0]:.0%}", flush=True)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", choices=("fit", "demo"))
    parser.add_argument("--averages", nargs="*", help="average_*.h5 files for the fit pair")
    parser.add_argument("--n-segments", type=int, default=32)
    args = parser.parse_args()
    print(machine(jax=jax.__version__))
    with tempfile.TemporaryDirectory(prefix="jaxfil_second_") as work:
        if args.only != "fit" or not args.averages:
            _pair("demo --quick", lambda k: ["demo", "--quick", "--no-progress", "--out",
                                             os.path.join(work, f"demo{k}")], work)
        if args.only != "demo":
            averages = args.averages or sorted(glob.glob(os.path.join(work, "demo1",
                                                                      "average_*.h5")))
            _pair("fit", lambda k: ["fit", *averages, "--n-segments", str(args.n_segments),
                                    "--out", os.path.join(work, f"fit{k}.h5")], work)


if __name__ == "__main__":
    main()
