"""Why the determined M's SE next to a held A was ~2x its scatter (issue 14, s7).

    python benchmarks/marginal_se.py run OUT.jsonl [SEED ...] [--store DIR]
    python benchmarks/marginal_se.py draw OUT.jsonl [--out PNG]

``run``: per seed of the image-level calibration (tests/test_calibration_images.py; PIV output
from ``DIR/piv_<seed>.pkl`` as /tmp/a14/run_seeds.py wrote them, default /tmp/a14/piv_store),
the joint (h, A, M) fit, and: M's SE conditional on the held A, the union SE (the larger
half-width of the union of conditional intervals over sqrt(q), reported before) and the
likelihood-weighted marginal one (now reported), A's profile with M re-fitted along it (the
ridge), and, where M is determined, M's own profile with A and h re-fitted (A free), which
says where the truth lies on it. ~1 min a seed on a loaded 2-core machine.
``draw``: the figures (default docs/gallery/m_marginal.png) and the table of figures.

    python benchmarks/marginal_se.py reread SEEDS.jsonl [MORE.jsonl ...] [--first 0 --stop 60]

``reread`` (issue 14, s9; post hoc, no fits): the seeds of ``tests/_calibration_chunk.py run``
(``seed_result`` records A's walked profile), M's SE next to the held A read in other ways
from the same profile: conditional on the held A; the likelihood-weighted marginal flat in
ln A (reported; again with the span's floor raised by 1.5 and 3, to show its dependence on
the span); and three readings of M's profile with A profiled inside its walked range, built
as the fit's union is (``min_t delta_A(t) + ((m - M(t)) / se_c)^2``): its 95 % interval's
width / (2 sqrt(q)), its delta <= 1 interval's half-width, and its sd as a density in M (flat
in M: the plateau's length in ln A does not enter). Then the determined M split by whether
that 95 % interval reaches the step-out limit M_c (the ridge closed by step-out, not by the
data; M_c: the median estimate of the seeds at step-out).
"""

import argparse
import json
import os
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
from step_out_cluster import stored_pipeline  # noqa: E402

import inverse  # noqa: E402
import jaxfil  # noqa: E402


def one_seed(seed, setup, pipeline):
    import equinox as eqx
    import jax.numpy as jnp

    from inverse import _fit

    p, truth = setup["p"], setup["truth"]
    data, frames = pipeline(setup["app"], seed, setup["state"], setup["height"])
    t0 = time.time()
    res = inverse.fit([data], setup["start"], p["field"], [cal.FREQUENCY], p["viscosity"],
                      free=cal.FREE, frames=[frames], **setup["fit_options"])
    names = list(res.names)
    i_a, i_m = names.index("bending_modulus"), names.index("magnetization")
    marginal = res.context.get("marginal") or {}
    rec = {"seed": seed, "wall_s": time.time() - t0, "truth": truth, "names": names,
           "determined": {k: np.asarray(v).tolist() for k, v in res.determined.items()},
           "at_step_out": list(res.context["at_step_out"]),
           "M": res.params["magnetization"], "A": res.params["bending_modulus"],
           "h": float(res.params["height"][0]),
           "se": {k: np.asarray(v).tolist() for k, v in res.stderr.items()},
           "ci_M": list(res.ci["magnetization"]),
           "ci_A": list(res.profile_ci.get("bending_modulus", (None, None))),
           "marginal": {k: np.asarray(v).tolist() for k, v in marginal.items()}}
    pa = res.profiles.get("bending_modulus")
    if pa is not None:
        rec["A_profile"] = {"values": pa.values.tolist(), "delta": np.asarray(pa.delta).tolist(),
                            "M": np.asarray(pa.fitted[:, i_m]).tolist(),
                            "h": np.asarray(pa.fitted[:, 0]).tolist()}
    if res.determined["magnetization"] and not res.determined["bending_modulus"]:
        # M's own profile, A released: the held problem with A's hold lifted
        ctx = res.context
        problem, model, options = ctx["problem"], ctx["model"], ctx["options"]
        free_index = list(model.free_index)
        full_m = free_index[i_m]
        hold = jnp.asarray(problem.hold).at[free_index[i_a]].set(False)
        theta_hat = np.asarray(ctx["theta_full"])
        base = eqx.tree_at(lambda q: (q.theta_fixed, q.hold), problem,
                           (jnp.asarray(theta_hat), hold))
        grid = np.sort(np.append(res.params["magnetization"] * np.array(
            [0.45, 0.55, 0.65, 0.75, 0.85, 0.93, 1.07, 1.15, 1.25, 1.4]), truth["magnetization"]))
        tr = problem.transform
        thetas = [float(tr.to_theta(jnp.asarray(theta_hat).at[full_m].set(v))[full_m])
                  for v in grid]
        outs, chi2, conv = _fit._scan(base, model, options, theta_hat[free_index], full_m,
                                      np.asarray(thetas), theta_hat[full_m])
        delta = ctx["profile_scale"] * (chi2 - ctx["objective"]) / res.residual_variance
        a_at = [float(np.asarray(tr.to_value(_fit.full_theta(o.theta, pr, model)))
                      [free_index[i_a]]) for o, pr in outs]
        rec["M_profile"] = {"values": grid.tolist(), "delta": delta.tolist(),
                            "converged": conv.tolist(), "A": a_at}
    return rec


def table(records):
    """Per determined-M seed and pooled: error, the three SEs, z rms and coverage."""
    rows = []
    for r in records:
        if not (r["determined"]["magnetization"] and r["marginal"]):
            continue
        i_m, mt = r["names"].index("magnetization"), r["truth"]["magnetization"]
        at = r["truth"]["bending_modulus"]
        err = r["M"] / mt - 1
        se = {k: r["marginal"][f"stderr_{k}"][i_m] / mt for k in ("conditional", "union")}
        se["weighted"] = r["se"]["magnetization"] / mt
        lam = np.nan
        if "M_profile" in r:
            mp = r["M_profile"]
            lam = float(np.interp(1.0, np.asarray(mp["values"]) / mt, mp["delta"]))
        ridge = [np.nan, np.nan]
        if "A_profile" in r:
            a = r["A_profile"]
            ridge = [float(np.interp(0.0, np.log(np.asarray(a["values"]) / r["truth"][
                "bending_modulus"]), np.asarray(a["M"]) / mt)), r["ci_M"][0] / mt]
        rows.append((r["seed"], err, se["conditional"], se["weighted"], se["union"], lam,
                     *ridge))
        print(f"seed {r['seed']}: M error {100 * err:+.1f} %, SE conditional "
              f"{100 * se['conditional']:.1f} %, weighted {100 * se['weighted']:.1f} %, union "
              f"{100 * se['union']:.1f} %; A held at {r['A'] / at:.3g}x, its interval's "
              f"upper end {(r['ci_A'][1] or np.inf) / at:.3g}x; M on the ridge at the true A "
              f"{ridge[0]:.3f}x, its interval's lower end {ridge[1]:.3f}x; delta of M's own "
              f"profile at the truth {lam:.2f}")
    rows = np.asarray(rows)
    if len(rows):
        err = rows[:, 1]
        print(f"{len(rows)} determined M: error mean {100 * err.mean():+.1f} %, sd "
              f"{100 * err.std(ddof=1):.1f} %")
        for k, name in ((2, "conditional"), (3, "weighted"), (4, "union")):
            z = err / rows[:, k]
            print(f"  {name}: median SE {100 * np.median(rows[:, k]):.1f} %, z rms "
                  f"{np.sqrt(np.mean(z**2)):.2f}, 2-SE coverage {np.mean(np.abs(z) <= 2):.2f}")
        print(f"  delta of M's profile at the truth: mean {np.nanmean(rows[:, 5]):.2f} "
              f"(chi-square 1: 1.00), max {np.nanmax(rows[:, 5]):.2f}")
    return rows


def draw(records, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 4, figsize=(17, 3.9))
    for k, r in enumerate(x for x in records if x["determined"]["magnetization"]):
        c, mt, at = f"C{k % 10}", r["truth"]["magnetization"], r["truth"]["bending_modulus"]
        if "A_profile" in r:
            a = r["A_profile"]
            ax[0].semilogx(np.asarray(a["values"]) / at, a["delta"], "o-", color=c, ms=3,
                           label=f"seed {r['seed']}")
            ax[1].semilogx(np.asarray(a["values"]) / at, np.asarray(a["M"]) / mt, "o-", color=c,
                           ms=3)
        if "M_profile" in r:
            mp = r["M_profile"]
            ax[2].plot(np.asarray(mp["values"]) / mt, mp["delta"], "o-", color=c, ms=3)
    q = 3.84
    for a in (ax[0], ax[2]):
        a.axhline(q, color="k", lw=0.5)
    ax[0].axvline(1, color="k", lw=0.5)
    ax[0].set(xlabel="A / A_true (held)", ylabel="delta chi-square", ylim=(-0.3, 8),
              title="A's profile (determined-M seeds)")
    ax[1].axvline(1, color="k", lw=0.5)
    ax[1].axhline(1, color="k", lw=0.5)
    ax[1].set(xlabel="A / A_true", ylabel="M / M_true", title="M along A's profile (the ridge)")
    ax[2].axvline(1, color="k", lw=0.5)
    ax[2].set(xlabel="M / M_true", ylabel="delta chi-square", ylim=(-0.3, 8),
              title="M's own profile (A, h re-fitted)")
    rows = table(records)
    if len(rows):
        x = np.arange(len(rows))
        ax[3].bar(x - 0.27, 100 * rows[:, 2], 0.27, label="conditional on the held A")
        ax[3].bar(x, 100 * rows[:, 3], 0.27, label="likelihood-weighted (now)")
        ax[3].bar(x + 0.27, 100 * rows[:, 4], 0.27, label="union (before)")
        ax[3].plot(x, 100 * np.abs(rows[:, 1]), "k*", label="|error|")
        ax[3].axhline(100 * rows[:, 1].std(ddof=1), color="k", ls=":", label="error sd")
        ax[3].set_xticks(x, [str(int(s)) for s in rows[:, 0]], fontsize=7)
        ax[3].set(xlabel="seed", ylabel="% of M_true", title="M's SE per seed")
        ax[3].legend(fontsize=7)
    ax[0].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=90)


Q95 = 3.841458820694124  # chi-square(1) at 0.95


def _linear(x, xp, fp):
    """``fp(xp)`` at ``x``, linear inside, constant past the ends (no extrapolation)."""
    return np.interp(x, xp, fp)


def ridge_profile(t, delta, m_ridge, se_conditional, grid):
    """M's profile with the held coordinate ``t`` profiled inside its walked range, on
    ``grid`` (M values): ``min_t delta(t) + ((m - M(t)) / se_conditional)^2``, the walked
    points joined linearly (the signed root of delta and M in t), zero at its minimum."""
    tt = np.linspace(t[0], t[-1], 2001)
    root = _linear(tt, t, np.sqrt(np.clip(delta, 0.0, None)))
    mm = _linear(tt, t, m_ridge)
    prof = np.min(root[None] ** 2 + ((grid[:, None] - mm[None]) / se_conditional) ** 2, axis=1)
    return prof - prof.min()


def _weighted_se(t, delta, m_ridge, estimate, se_conditional, floor):
    """The fit's likelihood-weighted marginal SE (flat in t from ``floor``)."""
    from inverse._fit import RidgeProfile, _ridge_second_moment

    keep = t >= floor - 1e-9
    if keep.sum() < 2:
        return np.nan
    values = np.stack([t[keep], m_ridge[keep]], axis=1)
    prof = RidgeProfile(t[keep], delta[keep], values, False, bool(delta[keep][-1] > Q95))
    second = _ridge_second_moment(prof, np.array([t[keep][np.argmin(delta[keep])], estimate]))
    return float(np.sqrt(se_conditional**2 + second[1, 1]))


def reread(paths, seeds):
    """Post hoc readings of the determined M's SE on stored calibration seeds (see module)."""
    records = {}
    for path in paths:
        for line in open(path):
            r = json.loads(line)
            if r["seed"] in seeds:
                records[r["seed"]] = r
    records = [records[k] for k in sorted(records)]
    step_out = [r["magnetization"]["estimate"] for r in records
                if r["magnetization"].get("at_step_out")]
    m_c = float(np.median(step_out)) if step_out else 0.0
    print(f"{len(records)} seeds; M at step-out in {len(step_out)}, M_c (their median) "
          f"{m_c:.4g} A m")
    rows = []
    for r in records:
        m = r["magnetization"]
        prof = r.get("profiles", {}).get("bending_modulus")
        if m["held"] or prof is None or prof.get("fitted") is None:
            continue
        i_m = r["names"].index("magnetization")
        fitted = np.asarray(prof["fitted"], float)
        t, delta = np.log(np.asarray(prof["values"], float)), np.asarray(prof["delta"], float)
        ok = (np.isfinite(delta) & np.all(np.isfinite(fitted), axis=1)
              & np.asarray(prof["converged"], bool))
        order = np.argsort(t[ok])
        t, delta, m_ridge = t[ok][order], delta[ok][order], fitted[ok, i_m][order]
        est, se_c, se_w = m["estimate"], m["se_conditional"], m["se"]
        truth = est - m["z"] * se_w
        grid = est + np.linspace(-8.0, 8.0, 4001) * max(se_w, se_c, m["se_union"])
        dm = ridge_profile(t, delta, m_ridge, se_c, grid)
        lo_q, hi_q = grid[dm <= Q95].min(), grid[dm <= Q95].max()
        lo_1, hi_1 = grid[dm <= 1.0].min(), grid[dm <= 1.0].max()
        w = np.exp(-dm / 2)
        row = {"seed": r["seed"], "truth": truth, "estimate": est, "conditional": se_c,
               "weighted": se_w, "union": m["se_union"],
               "weighted, floor +1.5": _weighted_se(t, delta, m_ridge, est, se_c, t[0] + 1.5),
               "weighted, floor +3": _weighted_se(t, delta, m_ridge, est, se_c, t[0] + 3.0),
               "profile 95 % width / 2 sqrt(q)": (hi_q - lo_q) / (2 * np.sqrt(Q95)),
               "profile delta <= 1 half-width": (hi_1 - lo_1) / 2,
               "profile sd, flat in M": float(np.sqrt(np.sum(w * (grid - est) ** 2) / w.sum())),
               "interval": (lo_q, hi_q), "open_to_step_out": bool(lo_q <= 1.1 * m_c),
               "recomputed weighted": _weighted_se(t, delta, m_ridge, est, se_c, t[0]),
               "delta at the truth": float(np.interp(truth, grid, dm))}
        rows.append(row)
        print(f"seed {row['seed']:2d}: error {100 * (est / truth - 1):+6.1f} %, SE (% of the "
              f"truth) conditional {100 * se_c / truth:.1f}, weighted {100 * se_w / truth:.1f} "
              f"(recomputed {100 * row['recomputed weighted'] / truth:.1f}), profile interval "
              f"[{lo_q / truth:.2f}, {hi_q / truth:.2f}] x the truth"
              f"{', reaches step-out' if row['open_to_step_out'] else ''}")
    keys = ("conditional", "weighted", "weighted, floor +1.5", "weighted, floor +3", "union",
            "profile 95 % width / 2 sqrt(q)", "profile delta <= 1 half-width",
            "profile sd, flat in M")
    for label, sel in (("all determined M", rows),
                       ("ridge closed by the data", [x for x in rows
                                                     if not x["open_to_step_out"]]),
                       ("ridge open to step-out", [x for x in rows if x["open_to_step_out"]])):
        if not sel:
            continue
        truth = np.asarray([x["truth"] for x in sel])
        err = np.asarray([x["estimate"] for x in sel]) - truth
        inside = [x["interval"][0] <= x["truth"] <= x["interval"][1] for x in sel]
        print(f"{label}: {len(sel)}, error mean {100 * np.mean(err / truth):+.1f} % (sd "
              f"{100 * np.std(err / truth, ddof=1) if len(sel) > 1 else np.nan:.1f} %), truth "
              f"inside the profile interval in {sum(inside)}, delta at the truth mean "
              f"{np.mean([x['delta at the truth'] for x in sel]):.2f}")
        for k in keys:
            se = np.asarray([x[k] for x in sel])
            z = err / se
            print(f"  {k:32s} median SE {100 * np.median(se / truth):5.1f} %, z mean "
                  f"{np.mean(z):+.2f}, rms {np.sqrt(np.mean(z**2)):.2f}, 2-SE coverage "
                  f"{np.mean(np.abs(z) <= 2):.3f}")
    return rows


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("action", choices=("run", "draw", "reread"))
    parser.add_argument("jsonl", nargs="+" if "reread" in sys.argv[1:2] else None)
    parser.add_argument("--first", type=int, default=0)
    parser.add_argument("--stop", type=int, default=60)
    parser.add_argument("seeds", nargs="*", type=int,
                        default=[21, 35, 58, 26, 54, 42, 29, 55, 38, 50])
    parser.add_argument("--store", default="/tmp/a14/piv_store")
    parser.add_argument("--out", default=os.path.join(os.path.dirname(_here), "docs", "gallery",
                                                      "m_marginal.png"))
    if "reread" in sys.argv[1:2]:
        parser.set_defaults(seeds=[])
        args, _ = parser.parse_known_args()
        reread(args.jsonl, range(args.first, args.stop))
        return
    args = parser.parse_args()
    if args.action == "run":
        jaxfil.enable_compilation_cache()
        print(machine())
        setup = cal._setup()
        pipeline = stored_pipeline(args.store)
        for seed in args.seeds:
            rec = one_seed(seed, setup, pipeline)
            with open(args.jsonl, "a") as fh:
                fh.write(json.dumps(rec) + "\n")
            print(f"seed {seed}: {rec['wall_s']:.0f} s", flush=True)
    records = [json.loads(line) for line in open(args.jsonl)]
    draw(records, args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
