"""Why the image-level fits of M cluster at 0.38-0.40 x the truth (issue 14): the step-out limit.

    python benchmarks/step_out_cluster.py [SEED ...] [--store DIR] [--out PNG]

For each seed of the image-level calibration (tests/test_calibration_images.py; its PIV output
read from ``DIR/piv_<seed>.pkl`` when there, as /tmp/a14/run_seeds.py wrote them, else images
and PIV are run), the joint (h, A, M) fit with the frames covariance, and:
- A's profile (delta chi-square against A, M and h re-fitted) and M along it (the A-M ridge),
- the step-out limit M_c(A) at the fitted h: the smallest M with a steady state (bisection of
  ``jaxfil.steady_state``), against which the fit's M sits,
- delta chi-square along M at the held A (only h re-fitted) and M's own profile (A and h
  re-fitted), which the fit reports when it ends at step-out,
- the fit from a start at the truth instead of the demo's (A 2x, M 0.6x).
Prints the figures and draws them (``--out``, default docs/gallery/m_step_out.png). ~1 min a
seed with the PIV stored, on a loaded 2-core machine.
"""

import argparse
import os
import pickle
import sys
import time

import numpy as np

_here = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _here]
sys.path.insert(0, os.path.dirname(_here))
sys.path.insert(0, os.path.join(os.path.dirname(_here), "tests"))
sys.path.append(_here)  # for _common, after the packages

import test_calibration_images as cal  # noqa: E402
from _common import machine  # noqa: E402

import inverse  # noqa: E402
import jaxfil  # noqa: E402


def stored_pipeline(store):
    """``cal._pipeline`` reading the PIV stage's output from ``store`` where it is there."""
    run = cal._pipeline

    def pipeline(app, seed, state, height):
        path = os.path.join(store or "", f"piv_{seed}.pkl")
        if not (store and os.path.exists(path)):
            return run(app, seed, state, height)
        with open(path, "rb") as fh:
            piv_out = pickle.load(fh)
        imaging, settings, _, _ = app.demo_settings(True)
        length = app.FILAMENT_0["length"]
        window = np.atleast_1d(settings.window)[-1]
        extent = settings.grid * np.floor((min(imaging.shape) / 2 - window / 2) / settings.grid)
        avg = app.average_stage(piv_out["fields"], piv_out["angles"], piv_out["centres"],
                                pixel_size=imaging.pixel_size,
                                dt=imaging.dt(cal.FREQUENCY, length), view=imaging.view,
                                frequency=cal.FREQUENCY, settings=settings, extent=extent,
                                length=length, footprint=piv_out["footprint"],
                                centrelines=piv_out["centrelines"])
        cut = app.near_cutoff(settings.window, imaging.pixel_size)
        data, _ = app.exclude_near_filament(avg["average"], avg["distance"], cut)
        return data, avg["frames"]

    return pipeline


def step_out_m(setup, bending_modulus, height, lo=0.05, hi=3.0, steps=20):
    """Smallest M (x the truth) with a steady state at A and h: bisection."""
    p, truth = setup["p"], setup["truth"]
    n_seg = setup["start"].n_segments

    def exists(m):
        fil = jaxfil.Filament(p["length"], p["radius"], bending_modulus,
                              m * truth["magnetization"], n_segments=n_seg)
        return bool(jaxfil.steady_state(fil, p["field"], cal.FREQUENCY, height, p["viscosity"],
                                        throw=False).converged)

    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if exists(mid) else (mid, hi)
    return hi


def one_seed(seed, setup, pipeline):
    p, truth = setup["p"], setup["truth"]
    data, frames = pipeline(setup["app"], seed, setup["state"], setup["height"])

    def fit(start):
        return inverse.fit([data], start, p["field"], [cal.FREQUENCY], p["viscosity"],
                           free=cal.FREE, frames=[frames], **setup["fit_options"])

    t0 = time.time()
    res = fit(setup["start"])
    wall = time.time() - t0
    names = list(res.names)
    i_h, i_a, i_m = (names.index(n) for n in ("height[0]", "bending_modulus", "magnetization"))
    pa = res.profiles["bending_modulus"]
    h_fit = float(res.params["height"][0])
    a_fit = float(res.params["bending_modulus"])
    out = {"seed": seed, "wall_s": wall, "message": res.message,
           "at_step_out": res.context.get("at_step_out", ()),
           "gaussian": res.context.get("at_step_out_gaussian", {}),
           "A": a_fit / truth["bending_modulus"], "M": float(res.params["magnetization"])
           / truth["magnetization"], "h": h_fit / truth["height"],
           "A_profile": (pa.values / truth["bending_modulus"], pa.delta,
                         pa.fitted[:, i_m] / truth["magnetization"]),
           "M_ci": [None if v is None else v / truth["magnetization"]
                    for v in res.ci["magnetization"]]}
    a_grid = truth["bending_modulus"] * np.geomspace(0.01, 30, 9)
    out["step_out"] = (a_grid / truth["bending_modulus"],
                       np.asarray([step_out_m(setup, a, h_fit) for a in a_grid]))
    if "magnetization" in res.profiles:
        pm = res.profiles["magnetization"]
        out["M_profile"] = (pm.values / truth["magnetization"], pm.delta,
                            pm.fitted[:, i_a] / truth["bending_modulus"])
        m0 = float(res.params["magnetization"])
        grid = m0 * np.array([0.97, 0.99, 1.0, 1.01, 1.03, 1.1, 1.25, 1.5, 2.0, 2.6])
        at_a = inverse.profile_likelihood(res, "magnetization", grid)
        out["M_at_held_A"] = (grid / truth["magnetization"], at_a.delta)
    start = jaxfil.Filament(p["length"], p["radius"], truth["bending_modulus"],
                            truth["magnetization"], n_segments=setup["start"].n_segments)
    res_t = fit(start)
    out["from_truth"] = {"A": float(res_t.params["bending_modulus"]) / truth["bending_modulus"],
                         "M": float(res_t.params["magnetization"]) / truth["magnetization"],
                         "at_step_out": res_t.context.get("at_step_out", ())}
    report = inverse.fit([data], setup["start"], p["field"], [cal.FREQUENCY], p["viscosity"],
                         free=cal.FREE, frames=[frames], undetermined="report",
                         **setup["fit_options"])
    out["unconstrained"] = {"A": float(report.params["bending_modulus"])
                            / truth["bending_modulus"],
                            "M": float(report.params["magnetization"]) / truth["magnetization"],
                            "code_message": report.message.split(";")[0], "i_h": i_h}
    return out


def draw(results, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(13, 3.8))
    for k, r in enumerate(results):
        c = f"C{k}"
        a, d, m = r["A_profile"]
        ax[0].semilogx(a, d, "o-", color=c, label=f"seed {r['seed']}")
        ax[1].semilogx(a, m, "o-", color=c)
        ax[1].semilogx(*r["step_out"], ":", color=c)
        if "M_profile" in r:
            ax[2].plot(r["M_profile"][0], r["M_profile"][1], "o-", color=c)
            ax[2].plot(r["M_at_held_A"][0], r["M_at_held_A"][1], "x--", color=c)
    q = 3.84
    ax[0].axhline(q, color="k", lw=0.5)
    ax[0].axvline(1, color="k", lw=0.5)
    ax[0].set(xlabel="A / A_true (held)", ylabel="delta chi-square (frames-scaled)",
              title="A's profile", ylim=(-0.5, 12))
    ax[1].axhline(1, color="k", lw=0.5)
    ax[1].set(xlabel="A / A_true", ylabel="M / M_true",
              title="M along A's profile; dotted: step-out M_c(A)")
    ax[2].axhline(q, color="k", lw=0.5)
    ax[2].axvline(1, color="k", lw=0.5)
    ax[2].set(xlabel="M / M_true", ylabel="delta chi-square", xlim=(0.3, 1.6), ylim=(-0.5, 12),
              title="M's profile (o, A free) and at the held A (x)")
    ax[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("seeds", nargs="*", type=int, default=[23, 24, 25, 27])
    parser.add_argument("--store", default="/tmp/a14/piv_store")
    parser.add_argument("--out", default=os.path.join(os.path.dirname(_here), "docs", "gallery",
                                                      "m_step_out.png"))
    args = parser.parse_args()
    jaxfil.enable_compilation_cache()
    print(machine())
    setup = cal._setup()
    pipeline = stored_pipeline(args.store)
    results = []
    for seed in args.seeds:
        r = one_seed(seed, setup, pipeline)
        results.append(r)
        u = r["unconstrained"]
        print(f"seed {seed} ({r['wall_s']:.0f} s): unconstrained fit A {u['A']:.3g}x M "
              f"{u['M']:.4f}x ({u['code_message']}); held fit A {r['A']:.3g}x M {r['M']:.4f}x "
              f"h {r['h']:.4f}x; step-out M_c at the fitted A, h "
              f"{np.interp(np.log(r['A']), np.log(r['step_out'][0]), r['step_out'][1]):.4f}x; "
              f"at step-out {r['at_step_out']}, M 95% profile interval {r['M_ci']}, the "
              f"Gaussian reading it replaced {r['gaussian']}; from the truth: "
              f"{r['from_truth']}", flush=True)
        a, d, m = r["A_profile"]
        print("   A's profile: " + ", ".join(f"A {x:.3g}x d {y:.2f} M {z:.3f}x"
                                             for x, y, z in zip(a, d, m)))
        if "M_profile" in r:
            print("   M's profile: " + ", ".join(f"M {x:.3f}x d {y:.2f} A {z:.3g}x"
                                                 for x, y, z in zip(*r["M_profile"])))
            print("   M at the held A: " + ", ".join(f"M {x:.3f}x d {y:.2f}"
                                                     for x, y in zip(*r["M_at_held_A"])))
    draw(results, args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
