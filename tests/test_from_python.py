"""The README's "From Python" section runs as written, from the public API alone, and its
numbers mean something; ``notebooks/quick_tour.ipynb`` holds exactly the same code."""

from __future__ import annotations

import ast
import os
import re
from pathlib import Path

import jax
import nbformat
import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def readme_code() -> str:
    text = (ROOT / "README.md").read_text()
    section = text.split("## From Python", 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_notebook_holds_the_readme_code():
    nb = nbformat.read(ROOT / "notebooks" / "quick_tour.ipynb", as_version=4)
    cells = [c.source.strip() for c in nb.cells if c.cell_type == "code"]
    assert "\n\n".join(cells) == readme_code().strip()
    assert all(
        not c.get("outputs") and c.get("execution_count") is None
        for c in nb.cells
        if c.cell_type == "code"
    )


def test_only_public_names_are_used():
    tree = ast.parse(readme_code())
    imported = [
        n
        for node in ast.walk(tree)
        if isinstance(node, ast.ImportFrom)
        for n in (node.module or "").split(".")
    ]
    attrs = [node.attr for node in ast.walk(tree) if isinstance(node, ast.Attribute)]
    assert not [n for n in imported + attrs if n.startswith("_")]


def test_readme_from_python_runs_and_beats_the_trivial_answers(tmp_path):
    here = os.getcwd()
    os.chdir(tmp_path)
    try:
        with jax.numpy_rank_promotion("allow"):  # as in a user's session (the suite raises)
            env: dict = {}
            exec(compile(readme_code(), "README.md (From Python)", "exec"), env)
    finally:
        os.chdir(here)
    # calibration: the bar for the reprojection RMS (measured 0.046 lenslets)
    assert env["result"].report.rms < 0.05
    # surface: the tilted plate's depth error (measured: 13 points, std 0.13 microlenses); a flat
    # plane at the mean depth has a std of ≈ 4 microlenses over this field of view, zeros ≈ 65
    depth_error = env["depth_error"]
    assert (
        depth_error.size >= 8
        and np.nanstd(depth_error) < 0.4
        and abs(np.nanmean(depth_error)) < 0.4
    )
    # flow: error std per component (measured 0.10 / 0.10 / 0.04 microlenses) and the bias of u
    # and v (measured 0.04 / 0.04; a zero field's is 1.9 / 1.0). w reads ≈ 0 (bias −0.63 of a
    # true 0.65 microlenses): the depth limit of plenoptic MART + PIV that issue 16 addresses.
    err = env["flow_error"]
    assert int(env["field"].valid.sum()) > 20
    assert np.all(err.std(("x", "y", "z")).values < 0.4)
    assert np.all(np.abs(err.mean(("x", "y", "z")).values[:2]) < 0.25)
