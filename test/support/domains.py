"""ROS domains for the tests' processes. Under pytest-xdist each worker keeps to domains of its
own residue (worker index modulo the worker count), so two workers' cells never meet in one
domain, whatever their offsets; the pid spreads a second test session on the host elsewhere."""

from __future__ import annotations

import os


def workers() -> tuple[int, int]:
    """(this worker's index, the number of workers): (0, 1) outside xdist."""
    name = os.environ.get('PYTEST_XDIST_WORKER', '')
    n = int(os.environ.get('PYTEST_XDIST_WORKER_COUNT', '1') or 1)
    return (int(name[2:]) % n if name.startswith('gw') else 0), max(1, n)


def process_domain(offset: int, span: int = 20) -> str:
    """A domain in offset .. offset + span - 1 for a test's processes (offset: the test file's
    own, a multiple of 10)."""
    w, n = workers()
    return str(offset + n * (os.getpid() % max(1, span // n)) + w)


def session_domain(controller_domain: int) -> int:
    """This worker's domain for the tests that run nodes in the test process (2..99)."""
    w, n = workers()
    return n * (1 + controller_domain % max(1, 100 // n - 1)) + w
