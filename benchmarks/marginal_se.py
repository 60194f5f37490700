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


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("action", choices=("run", "draw"))
    parser.add_argument("jsonl")
    parser.add_argument("seeds", nargs="*", type=int,
                        default=[21, 35, 58, 26, 54, 42, 29, 55, 38, 50])
    parser.add_argument("--store", default="/tmp/a14/piv_store")
    parser.add_argument("--out", default=os.path.join(os.path.dirname(_here), "docs", "gallery",
                                                      "m_marginal.png"))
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
