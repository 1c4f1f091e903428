"""Test session set-up: every DDS participant stays on loopback, in a domain of its own."""

import os

# Set before anything imports rclpy: no DDS traffic may leave loopback, and parallel or
# concurrent test runs must not see each other's nodes.
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', str(1 + os.getpid() % 100))
if os.environ.get('PYTEST_XDIST_WORKER', '').startswith('gw'):
    # pytest-xdist's workers inherit the controller's domain: each takes one of its own residue
    from .support.domains import session_domain

    os.environ['ROS_DOMAIN_ID'] = str(session_domain(int(os.environ['ROS_DOMAIN_ID'])))
os.environ.setdefault('MPLBACKEND', 'Agg')

from collections.abc import Iterator

import pytest

TIERS = ('pure', 'stepped', 'ros', 'process')


def pytest_sessionstart(session: pytest.Session) -> None:
    """A missing or broken native core fails the whole run at once, naming the fix. (Without the
    compiled module, `fivebar_packing/_motor_core/` - the stub folder - imports as an empty
    namespace package, and the tests would fail one by one with AttributeErrors.)"""
    try:
        import fivebar_packing._motor_core as core
    except ImportError as exc:
        raise pytest.UsageError(f'the native motor core does not import ({exc}): run scripts/build-native') from None
    if not str(getattr(core, '__file__', '') or '').endswith('.so'):
        raise pytest.UsageError('the native motor core is not built (fivebar_packing._motor_core*.so is missing): '
                                'run scripts/build-native')




def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Each test is marked with its tier, the folder it sits in (test/<tier>/)."""
    for item in items:
        tier = item.path.parent.name
        if tier not in TIERS:
            raise pytest.UsageError(f'{item.nodeid}: tests live in one of test/{{{",".join(TIERS)}}}/')
        item.add_marker(getattr(pytest.mark, tier))


_SLOW_RUN: dict[str, float] = {}  # node id -> seconds (set-up, call and teardown)
_SLOW_SETUP: dict[str, float] = {}  # set-up times of slow tests not (yet) run


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    """Set-up, call and teardown times of the slow tests that ran. A logreport hook, not a
    makereport one, so that it sees the reports of pytest-xdist's workers too (in the controller)."""
    if 'slow' not in report.keywords:
        return
    if report.when == 'call' or report.nodeid in _SLOW_RUN:  # ran (not skipped or failed at set-up)
        _SLOW_RUN[report.nodeid] = _SLOW_RUN.get(report.nodeid, 0.0) + report.duration
    elif report.when == 'setup':
        _SLOW_SETUP[report.nodeid] = report.duration
    if report.when == 'call':
        _SLOW_RUN[report.nodeid] += _SLOW_SETUP.pop(report.nodeid, 0.0)


def pytest_unconfigure(config: pytest.Config) -> None:
    """The last line of the run, after pytest's own summary: which slow tests ran, and how long
    each took (set-up, call and teardown)."""
    terminalreporter = config.pluginmanager.get_plugin('terminalreporter')
    if terminalreporter is None:
        return
    if _SLOW_RUN:
        ran = ', '.join(f'{name} {s:.0f} s' for name, s in _SLOW_RUN.items())
        line = f'slow tests run ({len(_SLOW_RUN)}, {sum(_SLOW_RUN.values()):.0f} s): {ran}'
    else:
        line = 'slow tests run: none'
    terminalreporter.write_line(line)


def _multiprocessing_helper(pid: int) -> bool:
    """multiprocessing's fork server or resource tracker: this process's own for its lifetime
    (synthesis_node starts the fork server once; killed and reaped here, a later module's
    node found its pid gone: ChildProcessError). The workers below them are killed all the same."""
    try:
        with open(f'/proc/{pid}/cmdline', 'rb') as f:
            cmd = f.read()
    except OSError:
        return False
    return b'multiprocessing.forkserver import main' in cmd or b'multiprocessing.resource_tracker import main' in cmd


@pytest.fixture(scope='module', autouse=True)
def _no_process_outlives_its_module() -> Iterator[None]:
    """After a module's tests and fixtures: any process this one started (and its children) that
    is still running is killed, and named on stderr, so that no node left behind by a failed or
    timed-out test slows the tests after it."""
    from .support.rclpy_harness import kill_tree, process_tree

    before = set(process_tree(os.getpid()))
    yield
    left = [p for p in process_tree(os.getpid()) if p not in before and not _multiprocessing_helper(p)]
    killed = kill_tree(reversed(left))
    if killed:
        import sys

        print(f'\nconftest: killed {len(killed)} process(es) left running by the module: {killed}', file=sys.stderr)
        for p in killed:
            try:
                os.waitpid(p, os.WNOHANG)
            except ChildProcessError:
                pass


@pytest.fixture
def harness() -> Iterator[object]:
    """An in-process rclpy harness, closed (nodes, their stream threads, the executor) even when
    the test fails. Imported here, not at the top: most test modules need no rclpy."""
    from .support.rclpy_harness import Harness

    with Harness() as h:
        yield h
