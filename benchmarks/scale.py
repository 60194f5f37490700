"""frequency_sweep throughput (steady states per second) vs batch size and device count.

    python benchmarks/scale.py [--n-segments 80] [--batch-sizes 8,32,128] [--cpu-devices 1,2,4,8]
                               [--repeat 3] [--no-cpu] [--no-accelerator] [--json out.json]

Each device count runs in its own subprocess (JAX fixes its devices at start-up): CPU runs use
``jax_num_cpu_devices`` fake devices sharing this machine's cores; when an accelerator (GPU) is
visible, a further subprocess runs on 1, 2, 4, ... of the real devices. Two sweeps per batch size:
``below`` (frequencies 0.05..0.9 of the rigid-rod step-out estimate: Newton from the straight rod
converges) and ``across`` (0.05..1.3: items near step-out need the continuation, items above it
fail after the full step budget). Warm time is the best of ``--repeat`` calls; compile is the
first call minus the warm time. The peer is a Python loop of ``jaxfil.steady_state`` calls (one
jitted solve per item, warm) on one device. Timings are wall-clock; no assertions. The script runs
unchanged on a GPU machine.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
_here = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(_here))

from _common import machine  # noqa: E402

PAPER_FILAMENT = dict(length=72.4e-6, radius=2.13e-6, bending_modulus=2.7e-21,
                      magnetization=3.3e-8)
FIELD, HEIGHT, VISCOSITY = 3.44e-3, 11.6e-6, 1e-3
RANGES = {"below": (0.05, 0.9), "across": (0.05, 1.3)}


def _worker(args):
    import jax

    if args.platform == "cpu":
        jax.config.update("jax_platforms", "cpu")
        jax.config.update("jax_num_cpu_devices", args.devices[-1])
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    import jaxfil

    fil = jaxfil.Filament(**PAPER_FILAMENT, n_segments=args.n_segments)
    _, zeta_perp = jaxfil.drag_coefficients(fil.length, fil.radius, HEIGHT, VISCOSITY)
    f_c = float(12 * fil.magnetization * FIELD / (2 * np.pi * zeta_perp * fil.length**2))
    devices = jax.devices()
    rows = []

    def timed(fn):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        first = time.perf_counter() - t0
        warm = []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            out = jax.block_until_ready(fn())
            warm.append(time.perf_counter() - t0)
        return first, min(warm), out

    for n_dev in args.devices:
        for mode in args.modes:
            for size in args.batch_sizes:
                lo, hi = RANGES[mode]
                freqs = jnp.linspace(lo, hi, size) * f_c
                first, warm, sweep = timed(lambda: jaxfil.frequency_sweep(
                    fil, FIELD, freqs, HEIGHT, VISCOSITY, devices=devices[:n_dev]))
                rows.append(dict(kind="sweep", platform=args.platform, device_kind=devices[0]
                                 .device_kind, devices=n_dev, mode=mode, batch=size,
                                 warm_s=warm, compile_s=first - warm,
                                 states_per_s=size / warm,
                                 converged=float(np.mean(np.asarray(sweep.converged)))))
                print(json.dumps(rows[-1]), flush=True)
    if args.peer:
        size = min(args.batch_sizes[0], 16)
        freqs = [jnp.asarray(f) for f in np.linspace(0.05, 0.9, size) * f_c]

        def loop():
            return [jaxfil.steady_state(fil, jnp.asarray(FIELD), f, jnp.asarray(HEIGHT),
                                        jnp.asarray(VISCOSITY), throw=False) for f in freqs]

        first, warm, _ = timed(loop)
        rows.append(dict(kind="peer", platform=args.platform,
                         device_kind=devices[0].device_kind, devices=1, mode="below",
                         batch=size, warm_s=warm, compile_s=first - warm,
                         states_per_s=size / warm, converged=float("nan")))
        print(json.dumps(rows[-1]), flush=True)


def _run(platform_name, devices, args):
    cmd = [sys.executable, os.path.abspath(__file__), "--worker", "--platform", platform_name,
           "--devices", ",".join(map(str, devices)), "--n-segments", str(args.n_segments),
           "--batch-sizes", ",".join(map(str, args.batch_sizes)), "--repeat", str(args.repeat),
           "--modes", ",".join(args.modes)] + (["--peer"] if args.peer_here else [])
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    if platform_name == "cpu":
        env["JAX_PLATFORMS"] = "cpu"
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        print(f"worker {platform_name} {devices} failed:\n{proc.stderr[-3000:]}", file=sys.stderr)
        return []
    return [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]


def _accelerators():
    """(platform, device kind) of every non-CPU device, found in a subprocess so that this process
    never opens the GPU (it would take the memory the worker needs)."""
    code = ("import jax, json; print(json.dumps([(d.platform, d.device_kind) for d in "
            "jax.devices() if d.platform != 'cpu']))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    if proc.returncode != 0:
        return []
    return [tuple(d) for d in json.loads(proc.stdout.strip().splitlines()[-1])]


def _ints(text):
    return [int(v) for v in text.split(",") if v]


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--n-segments", type=int, default=80)
    parser.add_argument("--batch-sizes", type=_ints, default=None,
                        help="default 8,32,128 on CPU, 64,256,1024,4096 on an accelerator")
    parser.add_argument("--cpu-devices", type=_ints, default=[1, 2, 4, 8])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--modes", type=lambda s: s.split(","), default=["below", "across"])
    parser.add_argument("--no-cpu", action="store_true", help="skip the fake-CPU-device runs")
    parser.add_argument("--no-accelerator", action="store_true", help="skip the GPU run")
    parser.add_argument("--json", help="also write the rows to this file")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--platform", default="cpu", help=argparse.SUPPRESS)
    parser.add_argument("--devices", type=_ints, default=[1], help=argparse.SUPPRESS)
    parser.add_argument("--peer", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        args.batch_sizes = args.batch_sizes or [8]
        return _worker(args)

    import jax

    accelerators = [] if args.no_accelerator else _accelerators()
    print(f"machine: {machine()}")
    print(f"jax {jax.__version__}; accelerators: "
          f"{', '.join(sorted({kind for _, kind in accelerators})) or 'none'} "
          f"(x{len(accelerators)}); n_segments = {args.n_segments}")
    rows = []
    if not args.no_cpu:
        sizes = args.batch_sizes or [8, 32, 128]
        for k, n in enumerate(args.cpu_devices):
            run_args = argparse.Namespace(**{**vars(args), "batch_sizes": sizes,
                                             "peer_here": k == 0})
            rows += _run("cpu", [n], run_args)
    if accelerators:
        sizes = args.batch_sizes or [64, 256, 1024, 4096]
        counts = [n for n in (1, 2, 4, 8, 16) if n <= len(accelerators)]
        run_args = argparse.Namespace(**{**vars(args), "batch_sizes": sizes, "peer_here": True})
        rows += _run(accelerators[0][0], counts, run_args)

    print()
    print(f"{'platform':<8} {'device':<22} {'dev':>3} {'mode':<6} {'batch':>5} {'warm s':>9} "
          f"{'compile s':>9} {'states/s':>10} {'vs 1 dev':>8} {'vs loop':>8} {'conv':>5}")
    peer = {r["platform"]: r["states_per_s"] for r in rows if r["kind"] == "peer"}
    one = {(r["platform"], r["mode"], r["batch"]): r["states_per_s"]
           for r in rows if r["kind"] == "sweep" and r["devices"] == 1}
    for r in rows:
        base = one.get((r["platform"], r["mode"], r["batch"]))
        speedup = f"{r['states_per_s'] / base:8.2f}" if base and r["kind"] == "sweep" else " " * 8
        vs_loop = (f"{r['states_per_s'] / peer[r['platform']]:8.1f}"
                   if r["platform"] in peer else " " * 8)
        label = "loop" if r["kind"] == "peer" else r["mode"]
        print(f"{r['platform']:<8} {r['device_kind'][:22]:<22} {r['devices']:>3} {label:<6} "
              f"{r['batch']:>5} {r['warm_s']:>9.4f} {r['compile_s']:>9.2f} "
              f"{r['states_per_s']:>10.1f} {speedup} {vs_loop} {r['converged']:>5.2f}")
    if args.json:
        tmp = args.json + ".tmp"
        with open(tmp, "w") as f:
            json.dump(dict(machine=machine(), rows=rows), f, indent=1)
        os.replace(tmp, args.json)


if __name__ == "__main__":
    main()
