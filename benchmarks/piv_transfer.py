"""The PIV's spatial transfer function against the fit's window model (issue 14, item 5).

    python benchmarks/piv_transfer.py [--amplitude PX] [--seeds K]

Synthetic double frames (288 x 288 px, the demo's tracers) of a shear wave: displacement
``a sin(2 pi y / lambda)`` along x, uniform in depth, no filament. Each pass setting measures u,
and the amplitude of the wave at the known wavelength is fitted (sine, cosine, offset: the phase
is free) over all vectors. The ratio measured / ``a`` is the PIV's response at that wavelength;
the fit's window model assumes the last pass's top-hat window, whose response is
``sinc(W / lambda)``. Rows: the demo's (48, 24)/(24, 12), the same with the last pass iterated
once more, and one 24 px pass without deformation. Seconds in all on a loaded 2-core machine.
"""

import argparse
import os
import sys

import numpy as np

_here = os.path.dirname(os.path.abspath(__file__))
# benchmarks/piv.py would shadow the package
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _here]
sys.path.insert(0, os.path.dirname(_here))
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import piv  # noqa: E402

PIXEL = 1.0e-6  # m per px
DT = 1.0e-3  # s between the exposures
WAVELENGTHS = (32, 48, 64, 96, 144, 288)  # px
SETTINGS = {"demo (48, 24) / (24, 12)": ((48, 24), (24, 12)),
            "last pass iterated (48, 24, 24)": ((48, 24, 24), (24, 12, 12)),
            "one 24 px pass": (24, 12)}


def shear_wave(amplitude_px, wavelength_px):
    """3-D velocity (m/s) of the wave: x-displacement amplitude_px sin(2 pi y / wavelength)."""
    speed = amplitude_px * PIXEL / DT

    def velocity(points):
        y_px = points[:, 1] / PIXEL
        u = speed * np.sin(2 * np.pi * y_px / wavelength_px)
        return np.column_stack([u, np.zeros_like(u), np.zeros_like(u)])

    return velocity


def response(window, step, amplitude_px, wavelength_px, seed):
    """Fitted amplitude of the measured wave over the true one."""
    pair = piv.synthetic_pair(shear_wave(amplitude_px, wavelength_px), (288, 288),
                              pixel_size=PIXEL, dt=DT, density=0.02, view="above", seed=seed,
                              focal_plane=10e-6, depth=3e-6, depth_of_field=3e-6)
    field = piv.correlate(pair.frame_a, pair.frame_b, window=window, step=step)
    u, y = np.asarray(field.u), np.asarray(field.y)
    ok = np.isfinite(u)
    phase = 2 * np.pi * y[ok] / wavelength_px
    basis = np.column_stack([np.sin(phase), np.cos(phase), np.ones_like(phase)])
    coef, *_ = np.linalg.lstsq(basis, u[ok], rcond=None)
    return np.hypot(coef[0], coef[1]) / amplitude_px


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--amplitude", type=float, default=2.0, help="displacement amplitude (px)")
    parser.add_argument("--seeds", type=int, default=4, help="particle realisations per wave")
    args = parser.parse_args()
    print(f"shear wave of {args.amplitude} px, {args.seeds} seeds; response (+- SE of the mean) "
          "and its ratio to a 24 px top-hat's sinc(24 / lambda)")
    print("| passes | " + " | ".join(f"lambda {lam} px" for lam in WAVELENGTHS) + " |")
    print("|---|" + "---|" * len(WAVELENGTHS))
    for name, (window, step) in SETTINGS.items():
        cells = []
        for lam in WAVELENGTHS:
            r = np.array([response(window, step, args.amplitude, lam, s)
                          for s in range(args.seeds)])
            top_hat = np.sinc(24 / lam)
            cells.append(f"{r.mean():.3f} +- {r.std(ddof=1) / np.sqrt(len(r)):.3f} "
                         f"({r.mean() / top_hat:.3f})")
        print(f"| {name} | " + " | ".join(cells) + " |", flush=True)
    print("| 24 px top-hat | " + " | ".join(f"{np.sinc(24 / lam):.3f}" for lam in WAVELENGTHS)
          + " |")


if __name__ == "__main__":
    main()
