"""Execute every examples/*.ipynb top to bottom; any cell error fails the test.

The notebooks run in a ``python3`` kernel that must be the interpreter running pytest (so that it imports
the lfwd_jax under test): ``JUPYTER_PREFER_ENV_PATH=1`` makes jupyter_client look for the kernelspec in
``sys.prefix/share/jupyter/kernels`` (installed there by ipykernel) before any user-level one, the spec's
``python`` is replaced by ``sys.executable``, and a first cell injected into the in-memory copy checks
``sys.prefix`` and switches on the run's compilation cache. The notebooks on disk are not modified.
"""
from __future__ import annotations

import re
import sys
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
NOTEBOOKS = sorted(EXAMPLES.glob("*.ipynb"))
ANSI = re.compile(r"\x1b\[[0-9;]*m")  # colour codes of the kernel's traceback

CHECK_KERNEL = (
    "import sys as _sys\n"
    f"assert _sys.prefix == {sys.prefix!r}, "
    f"f'kernel runs {{_sys.executable}} (prefix {{_sys.prefix}}), tests run {sys.executable}'\n"
    "del _sys\n"
    # the run's shared compilation cache ($LFWD_CACHE_DIR, tests/conftest.py), as the lfwd command keeps one: a
    # program that a test compiled earlier is not compiled again in the kernel (no result depends on it)
    "import lfwd_jax as _lf\n"
    "_lf.enable_compilation_cache()\n"
    "del _lf"
)


#: Notebooks that only rerun what faster tests cover: left to ``pytest -m slow``. montecarlo_study.ipynb (45-65 s)
#: calls lf.montecarlo, its plot, elasticities and tornado, and a vmapped run_reduced, which
#: tests/test_montecarlo.py (elasticities and their tornado plot), tests/test_demo.py (the study's plot) and
#: tests/test_batch.py check. The
#: other notebooks run in every run (fit_record.ipynb fits the README's example record, site_a.csv).
SLOW = {"montecarlo_study.ipynb"}


@pytest.mark.parametrize("path", [pytest.param(p, marks=pytest.mark.slow) if p.name in SLOW else p for p in NOTEBOOKS],
                         ids=[p.name for p in NOTEBOOKS])
def test_notebook_runs(path, monkeypatch):
    monkeypatch.setenv("JUPYTER_PREFER_ENV_PATH", "1")
    monkeypatch.setenv("PYDEVD_DISABLE_FILE_VALIDATION", "1")  # quiet debugpy's frozen-modules warning
    nb = nbformat.read(path, as_version=4)
    nb.cells.insert(0, nbformat.v4.new_code_cell(CHECK_KERNEL))
    client = nbclient.NotebookClient(
        nb,
        kernel_name="python3",
        timeout=300,
        allow_errors=False,
        resources={"metadata": {"path": str(EXAMPLES)}},  # cwd of the kernel
    )
    error = None
    try:
        client.execute()
    except nbclient.exceptions.CellExecutionError as exc:
        error = ANSI.sub("", str(exc))
    if error is not None:
        pytest.fail(f"{path.name}: a cell failed\n{error}", pytrace=False)
    # every cell that makes a figure shows it (importing lfwd_jax must not switch the notebook's backend away
    # from inline, which would silently drop every figure after the first lfwd_jax plot)
    for i, cell in enumerate(nb.cells):
        if cell.cell_type == "code" and re.search(r"(^|\n)\s*fig\b[^=\n]*=[^=]|tornado\(", cell.source):
            images = [o for o in cell.get("outputs", []) if "image/png" in o.get("data", {})]
            assert images, f"{path.name}: cell {i - 1} makes a figure but shows none:\n{cell.source[:200]}"
