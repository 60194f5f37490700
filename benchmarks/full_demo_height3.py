"""The full demo's 3 Hz height over seeds, and where on the averaged field its bias sits
(issue 14 item 5).

    python benchmarks/full_demo_height3.py SEED [SEED ...] [--condition K] [--noise-free]

For each seed the full demo's condition K (default 1: 3.44 mT, 3 Hz; 0 and 2: 1 and 5 Hz; 3: the
design's 2 mT, 3 Hz) is drawn and measured by the demo's stages (``full_demo_seeds.acquire``:
the demo's seed streams, 30 double frames of 288 x 288 px) and its height fitted alone,
linearised at the truth (A and M at the truth, the demo's fit settings), on all nodes the fit
uses and on those within the quick demo's reach (|x|, |y| <= 96 px, its 224 px frames' grid),
with the frames-covariance SE. ``--noise-free``: image noise 0 and a slab of zero depth (every
tracer in the focal plane). About 1.5 minutes per seed on the loaded 2-core machine.
"""

import argparse
import dataclasses
import os
import sys

import numpy as np

_here = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _here]
sys.path.insert(0, os.path.dirname(_here))

sys.path.append(_here)  # only for the shared helpers
from _common import sibling  # noqa: E402

SEEDS = sibling("full_demo_seeds")

QUICK_REACH = 96.0  # px: the quick demo's grid half-width (224 px frames)


def within(data, reach_px):
    """The field with the nodes beyond ``reach_px`` (px, in x or y) left out (NaN)."""
    far = np.maximum(np.abs(np.asarray(data.x)), np.abs(np.asarray(data.y))) > \
        reach_px * SEEDS.IMAGING.pixel_size * (1 + 1e-9)
    return data.replace(u=np.where(far, np.nan, data.u), v=np.where(far, np.nan, data.v))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("seeds", nargs="+", type=int)
    ap.add_argument("--condition", type=int, default=1)
    ap.add_argument("--noise-free", action="store_true")
    args = ap.parse_args(argv)
    if args.noise_free:
        SEEDS.IMAGING = dataclasses.replace(SEEDS.IMAGING, noise=0.0, depth=1e-9)
    field, f, h = SEEDS.CONDITIONS[args.condition]
    rows = []
    for seed in args.seeds:
        stream = SEEDS.demo_streams(seed)[args.condition]
        angle = float(np.random.default_rng(stream).uniform(0, 180))
        data, frames, lag = SEEDS.acquire(stream, field, f, h)
        out = []
        for reach in (np.inf, QUICK_REACH):
            _, step, se = SEEDS.linear_step([(within(data, reach), frames, lag, field, f, h)],
                                            ("height",), False)
            out += [step[0], se[0]]
        rows.append(out)
        print(f"seed {seed} ({f:g} Hz, {1e3 * field:g} mT, initial angle {angle:.0f} deg): "
              f"h {100 * out[0]:+.2f} % (SE {100 * out[1]:.2f}) on all nodes, "
              f"{100 * out[2]:+.2f} % (SE {100 * out[3]:.2f}) within {QUICK_REACH:g} px",
              flush=True)
    rows = np.asarray(rows)
    for j, what in ((0, "all nodes"), (2, f"within {QUICK_REACH:g} px")):
        x, z = rows[:, j], rows[:, j] / rows[:, j + 1]
        print(f"{len(rows)} seeds, {what}: mean h error {100 * x.mean():+.2f} +- "
              f"{100 * x.std(ddof=1) / np.sqrt(len(x)):.2f} %, sd {100 * x.std(ddof=1):.2f} %, "
              f"mean z {z.mean():+.2f}, z rms {np.sqrt(np.mean(z ** 2)):.2f}")


if __name__ == "__main__":
    main()
