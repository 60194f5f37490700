"""The demo (``jaxfil demo``): every stage chained on synthetic µPIV images of the paper's
filament 0 (Table 1) with known truth, and a report that sets the fits against the truth.

The stages do the work; this module holds the demo's settings and the order of the stages, and
writes the truth (``truth.h5``) that the report compares with. The design step (full mode, or
``design=True``) records the field's phase (the average stage turns it into the phase lag in
each average file), designs the next condition at the first fit's A and M with the noise
measured from the first fit's frames, measures it through the same stages and fits every
condition jointly with the phase lags.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Callable

import numpy as np

import inverse
import jaxfil
import piv
from jaxfil.io import write_hdf5

from ._average import average_stage, write_average
from ._design_stage import candidates_from, design_stage, write_design
from ._fit import (
    estimate,
    exclude_near_filament,
    fit_stage,
    near_cutoff,
    read_phase_lag,
    write_fit,
)
from ._images import Imaging, synthesize, write_images
from ._mixing_stage import fitted_flux, write_fitted_flux
from ._piv import piv_stage, write_piv
from ._report import design_lines, report_stage
from ._shared import (
    DEMO_FREQUENCIES,
    DEMO_HEIGHTS,
    FILAMENT_0,
    PivSettings,
    StageMissing,
    case_name,
    model_filament,
)
from ._simulate import simulate_stage

__all__ = ["DESIGN_FIELDS", "DESIGN_FREQUENCIES", "demo_settings", "run_demo"]

#: Candidates of the demo's design step: field amplitudes (T) x frequencies (Hz), filament 0,
#: flow and phase lag.
DESIGN_FIELDS = (1.0e-3, 2.0e-3)
DESIGN_FREQUENCIES = (1.0, 3.0)
#: Systematic error (deg) of the measured absolute filament angle in the phase lags: the
#: synthetic images' angle error is a few tenths of a degree.
PHASE_ANGLE_ACCURACY = 0.25


def demo_settings(quick: bool):
    """``(Imaging, PivSettings, n_segments, fit options)`` of the demo.

    ``quick`` (the test suite's size): 8 double frames of 224 x 224 px per frequency, N = 32, and
    a joint fit of (h, A, M). Full: 30 double frames of 288 x 288 px, N = 40, the same fit.
    Both use three-pass PIV (48, 32 then 24 px windows: the intermediate 32 px pass took the 3
    Hz height's bias from the vectors by -0.58 +- 0.12 % paired over 100 seeds, README
    uncertainties; the fit's window model and near cut-off use the last, 24 px, pass) and pool
    the bead chain's profile over each frequency's frames (``pool_beads``: one profile and
    radius for the sequence instead of each frame's noisy own; the beads' saturated interiors
    leave a single frame little of their profile; ~1 s CPU more a frequency). The fit's nuisance
    offsets are off: the angle at mid-exposure is corrected for instead (:func:`average_stage`),
    and with free angle offsets the full fit ended in a wrong minimum (h doubled at 5 Hz, M
    halved). The depth-of-correlation weighting is off too: with these optics (sd 0.53 um) it
    moved the fitted heights by less than 0.4 standard errors, at several times the cost. N = 80
    with all nuisance offsets made the full fit alone take over ten minutes on 2 cores. The
    joint fit's model is averaged over the last PIV window and the averaging disk by
    ``window_order`` = 2 Gauss-Legendre nodes per side (within 0.01 SE rms of a 10 x 10 rule, 4
    model evaluations per node): sampled at the nodes instead, the full demo's fit put h at 1 Hz
    13% (3.4 SE) too high.
    """
    if quick:
        return (Imaging(shape=(224, 224), n_frames=8),
                PivSettings(window=(48, 32, 24), step=(24, 16, 12), pool_beads=True), 32,
                {"free": ("height", "bending_modulus", "magnetization"), "depth": False,
                 "window_order": 2})
    return (Imaging(shape=(288, 288), n_frames=30),
            PivSettings(window=(48, 32, 24), step=(24, 16, 12), pool_beads=True), 40,
            {"free": ("height", "bending_modulus", "magnetization"), "depth": False,
             "window_order": 2})


def run_demo(out_dir="jaxfil-demo", *, quick=False, seed=0, progress=True,
             log: Callable[[str], None] = print, frequencies=DEMO_FREQUENCIES,
             heights=DEMO_HEIGHTS, design=None):
    """The whole pipeline on synthetic µPIV data of filament 0, with a report.

    Steady shapes and flows at 1, 3, 5 Hz -> synthetic double-frame sequences (TIFF) -> mask,
    angles, centre of rotation, PIV -> co-rotating average, line integrals -> height fit ->
    joint (h, A, M) fit -> figures and ``summary.md`` (true vs fitted ± SE).

    **Arguments:**
    - `out_dir`: report folder (created).
    - `quick`: small images, few frames, N = 40 segments (the test suite's size).
    - `seed`: seed of everything random; the same seed gives the same files.
    - `progress`: tqdm progress bars.
    - `log`: where one-line stage messages go.
    - `frequencies`, `heights`: the cases (Hz, m).
    - `design`: after the joint fit, :func:`inverse.design` at its A and M over
      :data:`DESIGN_FIELDS` x :data:`DESIGN_FREQUENCIES` (each condition's noise measured from
      the frames of the average at the nearest frequency, :func:`inverse.measured_noise`, on
      the nodes the fit uses), the recommended condition measured
      (in ``design_<condition>/``) and all conditions fitted jointly with the phase lags; None:
      on in full mode, off in quick mode.

    **Returns:** dict with ``out_dir``, ``summary`` (path), ``timings`` (s per stage),
    ``missing`` (stages that could not run, with the reason) and, with `design`, ``design``:
    the :class:`inverse.DesignResult`, the final ``fit`` (:func:`fit_stage`'s dict), the
    extra condition's ``folder`` and ``label``.
    """
    jaxfil.enable_compilation_cache()  # the demo's programs are compiled once per machine
    os.makedirs(out_dir, exist_ok=True)
    imaging, settings, n_segments, fit_options = demo_settings(quick)
    params = dict(FILAMENT_0)
    freqs = [float(f) for f in frequencies]
    hs = [float(h) for h in heights]
    design = (not quick) if design is None else bool(design)
    timings, missing = {}, {}
    design_extra, design_result = [], {}
    streams = np.random.SeedSequence(seed).generate_state(len(freqs))

    def stage(name):
        timings[name] = time.perf_counter()

    def done(name, message):
        timings[name] = time.perf_counter() - timings[name]
        log(f"[{name}] {message} ({timings[name]:.1f} s)")

    stage("forward")
    sim_path, states = simulate_stage(out_dir, params=params, frequencies=freqs, heights=hs,
                                      n_segments=n_segments, grid_points=25 if quick else 41,
                                      figures=False, progress=progress,
                                      rod_heights=(3e-6, 10e-6, 30e-6),
                                      tracers=not quick)
    done("forward", f"steady states at {', '.join(f'{f:g}' for f in freqs)} Hz -> {sim_path}")

    truth = {"heights": np.asarray(hs), "frequencies": np.asarray(freqs),
             "bending_modulus": params["bending_modulus"],
             "magnetization": params["magnetization"],
             "units": {"heights": "m", "frequencies": "Hz", "bending_modulus": "J m",
                       "magnetization": "A m"},
             "attrs": {"imaging": json.dumps(dataclasses.asdict(imaging)),
                       "piv": json.dumps(dataclasses.asdict(settings)), "seed": int(seed),
                       "quick": bool(quick)}}
    # One co-rotating grid for every frequency: the largest that the image covers at any angle.
    window = np.atleast_1d(settings.window)[-1]
    extent = settings.grid * np.floor((min(imaging.shape) / 2 - window / 2) / settings.grid)

    def acquire(folder, name, f, st, stream, field, truth, tag=""):
        """Images -> PIV -> co-rotating average of one condition, its files in ``folder``;
        the acquisition records the field's direction at each frame (a trigger). ``tag``
        tells its stages' times apart from another condition's at the same frequency."""
        stage(f"images {name}{tag}")
        seq = synthesize(st, f, imaging, stream, params["length"])
        tif = write_images(os.path.join(folder, f"images_{name}.tif"), seq.frames)
        # The field leads the filament's mid-part (the sequence's +x) by the true phase lag.
        field_phase = piv.physical_angle(seq.angles, imaging.view) + float(st.phase_lag)
        truth[name] = {"angles": seq.angles, "centres": seq.centres, "times": seq.times,
                       "field_phase": field_phase,
                       "units": {"angles": "deg", "centres": "px", "times": "s",
                                 "field_phase": "rad"},
                       "attrs": {"dt": seq.dt, "frame_rate": seq.frame_rate, "tiff": tif,
                                 "field": field, "phase_lag": float(st.phase_lag)}}
        done(f"images {name}{tag}", f"{imaging.n_frames} double frames {imaging.shape} -> {tif}")

        stage(f"piv {name}{tag}")
        res = piv_stage(seq.frames, times=seq.times, settings=settings, progress=progress)
        used = res["frame_index"]  # flagged frames are dropped by the stage
        res["times"], res["window"] = seq.times[used], settings.window
        # The PIV window and averaging radius (px) go with the files: `jaxfil fit` reads them.
        case_params = dict(params, field=field, frequency=f, pixel_size=imaging.pixel_size,
                           dt=seq.dt, view=imaging.view, frame_rate=imaging.frame_rate,
                           window=list(np.atleast_1d(settings.window).tolist()),
                           averaging_radius=float(settings.radius))
        piv_path = write_piv(os.path.join(folder, f"piv_{name}.h5"), res, case_params)
        err = np.abs((res["angles"] - seq.angles[used] + 90) % 180 - 90)
        cerr = np.hypot(*(res["centres"] - seq.centres[used]).T)
        truth[name]["attrs"].update(angle_error_max=float(err.max()),
                                    centre_error_max=float(cerr.max()))
        done(f"piv {name}{tag}", f"angle error <= {err.max():.2f} deg, centre error <= "
                            f"{cerr.max():.2f} px -> {piv_path}")

        stage(f"average {name}{tag}")
        avg = average_stage(res["fields"], res["angles"], res["centres"],
                            pixel_size=imaging.pixel_size, dt=seq.dt, view=imaging.view,
                            frequency=f, settings=settings, length=params["length"],
                            extent=extent,
                            footprint=res["footprint"], centrelines=res["centrelines"],
                            # the recorded field phase at frame a (instantaneous exposure)
                            field_phase=field_phase[used],
                            angle_accuracy=PHASE_ANGLE_ACCURACY)
        avg_path = write_average(os.path.join(folder, f"average_{name}.h5"), avg, case_params)
        # What `jaxfil fit` fits: the phase lag as the average file holds it.
        avg["phase_lag"] = lag = read_phase_lag(avg_path)
        truth[name]["attrs"].update(measured_phase_lag=lag.value,
                                    measured_phase_lag_stderr=lag.stderr)
        done(f"average {name}{tag}", f"{avg['average'].shape} co-rotating grid, phase lag "
                                f"{np.rad2deg(lag.value):.2f} ± {np.rad2deg(lag.stderr):.2f} deg "
                                f"(true {np.rad2deg(float(st.phase_lag)):.2f}) -> {avg_path}")
        return avg

    cases = [acquire(out_dir, case_name(f), f, st, int(streams[k]), params["field"], truth)
             for k, (f, st) in enumerate(zip(freqs, states))]
    write_hdf5(os.path.join(out_dir, "truth.h5"), {"truth": truth}, params=params)

    def joint_fit(cases, freqs, start, **more):
        """The fit stage (height fits, joint fit) on the averages of ``cases``."""
        # Tracer images fall off as exp(-8 dz^2 / dof^2); a correlation peak weighs the product
        # of both exposures, exp(-16 dz^2 / dof^2): a Gaussian in z of sd dof / sqrt(32).
        depth = imaging.depth_of_field / np.sqrt(32.0) if fit_options["depth"] else None
        return fit_stage([c["average"] for c in cases], freqs, params=params,
                         n_segments=n_segments, initial=start, free=fit_options["free"],
                         depth_of_correlation=depth, distances=[c["distance"] for c in cases],
                         near_cutoff=near_cutoff(settings.window, imaging.pixel_size),
                         window=window * imaging.pixel_size,
                         averaging_radius=settings.radius * imaging.pixel_size,
                         window_order=fit_options["window_order"],
                         frames=[c["frames"] for c in cases], progress=progress, **more)

    def design_step(first):
        """Design at the first fit's A and M (what a user has), measure the recommended
        condition through the same stages, fit every condition jointly with the phase lags;
        returns the summary's lines."""
        stage("design")
        before = first["joint"]
        guess = {n: float(estimate(before, n)[0][0])
                 for n in ("bending_modulus", "magnetization")}
        fitted_h = estimate(before, "height")[0]
        fil = model_filament(dict(params, **guess), n_segments)
        lags = [c["phase_lag"] for c in cases]
        # The noise the first fit's data have: measured from each average's frames on the
        # nodes the fit used (near-filament ones left out, as the design's `exclude` does).
        cutoff = near_cutoff(settings.window, imaging.pixel_size)
        noises = [inverse.measured_noise(c["frames"],
                                         exclude_near_filament(c["average"], c["distance"],
                                                               cutoff)[0],
                                         frequency=f, length=params["length"])
                  for c, f in zip(cases, freqs)]
        common = dict(frames=imaging.n_frames, extent=extent * imaging.pixel_size,
                      spacing=settings.grid * imaging.pixel_size,
                      exclude=cutoff + params["radius"])
        base = [inverse.Candidate(params["field"], f, float(h), fil=fil,
                                  phase_se=lag.stderr, noise=noise, **common)
                for f, h, lag, noise in zip(freqs, fitted_h, lags, noises)]
        order = np.argsort(freqs)
        cand_h = np.interp(DESIGN_FREQUENCIES, np.asarray(freqs)[order], fitted_h[order])
        # A candidate's noise: that of the measured frequency nearest to its own (relative to
        # the tip speed; the inter-frame time is set for a fixed tip displacement).
        candidates = [
            c.replace(noise=noises[int(np.argmin(np.abs(np.asarray(freqs) - c.frequency)))])
            for c in candidates_from(
                DESIGN_FIELDS, DESIGN_FREQUENCIES, [params["length"]], cand_h, fil=fil,
                phase_se=float(np.median([lag.stderr for lag in lags])), **common)]
        log("[design] measured frame noise " + ", ".join(
            f"{f:g} Hz {1e6 * n.frame_noise:.3g} um/s ({100 * n.relative_noise:.2g} % of the "
            f"tip speed, {n.n_frames} frames)" for f, n in zip(freqs, noises)))
        chosen, group = design_stage(candidates, base, fil=fil, viscosity=params["viscosity"],
                                     criterion="bending_modulus", k=1)
        design_path = write_design(os.path.join(out_dir, "design.h5"), group, params)
        pick = chosen.rows[chosen.steps[0].index].candidate
        label = chosen.rows[chosen.steps[0].index].label
        done("design", f"{len(candidates)} candidates; recommended {label} -> {design_path}")

        # The new condition's truth: the demo's heights interpolated to its frequency.
        h_true = float(np.interp(pick.frequency, np.asarray(freqs)[order],
                                 np.asarray(hs)[order]))
        folder = os.path.join(out_dir, f"design_{1e3 * pick.field:g}mT_"
                                       f"{case_name(pick.frequency)}")
        os.makedirs(folder, exist_ok=True)
        extra_params = dict(params, field=pick.field)
        stage("forward (design)")
        _, (st,) = simulate_stage(folder, params=extra_params, frequencies=[pick.frequency],
                                  heights=[h_true], n_segments=n_segments,
                                  grid_points=25 if quick else 41, figures=False,
                                  progress=progress, tracers=False)
        done("forward (design)", f"steady state at {label} -> {folder}")
        name = case_name(pick.frequency)
        extra_truth = {"heights": np.asarray([h_true]),
                       "frequencies": np.asarray([pick.frequency]),
                       "bending_modulus": params["bending_modulus"],
                       "magnetization": params["magnetization"]}
        seed_extra = int(np.random.SeedSequence([seed, 1]).generate_state(1)[0])
        extra_case = acquire(folder, name, pick.frequency, st, seed_extra, pick.field,
                             extra_truth, tag=" (design)")
        write_hdf5(os.path.join(folder, "truth.h5"), {"truth": extra_truth},
                   params=extra_params)

        stage("fit (design)")
        all_cases = cases + [extra_case]
        after = joint_fit(all_cases, freqs + [pick.frequency], guess,
                          fields=[params["field"]] * len(freqs) + [pick.field],
                          phase_lags=[c["phase_lag"] for c in all_cases])
        fit_path = write_fit(os.path.join(out_dir, "fit_design.h5"), after, params)
        done("fit (design)", f"joint fit of {len(all_cases)} conditions with phase lags "
                             f"-> {fit_path}")
        design_result.update(design=chosen, fit=after, folder=folder, label=label)
        return design_lines(chosen, before, after["joint"], dict(params, heights=hs + [h_true]),
                            extra_label=label)

    stage("fit")
    try:
        start = {"bending_modulus": 2.0 * params["bending_modulus"],
                 "magnetization": 0.6 * params["magnetization"]}
        # the heights' profile-likelihood intervals: at 1 Hz (h 0.82 um above the wall) the flow
        # is not linear in h over its interval and the Wald SE is not calibrated (README
        # "Uncertainties of the fits"); ~15 held fits on the compiled program, ~5 s
        result = joint_fit(cases, freqs, start, profile=("height",))
        fit_path = write_fit(os.path.join(out_dir, "fit.h5"), result, params)
        done("fit", f"height fit and joint fit -> {fit_path}")
        if design and result.get("joint") is not None:
            design_extra = design_step(result)
        if result.get("joint") is not None:
            stage("mixing")
            pumped = fitted_flux(result["joint"], params, freqs, n_segments, true_heights=hs)
            flux_path = write_fitted_flux(os.path.join(out_dir, "fitted_flux.h5"), pumped,
                                          params)
            done("mixing", f"axial flux of the fitted filament -> {flux_path}")
    except StageMissing as err:
        missing["fit"] = str(err)
        timings["fit"] = time.perf_counter() - timings["fit"]
        log(f"[fit] NOT RUN: {err}")

    stage("report")
    extra = ["## Stages", "", "| stage | time (s) |", "|---|---|"]
    extra += [f"| {k} | {v:.1f} |" for k, v in timings.items() if k != "report"]
    extra.append("")
    if missing:
        extra += ["## Stages that did not run", ""]
        extra += [f"- {k}: {v}" for k, v in missing.items()]
        extra.append("")
    extra += ["## Synthetic imaging (assumed optics)", "",
              f"- {imaging.pixel_size * 1e6:.3g} µm per pixel, {imaging.shape} px, "
              f"{imaging.n_frames} double frames per frequency at {imaging.frame_rate} Hz, "
              f"view from {imaging.view}",
              f"- {imaging.tracer_diameter * 1e6:.3g} µm tracers imaged "
              f"{imaging.particle_diameter:g} px across, {imaging.density} per px, "
              f"depth of field {imaging.depth_of_field * 1e6:.3g} µm, noise {imaging.noise}",
              f"- drift {imaging.drift} px per double frame; inter-frame time chosen for "
              f"{imaging.max_displacement:g} px at the filament tips",
              f"- PIV window {settings.window}, step {settings.step}; averaging grid "
              f"{settings.grid:g} px, radius {settings.radius:g} px; model N = {n_segments}",
              f"- seed {seed}{' (quick mode)' if quick else ''}", ""]
    # The quick demo (the test suite's size) skips the flow's SE maps: `jaxfil report` on its
    # folder draws them (tests/test_report_uncertainty.py checks them).
    # Its figures light too: streamlines and their arrows were most of its report's time.
    summary = report_stage(out_dir, extra_lines=design_extra + extra, flow_uncertainty=not quick,
                           light=quick)
    done("report", f"figures and {summary}")
    out = {"out_dir": out_dir, "summary": summary, "timings": timings, "missing": missing}
    if design_result:
        out["design"] = design_result
    return out

