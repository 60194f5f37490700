"""The images stage (the demo's synthetic experiment): µPIV double frames of a steady state
rotating above the wall, with known truth, written as a 12-bit TIFF stack.

Its file: ``images_<f>Hz.tif``, pages a, b, a, b, ... (what ``jaxfil piv`` reads).
"""

from __future__ import annotations

import dataclasses
import math
import os
import tempfile

import numpy as np
import tifffile

import piv

from ._shared import file_mode, flow

__all__ = ["Imaging", "synthesize", "write_images", "read_images"]


@dataclasses.dataclass(frozen=True)
class Imaging:
    """How the synthetic µPIV images are taken (SI units unless stated).

    The optics are an assumption, not the paper's values: 0.65 um per pixel (a 10x objective on a
    camera with 6.5 um pixels); 0.53 um tracers, whose diffraction-limited images are about 3 px
    across at that magnification.

    **Fields:**
    - `pixel_size`: object-plane size of a pixel (m).
    - `frame_rate`: double frames per second (Hz); the paper's camera: 6.1 Hz.
    - `max_displacement`: tracer displacement at the filament tips between the two frames of a
      double frame (px); sets the inter-frame time dt = max_displacement * pixel_size / (omega L/2).
    - `tracer_diameter`: tracer particle diameter (m); the seeded slab keeps them off the wall.
    - `particle_diameter`: e^-2 diameter of a tracer image (px).
    - `density`: tracers per pixel of image area.
    - `depth_of_field`: e^-2 full width of the intensity fall-off with distance from the focal
      plane (m).
    - `depth`: thickness of the seeded slab around the focal plane (m), clipped at the wall.
    - `noise`: image noise (fraction of full scale).
    - `drift`: slow drift of the centre of rotation (px per double frame).
    - `view`: ``"below"`` (inverted microscope, through the wall) or ``"above"``.
    - `shape`: image shape (rows, columns).
    - `n_frames`: double frames per frequency.
    - `n_beads`: the filament is drawn as a chain of this many beads of its radius (the
      paper's filaments: 11-17 touching beads); None: a smooth tube.
    """

    pixel_size: float = 0.65e-6
    frame_rate: float = 6.1
    max_displacement: float = 3.0
    tracer_diameter: float = 0.53e-6
    particle_diameter: float = 3.0
    density: float = 0.02
    depth_of_field: float = 3.0e-6
    depth: float = 6.0e-6
    noise: float = 0.05
    drift: tuple = (0.15, -0.1)
    view: str = "below"
    shape: tuple = (224, 224)
    n_frames: int = 12
    n_beads: int | None = 17

    def dt(self, frequency: float, length: float) -> float:
        """Inter-frame time (s) giving ``max_displacement`` px at the tips."""
        tip_speed = 2.0 * math.pi * abs(frequency) * length / 2.0
        return self.max_displacement * self.pixel_size / tip_speed


def synthesize(state, frequency, imaging: Imaging, seed: int, length: float):
    """A synthetic µPIV sequence (:func:`piv.rotating_sequence`) of the steady state rotating at
    ``frequency`` (Hz), imaged as ``imaging`` says; ``length`` (m) sets the inter-frame time."""
    height = float(state.height)
    dt = imaging.dt(frequency, length)
    # The seeded slab around the focal plane z = h stays a tracer radius off the wall.
    depth = min(imaging.depth, 2.0 * (height - imaging.tracer_diameter))
    pixel = imaging.pixel_size
    return piv.rotating_sequence(
        lambda q: flow(state, q), np.asarray(state.nodes)[:, :2], frequency, imaging.frame_rate,
        imaging.n_frames, shape=imaging.shape, drift=imaging.drift, pixel_size=pixel, dt=dt,
        view=imaging.view, density=imaging.density, particle_diameter=imaging.particle_diameter,
        depth=depth, focal_plane=height, depth_of_field=imaging.depth_of_field,
        noise=imaging.noise, bead_radius=float(state.radius) / pixel, n_beads=imaging.n_beads,
        seed=seed,
        initial_angle=float(np.random.default_rng(seed).uniform(0, 180)))


def write_images(path, frames):
    """Double frames (n, 2, H, W) in [0, 1] as a 12-bit TIFF stack a, b, a, b, ... (atomically)."""
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=os.path.basename(path) + ".", suffix=".tif", dir=folder)
    os.close(fd)
    pages = np.rint(np.clip(frames, 0, 1) * 4095).astype(np.uint16).reshape(
        (-1,) + frames.shape[-2:])
    tifffile.imwrite(tmp, pages)
    os.chmod(tmp, file_mode())
    os.replace(tmp, path)
    return path



def read_images(path):
    """Double frames (n, 2, H, W) from a stack or files a, b, a, b, ... (piv.read_images)."""
    images = piv.read_images(path)
    if len(images) < 2 or len(images) % 2:
        raise ValueError(f"need an even number of frames (double frames a, b, a, b, ...), got "
                         f"{len(images)}")
    return images.reshape((-1, 2) + images.shape[1:])
