"""`colcon build` of the package in a scratch workspace gives the layout `ros2 run` needs."""

import ast
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.cpu_only  # no ROS, no clock: run on both cores (scripts/test)

ROOT = Path(__file__).resolve().parents[2]


def _console_scripts() -> list[str]:
    text = (ROOT / 'setup.py').read_text()
    block = text[text.index("'console_scripts'"):]
    block = block[:block.index(']')]
    return re.findall(r"'([\w\-]+) = ", block)


def _package_files() -> list[str]:
    out = subprocess.run(['git', 'ls-files', '--cached', '--others', '--exclude-standard'], cwd=ROOT,
                         check=True, capture_output=True, text=True).stdout.split('\n')
    return [f for f in out if f and (ROOT / f).is_file()]


def test_colcon_build_installs_ros2_run_layout(tmp_path):
    colcon = Path(sys.executable).with_name('colcon')
    if not colcon.exists():
        pytest.fail('colcon is not installed in the venv (scripts/bootstrap installs it)')
    src = tmp_path / 'src' / 'fivebar_packing'
    for rel in _package_files():
        dst = src / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / rel, dst)
    proc = subprocess.run([str(colcon), 'build', '--event-handlers', 'console_direct-'], cwd=tmp_path,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    prefix = tmp_path / 'install' / 'fivebar_packing'
    scripts = _console_scripts()
    assert 'fivebar-synth' in scripts
    for name in scripts:
        assert (prefix / 'lib' / 'fivebar_packing' / name).is_file(), name
    share = prefix / 'share' / 'fivebar_packing'
    assert (share / 'package.xml').is_file()
    assert (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / 'fivebar_packing').is_file()
    for cfg in (ROOT / 'config').iterdir():
        assert (share / 'config' / cfg.name).is_file(), cfg.name
    assert (share / 'launch' / 'packing_cell.launch.py').is_file()
    # the native motor core was compiled by colcon and imports from install/
    site = next(prefix.glob('lib/python3*/site-packages'))
    assert list((site / 'fivebar_packing').glob('_motor_core*.so')), 'colcon did not build the motor core'
    for static in ('index.html', 'app.js', 'vendor/uPlot.iife.min.js'):  # the operator page's files
        assert (site / 'fivebar_packing' / 'web' / 'static' / static).is_file(), static
    probe = ('import fivebar_packing._motor_core as m, sys; '
             'assert m.__file__.startswith(sys.argv[1]), m.__file__; '
             'core = m.Core(m.testing.ScriptedBus(), m.Config()); core.step(1, 1); print(m.__file__)')
    # -S and another folder: neither the venv's editable finder nor the source tree is on the path
    imported = subprocess.run([sys.executable, '-S', '-c', probe, str(prefix)], capture_output=True, text=True,
                              env={'PYTHONPATH': str(site), 'PATH': '/usr/bin:/bin'}, cwd=tmp_path, timeout=60)
    assert imported.returncode == 0, imported.stdout + imported.stderr


def test_launch_file_compiles_and_names_the_three_nodes():
    """No `launch` package here (PyPI has none): the file must at least compile, define
    generate_launch_description, and start the three nodes with the cell's parameters file."""
    path = ROOT / 'launch' / 'packing_cell.launch.py'
    tree = ast.parse(path.read_text(), str(path))
    compile(tree, str(path), 'exec')
    assert 'generate_launch_description' in {n.name for n in tree.body if isinstance(n, ast.FunctionDef)}
    strings = {n.value for n in ast.walk(tree) if isinstance(n, ast.Constant) and isinstance(n.value, str)}
    assert {'synthesis_node', 'trajectory_node', 'can_bridge_node', 'packing_cell.yaml'} <= strings
