"""Is the quick demo's 3 Hz height bias (+1.0 +- 0.3 %) in the PIV or in the rest? (issue 14)

    python benchmarks/height_bias.py run OUT.jsonl FIRST STOP [--store DIR] [--piv VARIANT ...]
    python benchmarks/height_bias.py run OUT.jsonl FIRST STOP --store DIR --variants-only
        --piv VARIANT ... [--fit depth]             # the stored seeds through other PIV / fits
    python benchmarks/height_bias.py summary OUT.jsonl[,MORE.jsonl] [--store DIR]

``run``: for each seed FIRST..STOP-1 of the image-level calibration (tests/test_calibration_images.py:
``app.synthesize`` of the quick demo's 3 Hz, the demo's PIV stage), h is fitted alone (A and M at
the truth, the frames covariance, as the 1 Hz study of session 12) from
- ``piv``: the PIV's co-rotating average (the calibration's data),
- ``ideal``: the same frames' vectors replaced by the true model averaged over the last pass's
  24 px image-aligned window at the PIV's own positions, flags, angles and centres, through the
  same average and fit,
- each ``--piv`` variant: the same images (stored) through another PIV, same average and fit:
  ``iterate3``, ``iterate6`` (the last pass repeated to 3 or 6 passes of 24 px, Scarano 2002),
  ``passes-48-32-24`` (an intermediate pass), ``linear`` (zero-padded correlation), ``cubic``,
  ``parabolic``, ``predictor-true48`` / ``predictor-point`` (the last pass on the true flow
  averaged over the first pass's 48 px windows or at points, instead of the first pass),
- with ``--fit depth``: ``piv`` and ``ideal`` fitted with the depth-of-correlation weight.
One JSON line a seed (appended: a stopped run keeps its seeds). With ``--store`` each seed's
images, masks and PIV output are kept there (``seed_N.pkl``), and re-used by later runs, so the
variants are paired with the demo's PIV on the same images, and the per-vector PIV and ideal
displacements at the fit's nodes (``vectors_N.npz``) are written for ``summary``.

``summary``: the errors' means and SEs over the seeds, their paired differences, and the
per-vector gain of the PIV along the true flow (PIV displacement regressed on the ideal one,
through the origin), overall, by ideal displacement and by distance from the filament, its SE
from the scatter of the per-seed gains.
README, "Uncertainties of the fits", gives the figures. ~8 s a seed (PIV and two fits) on the
2-core AMD EPYC at load ~6; a PIV variant ~3 s more.
"""

import argparse
import dataclasses
import json
import os
import pickle
import sys

import numpy as np

_here = os.path.dirname(os.path.abspath(__file__))
# benchmarks/piv.py and inverse.py would shadow the packages
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _here]
sys.path.insert(0, os.path.dirname(_here))
sys.path.insert(0, os.path.join(os.path.dirname(_here), "tests"))

from scipy.spatial import cKDTree  # noqa: E402

import inverse  # noqa: E402
import jaxfil  # noqa: E402
import piv  # noqa: E402
from piv._field import FLAG_REPLACED, FLAG_VALID  # noqa: E402

sys.path.append(_here)  # after the packages: now only for the shared helpers
from _common import sibling  # noqa: E402

REPEATED = sibling("repeated_piv_error")  # the calibration's setup and one-pass helper
# The demo's two-pass PIV before session 13's three passes: the baseline that the README's
# variants table pairs with and that the stored seeds (--store) hold; its sequences use it too.
REPEATED.SETTINGS = dataclasses.replace(REPEATED.SETTINGS, window=(48, 24), step=(24, 12))
SETUP, APP, P, STATE = REPEATED.SETUP, REPEATED.APP, REPEATED.P, REPEATED.STATE
IMAGING, SETTINGS, N_SEG, F, DT = (REPEATED.IMAGING, REPEATED.SETTINGS, REPEATED.N_SEG,
                                   REPEATED.F, REPEATED.DT)
H_TRUE = SETUP["height"]
LAST_WINDOW = float(np.atleast_1d(SETTINGS.window)[-1])
TRUE_FILAMENT = jaxfil.Filament(P["length"], P["radius"], P["bending_modulus"],
                                P["magnetization"], n_segments=N_SEG)

# PIV variants on the stored images: piv.correlate's keywords over the demo's own
VARIANTS = {
    "cubic": dict(deformation_order=3),
    "parabolic": dict(subpixel="parabolic"),
    "iterate3": dict(window=(48, 24, 24, 24), step=(24, 12, 12, 12)),
    "linear": dict(correlation="linear"),
    "iterate6": dict(window=(48,) + (24,) * 6, step=(24,) + (12,) * 6),
    "passes-48-32-24": dict(window=(48, 32, 24), step=(24, 16, 12)),
}


def piv_run(seed, store):
    """The PIV stage's output of one calibration seed (the images of ``app.synthesize``), with
    its frames and masks (``pairs``);
    from ``store`` when it holds the seed."""
    path = None if store is None else os.path.join(store, f"seed_{seed}.pkl")
    if path is not None and os.path.exists(path):
        with open(path, "rb") as f:
            return pickle.load(f)
    # app.synthesize's sequence: its initial angle drawn from the seed
    out = REPEATED.sequence(float(np.random.default_rng(seed).uniform(0, 180)), seed)
    assert len(out["pairs"]) == len(out["fields"])
    if path is not None:
        tmp = path + ".tmp"
        with open(tmp, "wb") as f:
            pickle.dump(out, f)
        os.replace(tmp, path)
    return out


def average(run, fields):
    """The calibration's average of ``fields`` (the run's frames), nodes next to the filament out."""
    extent = SETTINGS.grid * np.floor((min(IMAGING.shape) / 2 - LAST_WINDOW / 2) / SETTINGS.grid)
    avg = APP.average_stage(fields, run["angles"], run["centres"], pixel_size=IMAGING.pixel_size,
                            dt=DT, view=IMAGING.view, frequency=F, settings=SETTINGS,
                            extent=extent, length=P["length"], footprint=run["footprint"])
    cut = APP.near_cutoff(SETTINGS.window, IMAGING.pixel_size)
    data, _ = APP.exclude_near_filament(avg["average"], avg["distance"], cut)
    return data, avg


# Fit variants on the same averages: the model with the demo's depth-of-correlation weight
# (the images' amplitude exp(-8 dz^2 / dof^2), squared in the correlation: sd dof / sqrt(32))
FITS = {"depth": dict(depth_of_correlation=IMAGING.depth_of_field / np.sqrt(32.0))}


def fit_height(data, frames, **options):
    """h alone (A, M at the truth), the frames covariance: (h, se) in m."""
    res = inverse.fit([data], TRUE_FILAMENT, P["field"], [F], P["viscosity"], free=("height",),
                      initial={"height": [H_TRUE]}, frames=[frames], **SETUP["fit_options"],
                      **options)
    return float(res.params["height"][0]), float(res.stderr["height"][0])


def ideal_fields(run):
    bias = sibling("full_demo_bias")
    return [bias.ideal_field(f, a, c, STATE, F, DT, LAST_WINDOW, pixel_size=IMAGING.pixel_size)
            for f, a, c in zip(run["fields"], run["angles"], run["centres"])]


# The last pass on a true predictor (the first pass's grid, its validation and replacement
# kept): the true flow averaged over the first pass's 48 px windows (what the first pass
# measures at best), or at points (a predictor without the first pass's smoothing).
PREDICTORS = {"predictor-true48": 48.0, "predictor-point": 1.0}


def variant_fields(run, variant):
    if variant in PREDICTORS:
        (w0, w1), (s0, s1) = SETTINGS.window, SETTINGS.step
        out = []
        for (a, b, m), angle, centre in zip(run["pairs"], run["angles"], run["centres"]):
            first = REPEATED._correlate_pass(a, b, m, w0, s0, None, 0.5)
            true = sibling("full_demo_bias").ideal_field(
                first, angle, centre, STATE, F, DT, PREDICTORS[variant],
                pixel_size=IMAGING.pixel_size)
            out.append(REPEATED._correlate_pass(a, b, m, w1, s1, true, 0.5))
        return out
    options = dict(window=SETTINGS.window, step=SETTINGS.step)
    options.update(VARIANTS[variant])
    return [piv.correlate(a, b, mask=m, **options) for a, b, m in run["pairs"]]


def node_vectors(run, fields, ideal, avg, data):
    """Per valid vector within the averaging radius of a fitted node: co-rotating PIV and ideal
    displacements (px/frame), distance to the filament footprint (px), frame index."""
    sense = 1.0 if IMAGING.view == "below" else -1.0
    angles = np.asarray(run["angles"], float) + sense * 0.5 * 360.0 * F * DT
    px = avg["average_px"]
    kept = np.isfinite(np.asarray(data.u)).ravel()
    nodes = np.column_stack([np.ravel(px.x), np.ravel(px.y)])[kept]
    near_node = cKDTree(nodes)
    foot = cKDTree(np.asarray(run["footprint"], float))
    rows = []
    for k, (f, g, ang, c) in enumerate(zip(fields, ideal, angles, run["centres"])):
        ok = (np.isin(np.asarray(f.flags), (FLAG_VALID, FLAG_REPLACED))
              & np.isfinite(f.u) & np.isfinite(f.v)).ravel()
        t = np.deg2rad(ang)
        rot = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
        co = (np.column_stack([np.ravel(f.x), np.ravel(f.y)]) - c) @ rot
        d_node, _ = near_node.query(co)
        sel = ok & (d_node <= SETTINGS.radius)
        meas = np.column_stack([np.ravel(f.u), np.ravel(f.v)]) @ rot
        true = np.column_stack([np.ravel(g.u), np.ravel(g.v)]) @ rot
        d_fil, _ = foot.query(co)
        rows.append(np.column_stack([meas[sel], true[sel], d_fil[sel], np.full(sel.sum(), k)]))
    return np.concatenate(rows)


def run(args):
    for seed in range(args.first, args.stop):
        r = piv_run(seed, args.store)
        ideal = ideal_fields(r)
        out = {"seed": seed}
        cases = [] if args.variants_only and not args.fit else [("piv", r["fields"]), ("ideal", ideal)]
        for name, fields in cases + [(v, variant_fields(r, v)) for v in args.piv]:
            data, avg = average(r, fields)
            h, se = fit_height(data, avg["frames"])
            out[name] = {"error": h / H_TRUE - 1, "se": se / H_TRUE}
            for fit in args.fit if name in ("piv", "ideal") else []:
                h, se = fit_height(data, avg["frames"], **FITS[fit])
                out[f"{name}+{fit}"] = {"error": h / H_TRUE - 1, "se": se / H_TRUE}
            if args.store is not None and name != "ideal":
                vec = node_vectors(r, fields, ideal, avg, data)
                np.savez(os.path.join(args.store, f"vectors_{name}_{seed}.npz"), rows=vec)
        with open(args.out, "a") as f:
            f.write(json.dumps(out) + "\n")
        print(seed, " ".join(f"{k} {100 * v['error']:+.2f} %" for k, v in out.items()
                             if k != "seed"), flush=True)


def mean_se(x):
    x = np.asarray(x, float)
    return x.mean(), x.std(ddof=1) / np.sqrt(len(x))


def gain(rows):
    """Least-squares gain of the PIV along the true flow, PIV = g * ideal, through the origin."""
    meas, true = rows[:, 0:2], rows[:, 2:4]
    return np.sum(meas * true) / np.sum(true * true)


def summary(args):
    merged = {}  # OUT may be several files, comma-separated: their cases merged by seed
    for path in args.out.split(","):
        for line in open(path):
            r = json.loads(line)
            merged.setdefault(r["seed"], {}).update(r)
    lines = [merged[k] for k in sorted(merged)]
    seeds = [r["seed"] for r in lines]
    print(f"{len(lines)} seeds ({min(seeds)}-{max(seeds)})")
    names = sorted({k for r in lines for k in r if k != "seed"}, key=lambda k: (k != "piv", k))
    for k in names:
        e = 100 * np.array([r[k]["error"] for r in lines if k in r])
        m, s = mean_se(e)
        print(f"  h error, {k}: {m:+.2f} +- {s:.2f} % (sd {e.std(ddof=1):.2f} %, n {len(e)})")
    for k in names:
        if k == "piv":
            continue
        d = 100 * np.array([r["piv"]["error"] - r[k]["error"] for r in lines
                            if k in r and "piv" in r])
        m, s = mean_se(d)
        print(f"  paired piv - {k}: {m:+.2f} +- {s:.2f} % (sd {d.std(ddof=1):.2f} %)")
    if args.store is None:
        return
    for k in ["piv"] + [n for n in names if n not in ("piv", "ideal")]:
        per_seed = {}
        for seed in seeds:
            path = os.path.join(args.store, f"vectors_{k}_{seed}.npz")
            if os.path.exists(path):
                per_seed[seed] = np.load(path)["rows"]
        if not per_seed:
            continue
        print(f"  per-vector gain of {k} along the true flow ({len(per_seed)} seeds, "
              f"{sum(len(v) for v in per_seed.values())} vectors; SE from the seeds' scatter):")

        def report(label, pick):
            g = [gain(v[pick(v)]) for v in per_seed.values() if pick(v).sum() > 10]
            n = sum(int(pick(v).sum()) for v in per_seed.values())
            m, s = mean_se(g)
            pooled = gain(np.concatenate([v[pick(v)] for v in per_seed.values()]))
            print(f"    {label}: {m:.4f} +- {s:.4f} (pooled {pooled:.4f}, {n} vectors)")

        report("all", lambda v: np.ones(len(v), bool))
        if k != "piv":  # paired with the demo's PIV on the same images and vectors
            base = {s: np.load(os.path.join(args.store, f"vectors_piv_{s}.npz"))["rows"]
                    for s in per_seed}
            m, s = mean_se([gain(per_seed[q]) - gain(base[q]) for q in per_seed])
            print(f"    gain - the demo PIV's, paired: {m:+.4f} +- {s:.4f}")
        # per seed, h's error against the gain (all vectors, and those 45-80 px from the
        # filament, where h's sensitivity lies): the slope is h's sensitivity to a uniform gain,
        # the intercept the error left at gain 1
        for label, pick in (("all", lambda v: np.ones(len(v), bool)),
                            ("45-80 px", lambda v: (v[:, 4] >= 45) & (v[:, 4] < 80))):
            both = [(gain(v[pick(v)]), merged[s][k]["error"]) for s, v in per_seed.items()
                    if k in merged[s]]
            g, e = np.array(both).T
            design = np.column_stack([np.ones_like(g), g - 1])
            coef, *_ = np.linalg.lstsq(design, e, rcond=None)
            resid = e - design @ coef
            cov = np.linalg.inv(design.T @ design) * (resid @ resid) / (len(e) - 2)
            print(f"    h error = {100 * coef[0]:+.2f} +- {100 * np.sqrt(cov[0, 0]):.2f} % + "
                  f"({coef[1]:.2f} +- {np.sqrt(cov[1, 1]):.2f}) x (gain {label} - 1) over the "
                  f"seeds (corr {np.corrcoef(g, e)[0, 1]:.2f})")
        far = lambda v: (v[:, 4] >= 45) & (v[:, 4] < 80)  # noqa: E731
        report("45-80 px from the filament", far)
        if k != "piv":
            m, s = mean_se([gain(per_seed[q][far(per_seed[q])]) - gain(base[q][far(base[q])])
                            for q in per_seed])
            print(f"    gain 45-80 px - the demo PIV's, paired: {m:+.4f} +- {s:.4f}")
        speed = lambda v: np.hypot(v[:, 2], v[:, 3])  # noqa: E731
        for lo, hi in ((0, 0.05), (0.05, 0.1), (0.1, 0.15), (0.15, 0.2), (0.2, 0.3), (0.3, 9)):
            report(f"ideal |d| {lo:g}-{hi:g} px", lambda v, lo=lo, hi=hi:
                   (speed(v) >= lo) & (speed(v) < hi))
        for lo, hi in ((0, 45), (45, 60), (60, 80), (80, 1e9)):
            report(f"{lo:g}-{hi:g} px from the filament", lambda v, lo=lo, hi=hi:
                   (v[:, 4] >= lo) & (v[:, 4] < hi))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mode", choices=("run", "summary"))
    ap.add_argument("out")
    ap.add_argument("first", type=int, nargs="?", default=0)
    ap.add_argument("stop", type=int, nargs="?", default=40)
    ap.add_argument("--store", default=None)
    ap.add_argument("--piv", nargs="+", default=[], choices=sorted(VARIANTS) + sorted(PREDICTORS))
    ap.add_argument("--fit", nargs="+", default=[], choices=sorted(FITS))
    ap.add_argument("--variants-only", action="store_true",
                    help="only the --piv variants (with --fit: the base cases' fit variants)")
    args = ap.parse_args(argv)
    if args.store is not None:
        os.makedirs(args.store, exist_ok=True)
    (run if args.mode == "run" else summary)(args)


if __name__ == "__main__":
    main()
