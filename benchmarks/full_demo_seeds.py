"""Is the full demo's "heights high, M low" a systematic or seed 0's draw? (issue 14 item 5)

    python benchmarks/full_demo_seeds.py SEED [SEED ...] [--stored FOLDER] [--out DIR]

For each seed the full demo's four conditions (3.44 mT at 1, 3, 5 Hz and the design step's
2 mT, 3 Hz; 30 double frames of 288 x 288 px, N = 40, the demo's seeds, imaging, PIV, average
and phase lags) are drawn and measured by the demo's own stage functions; ``--stored`` takes
seed 0's from a finished ``jaxfil demo`` folder instead. Then the fits, linearised at the truth
(the demo's fit settings: the window model at the centroids, near-filament nodes left out):
- the first fit's (h x 3, M) with A at the truth (flow only),
- the four-condition fit's (h x 4, A, M) with the phase lags,
each as the Gauss-Newton step from the truth (in ln of each parameter) with its sandwich
standard error (the frames covariance of the flow rows, the phase lags' own variance), and z.
One line per seed and fit; with ``--out`` an .npz per seed. Each seed costs about 4 minutes
(images and PIV) on the loaded 2-core machine.
"""

import argparse
import os
import sys

import jax
import numpy as np

_here = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _here]
sys.path.insert(0, os.path.dirname(_here))

import jaxfil  # noqa: E402
import piv  # noqa: E402
from inverse import _fit  # noqa: E402
from jaxfil import app as APP  # noqa: E402
from jaxfil.app._average import read_average  # noqa: E402
from jaxfil.app._demo import PHASE_ANGLE_ACCURACY  # noqa: E402
from jaxfil.app._fit import read_phase_lag  # noqa: E402
from jaxfil.app._images import synthesize  # noqa: E402
from jaxfil.app._shared import case_name, model_filament, steady  # noqa: E402

IMAGING, SETTINGS, N_SEG, OPTIONS = APP.demo_settings(False)
P = dict(APP.FILAMENT_0)
WINDOW = float(np.atleast_1d(SETTINGS.window)[-1])
FIT_OPTIONS = dict(window=WINDOW * IMAGING.pixel_size,
                   averaging_radius=SETTINGS.radius * IMAGING.pixel_size,
                   window_order=OPTIONS["window_order"])
#: (field T, frequency Hz, height m) of the full demo's four conditions (the last: the design's)
CONDITIONS = [(P["field"], f, h) for f, h in zip(APP.DEMO_FREQUENCIES, APP.DEMO_HEIGHTS)] + \
    [(2.0e-3, 3.0, 11.6e-6)]


def cut(avg, distance):
    return APP.exclude_near_filament(avg, distance,
                                     APP.near_cutoff(SETTINGS.window, IMAGING.pixel_size))[0]


def acquire(seed_stream, field, f, h):
    """One condition through the demo's images, PIV and average stages: (data, frames, lag)."""
    st = steady(model_filament(dict(P, field=field), N_SEG), field, f, h, P["viscosity"])
    seq = synthesize(st, f, IMAGING, seed_stream, P["length"])
    res = APP.piv_stage(seq.frames, times=seq.times, settings=SETTINGS, progress=False)
    used = res["frame_index"]
    field_phase = piv.physical_angle(seq.angles, IMAGING.view) + float(st.phase_lag)
    extent = SETTINGS.grid * np.floor((min(IMAGING.shape) / 2 - WINDOW / 2) / SETTINGS.grid)
    avg = APP.average_stage(res["fields"], res["angles"], res["centres"],
                            pixel_size=IMAGING.pixel_size, dt=seq.dt, view=IMAGING.view,
                            frequency=f, settings=SETTINGS, length=P["length"], extent=extent,
                            footprint=res["footprint"], field_phase=field_phase[used],
                            angle_accuracy=PHASE_ANGLE_ACCURACY)
    return cut(avg["average"], avg["distance"]), avg["frames"], avg["phase_lag"]


def demo_streams(seed):
    """The seeds the demo gives its three measured conditions and the design's one."""
    return [int(s) for s in np.random.SeedSequence(seed).generate_state(3)] + \
        [int(np.random.SeedSequence([seed, 1]).generate_state(1)[0])]


def stored(folder):
    """Seed 0's four conditions from a finished full-demo folder."""
    out = []
    for field, f, h in CONDITIONS:
        sub = folder if field == P["field"] else os.path.join(folder, "design_2mT_3Hz")
        path = os.path.join(sub, f"average_{case_name(f)}.h5")
        avg, info, _ = read_average(path)
        out.append((cut(avg, info["distance"]), info["frames"], read_phase_lag(path)))
    return out


def linear_step(cases, free, with_lags):
    """Gauss-Newton step from the truth (ln of each free parameter) and its sandwich SE."""
    fil = jaxfil.Filament(P["length"], P["radius"], P["bending_modulus"], P["magnetization"],
                          n_segments=N_SEG)
    prep = _fit.prepare([c[0] for c in cases], fil, [c[3] for c in cases],
                        [c[4] for c in cases], P["viscosity"], free=free,
                        initial={"height": np.asarray([c[5] for c in cases])},
                        phase_lags=[c[2] for c in cases] if with_lags else None,
                        **FIT_OPTIONS)

    def residuals(t):
        return _fit.joint_residuals(t, (prep.problem, prep.model))[0]

    r = np.asarray(residuals(prep.theta0))
    jac = np.asarray(jax.jacfwd(residuals)(prep.theta0))
    bread = np.linalg.inv(jac.T @ jac)
    step = -bread @ jac.T @ r
    k = len(cases)
    n_flow = k * 2 * max(len(d.points) for d in prep.datas)
    meat = _fit._frames_meat(jac, k, prep.datas, [c[1] for c in cases])[0]
    lag_rows = jac[n_flow:n_flow + k]  # the phase lags: independent, their own SE
    meat = meat + lag_rows.T @ lag_rows
    se = np.sqrt(np.diag(bread @ meat @ bread))
    names = [f"h{c[4]:g}Hz{'' if c[3] == P['field'] else '@2mT'}" for c in cases]
    names += [{"bending_modulus": "A", "magnetization": "M"}[n] for n in free if n != "height"]
    return names, step, se


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("seeds", nargs="*", type=int, default=[1])
    ap.add_argument("--stored", default=None, help="seed 0's full-demo folder")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    runs = ([("0 (stored)", None)] if args.stored else []) + [(str(s), s) for s in args.seeds]
    for label, seed in runs:
        if seed is None:
            measured = stored(args.stored)
        else:
            measured = [acquire(s, field, f, h)
                        for s, (field, f, h) in zip(demo_streams(seed), CONDITIONS)]
        cases = [m + c for m, c in zip(measured, CONDITIONS)]
        record = {}
        for what, sel, free, lags in (
                ("first fit (h, M; A true)", slice(0, 3), ("height", "magnetization"), False),
                ("four conditions (h, A, M) + lags", slice(0, 4),
                 ("height", "bending_modulus", "magnetization"), True)):
            names, step, se = linear_step(cases[sel], free, lags)
            record[what] = np.stack([step, se])
            print(f"seed {label}, {what}: " + ", ".join(
                f"{n} {100 * s:+.2f}% (z {s / e:+.2f})" for n, s, e in zip(names, step, se)),
                flush=True)
        if args.out:
            os.makedirs(args.out, exist_ok=True)
            np.savez(os.path.join(args.out, f"seed_{label.split()[0]}.npz"),
                     **{k.split()[0]: v for k, v in record.items()})


if __name__ == "__main__":
    main()
