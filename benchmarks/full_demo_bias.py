"""Where the full demo's heights-high / M-low bias comes from (issue 14 item 5), by elimination.

    python benchmarks/full_demo_bias.py [FOLDER] [--window PX] [--true-geometry]

FOLDER is the output of one ``jaxfil demo`` (full mode; default /tmp/s7/fulldemo): its stored
PIV files (per-frame vectors, measured angles and centres), averages, phase lags and truth, for
the four conditions (1, 3, 5 Hz and the design step's 2 mT, 3 Hz in ``design_2mT_3Hz/``). The
first fit's (h x 3, M; A true) and the four-condition fit's (h x 4, A, M, phase lags) fits,
linearised at the truth with the demo's fit settings (``full_demo_seeds.linear_step``), are
taken on
- (stored) the stored average files and phase lags: the data the demo's fits saw;
- (ideal) each frame's vectors replaced by the true model (the drawing's steady state, N = 40)
  averaged over an image-aligned square of the last pass's window (or ``--window``) at the PIV's
  own positions and flags, with the measured (or, ``--true-geometry``, the true) angles and
  centres, through the demo's average stage, and the true phase lags: what the average and the
  fit's model do on their own (items (a) and (b) of the issue);
and the PIV's error per vector against the ideal one, by distance from the filament's centre
line and from the image border (item (c)). About 5 minutes on the loaded 2-core machine.
"""

import argparse
import os
import sys

import numpy as np

_here = os.path.dirname(os.path.abspath(__file__))
# benchmarks/piv.py and inverse.py would shadow the packages
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _here]
sys.path.insert(0, os.path.dirname(_here))

import h5py  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

import piv  # noqa: E402
from jaxfil import app as APP  # noqa: E402
from jaxfil.app._average import read_average  # noqa: E402
from jaxfil.app._fit import read_phase_lag  # noqa: E402
from jaxfil.app._piv import read_piv  # noqa: E402
from jaxfil.app._shared import case_name, flow, model_filament, steady  # noqa: E402
from piv._field import FLAG_REPLACED, FLAG_VALID  # noqa: E402

sys.path.append(_here)  # after the packages: now only for the shared helpers
from _common import sibling  # noqa: E402

SEEDS = sibling("full_demo_seeds")  # the conditions, the stages and the linearised fit

IMAGING, SETTINGS, N_SEG, P, WINDOW = (SEEDS.IMAGING, SEEDS.SETTINGS, SEEDS.N_SEG, SEEDS.P,
                                      SEEDS.WINDOW)


def load(folder, name):
    """One condition's stored PIV output, stored average (with frames) and truth."""
    fields, geom, params = read_piv(os.path.join(folder, f"piv_{name}.h5"))
    avg, info, _ = read_average(os.path.join(folder, f"average_{name}.h5"))
    with h5py.File(os.path.join(folder, "truth.h5")) as fh:
        truth = {k: np.asarray(fh[f"truth/{name}/{k}"]) for k in ("angles", "centres")}
    used = np.asarray(geom["frame_index"], int)
    return {"fields": fields, "angles": np.asarray(geom["angles"]),
            "centres": np.asarray(geom["centres"]), "footprint": np.asarray(geom["footprint"]),
            "true_angles": truth["angles"][used], "true_centres": truth["centres"][used],
            "dt": float(params["dt"]), "stored": avg, "distance": info["distance"],
            "stored_frames": info["frames"]}


def average(case, fields, frequency):
    """The demo's average stage on ``fields`` (the case's measured angles and centres)."""
    extent = SETTINGS.grid * np.floor((min(IMAGING.shape) / 2 - WINDOW / 2) / SETTINGS.grid)
    avg = APP.average_stage(fields, case["angles"], case["centres"],
                            pixel_size=IMAGING.pixel_size, dt=case["dt"], view=IMAGING.view,
                            frequency=frequency, settings=SETTINGS, extent=extent,
                            length=P["length"], footprint=case["footprint"])
    return avg["average"], avg["frames"], avg["distance"]


cut = SEEDS.cut



def ideal_field(f, angle, centre, state, frequency, dt, window, order=4, pixel_size=None):
    """Frame ``f`` with its vectors replaced by the true model of ``state`` (co-rotating, view
    from below) averaged over an image-aligned square of side ``window`` px (order x order
    Gauss-Legendre) at its own positions (px/frame). ``angle`` is the frame-a angle (deg); the
    vectors turn with the mid-exposure angle. ``pixel_size``: m, default the demo's."""
    pixel = IMAGING.pixel_size if pixel_size is None else float(pixel_size)
    x_g, w_g = np.polynomial.legendre.leggauss(order)
    ox, oy = np.meshgrid(0.5 * window * x_g, 0.5 * window * x_g)
    weights = np.outer(w_g, w_g).ravel() / 4
    a = np.deg2rad(angle + 0.5 * 360.0 * frequency * dt)  # mid-exposure, as average_stage
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    x, y = np.asarray(f.x, float).ravel(), np.asarray(f.y, float).ravel()
    px = np.stack([x[:, None] + ox.ravel()[None], y[:, None] + oy.ravel()[None]], -1)
    co = (px - centre) @ rot  # co-rotating px (view from below: no mirror)
    q = np.concatenate([co.reshape(-1, 2) * pixel,
                        np.full((co.size // 2, 1), float(state.height))], axis=1)
    u = flow(state, q)[:, :2].reshape(len(x), -1, 2)
    u = np.einsum("nqc,q->nc", u, weights) * dt / pixel @ rot.T
    return f.replace(u=u[:, 0].reshape(f.x.shape), v=u[:, 1].reshape(f.x.shape))


def vector_errors(case, ideal, state):
    """Per-vector PIV - ideal (px/frame) with each vector's distance to the centre line and to
    the image border (px)."""
    nodes = np.asarray(state.nodes)[:, :2] / IMAGING.pixel_size
    line = cKDTree(np.concatenate([nodes[i] + (nodes[i + 1] - nodes[i])
                                   * np.linspace(0, 1, 10)[:, None]
                                   for i in range(len(nodes) - 1)]))
    rows = []
    for f, g, ang, c in zip(case["fields"], ideal, case["angles"], case["centres"]):
        ok = np.isin(np.asarray(f.flags), (FLAG_VALID, FLAG_REPLACED)) & np.isfinite(f.u)
        t = np.deg2rad(ang)
        rot = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
        xy = np.column_stack([np.ravel(f.x), np.ravel(f.y)])
        d_line = line.query((xy - c) @ rot)[0]
        h, w = IMAGING.shape
        d_edge = np.min(np.column_stack([xy[:, 0], xy[:, 1], w - 1 - xy[:, 0],
                                         h - 1 - xy[:, 1]]), axis=1)
        # the error along the flow's direction (in the co-rotating frame: radial/azimuthal)
        du = np.column_stack([np.ravel(f.u - g.u), np.ravel(f.v - g.v)])
        gu = np.column_stack([np.ravel(g.u), np.ravel(g.v)])
        ok = ok.ravel()
        rows.append(np.column_stack([du[ok], gu[ok], d_line[ok], d_edge[ok]]))
    return np.concatenate(rows)


def report_errors(name, e):
    du, gu, d_line, d_edge = e[:, :2], e[:, 2:4], e[:, 4], e[:, 5]
    speed = np.linalg.norm(gu, axis=1)
    along = np.sum(du * gu, axis=1) / np.where(speed > 0, speed, 1)
    print(f"  {name}: PIV - ideal per vector, {len(e)} vectors")
    for lo, hi in ((0, 12), (12, 24), (24, 36), (36, 60), (60, 1e9)):
        s = (d_line >= lo) & (d_line < hi)
        if s.sum() < 10:
            continue
        gain = np.sum(along[s] * speed[s]) / np.sum(speed[s] ** 2)
        print(f"    {lo:g}-{hi:g} px from the centre line: rms {np.sqrt(np.mean(du[s] ** 2)):.4f}"
              f" px, mean along the flow {np.mean(along[s]):+.4f} px, gain {gain:+.4f} "
              f"(n {s.sum()})")
    far = d_line >= 36
    for lo, hi in ((0, 24), (24, 48), (48, 1e9)):
        s = far & (d_edge >= lo) & (d_edge < hi)
        if s.sum() < 10:
            continue
        gain = np.sum(along[s] * speed[s]) / np.sum(speed[s] ** 2)
        print(f"    >= 36 px from the line, {lo:g}-{hi:g} px from the border: rms "
              f"{np.sqrt(np.mean(du[s] ** 2)):.4f} px, gain {gain:+.4f} (n {s.sum()})")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", nargs="?", default="/tmp/s7/fulldemo")
    ap.add_argument("--window", type=float, default=WINDOW)
    ap.add_argument("--true-geometry", action="store_true")
    args = ap.parse_args(argv)
    stored, ideal = [], []
    for field, f, h in SEEDS.CONDITIONS:
        design = field != P["field"]
        folder = os.path.join(args.folder, "design_2mT_3Hz") if design else args.folder
        name = case_name(f)
        case = load(folder, name)
        state = steady(model_filament(dict(P, field=field), N_SEG), field, f, h, P["viscosity"])
        lag = read_phase_lag(os.path.join(folder, f"average_{name}.h5"))
        stored.append((cut(case["stored"], case["distance"]), case["stored_frames"], lag,
                       field, f, h))
        geo = ("true_angles", "true_centres") if args.true_geometry else ("angles", "centres")
        g = [ideal_field(fl, a, c, state, f, case["dt"], args.window)
             for fl, a, c in zip(case["fields"], case[geo[0]], case[geo[1]])]
        avg_i, frames_i, dist_i = average(case, g, f)
        # the ideal phase lag: the truth, with the measured one's standard error
        ideal.append((cut(avg_i, dist_i), frames_i,
                      piv.PhaseLag(float(state.phase_lag), lag.stderr, lag.per_frame,
                                   lag.n_frames), field, f, h))
        report_errors(f"{name}{' (design, 2 mT)' if design else ''}",
                      vector_errors(case, g, state))
    for what, cases in (("stored averages", stored),
                        (f"ideal vectors ({args.window:g} px window)", ideal)):
        for fit, sel, free, lags in (
                ("first fit (h, M; A true)", slice(0, 3), ("height", "magnetization"), False),
                ("four conditions (h, A, M) + lags", slice(0, 4),
                 ("height", "bending_modulus", "magnetization"), True)):
            names, step, se = SEEDS.linear_step(cases[sel], free, lags)
            print(f"{what}, {fit}: " + ", ".join(
                f"{n} {100 * s:+.2f}% (z {s / e:+.2f})" for n, s, e in zip(names, step, se)),
                flush=True)


if __name__ == "__main__":
    main()
