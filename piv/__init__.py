"""µPIV image processing: correlation, masking, angles, alignment, co-rotating averaging, integrals, I/O.

Image coordinates throughout: x along columns (right), y along rows (down), u and v in pixels per
frame, origin at the centre of pixel (0, 0). :func:`to_physical` is the one place that converts to
metres and m/s in the right-handed frame with z up into the fluid.
"""

import pkgutil as _pkgutil

import lazy_loader as _lazy

# The public API: submodule -> the names it exports. Each is imported on first use (PEP 562):
# a process that only reads fields and averages (`jaxfil fit`) loads neither the image code
# (scikit-image: masks, centre lines, angles) nor the synthetic images (scipy.stats).
_EXPORTS = {
    # the field and its flags
    "_field": ["FLAG_INVALID", "FLAG_MASKED", "FLAG_REPLACED", "FLAG_VALID", "VectorField"],
    # correlation, validation, physical units, files
    "_correlate": ["correlate", "correlation_planes", "peak_displacement", "window_centres"],
    "_physical": ["to_physical", "to_pixels"],
    "_validate": ["global_std_filter", "normalized_median_test", "replace_outliers",
                  "snr_filter"],
    "io": ["load", "read_images", "read_openpiv", "read_pivlab", "save"],
    # geometry, averaging, integrals, synthetic images
    "_angles": ["AngleResult", "filament_angle", "frame_shifts", "rotation_angles",
                "rotation_centre"],
    "_average": ["corotating_average", "ensemble_average"],
    "_centreline": ["Centreline", "centreline", "orient_centrelines"],
    "_integrals": ["line_integrals"],
    "_beads": ["BeadModel"],
    "_mask": ["FilamentSegmentation", "filament_mask", "pooled_bead_model", "segment_filament"],
    "_phase": ["PhaseLag", "phase_lag", "physical_angle"],
    "_relaxation": ["CentrelineSeries", "relaxation_sequence"],
    "_shape": ["CorotatingShape", "corotating_shape", "points_to_physical"],
    "_synthetic": ["RotatingSequence", "SyntheticPair", "rotating_sequence", "synthetic_pair"],
}
__getattr__, _lazy_names, _ = _lazy.attach(
    __name__, submodules=[m.name for m in _pkgutil.iter_modules(__path__)], submod_attrs=_EXPORTS)


def __dir__():
    return sorted(set(globals()) | set(_lazy_names()))


__all__ = sorted(["io"] + [name for names in _EXPORTS.values() for name in names])
