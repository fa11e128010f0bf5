"""The code style the repository keeps: flake8 (pycodestyle + pyflakes) at 100 columns.

The settings are the repository's ``.flake8``; this runs the same check as ``flake8`` from the
repository root, so a line over 100 characters, an unused import or an undefined name fails here.
"""
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_flake8_clean():
    pytest.importorskip("flake8")
    paths = ("pcnormal", "tests", "benchmarks", "examples", "scripts")   # not a venv inside
    run = subprocess.run([sys.executable, "-m", "flake8", *paths], cwd=ROOT,
                         capture_output=True, text=True)
    assert run.returncode == 0, run.stdout + run.stderr
