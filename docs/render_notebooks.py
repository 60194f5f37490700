"""Execute the notebooks and store them with their outputs in ``docs/notebooks/``.

    python docs/render_notebooks.py            # full size (as a reader runs them)
    python docs/render_notebooks.py --quick    # small sizes (JAXFIL_NOTEBOOK_QUICK=1)

``notebooks/`` keeps them without outputs (the test suite executes them); the copies here carry
the figures for a reader on the web (GitHub renders ``.ipynb`` files with their outputs).
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys
import tempfile
import time

import nbformat
from nbclient import NotebookClient

ROOT = pathlib.Path(__file__).resolve().parent.parent
SOURCE = ROOT / "notebooks"
TARGET = ROOT / "docs" / "notebooks"


def render(path: pathlib.Path, quick: bool, timeout: int = 1800) -> pathlib.Path:
    """Execute one notebook (in a scratch folder) and write it with outputs to ``TARGET``."""
    os.environ.update(OPENBLAS_NUM_THREADS="1", MPLBACKEND="Agg", PYTHONPATH=str(ROOT),
                      JAXFIL_NOTEBOOK_QUICK="1" if quick else "0")
    book = nbformat.read(path, as_version=4)
    with tempfile.TemporaryDirectory() as scratch:
        NotebookClient(book, timeout=timeout, kernel_name="python3",
                       resources={"metadata": {"path": scratch}}).execute()
    book.metadata["jaxfil_rendered"] = {"quick": quick, "date": time.strftime("%Y-%m-%d")}
    TARGET.mkdir(parents=True, exist_ok=True)
    out = TARGET / path.name
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", dir=TARGET)
    with os.fdopen(fd, "w", encoding="utf-8") as fh:
        nbformat.write(book, fh)
    os.chmod(tmp, 0o644)
    os.replace(tmp, out)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="the test suite's small sizes")
    parser.add_argument("names", nargs="*", help="notebook file names (default: all)")
    args = parser.parse_args(argv)
    paths = [SOURCE / n for n in args.names] or sorted(SOURCE.glob("*.ipynb"))
    for path in paths:
        start = time.perf_counter()
        out = render(path, args.quick)
        print(f"{path.name}: {time.perf_counter() - start:.0f} s -> {out.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
