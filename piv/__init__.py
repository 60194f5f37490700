"""µPIV image processing: correlation, masking, angles, alignment, co-rotating averaging, integrals, I/O.

Image coordinates throughout: x along columns (right), y along rows (down), u and v in pixels per
frame, origin at the centre of pixel (0, 0). :func:`to_physical` is the one place that converts to
metres and m/s in the right-handed frame with z up into the fluid.
"""

from ._field import FLAG_INVALID as FLAG_INVALID
from ._field import FLAG_MASKED as FLAG_MASKED
from ._field import FLAG_REPLACED as FLAG_REPLACED
from ._field import FLAG_VALID as FLAG_VALID
from ._field import VectorField as VectorField

# --- correlation, validation, physical units, files (piv/_correlate.py, _validate.py, _physical.py, io.py) ---
from . import io as io
from ._correlate import correlate as correlate
from ._correlate import correlation_planes as correlation_planes
from ._correlate import peak_displacement as peak_displacement
from ._correlate import window_centres as window_centres
from ._physical import to_physical as to_physical
from ._physical import to_pixels as to_pixels
from ._validate import global_std_filter as global_std_filter
from ._validate import normalized_median_test as normalized_median_test
from ._validate import replace_outliers as replace_outliers
from ._validate import snr_filter as snr_filter
from .io import load as load
from .io import read_images as read_images
from .io import read_openpiv as read_openpiv
from .io import read_pivlab as read_pivlab
from .io import save as save
# (end correlation section)

# --- geometry, averaging, integrals, synthetic images (piv/_mask.py, _centreline.py, _angles.py,
#     _shape.py, _average.py, _integrals.py, _synthetic.py) ---
from ._angles import AngleResult as AngleResult
from ._angles import filament_angle as filament_angle
from ._angles import frame_shifts as frame_shifts
from ._angles import rotation_angles as rotation_angles
from ._angles import rotation_centre as rotation_centre
from ._average import corotating_average as corotating_average
from ._centreline import Centreline as Centreline
from ._centreline import centreline as centreline
from ._centreline import orient_centrelines as orient_centrelines
from ._average import ensemble_average as ensemble_average
from ._integrals import line_integrals as line_integrals
from ._mask import FilamentSegmentation as FilamentSegmentation
from ._phase import PhaseLag as PhaseLag
from ._relaxation import CentrelineSeries as CentrelineSeries
from ._relaxation import relaxation_sequence as relaxation_sequence
from ._phase import phase_lag as phase_lag
from ._phase import physical_angle as physical_angle
from ._mask import filament_mask as filament_mask
from ._mask import segment_filament as segment_filament
from ._shape import CorotatingShape as CorotatingShape
from ._shape import corotating_shape as corotating_shape
from ._shape import points_to_physical as points_to_physical
from ._synthetic import RotatingSequence as RotatingSequence
from ._synthetic import SyntheticPair as SyntheticPair
from ._synthetic import rotating_sequence as rotating_sequence
from ._synthetic import synthetic_pair as synthetic_pair
# (end geometry section)
