"""The ``jaxfil`` command line: ``demo``, ``simulate``, ``piv``, ``average``, ``fit``, ``mixing``,
``design``, ``report``.

Every subcommand is a thin layer over one stage function of :mod:`jaxfil.app` (the same ones the
demo chains): it parses its options, checks them, calls the stage and writes the stage's file.
The options of each subcommand are one table (:data:`OPTIONS`: name, type, unit, default, help)
that builds the parser, its ``--help`` and the keys of the TOML configuration
(:mod:`jaxfil.app.config`). SI units (metres, seconds, tesla, J m, A m, Pa s; pixels where it says
px). A user error (missing file, wrong units, unreadable image, parameter out of range) is one
line on stderr with exit status 2; ``JAXFIL_DEBUG=1`` gives the full traceback instead.
"""

from __future__ import annotations

import os
import sys

# One BLAS thread, before numpy or jax is loaded: on few cores OpenBLAS's threads fight JAX's own
# thread pool (a diffrax solve ran ~46x slower). OpenBLAS reads this once, when it is loaded; the
# console script imports the jaxfil package (and so numpy) before this module, in which case
# main() restarts the interpreter once with the variable set.
_BLAS_LOADED_UNLIMITED = "OPENBLAS_NUM_THREADS" not in os.environ and "numpy" in sys.modules
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import glob  # noqa: E402
import math  # noqa: E402
from collections.abc import Callable  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

import jaxfil  # noqa: E402
from jaxfil.io import SchemaError  # noqa: E402

from . import config as cfg  # noqa: E402
from ._shared import PivSettings, StageMissing  # noqa: E402

# The stage modules (and with them piv, inverse, matplotlib) are imported by the subcommand that
# needs them, so that --help and argument errors come back at once.

__all__ = ["main", "build_parser", "Option", "OPTIONS"]

USER_ERROR = 2
MISSING_STAGE = 3

_FREE = ("height", "bending_modulus", "magnetization", "field", "viscosity", "angle_offset",
         "centre_offset")
_FREE_DEFAULT = ("height", "bending_modulus", "magnetization", "angle_offset", "centre_offset")
_TABLE1 = dict(length=72.4e-6, radius=2.13e-6, field=3.44e-3, bending_modulus=2.7e-21,
               magnetization=3.3e-8, viscosity=1e-3)


class UserError(ValueError):
    """A mistake in the command line or configuration: one line, exit status 2."""


# ------------------------------------------------------------------------------ value types
def floats(text) -> list[float]:
    """A comma- or space-separated list of numbers (also accepts a single number)."""
    try:
        return [float(t) for t in str(text).replace(",", " ").split()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number or list of numbers: {text!r}") from None


def ints(text) -> int | tuple[int, ...]:
    """One integer, or a comma-separated tuple of them (one per PIV pass)."""
    try:
        values = [int(t) for t in str(text).replace(",", " ").split()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer or list of integers: {text!r}") from None
    return values[0] if len(values) == 1 else tuple(values)


def names(text) -> tuple[str, ...]:
    """A comma-separated list of names."""
    return tuple(s.strip() for s in str(text).split(",") if s.strip())


#: The type of an on/off switch (``--quick``): absent False, given True.
FLAG = bool
_METAVARS = {"m": "M", "m per px": "M", "Hz": "HZ", "px": "PX", "s": "S", "T": "T",
             "J m": "JM", "A m": "AM", "Pa s": "PAS"}


# ---------------------------------------------------------------------------- option tables
@dataclasses.dataclass(frozen=True)
class Option:
    """One option of a subcommand: a flag on the command line and a key of the TOML config.

    **Fields:**
    - `name`: the long flag without its dashes (``"pixel-size"``); the config key is the same
      with dashes or underscores (``pixel_size``).
    - `type`: converts one command-line string: ``float``, ``int``, ``str``, :func:`floats`,
      :func:`ints`, :func:`names`, or :data:`FLAG` for an on/off switch.
    - `unit`: shown in ``--help`` as ``(unit)`` right after `help`.
    - `default`: the value when neither flag nor config gives one.
    - `help`: what it is (before the unit); `more`: what follows the unit.
    - `required`: the subcommand checks it is given (shown as ``[required]``).
    - `default_text`: how ``--help`` shows the default, when not just the value ("" for none).
    - `choices`, `metavar`: as in argparse (`metavar` defaults from the unit).
    - `positional`: a positional argument (`nargs` ``"*"`` or ``"?"``), not a flag.
    """

    name: str
    type: Callable = float
    unit: str = ""
    default: Any = None
    help: str = ""
    more: str = ""
    required: bool = False
    default_text: str | None = None
    choices: tuple | None = None
    metavar: str | None = None
    positional: bool = False
    nargs: str | None = None

    @property
    def dest(self) -> str:
        return self.name.replace("-", "_")

    def help_text(self) -> str:
        text = self.help + (f" ({self.unit})" if self.unit else "") + self.more
        shown = self.default_text
        if shown is None:
            shown = "" if self.default is None or self.type is FLAG else _show(self.default)
        if self.required:
            text += " [required]"
        elif shown:
            text += f" [default: {shown}]"
        return text.replace("%", "%%")  # argparse formats help strings with %

    def add_to(self, parser: argparse.ArgumentParser) -> None:
        if self.type is FLAG:
            parser.add_argument(f"--{self.name}", action="store_true", help=self.help_text())
            return
        kwargs = dict(default=self.default, help=self.help_text(), choices=self.choices,
                      metavar=self.metavar or (None if self.choices else _METAVARS.get(self.unit)))
        if self.type is not str:
            kwargs["type"] = self.type
        if self.nargs is not None:
            kwargs["nargs"] = self.nargs
        if self.positional:
            parser.add_argument(self.dest, **kwargs)
        else:
            parser.add_argument(f"--{self.name}", **kwargs)

    def from_config(self, value, source: str):
        """A value from the TOML file as the command line would have given it."""
        if self.type is FLAG:
            if not isinstance(value, bool):
                raise UserError(f"{source}: {self.dest} must be true or false, got {value!r}")
            return value
        items = value if isinstance(value, list) else [value]
        try:
            if self.nargs in ("*", "+"):
                return [self.type(v) if self.type is not str else str(v) for v in items]
            if self.type is floats:
                return [float(v) for v in items]
            if self.type is ints:
                out = [int(v) for v in items]
                return out[0] if len(out) == 1 else tuple(out)
            if self.type is names:
                return tuple(str(v) for v in items) if isinstance(value, list) else names(value)
            if isinstance(value, list):
                raise TypeError
            out = self.type(value)
        except (TypeError, ValueError, argparse.ArgumentTypeError):
            raise UserError(f"{source}: {self.dest} = {value!r} is not valid for "
                            f"--{self.name}") from None
        if self.choices is not None and out not in self.choices:
            raise UserError(f"{source}: {self.dest} must be one of {list(self.choices)}")
        return out


def _show(value) -> str:
    if isinstance(value, (list, tuple)):
        return ",".join(_show(v) for v in value)
    return f"{value:g}" if isinstance(value, float) else str(value)


def _out(default, what=""):
    kind = "DIR" if "." not in default else "FILE"
    return Option("out", str, default=default, metavar=kind,
                  help=f"output {'folder' if kind == 'DIR' else 'file'}{what}")


def _filament_options(starting: bool = False) -> tuple[Option, ...]:
    start = " (starting value of the joint fit)" if starting else ""
    return (
        Option("length", unit="m", default=_TABLE1["length"], help="filament length L",
               default_text=f"{_TABLE1['length']:g}, Table 1 filament 0"),
        Option("radius", unit="m", default=_TABLE1["radius"], help="filament (bead) radius a"),
        Option("field", unit="T", default=_TABLE1["field"],
               help="rotating field amplitude mu0 H"),
        Option("bending-modulus", unit="J m", default=_TABLE1["bending_modulus"],
               help="bending modulus A", more=start),
        Option("magnetization", unit="A m", default=_TABLE1["magnetization"],
               help="magnetisation per length M", more=start),
        Option("viscosity", unit="Pa s", default=_TABLE1["viscosity"],
               help="fluid viscosity eta"),
        Option("n-segments", int, default=80, metavar="N",
               help="segments of the model centre line"),
    )


#: Every subcommand's options, in ``--help`` order (``--config`` is added to each).
OPTIONS: dict[str, tuple[Option, ...]] = {
    "demo": (
        _out("jaxfil-demo", " for the report"),
        Option("quick", FLAG, help="small images, few frames, N = 32 (about a minute)"),
        Option("seed", int, default=0, help="random seed"),
        Option("design", FLAG, help="add the condition that experiment design recommends and "
                                    "fit all jointly with the phase lags (default in full mode)"),
        Option("no-design", FLAG, help="no design step (default in quick mode)"),
        Option("no-progress", FLAG, help="no progress bars"),
    ),
    "simulate": (
        Option("frequencies", floats, "Hz", [1.0, 3.0, 5.0], "field frequencies f",
               ", comma-separated"),
        Option("heights", floats, "m", [2.95e-6, 11.6e-6, 20e-6], "height h above the wall",
               ", one for all or one per frequency"),
        *_filament_options(),
        Option("grid-points", int, default=41, metavar="N", help="flow grid points per side"),
        Option("extent", unit="m", help="half-width of the flow grid", default_text="0.8 L"),
        Option("rod-heights", floats, "m", help="also straight-rod fields at these heights"),
        Option("tracers", FLAG, help="also tracer paths near a rod and near the bent filament"),
        Option("no-figures", FLAG, help="HDF5 only, no PNG"),
        _out("jaxfil-simulation", ": simulation.h5, shapes.png, flow_<f>Hz.png"),
    ),
    "piv": (
        Option("images", str, nargs="*", positional=True, metavar="IMAGE",
               help="image files or a quoted glob pattern, frames a, b, a, b, ..."),
        Option("pixel-size", unit="m per px", required=True, help="object-plane pixel size"),
        Option("dt", unit="s", required=True,
               help="time between the two frames of a double frame"),
        Option("frame-rate", unit="Hz", help="double frames per second",
               more=", for the drift of the centre", default_text="the frame index"),
        Option("frequency", unit="Hz", help="field frequency f",
               more=", stored for the later stages"),
        Option("view", str, default="below", choices=("below", "above"),
               help="imaged from below through the wall (inverted microscope, mirrored) or from "
                    "above"),
        Option("window", ints, "px", 32, "interrogation window",
               "; several (e.g. 64,32) for multi-pass"),
        Option("step", ints, "px", 16, "window step", ", one or one per pass"),
        Option("dilation-radius", int, "px", 3, "growth of the filament mask"),
        Option("polarity", str, default="auto", choices=("auto", "bright", "dark"),
               help="filament brighter or darker than the background"),
        Option("beads", int, help="number of beads of the filament",
               more=" (with --bead-diameter: frames of another length are flagged and dropped)",
               default_text="not checked"),
        Option("bead-diameter", unit="px", help="bead diameter (filament width)",
               default_text="estimated per frame"),
        Option("pool-beads", FLAG,
               help="fit the bead chain's profile (radius, shape, blur) once for the whole "
                    "sequence and hold it in every frame; frames whose beads disagree are "
                    "flagged and dropped; the model is written to /geometry's attribute "
                    "'bead_model' (not with --bead-diameter, which fixes the beads)"),
        Option("vectors", str, nargs="*", metavar="FILE",
               help="take the vectors from PIVlab or OpenPIV exports (in px, one file per double "
                    "frame, or one PIVlab MAT file) instead of correlating; the images still give "
                    "the angles and centres"),
        Option("vectors-format", str, default="pivlab", choices=("pivlab", "openpiv"),
               help="format of --vectors"),
        _out("piv.h5"),
    ),
    "average": (
        Option("piv-file", str, nargs="?", positional=True, metavar="PIV_H5",
               help="output of 'jaxfil piv'"),
        Option("grid", unit="px", default=16.0, help="averaging grid spacing"),
        Option("radius", unit="px", default=9.0, help="averaging radius"),
        Option("extent", unit="px", help="half-width of the grid", default_text="that of the data"),
        Option("radii", floats, "m", help="circle radii", more=" for the line integrals",
               default_text="1.1 to 1.9 L/2"),
        Option("length", unit="m", default=_TABLE1["length"], help="filament length L",
               more=", for the default radii"),
        Option("field-phase", str, metavar="FILE",
               help="the recorded field direction at each double frame's frame a (rad, "
                    "counter-clockwise seen from +z, 0 = the image's +x; a text or .npy file, "
                    "one value per double frame of the sequence): writes the phase lag",
               default_text="no phase lag"),
        Option("start-phase", unit="rad", metavar="RAD",
               help="instead, the field direction at t = 0 (the field then turns at the file's "
                    "frequency; frame times from the PIV file)", default_text="no phase lag"),
        Option("exposure", unit="s", default=0.0,
               help="exposure time: the field is taken at mid-exposure", more=" (--start-phase)"),
        Option("angle-accuracy", unit="deg", default=0.0,
               help="systematic error of the absolute filament angle",
               more=", added to the phase lag's SE"),
        _out("average.h5"),
    ),
    "fit": (
        Option("averages", str, nargs="*", positional=True, metavar="AVERAGE_H5",
               help="outputs of 'jaxfil average', one per frequency"),
        Option("frequencies", floats, "Hz", help="field frequency of each file",
               default_text="read from the files"),
        *_filament_options(starting=True),
        Option("free", names, default=_FREE_DEFAULT, metavar="NAMES",
               help="parameters of the joint fit, comma-separated, from " + ", ".join(_FREE)
                    + "; the offsets are nuisance parameters of the frame convention"),
        Option("depth-of-correlation", unit="m", default_text="none",
               help="sd of a Gaussian weight in z over which the model velocity is averaged",
               more=" (µPIV measures a slab, not a plane)"),
        Option("near-filament", unit="m",
               help="leave the nodes closer than this to the filament out of the joint fit",
               more=", where PIV smooths the flow over its windows; 0 keeps all",
               default_text="1.5 interrogation windows, from the files"),
        Option("window-order", int, default=0, metavar="N",
               help="average the joint fit's model over the last PIV interrogation window and "
                    "the co-rotating averaging disk (sizes read from the files) by an N x N "
                    "Gauss-Legendre rule, as PIV measures it; 0: the model at the nodes"),
        Option("height-only", FLAG, help="only the straight-rod height fit"),
        Option("no-shape", FLAG, help="leave the measured centre line (the average files' shape "
                                      "group) out of the joint fit: flow data only"),
        Option("no-phase-lag", FLAG, help="leave the measured phase lag (the average files' "
                                          "phase_lag group) out of the joint fit"),
        _out("fit.h5"),
    ),
    "mixing": (
        Option("frequencies", floats, "Hz", help="field frequencies f", more=", comma-separated",
               default_text="--n-frequencies from 0.1 to 1.0 times the rigid step-out frequency"),
        Option("n-frequencies", int, default=8, metavar="N",
               help="number of default frequencies"),
        Option("height", unit="m", default=11.6e-6, help="height h of the filament above the wall"),
        *_filament_options(),
        Option("bending-moduli", floats, "J m", help="other bending moduli A to compare",
               more=", comma-separated", default_text="A/4, 4A"),
        Option("tracers", int, default=8, metavar="N", help="tracers of the lifted-fraction cloud",
               more=" (in the filament's plane, 0.3 to 0.45 L from the axis; 0: none)"),
        Option("rotations", float, default=30.0, metavar="N",
               help="rotations the tracers are followed for"),
        Option("lift", float, default=0.25, metavar="X",
               help="a tracer counts as lifted above the filament's plane + X L"),
        Option("disk-offset", float, default=0.25, metavar="X",
               help="axial-flux disk X L above the filament's plane"),
        Option("disk-radius", float, default=0.5, metavar="X", help="axial-flux disk radius X L"),
        Option("grid-points", int, default=25, metavar="N",
               help="grid points per side of the streamline plane"),
        Option("no-figures", FLAG, help="HDF5 only, no PNG"),
        _out("jaxfil-mixing", ": mixing.h5, mixing_flux.png, mixing_streamlines.png"),
    ),
    "design": (
        Option("fields", floats, "T", [3.44e-3, 1e-3], "candidate field amplitudes mu0 H",
               ", comma-separated"),
        Option("frequencies", floats, "Hz", [3.0, 1.0], "candidate field frequencies f",
               ", comma-separated"),
        Option("lengths", floats, "m", [_TABLE1["length"]], "candidate filament lengths L",
               ", comma-separated (the same beads)"),
        Option("heights", floats, "m", [11.6e-6, 8e-6], "height guesses h",
               ", one for all or one per frequency"),
        Option("radius", unit="m", default=_TABLE1["radius"], help="filament (bead) radius a"),
        Option("bending-modulus", unit="J m", default=_TABLE1["bending_modulus"],
               help="guess of the bending modulus A"),
        Option("magnetization", unit="A m", default=_TABLE1["magnetization"],
               help="guess of the magnetisation per length M"),
        Option("viscosity", unit="Pa s", default=_TABLE1["viscosity"], help="fluid viscosity eta"),
        Option("n-segments", int, default=80, metavar="N",
               help="segments of the model centre line"),
        Option("frames", int, default=100, metavar="N", help="frames averaged per condition"),
        Option("frame-noise", unit="m/s", metavar="MPS",
               help="standard error of one vector of one frame",
               default_text="--relative-noise times the tip speed"),
        Option("relative-noise", float, default=0.3, metavar="X",
               help="one frame's vector noise as a fraction of the tip speed 2 pi f L/2"),
        Option("noise-from", str, metavar="AVERAGE_H5",
               help="measure one frame's vector noise (relative to the tip speed) and its "
                    "spatial correlation from the frames of an average already taken (output "
                    "of 'jaxfil average'; near-filament nodes left out as 'jaxfil fit' does)",
               default_text="--relative-noise, independent vectors"),
        Option("phase-se", unit="rad", metavar="RAD",
               help="every candidate with its phase lag measured to this",
               default_text="no phase data"),
        Option("shape-se", unit="m", help="every candidate with its centre line measured to this",
               more=" per point", default_text="no shape data"),
        Option("extent", unit="m", help="half-width of the flow grid", default_text="0.9 L"),
        Option("grid-points", int, default=25, metavar="N", help="flow grid nodes per side"),
        Option("piv-window", unit="m", help="PIV interrogation window",
               more=", for the correlation of overlapping windows",
               default_text="independent vectors"),
        Option("base-field", floats, "T", help="conditions already measured: their amplitudes",
               more=" (with --base-frequency, --base-height; same length as them)"),
        Option("base-frequency", floats, "Hz", help="frequencies of the measured conditions"),
        Option("base-height", floats, "m", help="height guesses of the measured conditions"),
        Option("base-length", floats, "m", help="filament lengths of the measured conditions",
               default_text="the first of --lengths"),
        Option("criterion", str, default="bending_modulus",
               choices=("bending_modulus", "magnetization", "D"),
               help="minimise var(ln A), var(ln M) or log det of their covariance (D)"),
        Option("k", int, default=1, metavar="N", help="conditions to choose"),
        _out("design.h5"),
    ),
    "report": (
        Option("folder", str, nargs="?", positional=True, metavar="DIR",
               help="where the result files are"),
        Option("out", str, metavar="DIR", help="output folder", default_text="the folder itself"),
    ),
}

#: One line (``jaxfil --help``) and a paragraph (``jaxfil <command> --help``) per subcommand.
DESCRIPTIONS = {
    "demo": ("the whole pipeline on synthetic µPIV data with known truth",
             "Filament 0 of Table 1 at 1, 3 and 5 Hz (h = 2.95, 11.6, 20 µm): steady shapes and "
             "flows -> synthetic µPIV double frames (6.1 Hz camera, drift, noise, 0.53 µm "
             "tracers) -> mask, angles, centre, PIV -> co-rotating average, line integrals -> "
             "height fit -> joint (h, A, M) fit -> report folder (HDF5 per stage, PNG figures, "
             "summary.md with true vs fitted ± SE)."),
    "simulate": ("steady shapes and flows of a filament (HDF5 + PNG)",
                 "Steady co-rotating states at several field frequencies: shapes, force "
                 "densities, tension, and the flow on a grid in the plane z = h. Without "
                 "arguments: filament 0 of Table 1 at 1, 3, 5 Hz."),
    "piv": ("double-frame images -> angles, centres, PIV fields (HDF5)",
            "Reads a double-frame sequence (TIFF stack or pages a, b, a, b, ...; PNG/BMP files in "
            "that order), finds the filament mask, rotation angles and the centre of rotation "
            "(with linear drift), and correlates every double frame. Writes /piv (fields in px, "
            "px/frame) and /geometry."),
    "average": ("co-rotating average and line integrals (HDF5)",
                "Rotates every PIV field of a piv.h5 into the filament's frame (centre of "
                "rotation at the origin, mid-part along +x), averages on a grid, converts to "
                "metres and m/s, and computes circulation and flux on circles. Writes /average "
                "(m), /average_px and /integrals."),
    "fit": ("height fit and joint (h, A, M) fit (HDF5)",
            "Fits averaged fields (outputs of 'jaxfil average', one per frequency): the "
            "straight-rod height fit along x = ±L/4 per field, then the joint fit of "
            "per-frequency heights and shared A and M with the full model."),
    "mixing": ("pumping of the bent filament vs a straight rod, over frequency (HDF5 + PNG)",
               "Steady states of the filament, of the same filament at other bending moduli and "
               "of a straight rigid rod of the same length, at frequencies up to step-out: the "
               "axial flux through a disk above the filament (upward > 0), the radial inflow on "
               "circles in its plane (peak over r), and the fraction of a tracer cloud lifted "
               "above a height after some rotations. Writes /mixing and figures of them against "
               "frequency and of the streamlines in a vertical plane through the axis."),
    "design": ("expected SEs of candidate measurements, greedy choice of the next (HDF5)",
               "For every combination of the candidate field amplitudes, frequencies and "
               "filament lengths: the standard errors of ln h, ln A and ln M that its averaged "
               "flow field (and the phase lag and centre line, when measured) would give, from "
               "the Fisher information at the guessed parameters; then the k conditions that, "
               "added to those already measured (--base-*), minimise the criterion. Prints the "
               "table; writes /design. Candidates above step-out are marked infeasible."),
    "report": ("figures and summary.md from result files",
               "Reads average_*.h5, fit.h5 and (when present) simulation.h5 and truth.h5 in a "
               "folder and writes PNG figures and summary.md."),
}


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (and the hint where to find help) and exit status 2."""

    def error(self, message):
        self.exit(USER_ERROR, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``jaxfil`` and all its subcommands, from :data:`OPTIONS`."""
    top = _Parser(prog="jaxfil", description=(
        "Flexible ferromagnetic filaments rotating above a wall: simulate, process µPIV images, "
        "average, fit, report. SI units throughout (m, s, T, J m, A m, Pa s); image quantities "
        "in px. Positive frequency = counter-clockwise seen from +z (into the fluid)."))
    top.add_argument("--version", action="store_true", help="print the version and exit")
    sub = top.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for command, options in OPTIONS.items():
        summary, description = DESCRIPTIONS[command]
        p = sub.add_parser(command, help=summary, description=description)
        for option in options:
            option.add_to(p)
        p.add_argument("--config", metavar="TOML",
                       help="TOML file with any of these options as keys (dashes or "
                            f"underscores; a [{command}] table overrides top-level keys); flags "
                            "win")
    return top


# ------------------------------------------------------------------------------ configuration
def _parse(argv):
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None or getattr(args, "config", None) is None:
        return parser, args
    table = {o.dest: o for o in OPTIONS[args.command]}
    values = cfg.config_for(cfg.load_config(args.config), args.command,
                            {name: [o.dest for o in opts] for name, opts in OPTIONS.items()},
                            source=args.config)
    values = {k: table[k].from_config(v, args.config) for k, v in values.items()}
    sub = next(a for a in parser._actions
               if isinstance(a, argparse._SubParsersAction)).choices[args.command]
    sub.set_defaults(**values)
    args = parser.parse_args(argv)
    # Positional lists given only in the file: argparse's nargs="*" default is [] otherwise.
    for k, v in values.items():
        if table[k].nargs == "*" and getattr(args, k) == [] and v:
            setattr(args, k, v)
    return parser, args


# ------------------------------------------------------------------------------- validation
def _positive(args, *names):
    for name in names:
        value = getattr(args, name)
        if value is None:
            raise UserError(f"--{name.replace('_', '-')} is required (give it as a flag or in "
                            "the --config file)")
        values = value if isinstance(value, (list, tuple)) else [value]
        for v in values:
            if not (math.isfinite(v) and v > 0):
                raise UserError(f"--{name.replace('_', '-')} must be positive, got {v:g}")


def _filament_params(args):
    _positive(args, "length", "radius", "field", "bending_modulus", "magnetization", "viscosity")
    if args.radius * 2 >= args.length:
        raise UserError(f"--radius ({args.radius:g} m) must be much smaller than --length "
                        f"({args.length:g} m)")
    if args.n_segments < 2:
        raise UserError(f"--n-segments must be at least 2, got {args.n_segments}")
    return {k: float(getattr(args, k)) for k in _TABLE1}


def _check_heights(heights, n, radius):
    if len(heights) not in (1, n):
        raise UserError(f"give one height or one per frequency ({n}), got {len(heights)}")
    for h in heights:
        if not h > radius:
            raise UserError(f"height {h:g} m must exceed the radius {radius:g} m (the filament "
                            "would touch the wall); heights are in metres, e.g. 11.6e-6")


def _progress_enabled(args):
    return not getattr(args, "no_progress", False)


# --------------------------------------------------------------------------------- commands
def _cmd_demo(args):
    from ._demo import run_demo

    if args.design and args.no_design:
        raise UserError("give --design or --no-design, not both")
    design = True if args.design else (False if args.no_design else None)
    res = run_demo(args.out, quick=args.quick, seed=args.seed, progress=_progress_enabled(args),
                   design=design)
    print(f"report: {res['summary']}")
    if res["missing"]:
        for stage, why in res["missing"].items():
            print(f"stage '{stage}' did not run: {why}", file=sys.stderr)
        return MISSING_STAGE
    return 0


def _cmd_simulate(args):
    from ._simulate import simulate_stage

    params = _filament_params(args)
    freqs = args.frequencies
    if not freqs:
        raise UserError("--frequencies needs at least one frequency (Hz)")
    for f in freqs:
        if not f == f or f == 0 or abs(f) == float("inf"):
            raise UserError(f"frequencies must be finite and non-zero (Hz), got {f:g}")
    _check_heights(args.heights, len(freqs), params["radius"])
    if args.grid_points < 2:
        raise UserError(f"--grid-points must be at least 2, got {args.grid_points}")
    if args.extent is not None:
        _positive(args, "extent")
    if args.rod_heights is not None:
        _check_heights(args.rod_heights, len(args.rod_heights), params["radius"])
    path, states = simulate_stage(args.out, params=params, frequencies=freqs,
                                  heights=args.heights, n_segments=args.n_segments,
                                  grid_points=args.grid_points, extent=args.extent,
                                  figures=not args.no_figures, tracers=args.tracers,
                                  rod_heights=args.rod_heights)
    for f, st in zip(freqs, states):
        print(f"{f:g} Hz: phase lag {float(st.phase_lag):.4f} rad, "
              f"step-out estimate {float(st.step_out_estimate):.3g} Hz")
    print(f"wrote {path}")
    return 0


def _cmd_piv(args):
    from ._images import read_images
    from ._piv import piv_stage, write_piv

    if not args.images:
        raise UserError("no images given (files or a quoted glob pattern, frames a, b, a, b, ...)")
    _positive(args, "pixel_size", "dt")
    if args.frame_rate is not None:
        _positive(args, "frame_rate")
    if args.pixel_size > 1e-3:
        raise UserError(f"--pixel-size {args.pixel_size:g} m per px is implausible: the unit is "
                        "metres (e.g. 0.65e-6)")
    frames = read_images(args.images if len(args.images) > 1 else args.images[0])
    times = None if args.frame_rate is None else np.arange(len(frames)) / args.frame_rate
    if args.beads is not None and (args.beads < 1 or args.bead_diameter is None):
        raise UserError("--beads needs a positive count and --bead-diameter (px)")
    if args.bead_diameter is not None:
        _positive(args, "bead_diameter")
        if args.pool_beads:  # the given diameter would silently replace the pooled fit
            raise UserError("--pool-beads fits the beads from the sequence and --bead-diameter "
                            "fixes them: give one of the two")
    settings = PivSettings(window=args.window, step=args.step,
                           dilation_radius=args.dilation_radius, polarity=args.polarity,
                           n_beads=args.beads, bead_diameter=args.bead_diameter,
                           pool_beads=args.pool_beads)
    vectors = None
    if args.vectors:
        vectors = _read_vectors(args.vectors, args.vectors_format)
        if len(vectors) != len(frames):
            raise UserError(f"--vectors gives {len(vectors)} fields for {len(frames)} double "
                            "frames; need one per double frame")
    res = piv_stage(frames, times=times, settings=settings, fields=vectors)
    res["times"] = None if times is None else times[res["frame_index"]]
    params = {"pixel_size": args.pixel_size, "dt": args.dt, "view": args.view,
              "frame_rate": args.frame_rate, "frequency": args.frequency,
              "window": args.window, "step": args.step, "images": list(args.images),
              "pool_beads": args.pool_beads}
    path = write_piv(args.out, res, params)
    print(f"{len(frames)} double frames, {len(np.unique(np.round(res['angles'])))} distinct "
          f"angles, centre {res['common_centre'].round(1).tolist()} px -> {path}")
    model = res["bead_model"]
    if model is not None:
        print(f"  pooled beads: radius {model.radius:.3f} +- {model.radius_se:.3f} px, shape "
              f"{model.shape:g}, blur {model.blur:.2f} px")
        if model.note:
            print(f"  pooled beads: {model.note}")
    elif args.pool_beads:
        print("  --pool-beads: no frame's beads could be fitted; each frame estimated alone")
    for k in np.flatnonzero(res["flagged"]):
        print(f"  frame {k} dropped: {res['reasons'][k]}")
    for k, note in enumerate(res["notes"]):
        if note:
            print(f"  frame {k} used, noted: {note}")
    return 0


def _read_vectors(paths, kind):
    """PIVlab / OpenPIV exports as a list of fields in pixels (one per double frame), with the
    origin at the centre of pixel (0, 0)."""
    import piv

    files = []
    for p in paths:
        matches = sorted(glob.glob(p)) if any(ch in p for ch in "*?[") else [p]
        if not matches:
            raise UserError(f"no vector files match {p!r}")
        files += matches
    fields = []
    for path in files:
        got = piv.read_pivlab(path) if kind == "pivlab" else piv.read_openpiv(path)
        fields += got if isinstance(got, list) else [got]
    if any(f.unit != "px" for f in fields):
        raise UserError("--vectors must be in pixels and px/frame (export PIVlab / OpenPIV "
                        "results uncalibrated); jaxfil converts with --pixel-size and --dt")
    if kind == "pivlab":
        # PIVlab counts pixels from 1 (MATLAB); the images' angles and centres count from 0.
        fields = [f.replace(x=np.asarray(f.x, float) - 1.0, y=np.asarray(f.y, float) - 1.0)
                  for f in fields]
    return fields


def _cmd_average(args):
    from ._average import average_stage, write_average
    from ._piv import read_piv

    if not args.piv_file:
        raise UserError("no PIV file given (the output of 'jaxfil piv')")
    _positive(args, "grid", "radius", "length")
    if args.extent is not None:
        _positive(args, "extent")
    fields, geometry, params = read_piv(args.piv_file)
    for key in ("pixel_size", "dt"):
        if not isinstance(params.get(key), (int, float)):
            raise UserError(f"{args.piv_file} has no {key} parameter (not written by 'jaxfil piv')")
    if args.radii is not None:
        _positive(args, "radii")
        if max(args.radii) > 1.0:
            raise UserError("--radii are in metres (e.g. 40e-6), got values above 1 m")
    settings = PivSettings(grid=args.grid, radius=args.radius)
    frequency = params.get("frequency")
    phase = _recorded_phase(args, geometry, frequency)
    res = average_stage(fields, geometry["angles"], geometry["centres"],
                        pixel_size=params["pixel_size"], dt=params["dt"],
                        view=params.get("view", "below"),
                        frequency=frequency if isinstance(frequency, (int, float)) else None,
                        settings=settings, extent=args.extent, radii=args.radii,
                        length=args.length, footprint=geometry.get("footprint"),
                        centrelines=geometry.get("centrelines"), **phase)
    out_params = dict(params, grid=args.grid, averaging_radius=args.radius, length=args.length)
    path = write_average(args.out, res, out_params)
    print(f"co-rotating average on {res['average'].shape} nodes -> {path}")
    if res.get("phase_lag") is not None:
        lag = res["phase_lag"]
        print(f"phase lag {np.rad2deg(lag.value):.3f} ± {np.rad2deg(lag.stderr):.3f} deg over "
              f"{lag.n_frames} frames")
    return 0


def _recorded_phase(args, geometry, frequency):
    """average_stage's field-phase arguments from --field-phase / --start-phase ({} without)."""
    if args.field_phase is not None and args.start_phase is not None:
        raise UserError("give --field-phase or --start-phase, not both")
    if args.exposure < 0 or args.angle_accuracy < 0:
        raise UserError("--exposure and --angle-accuracy must be >= 0")
    out = dict(angle_accuracy=args.angle_accuracy)
    used = np.asarray(geometry.get("frame_index", np.arange(len(geometry["angles"]))), int)
    if args.field_phase is not None:
        path = args.field_phase
        try:
            phase = np.load(path) if path.endswith(".npy") else np.loadtxt(path, ndmin=1)
        except (OSError, ValueError) as err:
            raise UserError(f"--field-phase: cannot read {path}: {err}") from None
        phase = np.asarray(phase, float).ravel()
        if phase.size <= used.max(initial=-1):
            raise UserError(f"--field-phase has {phase.size} values; the PIV file's sequence has "
                            f"at least {used.max() + 1} double frames (one value each)")
        return dict(out, field_phase=phase[used])
    if args.start_phase is not None:
        if not isinstance(frequency, (int, float)) or geometry.get("times") is None:
            raise UserError("--start-phase needs the field frequency and the frame times in the "
                            "PIV file (written by 'jaxfil piv --frequency ...')")
        return dict(out, start_phase=args.start_phase, times=geometry["times"],
                    exposure=args.exposure)
    return {}


def _cmd_fit(args):
    from ._average import read_average
    from ._fit import estimate, fit_stage, near_cutoff, read_phase_lag, read_shape, write_fit

    if not args.averages:
        raise UserError("no averaged fields given (outputs of 'jaxfil average')")
    params = _filament_params(args)
    averages, freqs, distances, cutoffs, file_params = [], [], [], [], []
    frame_stacks, shapes, lags = [], [], []
    for path in args.averages:
        avg, info, p = read_average(path)
        averages.append(avg)
        shapes.append(None if args.no_shape else read_shape(path))
        lags.append(None if args.no_phase_lag else read_phase_lag(path))
        frame_stacks.append(info.get("frames"))
        file_params.append(p)
        freqs.append(p.get("frequency"))
        distances.append(info["distance"])
        if p.get("window") is not None and isinstance(p.get("pixel_size"), (int, float)):
            cutoffs.append(near_cutoff(p["window"], p["pixel_size"]))
    if args.frequencies is not None:
        if len(args.frequencies) != len(averages):
            raise UserError(f"--frequencies gives {len(args.frequencies)} values for "
                            f"{len(averages)} files")
        freqs = list(args.frequencies)
    missing = [p for p, f in zip(args.averages, freqs) if not isinstance(f, (int, float))]
    if missing:
        raise UserError(f"no field frequency known for {', '.join(missing)}: give --frequencies")
    free = tuple(args.free)
    bad = [f for f in free if f not in _FREE]
    if bad:
        raise UserError(f"--free: unknown parameter(s) {', '.join(bad)} (choose from "
                        f"{', '.join(_FREE)})")
    if args.depth_of_correlation is not None:
        _positive(args, "depth_of_correlation")
    cutoff = args.near_filament
    if cutoff is None and cutoffs and all(d is not None for d in distances):
        cutoff = max(cutoffs)
    if cutoff is not None and not cutoff > 0:
        cutoff = None
    if cutoff is not None and any(d is None for d in distances):
        raise UserError("--near-filament needs averages written by 'jaxfil average' from a "
                        "'jaxfil piv' file (they hold the filament's footprint)")
    window = {}
    if args.window_order < 0:
        raise UserError(f"--window-order must be >= 0, got {args.window_order}")
    if args.window_order > 0:
        lacking = [f for f, p in zip(args.averages, file_params)
                   if p.get("window") is None
                   or not isinstance(p.get("pixel_size"), (int, float))]
        if lacking:
            raise UserError("--window-order needs the PIV window and pixel size in the files "
                            "(written by 'jaxfil piv' and 'jaxfil average'): "
                            + ", ".join(lacking))
        window = dict(
            window=[float(np.atleast_1d(p["window"])[-1]) * p["pixel_size"] for p in file_params],
            averaging_radius=[float(p.get("averaging_radius", 0.0)) * p["pixel_size"]
                              for p in file_params],
            window_order=args.window_order)
    res = fit_stage(averages, freqs, params=params, n_segments=args.n_segments, free=free,
                    joint=not args.height_only, depth_of_correlation=args.depth_of_correlation,
                    distances=distances, near_cutoff=cutoff, frames=frame_stacks,
                    shapes=shapes, phase_lags=lags, **window)
    path = write_fit(args.out, res, dict(params, n_segments=args.n_segments,
                                         files=list(args.averages)))
    for f, r in zip(freqs, res["height"]):
        h, se = estimate(r, "height")
        print(f"{f:g} Hz: height fit h = {h[0]:.4g} ± {se[0]:.2g} m ({r.message})")
    if res["joint"] is not None:
        j = res["joint"]
        a, sa = estimate(j, "bending_modulus")
        m, sm = estimate(j, "magnetization")
        h, sh = estimate(j, "height")
        print("joint fit: h = " + ", ".join(f"{v:.4g} ± {e:.2g}" for v, e in zip(h, sh))
              + f" m, A = {a[0]:.4g} ± {sa[0]:.2g} J m, M = {m[0]:.4g} ± {sm[0]:.2g} A m "
              f"({j.message})")
        used = [f for f, n in zip(args.averages, res["shape_points"]) if n]
        print("shape data (measured centre line) used from " + ", ".join(used) if used else
              "no shape data in the joint fit" + (" (--no-shape)" if args.no_shape else ""))
        with_lag = [f for f, lag in zip(args.averages, lags) if lag is not None]
        print("phase lag fitted from " + ", ".join(with_lag) if with_lag else
              "no phase lag in the joint fit" + (" (--no-phase-lag)" if args.no_phase_lag
                                                  else ""))
    print(f"wrote {path}")
    return 0


def _cmd_mixing(args):
    from ._mixing_stage import mixing_stage

    params = _filament_params(args)
    _check_heights([args.height], 1, params["radius"])
    if args.frequencies is not None:
        _positive(args, "frequencies")
    if args.n_frequencies < 1:
        raise UserError(f"--n-frequencies must be at least 1, got {args.n_frequencies}")
    if args.bending_moduli is not None:
        _positive(args, "bending_moduli")
    _positive(args, "rotations", "lift", "disk_offset", "disk_radius")
    if args.tracers < 0 or args.grid_points < 2:
        raise UserError("--tracers must be at least 0 and --grid-points at least 2")
    path, res = mixing_stage(args.out, params=params, height=args.height,
                             frequencies=args.frequencies, n_frequencies=args.n_frequencies,
                             bending_moduli=args.bending_moduli, n_segments=args.n_segments,
                             disk_offset=args.disk_offset, disk_radius=args.disk_radius,
                             n_tracers=args.tracers, n_rotations=args.rotations, lift=args.lift,
                             grid_points=args.grid_points, figures=not args.no_figures)
    freqs = res["frequencies"]
    for name in [c for c in res["attrs"]["cases"] if c in res]:
        case = res[name]
        ok = case["converged"]
        q = case["axial_flux"]
        best = int(np.nanargmax(q)) if ok.any() else None
        text = ("no steady state at these frequencies" if best is None else
                f"max axial flux {q[best] * 1e18:.4g} µm^3/s at {freqs[best]:.3g} Hz, lifted "
                f"fraction {case['lifted_fraction'][best]:.2f} there")
        steps = f"; steps out above {freqs[ok].max():.3g} Hz" if ok.any() and not ok.all() else ""
        print(f"{case['attrs']['label']}: {text}{steps}")
    print(f"wrote {path}")
    return 0


def _cmd_design(args):
    from ._design_stage import candidates_from, design_stage, write_design

    _positive(args, "fields", "lengths", "heights", "radius", "bending_modulus",
              "magnetization", "viscosity", "relative_noise")
    for f in list(args.frequencies) + list(args.base_frequency or []):
        if not (math.isfinite(f) and f != 0):
            raise UserError(f"frequencies must be finite and non-zero (Hz), got {f:g}")
    for name in ("frame_noise", "phase_se", "shape_se", "extent", "piv_window"):
        if getattr(args, name) is not None:
            _positive(args, name)
    for name in ("frames", "grid_points"):
        if getattr(args, name) < (1 if name == "frames" else 2):
            raise UserError(f"--{name.replace('_', '-')} must be at least "
                            f"{1 if name == 'frames' else 2}, got {getattr(args, name)}")
    if args.k < 1:
        raise UserError(f"--k must be at least 1, got {args.k}")
    if args.n_segments < 2:
        raise UserError(f"--n-segments must be at least 2, got {args.n_segments}")
    if args.radius * 2 >= min(args.lengths):
        raise UserError(f"--radius ({args.radius:g} m) must be much smaller than --lengths")
    _check_heights(args.heights, len(args.frequencies), args.radius)
    fil = jaxfil.Filament(args.lengths[0], args.radius, args.bending_modulus,
                          args.magnetization, n_segments=args.n_segments)

    noise = None if args.noise_from is None else _measured_noise(args.noise_from,
                                                                 args.lengths[0])

    def common(length):
        extent = 0.9 * length if args.extent is None else args.extent
        return dict(frames=args.frames, frame_noise=args.frame_noise,
                    relative_noise=args.relative_noise, phase_se=args.phase_se,
                    shape_se=args.shape_se, extent=extent,
                    spacing=2 * extent / (args.grid_points - 1), piv_window=args.piv_window,
                    noise=noise)

    cands = [c for length in args.lengths for c in candidates_from(
        args.fields, args.frequencies, [length], args.heights, fil=fil, **common(length))]
    base = []
    given = [args.base_field, args.base_frequency, args.base_height]
    if any(g is not None for g in given):
        if any(g is None for g in given) or len({len(g) for g in given}) != 1:
            raise UserError("--base-field, --base-frequency and --base-height must be given "
                            "together, one entry per measured condition")
        lengths = args.base_length or [args.lengths[0]] * len(args.base_field)
        if len(lengths) not in (1, len(args.base_field)):
            raise UserError("--base-length: give one length or one per measured condition")
        lengths = lengths * len(args.base_field) if len(lengths) == 1 else lengths
        _check_heights(args.base_height, len(args.base_height), args.radius)
        for b, f, h, length in zip(args.base_field, args.base_frequency, args.base_height,
                                   lengths):
            base += candidates_from([b], [f], [length], [h], fil=fil, **common(length))
    res, group = design_stage(cands, base, fil=fil, viscosity=args.viscosity,
                              criterion=args.criterion, k=args.k)
    print(res.table())
    path = write_design(args.out, group, {
        "radius": args.radius, "bending_modulus": args.bending_modulus,
        "magnetization": args.magnetization, "viscosity": args.viscosity,
        "n_segments": args.n_segments, "frames": args.frames, "criterion": args.criterion,
        "k": args.k})
    print(f"wrote {path}")
    return 0


def _measured_noise(path, length):
    """inverse.measured_noise of an average file's frames, on the nodes 'jaxfil fit' uses."""
    import inverse

    from ._average import read_average
    from ._fit import exclude_near_filament, near_cutoff

    avg, info, p = read_average(path)
    if info.get("frames") is None:
        raise UserError(f"--noise-from: {path} has no per-frame stack (/frames); write it with "
                        "'jaxfil average'")
    if info.get("distance") is not None and p.get("window") is not None and \
            isinstance(p.get("pixel_size"), (int, float)):
        avg = exclude_near_filament(avg, info["distance"],
                                    near_cutoff(p["window"], p["pixel_size"]))[0]
    frequency = p.get("frequency") if isinstance(p.get("frequency"), (int, float)) else None
    length = p.get("length") if isinstance(p.get("length"), (int, float)) else length
    noise = inverse.measured_noise(info["frames"], avg, frequency=frequency, length=length)
    rel = (f" = {100 * noise.relative_noise:.3g} % of the tip speed at {frequency:g} Hz"
           if frequency is not None else " (no frequency in the file: taken as it is)")
    print(f"measured noise ({path}): one frame's vector {noise.frame_noise:.3g} m/s{rel}, "
          f"{noise.n_frames} frames, {noise.n_vectors} components")
    return noise


def _cmd_report(args):
    from ._report import report_stage

    if not args.folder:
        raise UserError("no folder given (where average_*.h5, fit.h5 ... are)")
    path = report_stage(args.folder, args.out)
    print(f"wrote {path}")
    return 0


_COMMANDS = {"demo": _cmd_demo, "simulate": _cmd_simulate, "piv": _cmd_piv,
             "average": _cmd_average, "fit": _cmd_fit, "mixing": _cmd_mixing,
             "design": _cmd_design, "report": _cmd_report}


def _user_errors():
    """Exception types that mean the input was wrong, not the program."""
    errors = [UserError, ValueError, FileNotFoundError, IsADirectoryError, NotADirectoryError,
              PermissionError, SchemaError]
    return tuple(errors) + (jaxfil.SteppedOutError,)


def _one_line(err) -> str:
    text = str(err).strip() or type(err).__name__
    return " ".join(text.split())


CLASSIC_EMITTERS_FLAG = "--xla_cpu_use_fusion_emitters=false"


def _prefer_classic_cpu_emitters(environ) -> bool:
    """Compile this process's programs with XLA:CPU's classic emitters (an application choice,
    made before JAX starts its backend; the library never sets it).

    On the 2-core AMD EPYC, idle (README "Accuracy and speed of the forward model", session 13):
    one joint fit's first call 12.2-12.7 s against 18.0-18.3 s, warm 0.45-0.55 s against
    0.47-0.49 s, the 1, 3, 5 Hz fit warm 0.89 against 1.08-1.18 s; the PIV as fast either way.
    Left alone where ``XLA_FLAGS`` already names the option, where ``JAXFIL_XLA_DEFAULTS=1``, or
    once the backend has started (a second call in one process: too late to matter).

    **Returns:** whether the flag was added to ``environ["XLA_FLAGS"]``.
    """
    from jax._src import xla_bridge  # the public API has no "has the backend started" query

    flags = environ.get("XLA_FLAGS", "")
    if (environ.get("JAXFIL_XLA_DEFAULTS", "") not in ("", "0")
            or "xla_cpu_use_fusion_emitters" in flags or xla_bridge.backends_are_initialized()):
        return False
    environ["XLA_FLAGS"] = f"{flags} {CLASSIC_EMITTERS_FLAG}".strip()
    return True


def main(argv=None) -> int:
    """Run the ``jaxfil`` command line; returns the exit status.

    **Arguments:**
    - `argv`: the arguments (default ``sys.argv[1:]``).

    **Returns:** 0 on success, 2 for a user error (one line on stderr), 3 when a stage needs a
    library function this installation lacks.
    """
    from_console = argv is None
    argv = sys.argv[1:] if argv is None else list(argv)
    debug = os.environ.get("JAXFIL_DEBUG", "") not in ("", "0")
    try:
        parser, args = _parse(argv)
    except ValueError as err:  # configuration file problems
        print(f"jaxfil: error: {_one_line(err)}", file=sys.stderr)
        return USER_ERROR
    except SystemExit as done:  # --help (0) or a command-line error (2, message printed)
        return int(done.code or 0)
    if args.version:
        print(f"jaxfil {jaxfil.__version__}")
        return 0
    if args.command is None:
        parser.print_help()
        return USER_ERROR
    if from_console and _BLAS_LOADED_UNLIMITED and os.environ.get("JAXFIL_NO_REEXEC") is None:
        # Too late for this process (see the top of the module): run again with one BLAS thread.
        os.environ["JAXFIL_NO_REEXEC"] = "1"
        sys.stdout.flush()
        os.execv(sys.executable, [sys.executable, "-m", "jaxfil.app.cli", *argv])
    # Compile once per machine: later runs load the compiled programs (JAXFIL_NO_CACHE=1: off).
    jaxfil.enable_compilation_cache()
    _prefer_classic_cpu_emitters(os.environ)
    try:
        return _COMMANDS[args.command](args)
    except StageMissing as err:
        if debug:
            raise
        print(f"jaxfil {args.command}: not available: {_one_line(err)}", file=sys.stderr)
        return MISSING_STAGE
    except _user_errors() as err:
        if debug:
            raise
        print(f"jaxfil {args.command}: error: {_one_line(err)}", file=sys.stderr)
        return USER_ERROR
    except KeyboardInterrupt:
        print(f"jaxfil {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
