"""The demo's design step (``jaxfil demo --quick --design``) ends with A and M determined.

Slow (several minutes on 2 cores): the quick demo, then experiment design at the first fit's A
and M, the recommended condition synthesised, PIV'd and averaged through the same stages, and
the joint fit of all conditions with the measured phase lags.
"""

import os

import numpy as np
import pytest

from jaxfil.app._demo import run_demo
from jaxfil.app._fit import estimate
from jaxfil.app._shared import FILAMENT_0
from jaxfil.app.cli import main


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("JAXFIL_NO_CACHE", "1")  # keep the user's compilation cache out of the suite
        out = tmp_path_factory.mktemp("demo_design")
        res = run_demo(str(out), quick=True, design=True, seed=0, progress=False)
    return out, res


@pytest.mark.slow
def test_design_step_writes_its_files_and_table(demo):
    out, res = demo
    assert not res["missing"]
    folder = res["design"]["folder"]
    assert os.path.dirname(folder) == str(out) and os.path.basename(folder).startswith("design_")
    names = set(os.listdir(folder))
    for prefix in ("images_", "piv_", "average_"):
        assert any(n.startswith(prefix) for n in names), (prefix, names)
    assert {"simulation.h5", "truth.h5"} <= names
    assert (out / "design.h5").exists() and (out / "fit_design.h5").exists()
    summary = (out / "summary.md").read_text()
    assert "## Experiment design: the next condition" in summary
    assert "SE(ln A) alone" in summary and "Without the extra data" in summary
    section = summary.split("## Experiment design: the next condition")[1].split("\n## ")[0]
    rows = [line for line in section.splitlines()
            if line.startswith(("| bending_modulus |", "| magnetization |"))]
    assert len(rows) == 2 and all(r.rstrip().endswith("| yes |") for r in rows), rows


@pytest.mark.slow
def test_design_fit_determines_and_recovers_a_and_m(demo):
    _, res = demo
    design = res["design"]["design"]
    chosen = design.rows[design.steps[0].index]
    # The design's promise: the chosen condition lowers the expected SE(ln A) of the base.
    assert chosen.added["bending_modulus"] < design.base_stderr["bending_modulus"]
    joint = res["design"]["fit"]["joint"]
    assert joint.converged, joint.message
    for name in ("bending_modulus", "magnetization"):
        assert bool(np.all(joint.determined[name])), name
        value, se = estimate(joint, name)
        assert np.isfinite(se[0]) and se[0] > 0
        assert abs(value[0] - FILAMENT_0[name]) <= 2.5 * se[0], (name, value[0], se[0])
    heights, h_se = estimate(joint, "height")
    assert heights.shape == (4,) and np.all(np.isfinite(h_se))


def test_design_flags_exclude_each_other(capsys):
    assert main(["demo", "--quick", "--design", "--no-design", "--out", "unused"]) != 0
    assert "--design or --no-design" in capsys.readouterr().err
