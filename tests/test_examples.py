"""The parametric-study scripts of examples/ run as a user runs them and write their figures.

Each runs in a fresh process (`python examples/study_*.py`); the eps_k study's printed table is also checked
against the limit it draws: as K_p / K grows the near-field model tends to the cone (MODEL_NOTES item 6).
"""
from __future__ import annotations

import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
STUDIES = {
    "study_evd_vs_edyn.py": "evd_vs_edyn.png",
    "study_precompression_drop_height.py": "precompression_drop_height.png",
    "study_sawtooth_sequence.py": "sawtooth_sequence.png",
    "study_eps_k.py": "eps_k.png",
    "study_displayed_smax.py": "study_displayed_smax.png",
}


def _run(script: str) -> str:
    p = subprocess.run([sys.executable, str(EXAMPLES / script)], capture_output=True, text=True, timeout=600,
                       cwd=EXAMPLES.parent)
    assert p.returncode == 0, p.stderr[-2000:]
    return p.stdout


@pytest.mark.parametrize("script", sorted(STUDIES))
def test_study_runs_and_writes_its_figure(script):
    start = time.time()
    out = _run(script)
    fig = EXAMPLES / "figures" / STUDIES[script]
    assert fig.exists() and fig.stat().st_mtime >= start - 1 and fig.stat().st_size > 10_000, fig
    if script == "study_eps_k.py":
        rows = re.findall(r"-> ([\d.]+) \(eps_k = 100\); cone limit ([\d.]+)", out)
        assert len(rows) == 3, out
        for stiff, cone in rows:
            assert float(stiff) == pytest.approx(float(cone), rel=0.02)  # the near field's cone limit
