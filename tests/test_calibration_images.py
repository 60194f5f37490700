"""Image-level calibration of the joint fit's standard errors: the demo's pipeline (synthetic
images -> PIV -> co-rotating average with its per-frame stack -> joint fit of (h, A, M) with the
correlation-aware covariance) at quick settings, repeated over seeds with known truth.

One frequency, 3 Hz at the paper's 11.6 um: one fit shape, so the whole run compiles one fit
program. A is not determined there by the in-plane flow (it is held and bounded by its profile),
and in ~45 % of the seeds M ends at the step-out limit, where it is reported by its own profile
interval (tests/test_inverse_step_out.py). Each seed gives three 95 % statements (h's and a
determined M's 2-SE intervals, A's and a held M's profile intervals): 60 seeds give 180, the sd
of a calibrated coverage sqrt(0.95 * 0.05 / 180) = 0.016, so the band 0.95 +- 0.04 is 2.5 sd;
the ~95 determined estimates give a z rms with sd ~1 / sqrt(2 * 95) = 0.073 (band 1.0 +- 0.15:
2 sd) and a 2-SE coverage with sd 0.022 (1.8 sd). The default suite has no fast version:
one seed costs ~15 s of images and PIV and ~30 s of fits (the held A's profile walk), so 10
seeds would be several minutes.

Measured (README, "Uncertainties of the fits"): NOT calibrated. Before issue 14's centroids (40
seeds): h coverage 0.70 and z rms 1.85, M 0.85 and 1.40. With the model at the centroids and the
frames covariance (60 seeds): h 0.82 and 2.05 (its bias gone: mean error -0.5 % against +1.1 %),
M 0.88 and 1.69; with the repeated-error scale of the frames covariance (post hoc on those
seeds) h 0.87 and 1.25, M 0.95 and 1.29, pooled 0.90 and 1.37. Four seeds of 60 have h 13-21 %
low with residuals 3.5-7.7 times the frames' scatter, three of seeds 60-76 22-26 % high: traced
to field-edge nodes seen by 2-3 of the 8 frames, now masked by the average stage (min_frames,
half the frames). With that (main 925d9ed), over seeds 0-59 (run once, issue 14 session s5-a14;
`_calibration_chunk.py merge ... --seeds 0 60`): 60 of 60 converged, A held in 59; h coverage
0.967, z mean +0.17, z rms 1.03 (error +0.9 %, sd 4.1 %, median SE 3.9 %); M 0.90, -0.70, 1.18;
pooled over the 120 determined estimates 0.925 and 1.148: inside the bands, the z rms by 0.002,
so the test is expected to pass at its edge (the figures are the chunk runs of seed_result, not
one run of this test). M alone is not calibrated (the A-M ridge). The h error that the frames
do not see repeats in every frame at the sequence's orientation and comes from the PIV vectors
(README "Where h's remaining scatter comes from"; the average and the fit's window model
reproduce ideal vectors to 0.1 %).

M's cluster at 0.376-0.399 x the truth (23 of those 59 seeds, z -1.4 ... -2.3) is the step-out
limit of the fitted state (README "M at the step-out limit"); the fit now reports M there by its
profile, bounded below by step-out (session s6-a14, main 57bdaba + this branch, run once by
chunks of seed_result: seeds 21-59 without 28, 30, 37, 48 from their stored PIV output, average
and fit re-run, and 0-14 through the whole pipeline; 50 seeds, not one pytest run, not the
test's 60): 50 of 50 converged; h 2-SE coverage 0.980, z mean +0.05, z rms 1.08 (error +0.5 %,
sd 3.9 %, median SE 3.6 %); A held in 49 (truth inside its profile interval in 49), seed 10's A
"determined" at 7 x (z +3.3, M held, unbounded); M at step-out in 22, its profile interval
holds the truth in 22 of 22 (the Gaussian reading it replaced: coverage 0.77, z mean -1.75,
rms 1.77); M determined in 27: coverage 1.000, z mean +0.11, z rms 0.51 (error +6.9 %, sd
14.2 %, median SE 28.7 %: its SE, marginal over A's profile, is too wide: conservative, not
calibrated). Pooled: the 78 determined estimates 0.974 / 0.99, all 150 statements 0.987: inside
the bands, the statements at the conservative edge (0.99). The same seeds read as before
(the Gaussian M at step-out): M 0.898 / -0.72 / 1.24, pooled 100 estimates 0.930 / 1.20.

The others' SE next to a held component is now the likelihood-weighted marginal along its
profile, not the union's larger half-width (session s7-a14, the same 50 seeds run again, 21-59
from their stored PIV output and 0-14 whole, by chunks of seed_result; the same fits: 50 of 50
converged, h's and M's errors as above): h 0.980 / +0.06 / 1.12; M determined in 27: coverage
1.000, z mean +0.25, z rms 0.68 (median SE 18.0 %, was 28.7 %; error sd 14.2 %): still
conservative, ~1.5x, not calibrated; its SE conditional on the held A would give 0.926 / 1.40
(too small). Seed 10's A ("determined") z +4.2. Pooled: the 78 determined estimates 0.974 /
1.09, all 150 statements 0.987: inside the bands. ``seed_result`` records the conditional and
the union SEs too (``se_conditional``, ``se_union``), and A's walked profile (``profiles``:
held values, delta, every free component re-fitted there) for post hoc readings
(``python benchmarks/marginal_se.py reread``).

One run on one code version (session s9-c14: main ae0f019 plus that record, seeds 0-59 each
through the whole pipeline by one ``_calibration_chunk.py run``, 21 min at load ~6-7): 60 of 60
converged; A held in 60, truth inside its profile interval in 60; h 2-SE coverage 0.883, z
mean +0.47, z rms 1.21 (error +1.9 %, sd 4.2 %, median SE 3.5 %): h alone is outside the
bands, biased high; M at step-out in 28, truth inside its profile interval in 27; M determined
in 32: coverage 1.000, z mean +0.06, z rms 0.67 (error +3.9 %, sd 11.4 %, median SE 17.9 %:
conservative). Pooled over the 92 determined estimates 0.924 / 1.06 and all 180 statements
0.956: every assertion below holds, but the pooled z rms is h's too-small SE averaged with M's
too-large one, not a calibration of either (README "Uncertainties of the fits"). Seeds 60-99
on the same code: h 1.000 / +0.02 / 1.03; over the 100 seeds h 0.930 / +0.29 / 1.14 (error
+1.3 +- 0.4 %), M determined in 52: 1.000 / +0.21 / 0.65, pooled 0.954 / 1.00 (152), all 300
statements 0.973. Not the filament drawing of 77b492c: the 100 seeds with the drawing before it
give h +1.45 % against +1.30 % (difference -0.15 +- 0.37 %). With each image's noise from its
own streams (session s12-e14, main db91a98 + 3263248, seeds 0-99, one run): h 0.920 / +0.14 /
1.14 (error +0.8 +- 0.4 %), M determined in 61: 1.000 / +0.25 / 0.64, pooled 0.944 / 1.10
(162), all 300 statements 0.970; main db91a98 on the old noise, the same seeds: ae0f019's figures
again; paired, h new - old -0.55 +- 0.57 %, the two draws' mean +1.04 +- 0.27 %.
"""

import numpy as np
import pytest

import inverse
import jaxfil

N_SEEDS = 60
FREQUENCY = 3.0
FREE = ("height", "bending_modulus", "magnetization")


def _pipeline(app, seed, state, height, frequency=FREQUENCY, with_average=False):
    """Images -> PIV -> co-rotating average of one seed, as ``run_demo`` runs them; the average
    with the nodes next to the filament left out (as the demo's fit stage) and its frame stack
    (with ``with_average``, also ``average_stage``'s whole dict: the line integrals)."""
    imaging, settings, _, _ = app.demo_settings(True)
    seq = app.synthesize(state, frequency, imaging, seed, app.FILAMENT_0["length"])
    res = app.piv_stage(seq.frames, times=seq.times, settings=settings, progress=False)
    window = np.atleast_1d(settings.window)[-1]
    extent = settings.grid * np.floor((min(imaging.shape) / 2 - window / 2) / settings.grid)
    avg = app.average_stage(res["fields"], res["angles"], res["centres"],
                            pixel_size=imaging.pixel_size, dt=seq.dt, view=imaging.view,
                            frequency=frequency, settings=settings, extent=extent,
                            length=app.FILAMENT_0["length"], footprint=res["footprint"],
                            centrelines=res["centrelines"])
    cut = app.near_cutoff(settings.window, imaging.pixel_size)
    data, _ = app.exclude_near_filament(avg["average"], avg["distance"], cut)
    return (data, avg["frames"], avg) if with_average else (data, avg["frames"])


def _setup():
    """The truth, the true steady state, the demo's start and the fit options (shared by the
    seeds and by ``benchmarks``-style scripts that run seed chunks)."""
    from jaxfil import app
    from jaxfil.app._shared import model_filament, steady

    imaging, settings, n_seg, options = app.demo_settings(True)
    p = dict(app.FILAMENT_0)
    height = dict(zip(app.DEMO_FREQUENCIES, app.DEMO_HEIGHTS))[FREQUENCY]
    truth = {"height": height, "bending_modulus": p["bending_modulus"],
             "magnetization": p["magnetization"]}
    state = steady(model_filament(p, n_seg), p["field"], FREQUENCY, height, p["viscosity"])
    # The demo's starting point: A twice, M 0.6 times the truth.
    start = jaxfil.Filament(p["length"], p["radius"], 2 * p["bending_modulus"],
                            0.6 * p["magnetization"], n_segments=n_seg)
    fit_options = dict(window=np.atleast_1d(settings.window)[-1] * imaging.pixel_size,
                       averaging_radius=settings.radius * imaging.pixel_size,
                       window_order=options["window_order"])
    return dict(app=app, p=p, height=height, truth=truth, state=state, start=start,
                fit_options=fit_options)


def seed_result(seed, setup, at_centroids=True):
    """One seed's fit: ``{"seed", "converged", name: {"estimate", "z", "z_independent",
    "held", "interval", "inside"}}``. ``at_centroids=False`` drops the average's centroids
    (the model at the grid nodes with the disk's uniform moments: the fit before issue 14)."""
    app, p, truth = setup["app"], setup["p"], setup["truth"]
    data, frames = _pipeline(app, seed, setup["state"], setup["height"])
    if not at_centroids:
        data = data.replace(centroid=None, spread=None)
    res = inverse.fit([data], setup["start"], p["field"], [FREQUENCY], p["viscosity"],
                      free=FREE, frames=[frames], **setup["fit_options"])
    se_independent = dict(zip(res.names, res.frame_correlation["stderr_independent"]))
    record = res.frame_correlation
    ratio = dict(zip(res.names, np.asarray(record.get("residual_se_ratio", []), float).tolist()))
    out = {"seed": seed, "converged": bool(res.converged),
           "repeated_error": float(record.get("repeated_error", np.nan))}
    # with a held component: the SE conditional on the held values and the union's (reported
    # before issue 14's s7), next to the likelihood-weighted marginal one the fit reports
    marginal = res.context.get("marginal") or {}
    compare = {k: dict(zip(res.names, np.asarray(v, float).tolist()))
               for k, v in marginal.items()}
    for name in FREE:
        component = name + ("[0]" if name == "height" else "")
        if not np.all(res.determined[name]):
            lo, hi = res.profile_ci[component]
            ok = (lo is None or lo <= truth[name]) and (hi is None or truth[name] <= hi)
            out[name] = {"held": True, "interval": (lo, hi), "inside": bool(ok),
                         "estimate": float(np.ravel(res.params[name])[0]),
                         "at_step_out": component in res.context.get("at_step_out", ())}
            if out[name]["at_step_out"]:  # the Gaussian reading the fit no longer gives
                est, se = res.context["at_step_out_gaussian"][component]
                out[name]["z_gaussian"] = (est - truth[name]) / se
            continue
        est = float(np.ravel(res.params[name])[0])
        out[name] = {"held": False, "estimate": est,
                     "z": (est - truth[name]) / float(np.ravel(res.stderr[name])[0]),
                     # conditional on a held A
                     "z_independent": (est - truth[name]) / se_independent[component],
                     "se": float(np.ravel(res.stderr[name])[0]),
                     **{k.replace("stderr", "se"): v[component] for k, v in compare.items()},
                     "residual_se_ratio": ratio.get(component, float("nan"))}
    # the held components' walked profiles (held value, delta, the others re-fitted there, SI)
    # for post hoc readings of the others' uncertainty
    out["profiles"] = {k: {"values": np.asarray(pr.values, float).tolist(),
                           "delta": np.asarray(pr.delta, float).tolist(),
                           "converged": np.asarray(pr.converged, bool).tolist(),
                           "fitted": None if pr.fitted is None
                           else np.asarray(pr.fitted, float).tolist()}
                       for k, pr in (res.profiles or {}).items()}
    out["names"] = list(res.names)
    return out


def summarise(results):
    """Print the per-parameter figures; return the pooled (coverage, z rms, n estimates,
    n converged, coverage of every 95 % statement, their number).

    Per parameter: the determined estimates' 2-SE coverage and z; the held ones' (A not
    determined, M at the step-out limit) profile intervals and how often they hold the truth;
    for M at step-out also the Gaussian reading the fit used to give there (``z_gaussian``).
    The last pooled figure counts each determined estimate's 2-SE interval and each held
    component's 95 % profile interval as one statement that holds the truth or not."""
    converged = sum(r["converged"] for r in results)
    print(f"\n{len(results)} seeds, {converged} converged")
    pooled, statements = [], []
    for name in FREE:
        held = [r[name] for r in results if r[name]["held"]]
        inside = [x["inside"] for x in held]
        step_out = [x for x in held if x.get("at_step_out")]
        if held:
            print(f"{name}: held in {len(held)} ({len(step_out)} at the step-out limit), truth "
                  f"inside the profile interval in {sum(inside)}")
            statements += inside
        z_gauss = np.asarray([x["z_gaussian"] for x in step_out if "z_gaussian" in x])
        if z_gauss.size:
            print(f"{name} at step-out, the Gaussian reading replaced: 2-SE coverage "
                  f"{np.mean(np.abs(z_gauss) <= 2):.3f}, z mean {z_gauss.mean():+.2f}, rms "
                  f"{np.sqrt(np.mean(z_gauss**2)):.2f} over {z_gauss.size}")
        for key in ("z", "z_independent"):
            v = np.asarray([r[name][key] for r in results if not r[name]["held"]])
            if v.size:
                print(f"{name} ({key}): {v.size} determined, 2-SE coverage "
                      f"{np.mean(np.abs(v) <= 2):.3f}, z mean {v.mean():+.2f}, "
                      f"rms {np.sqrt(np.mean(v**2)):.2f}")
                if key == "z":
                    pooled.append(v)
                    statements += list(np.abs(v) <= 2)
        d = [r[name] for r in results if not r[name]["held"] and "se" in r[name]]
        if len(d) > 1:
            # the truth is estimate - z SE: the error relative to it, against the SEs
            est, se = (np.asarray([x[k] for x in d]) for k in ("estimate", "se"))
            truth = est - np.asarray([x["z"] for x in d]) * se
            err = est / truth - 1
            print(f"{name}: error mean {100 * err.mean():+.1f} % (sd {100 * err.std(ddof=1):.1f} "
                  f"%), median SE {100 * np.median(se / truth):.1f} %")
    pooled = np.concatenate(pooled) if pooled else np.zeros(0)
    cover, rms = np.mean(np.abs(pooled) <= 2), np.sqrt(np.mean(pooled**2))
    print(f"pooled (frames): {pooled.size} determined estimates, coverage {cover:.3f}, z rms "
          f"{rms:.2f}; all {len(statements)} 95 % statements (2-SE and profile intervals): "
          f"{np.mean(statements):.3f} hold the truth")
    return cover, rms, pooled.size, converged, float(np.mean(statements)), len(statements)


@pytest.mark.slow
def test_image_level_calibration_over_seeds():
    setup = _setup()
    results = []
    for seed in range(N_SEEDS):
        results.append(seed_result(seed, setup))
        print(results[-1], flush=True)
    cover, rms, n, converged, statements, n_statements = summarise(results)
    assert converged == N_SEEDS
    # h, A and M per seed each give one 95 % statement (a 2-SE interval where determined, the
    # profile interval where held): 180, the sd of a calibrated coverage 0.016
    assert n_statements == 3 * N_SEEDS
    assert abs(statements - 0.95) <= 0.04
    # the determined estimates (h, and M where not at step-out: ~95): sd of the z rms ~0.07
    assert n >= N_SEEDS
    assert abs(cover - 0.95) <= 0.04
    assert abs(rms - 1.0) <= 0.15
