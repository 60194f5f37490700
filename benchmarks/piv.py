"""piv.correlate vs OpenPIV on one synthetic image pair: warm time, compile time, RMS error.

    python benchmarks/piv.py [--size 1024] [--repeat 3] [--geometry-only]

The last section (``--geometry-only`` runs it alone) times the filament geometry per frame
(segmentation, centre line, angle) on a 512 x 512 bead-chain frame next to one PIV pass.

Single pass: ``piv.correlate(a, b, window=48, step=16)`` vs
``openpiv.pyprocess.extended_search_area_piv`` (window 48, overlap 32, search 48, normalised
correlation, peak2peak, Gaussian sub-pixel): the default per-window loop and the
``use_vectorized=True`` variant with ``backend="scipy"``, and the vectorised one with
``backend="rust"`` (the ``openpiv-rust`` package, multithreaded real FFTs; rows skipped when it
is not installed). Multi-pass: ``window=(96, 48, 48), step=(32, 16, 16)`` vs
``openpiv.windef.simple_multipass`` with the same passes (symmetric deformation of both frames,
validation and replacement after every pass, its default cubic interpolation of the images), with
either backend. The distance to the limit: the real-to-complex FFT correlation alone (forward
transforms of both windows, product, inverse) of the same windows, precut and on the device, in
one jitted call per pass.
Ours splits the window grid into strips of rows, one per core, run on threads (and deforms both
frames at once) when the load average leaves cores idle, in turn otherwise; the "one strip" and
"one strip per core" rows force either choice (same results).
Ours runs with its default quintic image interpolation (more work than the peer's cubic, and the
one that meets the accuracy target) and, for equal settings, with ``deformation_order=3``.

All methods run interleaved in one loop (one call of each per round, ``--repeat`` rounds) and the
minimum per method is reported, so that other processes on a shared machine affect peer and ours
alike; the load average before and after is printed. The RMS error is against the known
displacement at the window centres, over the interior vectors (one row of windows at each edge
left out). Timings are wall-clock on this machine; no assertions.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
# this script is itself called piv.py: import the package from the repository, not the script
_here = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _here]
sys.path.insert(0, os.path.dirname(_here))

import numpy as np  # noqa: E402

import piv  # noqa: E402
from piv._synthetic import _render_particles  # noqa: E402

sys.path.append(_here)  # after `import piv`: now only for the shared helpers
from _common import machine  # noqa: E402


def render(shape, xs, ys, diameter):
    """Particles (e^-2 diameter ``diameter`` px, peak ~1) at (xs, ys), erf-integrated per pixel."""
    return _render_particles(np.stack([xs, ys], axis=1), np.ones(len(xs)), shape, diameter / 4.0)


def displacement(x, y, size):
    """A smooth field with sub-pixel and multi-pixel parts (u right, v down, px per frame)."""
    k = 2 * np.pi / size
    return 2.3 + 1.5 * np.sin(k * y), 0.7 + 1.2 * np.cos(k * x)


def make_pair(size, seed=0, diameter=3.0, density=0.02, noise=0.05):
    rng = np.random.default_rng(seed)
    m = 12
    n = int(density * (size + 2 * m) ** 2)
    x = rng.uniform(-m, size + m, n)
    y = rng.uniform(-m, size + m, n)
    u, v = displacement(x, y, size)
    shape = (size, size)
    a = render(shape, x - u / 2, y - v / 2, diameter) + noise * rng.standard_normal(shape)
    b = render(shape, x + u / 2, y + v / 2, diameter) + noise * rng.standard_normal(shape)
    return a, b


def rms(x, y, u, v, size):
    tu, tv = displacement(x, y, size)
    e = ((u - tu) ** 2 + (v - tv) ** 2)[1:-1, 1:-1] / 2
    return float(np.sqrt(np.nanmean(e)))


def load() -> str:
    return "load average " + " ".join(f"{x:.2f}" for x in os.getloadavg())


def interleaved(methods, repeat):
    """Best wall time of every method over ``repeat`` rounds, one call of each per round."""
    best = {name: np.inf for name in methods}
    out = {}
    for _ in range(repeat):
        for name, fn in methods.items():
            t = time.perf_counter()
            out[name] = fn()
            best[name] = min(best[name], time.perf_counter() - t)
    return best, out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=1024)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args(argv)
    size = args.size
    a, b = make_pair(size)
    print(f"machine: {machine()}")
    print(f"image {size}x{size}, 3 px particles, 0.02 ppp, 5 % noise; min over {args.repeat} "
          f"interleaved rounds")
    print(f"before: {load()}")

    import contextlib
    import io

    from openpiv import pyprocess, windef

    from piv import _correlate, _deform

    windows, steps = (96, 48, 48), (32, 16, 16)

    def ours_single():
        return piv.correlate(a, b, window=48, step=16)

    def ours_multi(order=5):
        return piv.correlate(a, b, window=windows, step=steps, deformation_order=order)

    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()

    def with_workers(fn, n):
        """``fn`` with the window grid in ``n`` strips run concurrently on threads (frames
        deformed concurrently when n > 1), instead of piv's choice (one strip per core, run
        concurrently only when the load average leaves cores idle)."""
        def run():
            saved = _correlate._n_strips, _correlate._in_parallel
            _correlate._n_strips, _correlate._in_parallel = (lambda: n), (lambda: n > 1)
            try:
                return fn()
            finally:
                _correlate._n_strips, _correlate._in_parallel = saved
        return run

    def one_core(fn):
        return with_workers(fn, 1)

    def all_cores(fn):
        return with_workers(fn, cores)

    try:
        import openpiv_rust  # noqa: F401
        backends = ("scipy", "rust")
    except ImportError:
        backends = ("scipy",)
        print("openpiv-rust is not installed (pip install openpiv-rust): no Rust-backend rows")

    def openpiv_single(vectorized, backend="scipy"):
        with contextlib.redirect_stdout(io.StringIO()):  # "Found 0 bad peak(s)"
            return pyprocess.extended_search_area_piv(
                a, b, window_size=48, overlap=32, search_area_size=48,
                correlation_method="circular", subpixel_method="gaussian",
                sig2noise_method="peak2peak", normalized_correlation=True,
                use_vectorized=vectorized, backend=backend)

    # The FFT work of the same windows: every window of both frames cut beforehand and put on
    # the device, then rfft2 of both, the conjugate product and irfft2, per pass.
    import jax
    import jax.numpy as jnp

    @jax.jit
    def fft_correlation(wa, wb):
        return jnp.fft.irfft2(jnp.conj(jnp.fft.rfft2(wa)) * jnp.fft.rfft2(wb), s=wa.shape[-2:])

    def cut(size, step):
        return [jax.device_put(_correlate._windows(img, size, step)) for img in (a, b)]

    single_windows = [cut(48, 16)]
    multi_windows = [cut(w, s) for w, s in zip(windows, steps)]

    def fft_only(cut_windows):
        return [fft_correlation(wa, wb) for wa, wb in cut_windows][-1].block_until_ready()

    settings = windef.PIVSettings()
    settings.windowsizes = windows
    settings.overlap = tuple(w - s for w, s in zip(windows, steps))
    settings.num_iterations = len(windows)
    settings.correlation_method = "circular"
    settings.normalized_correlation = True
    settings.subpixel_method = "gaussian"
    settings.sig2noise_method = "peak2peak"
    settings.deformation_method = "symmetric"
    settings.interpolation_order = 3  # windef's default
    settings.use_vectorized = True
    settings.show_all_plots = False

    def openpiv_multi(backend="scipy"):
        settings.backend = backend
        with contextlib.redirect_stdout(io.StringIO()):  # windef prints per pass
            return windef.simple_multipass(a, b, settings)

    # ---- compile (first calls), then check that warm calls do not compile again ---------
    compile_time = {}
    for name, fn in (("single", ours_single), ("multi", ours_multi),
                     ("multi3", lambda: ours_multi(3)), ("single_1core", one_core(ours_single)),
                     ("multi_1core", one_core(ours_multi)),
                     ("single_all", all_cores(ours_single)), ("multi_all", all_cores(ours_multi))):
        t = time.perf_counter()
        fn()
        compile_time[name] = time.perf_counter() - t
    kernels = (_correlate._displacements_from_images, _deform.resample)
    cached = [k._cache_size() for k in kernels]

    fft_only(single_windows), fft_only(multi_windows)  # compile
    methods = {
        "ours_single": ours_single,
        "ours_single_1core": one_core(ours_single),
        "ours_single_all": all_cores(ours_single),
        "fft_single": lambda: fft_only(single_windows),
        "openpiv_single_loop": lambda: openpiv_single(False),
        "openpiv_single_vec": lambda: openpiv_single(True),
        "ours_multi": ours_multi,
        "ours_multi_1core": one_core(ours_multi),
        "ours_multi_all": all_cores(ours_multi),
        "ours_multi3": lambda: ours_multi(3),
        "fft_multi": lambda: fft_only(multi_windows),
        "openpiv_multi": openpiv_multi,
    }
    if "rust" in backends:
        methods["openpiv_single_rust"] = lambda: openpiv_single(True, "rust")
        methods["openpiv_multi_rust"] = lambda: openpiv_multi("rust")
    best, out = interleaved(methods, args.repeat)
    recompiled = [k._cache_size() for k in kernels] != cached
    after = load()

    f, m, m3 = out["ours_single"], out["ours_multi"], out["ours_multi3"]
    print(f"piv's choice now: {_correlate._n_strips()} strips, concurrently: "
          f"{_correlate._in_parallel()} ({cores} cores, {load()})")
    for fast, serial in (("ours_single_all", "ours_single_1core"),
                         ("ours_multi_all", "ours_multi_1core")):
        same = max(np.nanmax(np.abs(out[fast].u - out[serial].u)),
                   np.nanmax(np.abs(out[fast].v - out[serial].v)))
        print(f"{fast}: all cores vs one core differ by {same:.1e} px at most")
    xo, yo = pyprocess.get_coordinates(a.shape, 48, 32, center_on_field=False)
    err = {"ours_single": rms(f.x, f.y, f.u, f.v, size),
           "ours_multi": rms(m.x, m.y, m.u, m.v, size),
           "ours_multi3": rms(m3.x, m3.y, m3.u, m3.v, size)}
    for kind in ("1core", "all"):
        err[f"ours_single_{kind}"] = err["ours_single"]
        err[f"ours_multi_{kind}"] = err["ours_multi"]
    for name in ("openpiv_single_loop", "openpiv_single_vec", "openpiv_single_rust"):
        if name in out:
            u, v, _ = out[name]
            err[name] = rms(xo - 0.5, yo - 0.5, u, v, size)
    # simple_multipass returns transform_coordinates output: y reversed, v negated (y up)
    xg, yg = pyprocess.get_coordinates(a.shape, windows[-1], settings.overlap[-1],
                                       center_on_field=False)
    for name in ("openpiv_multi", "openpiv_multi_rust"):
        if name in out:
            _, _, u2, v2, _ = out[name]
            err[name] = rms(xg - 0.5, yg - 0.5, u2, -v2, size)
    err["fft_single"] = err["fft_multi"] = float("nan")

    # ---- report ---------------------------------------------------------------------------
    labels = {
        "ours_single": "piv.correlate single pass 48/16",
        "ours_single_1core": "  same, one strip (one core)",
        "ours_single_all": "  same, one strip per core (forced)",
        "openpiv_single_loop": "openpiv extended_search_area_piv 48/32 (vectorized=False)",
        "openpiv_single_vec": "openpiv extended_search_area_piv 48/32 (vectorized, scipy)",
        "openpiv_single_rust": "openpiv extended_search_area_piv 48/32 (vectorized, rust)",
        "fft_single": "FFT correlation only, same 48/16 windows (the limit)",
        "ours_multi": "piv.correlate (96,48,48)/(32,16,16), quintic (default)",
        "ours_multi_1core": "  same, one strip, frames one after the other",
        "ours_multi_all": "  same, one strip per core, frames at once (forced)",
        "ours_multi3": "piv.correlate (96,48,48)/(32,16,16), deformation_order=3",
        "openpiv_multi": "openpiv windef.simple_multipass, same passes, cubic, scipy",
        "openpiv_multi_rust": "openpiv windef.simple_multipass, same passes, cubic, rust",
        "fft_multi": "FFT correlation only, same windows of the 3 passes (the limit)",
    }
    labels = {name: label for name, label in labels.items() if name in methods}
    first = {"ours_single": compile_time["single"], "ours_multi": compile_time["multi"],
             "ours_multi3": compile_time["multi3"],
             **{f"ours_{k}": compile_time[k] for k in ("single_1core", "multi_1core",
                                                       "single_all", "multi_all")}}
    print(f"\n{'method':58s} {'best [s]':>9s} {'1st call [s]':>12s} {'RMS [px]':>9s}")
    for name, label in labels.items():
        fc = f"{first[name]:12.2f}" if name in first else f"{'-':>12s}"
        print(f"{label:58s} {best[name]:9.3f} {fc} {err[name]:9.4f}")
    print(f"recompiled during the timed calls: {recompiled}")
    print("\nspeed ratio (OpenPIV time / ours, best of interleaved rounds):")
    print(f"  single pass vs extended_search_area_piv vectorized=False: "
          f"{best['openpiv_single_loop'] / best['ours_single']:.2f}x")
    print(f"  single pass vs extended_search_area_piv vectorized=True:  "
          f"{best['openpiv_single_vec'] / best['ours_single']:.2f}x")
    print(f"  multi-pass vs windef (ours quintic, peer cubic):           "
          f"{best['openpiv_multi'] / best['ours_multi']:.2f}x")
    print(f"  multi-pass vs windef (both cubic, equal settings):         "
          f"{best['openpiv_multi'] / best['ours_multi3']:.2f}x")
    if "rust" in backends:
        print(f"  single pass vs extended_search_area_piv, rust backend:     "
              f"{best['openpiv_single_rust'] / best['ours_single']:.2f}x  (target >= 3)")
        print(f"  multi-pass vs windef, rust backend (ours quintic):         "
              f"{best['openpiv_multi_rust'] / best['ours_multi']:.2f}x  (target >= 4)")
        print(f"  multi-pass vs windef, rust backend (both cubic):           "
              f"{best['openpiv_multi_rust'] / best['ours_multi3']:.2f}x")
    print(f"  one strip per core vs one strip (ours, time of one / time of all): single pass "
          f"{best['ours_single_1core'] / best['ours_single_all']:.2f}x, multi-pass "
          f"{best['ours_multi_1core'] / best['ours_multi_all']:.2f}x")
    print("\ndistance to the limit (ours / FFT correlation of the same windows alone, one core):")
    print(f"  single pass: {best['ours_single'] / best['fft_single']:.2f}x; multi-pass (quintic): "
          f"{best['ours_multi'] / best['fft_multi']:.2f}x; (cubic): "
          f"{best['ours_multi3'] / best['fft_multi']:.2f}x")
    print(f"JAX backend: {jax.default_backend()} ({jax.devices()[0].device_kind})")
    print(f"\nbefore: see above; after: {after}")


# ---- segmentation + centre line + angle per frame, next to one PIV pass (issue 13) -----------
def geometry(argv=None):
    """Time per frame of the filament geometry on a bead-chain frame, next to one PIV pass.

    A bright S-shaped chain of 17 beads of 8 px (136 px long) among 0.03 ppp tracers
    of a third of its brightness, 8 stuck to it, 2 % noise. Timed, interleaved, on the same
    frame: ``piv.segment_filament``, ``piv.centreline`` (segmentation + centre line) and
    ``piv.rotation_angles`` of a stack of two frames per frame (its sinogram, segmentation and
    centre-line check), next to ``piv.correlate(a, b, 48, 16)``; the ratios are to the PIV pass.
    The segmentation's memo is cleared before every call, so each one does the whole work.
    """
    from piv import _mask
    parser = argparse.ArgumentParser(description=geometry.__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--repeat", type=int, default=3)
    args, _ = parser.parse_known_args(argv)
    size = args.size
    s = np.linspace(-1, 1, 101)
    length = 136.0
    nodes = np.column_stack([s * length / 2, 0.1 * length * s**3]) * 1e-6
    seq = piv.rotating_sequence(lambda q: np.zeros_like(q), nodes, 1.0, 6.1, 2,
                                shape=(size, size), density=0.03, intensity=0.33, noise=0.02,
                                n_beads=17, bead_radius=length / 34, stuck_tracers=8, seed=0)
    a, b = seq.frames[0]
    piv.correlate(a, b, window=48, step=16)  # compile outside the timing
    methods = {
        "piv": lambda: piv.correlate(a, b, window=48, step=16),
        "segment": lambda: (_mask._CACHE.clear(), piv.segment_filament(a))[1],
        "centreline": lambda: (_mask._CACHE.clear(), piv.centreline(a))[1],
        "angles": lambda: (_mask._CACHE.clear(), piv.rotation_angles(seq.frames[:, 0]))[1],
    }
    print(f"\nmachine: {machine()}; before: {load()}")
    best, out = interleaved(methods, args.repeat)
    best["angles"] /= 2  # per frame
    err = np.abs(np.mod(out["angles"] - seq.angles + 90, 180) - 90).max()
    print(f"bead-chain frame {size}x{size}, 17 beads of {2 * length / 34:.1f} px; min over "
          f"{args.repeat} interleaved rounds; angle error {err:.3f} deg")
    labels = {"piv": "piv.correlate single pass 48/16 (one frame pair)",
              "segment": "piv.segment_filament",
              "centreline": "piv.centreline (segmentation + centre line)",
              "angles": "piv.rotation_angles per frame (+ segmentation, centre line)"}
    print(f"{'step':60s} {'best [s]':>9s} {'/ PIV pass':>10s}")
    for name, label in labels.items():
        print(f"{label:60s} {best[name]:9.3f} {best[name] / best['piv']:10.2f}")
    print(f"after: {load()}")


if __name__ == "__main__":
    if "--geometry-only" not in sys.argv:
        main([a for a in sys.argv[1:] if a != "--geometry-only"])
    geometry([a for a in sys.argv[1:] if a != "--geometry-only"])
