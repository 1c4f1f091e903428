"""ruff on the package, tests and benches, mypy on the package, the import contracts: findings fail the suite."""

import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.cpu_only  # no ROS, no clock: run on both cores (scripts/test)

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent


def test_ruff():
    proc = subprocess.run([str(BIN / 'ruff'), 'check', 'fivebar_packing', 'test', 'bench'], cwd=ROOT,
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_mypy():
    proc = subprocess.run([str(BIN / 'mypy')], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_import_contracts():
    """The layers, the ROS-free packages and the absence of cycles (.importlinter)."""
    proc = subprocess.run([str(BIN / 'lint-imports'), '--no-cache'], cwd=ROOT, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
