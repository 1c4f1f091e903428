"""The native core's stub (fivebar_packing/_motor_core/__init__.pyi and testing.pyi) against the
compiled module: mypy's stubtest with no allowlist, and, since stubtest cannot read the signatures
of pybind11's functions, each stubbed function's parameters against pybind11's own signature line."""

import ast
import importlib
import re
import subprocess
import sys
from pathlib import Path

import pytest

import fivebar_packing._motor_core  # noqa: F401  (a missing build fails here, not in stubtest)

pytestmark = pytest.mark.cpu_only  # no ROS, no clock: run on both cores (scripts/test)

ROOT = Path(__file__).resolve().parents[2]
STUBS = ROOT / 'fivebar_packing' / '_motor_core'


def test_stubtest_finds_nothing():
    proc = subprocess.run([sys.executable, '-m', 'mypy.stubtest', 'fivebar_packing._motor_core'], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert 'in 2 modules' in proc.stdout, proc.stdout  # the testing submodule too


def _split(args: str) -> list[str]:
    """Top-level comma split of a parameter list (brackets and quotes kept whole)."""
    out, depth, quote, cur = [], 0, '', ''
    for ch in args:
        if quote:
            quote = '' if ch == quote else quote
        elif ch in '\'"':
            quote = ch
        elif ch in '[(':
            depth += 1
        elif ch in '])':
            depth -= 1
        elif ch == ',' and depth == 0:
            out.append(cur.strip())
            cur = ''
            continue
        cur += ch
    return [a for a in [*out, cur.strip()] if a]


def _runtime_params(obj) -> list[tuple[str, bool]] | None:
    """(name, has default) of each parameter but self, from pybind11's first docstring line."""
    line = (obj.__doc__ or '').split('\n', 1)[0]
    m = re.fullmatch(rf'{re.escape(obj.__name__)}\((.*)\) -> .*', line)
    if m is None:
        return None
    params = [(p.split(':', 1)[0].strip(), '=' in p) for p in _split(m.group(1))]
    return [p for p in params if p[0] != 'self']


def _stub_functions():
    """(module, class or None, FunctionDef) of every stubbed function with a real parameter list."""
    for path, module in ((STUBS / '__init__.pyi', 'fivebar_packing._motor_core'),
                         (STUBS / 'testing.pyi', 'fivebar_packing._motor_core.testing')):
        tree = ast.parse(path.read_text())
        for node in tree.body:
            if isinstance(node, ast.FunctionDef):
                defs = [(None, node)]
            elif isinstance(node, ast.ClassDef):
                defs = [(node.name, d) for d in node.body if isinstance(d, ast.FunctionDef)]
            else:
                continue
            for cls, fn in defs:
                decorated = any(isinstance(d, ast.Name) and d.id == 'property' for d in fn.decorator_list)
                if not decorated and fn.args.vararg is None:
                    yield module, cls, fn


def test_every_stubbed_function_has_the_runtime_parameters():
    checked = 0
    for module, cls, fn in _stub_functions():
        owner = importlib.import_module(module)
        obj = getattr(getattr(owner, cls), fn.name) if cls else getattr(owner, fn.name)
        runtime = _runtime_params(obj)
        if runtime is None:
            assert fn.name.startswith('__'), f'{module}.{cls}.{fn.name}: no pybind11 signature line'
            continue
        args = [a.arg for a in fn.args.args if a.arg != 'self']
        with_default = len(fn.args.defaults)
        stub = [(a, i >= len(args) - with_default) for i, a in enumerate(args)]
        assert stub == runtime, f'{module}.{cls or ""}.{fn.name}: stub {stub}, runtime {runtime}'
        checked += 1
    assert checked >= 40, checked
