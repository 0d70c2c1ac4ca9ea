"""The notebooks in notebooks/ execute without errors (nbclient, kernel python3) and write their figures.

Each runs in a fresh kernel in a temporary working directory (with an on-disk compile cache only
when ``CONTACTJAX_CACHE_DIR`` names a folder; conftest.py turns it off).
"""

from __future__ import annotations

import os
from pathlib import Path

import matplotlib.image as mpimg
import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"


def _execute(name: str, workdir: Path, monkeypatch) -> "nbformat.NotebookNode":
    cache = os.environ.get("CONTACTJAX_CACHE_DIR")
    if cache and cache.strip().lower() not in ("0", "off", "none", "false") and not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", cache)  # inherited by the kernel
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    client = nbclient.NotebookClient(nb, kernel_name="python3", timeout=None,
                                     resources={"metadata": {"path": str(workdir)}})
    client.execute()  # raises CellExecutionError naming the cell on any error
    return nb


def _text(nb) -> str:
    out = []
    for cell in nb.cells:
        for o in cell.get("outputs", []):
            if o.get("output_type") == "error":
                raise AssertionError(f"cell errored: {o.get('ename')}: {o.get('evalue')}")
            out.append(o.get("text", "") or "".join(o.get("data", {}).get("text/plain", "")))
    return "\n".join(out)


def _png(path: Path, min_px: int = 200):
    assert path.is_file() and path.stat().st_size > 1000, path
    img = mpimg.imread(path)
    assert min(img.shape[:2]) >= min_px and img[..., :3].std() > 0.02, path


def test_paper_experiment_notebook(tmp_path, monkeypatch):
    nb = _execute("paper_experiment.ipynb", tmp_path, monkeypatch)
    text = _text(nb)
    assert "HMM-2f" in text and "HMM-2r" in text
    assert text.count("peg radius") >= 2 and "truth" in text  # the property tables
    _png(tmp_path / "fig_paper.png")
    _png(tmp_path / "fig_unexpected_result.png")
    assert any(o.get("output_type") == "display_data" and "image/png" in o.get("data", {})
               for c in nb.cells for o in c.get("outputs", []))


def test_batch_and_tuning_notebook(tmp_path, monkeypatch):
    nb = _execute("batch_and_tuning.ipynb", tmp_path, monkeypatch)
    text = _text(nb)
    assert text.count(" ok") >= 3 and "conditional loss" in text
    for sub in ("batch_default", "batch_tuned"):
        assert (tmp_path / sub / "summary.csv").is_file()
        assert len(list((tmp_path / sub).glob("sim_*.json"))) == 3
    assert (tmp_path / "tuned_hmm.json").is_file()
    _png(tmp_path / "summary_default.png")
    _png(tmp_path / "tuning_loss.png")
