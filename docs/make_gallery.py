"""Make the README's gallery from one demo run, so that its figures and table cannot go stale.

    python docs/make_gallery.py              # runs `jaxfil demo` (full, seed 0), ~3 min, 2 cores
    python docs/make_gallery.py --quick         # the quick demo instead
    python docs/make_gallery.py --from DIR      # an existing report folder (of `jaxfil demo`)

Copies the report's figures, reduced, into ``docs/gallery/`` and rewrites the part of README.md
between ``<!-- gallery:start -->`` and ``<!-- gallery:end -->``: the fitted-vs-true table is the
one of the run's ``summary.md``, with the run's mode, seed and stage times above it.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import re
import sys
import tempfile

ROOT = pathlib.Path(__file__).resolve().parent.parent
GALLERY = ROOT / "docs" / "gallery"
README = ROOT / "README.md"
START, END = "<!-- gallery:start -->", "<!-- gallery:end -->"

# (figure, the text above it); figures the run did not make (e.g. tracer paths in quick mode)
# are left out.
FIGURES = [
    ("fields_measured.png", "Co-rotating averaged fields from the synthetic µPIV images "
     "(streamlines over the speed normalised by the tip speed ωL/2)"),
    ("model_vs_measured_3Hz.png", "Fitted model and measured field at 3 Hz, and their "
     "difference"),
    ("rod_fields.png", "Straight rotating rod at three heights"),
    ("height_fit_1Hz.png", "The paper's height fit, v_y along x = ±L/4 at 1 Hz"),
    ("height_vs_frequency.png", "Fitted heights against frequency with ±2 SE"),
    ("line_integrals.png", "Circulation and flux on circles around the filament: model lines "
     "(the fitted model's field on the same grid through the same `piv.line_integrals`), "
     "measured crosses. The in-plane flux is negative, an inflow: the flow leaves along the "
     "rotation axis"),
    ("tracer_paths.png", "Tracer trajectories near a straight rod and near the bent filament, "
     "coloured by time"),
    ("shapes.png", "The steady shapes"),
]
MAX_WIDTH = 900  # px of the reduced copies (256 colours)


def _section(summary: str, title: str) -> list[str]:
    """The lines of one ``## title`` section of summary.md (without the heading)."""
    lines = summary.splitlines()
    try:
        start = lines.index(f"## {title}") + 1
    except ValueError:
        raise SystemExit(f"summary.md has no '## {title}' section: did the fit stage run?")
    end = next((k for k in range(start, len(lines)) if lines[k].startswith("## ")), len(lines))
    return lines[start:end]


def _reduce(src: pathlib.Path, dst: pathlib.Path) -> None:
    from PIL import Image

    with Image.open(src) as image:
        if image.width > MAX_WIDTH:
            height = round(image.height * MAX_WIDTH / image.width)
            image = image.resize((MAX_WIDTH, height), Image.LANCZOS)
        image = image.convert("RGB").quantize(256)  # a figure needs few colours: 4x smaller
        fd, tmp = tempfile.mkstemp(suffix=".png", dir=dst.parent)
        os.close(fd)
        image.save(tmp, optimize=True)
    os.chmod(tmp, 0o644)
    os.replace(tmp, dst)


def gallery_markdown(report: pathlib.Path, how: str) -> str:
    """The README's gallery section from a report folder (figures already copied)."""
    summary = (report / "summary.md").read_text(encoding="utf-8")
    table = _section(summary, "Fitted vs true parameters")
    stages = [line for line in _section(summary, "Stages") if line.startswith("| ")
              and not line.startswith(("| stage", "|---"))]
    total = sum(float(line.split("|")[2]) for line in stages)
    out = [START, "", f"{how}: {total / 60:.1f} minutes of stage time; made by "
           "`python docs/make_gallery.py` (the figures in `docs/gallery/` are reduced copies of "
           "the report folder's).", ""]
    rows = [line for line in table if line.startswith("|")]
    out += [table[k] for k in range(len(table)) if table[k] and not table[k].startswith("|")][:1]
    out += [""] + rows + [""]
    for name, text in FIGURES:
        if (GALLERY / name).exists():
            out += [f"{text} (`{name}`):", "", f"![{name[:-4]}](docs/gallery/{name})", ""]
    out += ["The report folder also holds `flow_<f>Hz.png` (model flow maps at z = h), "
            "`model_vs_measured_<f>Hz.png` and `height_fit_<f>Hz.png` for every frequency, and "
            "`summary.md`.", "", END]
    return "\n".join(out)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--from", dest="source", metavar="DIR",
                        help="an existing report folder of `jaxfil demo` instead of a new run")
    parser.add_argument("--quick", action="store_true", help="run the quick demo")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.source:
        report, machine = pathlib.Path(args.source), ""
    else:
        sys.path.insert(0, str(ROOT))
        from jaxfil.app import run_demo

        report = pathlib.Path(tempfile.mkdtemp(prefix="jaxfil-gallery-"))
        run_demo(str(report), quick=args.quick, seed=args.seed, progress=False)
        machine = (f" on {os.cpu_count()} CPU cores at load {os.getloadavg()[0]:.1f}")
    summary = (report / "summary.md").read_text(encoding="utf-8")
    seed = re.search(r"^- seed (\d+)", summary, flags=re.M)
    quick = "(quick mode)" in summary
    how = (f"A `jaxfil demo{' --quick' if quick else ''}` run "
           f"(seed {seed.group(1) if seed else '?'}){machine}")
    GALLERY.mkdir(parents=True, exist_ok=True)
    for old in GALLERY.glob("*.png"):
        old.unlink()
    for name, _ in FIGURES:
        if (report / name).exists():
            _reduce(report / name, GALLERY / name)
    text = README.read_text(encoding="utf-8")
    if START not in text or END not in text:
        raise SystemExit(f"README.md lacks the {START} ... {END} markers")
    new = re.sub(re.escape(START) + ".*?" + re.escape(END), lambda _: gallery_markdown(report, how),
                 text, flags=re.S)
    fd, tmp = tempfile.mkstemp(prefix="README.md.", dir=ROOT)
    with os.fdopen(fd, "w", encoding="utf-8") as fh:
        fh.write(new)
    os.chmod(tmp, 0o644)
    os.replace(tmp, README)
    print(f"gallery from {report}: {len(list(GALLERY.glob('*.png')))} figures, README updated")
    return 0


if __name__ == "__main__":
    sys.exit(main())
