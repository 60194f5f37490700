"""The demo (``jaxfil demo``): every stage chained on synthetic µPIV images of the paper's
filament 0 (Table 1) with known truth, and a report that sets the fits against the truth.

The stages do the work; this module holds the demo's settings and the order of the stages, and
writes the truth (``truth.h5``) that the report compares with.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Callable

import numpy as np

import jaxfil
from jaxfil.io import write_hdf5

from ._average import average_stage, write_average
from ._fit import fit_stage, near_cutoff, write_fit
from ._images import Imaging, synthesize, write_images
from ._mixing_stage import fitted_flux, write_fitted_flux
from ._piv import piv_stage, write_piv
from ._report import report_stage
from ._shared import (
    DEMO_FREQUENCIES,
    DEMO_HEIGHTS,
    FILAMENT_0,
    PivSettings,
    StageMissing,
    case_name,
)
from ._simulate import simulate_stage

__all__ = ["demo_settings", "run_demo"]


def demo_settings(quick: bool):
    """``(Imaging, PivSettings, n_segments, fit options)`` of the demo.

    ``quick`` (the test suite's size): 8 double frames of 224 x 224 px per frequency, N = 32, and
    a joint fit of (h, A, M). Full: 30 double frames of 288 x 288 px, N = 40, the same fit.
    Both use two-pass PIV (48 then 24 px windows). The fit's nuisance offsets are off: the angle
    at mid-exposure is corrected for instead (:func:`average_stage`), and with free angle offsets
    the full fit ended in a wrong minimum (h doubled at 5 Hz, M halved). The depth-of-correlation
    weighting is off too: with these optics (sd 0.53 um) it moved the fitted heights by less
    than 0.4 standard errors, at several times the cost. N = 80 with all nuisance offsets made
    the full fit alone take over ten minutes on 2 cores. The joint fit's model is averaged over
    the last PIV window and the averaging disk by ``window_order`` = 2 Gauss-Legendre nodes per
    side (within 0.01 SE rms of a 10 x 10 rule, 4 model evaluations per node): sampled at
    the nodes instead, the full demo's fit put h at 1 Hz 13% (3.4 SE) too high.
    """
    if quick:
        return (Imaging(shape=(224, 224), n_frames=8),
                PivSettings(window=(48, 24), step=(24, 12)), 32,
                {"free": ("height", "bending_modulus", "magnetization"), "depth": False,
                 "window_order": 2})
    return (Imaging(shape=(288, 288), n_frames=30),
            PivSettings(window=(48, 24), step=(24, 12)), 40,
            {"free": ("height", "bending_modulus", "magnetization"), "depth": False,
             "window_order": 2})


def run_demo(out_dir="jaxfil-demo", *, quick=False, seed=0, progress=True,
             log: Callable[[str], None] = print, frequencies=DEMO_FREQUENCIES,
             heights=DEMO_HEIGHTS):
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

    **Returns:** dict with ``out_dir``, ``summary`` (path), ``timings`` (s per stage) and
    ``missing`` (stages that could not run, with the reason).
    """
    jaxfil.enable_compilation_cache()  # the demo's programs are compiled once per machine
    os.makedirs(out_dir, exist_ok=True)
    imaging, settings, n_segments, fit_options = demo_settings(quick)
    params = dict(FILAMENT_0)
    freqs = [float(f) for f in frequencies]
    hs = [float(h) for h in heights]
    timings, missing = {}, {}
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
    averages, distances, frame_stacks = [], [], []
    # One co-rotating grid for every frequency: the largest that the image covers at any angle.
    window = np.atleast_1d(settings.window)[-1]
    extent = settings.grid * np.floor((min(imaging.shape) / 2 - window / 2) / settings.grid)
    for k, (f, st) in enumerate(zip(freqs, states)):
        name = case_name(f)
        stage(f"images {name}")
        seq = synthesize(st, f, imaging, int(streams[k]), params["length"])
        tif = write_images(os.path.join(out_dir, f"images_{name}.tif"), seq.frames)
        truth[name] = {"angles": seq.angles, "centres": seq.centres, "times": seq.times,
                       "units": {"angles": "deg", "centres": "px", "times": "s"},
                       "attrs": {"dt": seq.dt, "frame_rate": seq.frame_rate, "tiff": tif}}
        done(f"images {name}", f"{imaging.n_frames} double frames {imaging.shape} -> {tif}")

        stage(f"piv {name}")
        res = piv_stage(seq.frames, times=seq.times, settings=settings, progress=progress)
        used = res["frame_index"]  # flagged frames are dropped by the stage
        res["times"], res["window"] = seq.times[used], settings.window
        # The PIV window and averaging radius (px) go with the files: `jaxfil fit` reads them.
        case_params = dict(params, frequency=f, pixel_size=imaging.pixel_size, dt=seq.dt,
                           view=imaging.view, frame_rate=imaging.frame_rate,
                           window=list(np.atleast_1d(settings.window).tolist()),
                           averaging_radius=float(settings.radius))
        piv_path = write_piv(os.path.join(out_dir, f"piv_{name}.h5"), res, case_params)
        err = np.abs((res["angles"] - seq.angles[used] + 90) % 180 - 90)
        cerr = np.hypot(*(res["centres"] - seq.centres[used]).T)
        truth[name]["attrs"].update(angle_error_max=float(err.max()),
                                    centre_error_max=float(cerr.max()))
        done(f"piv {name}", f"angle error <= {err.max():.2f} deg, centre error <= "
                            f"{cerr.max():.2f} px -> {piv_path}")

        stage(f"average {name}")
        avg = average_stage(res["fields"], res["angles"], res["centres"],
                            pixel_size=imaging.pixel_size, dt=seq.dt, view=imaging.view,
                            frequency=f, settings=settings, length=params["length"],
                            extent=extent,
                            footprint=res["footprint"], centrelines=res["centrelines"])
        avg_path = write_average(os.path.join(out_dir, f"average_{name}.h5"), avg, case_params)
        averages.append(avg["average"])
        distances.append(avg["distance"])
        frame_stacks.append(avg["frames"])
        done(f"average {name}", f"{avg['average'].shape} co-rotating grid -> {avg_path}")
    write_hdf5(os.path.join(out_dir, "truth.h5"), {"truth": truth}, params=params)

    stage("fit")
    try:
        start = {"bending_modulus": 2.0 * params["bending_modulus"],
                 "magnetization": 0.6 * params["magnetization"]}
        # Tracer images fall off as exp(-8 dz^2 / dof^2); a correlation peak weighs the product
        # of both exposures, exp(-16 dz^2 / dof^2): a Gaussian in z of sd dof / sqrt(32).
        depth = imaging.depth_of_field / np.sqrt(32.0) if fit_options["depth"] else None
        result = fit_stage(averages, freqs, params=params, n_segments=n_segments, initial=start,
                           free=fit_options["free"], depth_of_correlation=depth,
                           distances=distances, near_cutoff=near_cutoff(settings.window,
                                                                        imaging.pixel_size),
                           window=window * imaging.pixel_size,
                           averaging_radius=settings.radius * imaging.pixel_size,
                           window_order=fit_options["window_order"], frames=frame_stacks,
                           progress=progress)
        fit_path = write_fit(os.path.join(out_dir, "fit.h5"), result, params)
        done("fit", f"height fit and joint fit -> {fit_path}")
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
    summary = report_stage(out_dir, extra_lines=extra)
    done("report", f"figures and {summary}")
    return {"out_dir": out_dir, "summary": summary, "timings": timings, "missing": missing}

