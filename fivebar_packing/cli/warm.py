"""Work for later in a process forked now, which imports what that work needs meanwhile.

fivebar-synth run spends its first second on stage 1 in one process while the second core idles;
the throughput's retiming (toppra, which imports matplotlib) and the plots need a second of
imports each. Forked before the synthesis, a WarmProcess imports them on the idle core, then runs
its calls when the synthesis has given their arguments, beside the rest of the run.

A process of our own (a Pipe, no helper threads), not a multiprocessing pool: a pool's threads
in this process would make every later fork (the synthesis's pool) unsafe.
"""

from __future__ import annotations

import importlib
import multiprocessing as mp
import os
import signal
import threading
from collections.abc import Callable
from typing import Any

POLL_S = 0.5  # how often a waiting worker checks that its parent still lives


def can_fork() -> bool:
    """Whether forking is safe here: fork exists and this process runs no other thread (a child
    could inherit a lock held by one)."""
    return 'fork' in mp.get_all_start_methods() and threading.active_count() == 1


def _serve(conn: Any, modules: tuple[str, ...], parent: int) -> None:
    # The parent ends this process (SIGTERM) and handles Ctrl-C itself.
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    for name in modules:
        importlib.import_module(name)
    while True:
        while not conn.poll(POLL_S):
            if os.getppid() != parent:  # the parent died without closing its end
                return
        try:
            fn, args = conn.recv()
        except EOFError:  # the parent closed its end: nothing more to do
            return
        try:
            reply: tuple[bool, Any] = (True, fn(*args))
        except Exception as exc:  # raised again in the parent
            reply = (False, exc)
        try:
            conn.send(reply)
        except Exception as exc:  # a result or an exception that cannot be pickled
            conn.send((False, RuntimeError(f'{fn.__name__}: its outcome could not be sent back: {exc}')))


class WarmProcess:
    """One forked process that imports `modules` at once and runs calls in order (submit, then
    result). Where forking is unsafe or unwanted (fork=False), each call runs here, in result:
    the same functions on the same arguments, so the same results."""

    def __init__(self, modules: tuple[str, ...], fork: bool = True):
        self._conn: Any = None
        self._proc: Any = None
        self._queued: list[tuple[Callable[..., Any], tuple[Any, ...]]] = []
        if fork and can_fork():
            ctx = mp.get_context('fork')
            self._conn, child = ctx.Pipe()
            # not a daemon: a call may fork processes of its own (the plots do); close() ends it
            self._proc = ctx.Process(target=_serve, args=(child, modules, os.getpid()), name='fivebar-warm')
            self._proc.start()
            child.close()

    @property
    def forked(self) -> bool:
        return self._proc is not None

    def submit(self, fn: Callable[..., Any], *args: Any) -> None:
        """fn(*args) to run (fn and args must pickle: a module-level function and plain values)."""
        if self._conn is None:
            self._queued.append((fn, args))
        else:
            self._conn.send((fn, args))

    def result(self) -> Any:
        """The outcome of the oldest call submitted and not yet taken; raises what it raised."""
        if self._conn is None:
            fn, args = self._queued.pop(0)
            return fn(*args)
        try:
            ok, value = self._conn.recv()
        except EOFError:
            raise RuntimeError(f'the worker process ended before it answered (exit {self._proc.exitcode})') from None
        if not ok:
            raise value
        return value

    def close(self) -> None:
        """End the process (a call still running is abandoned)."""
        if self._proc is not None:
            self._conn.close()
            self._proc.terminate()
            self._proc.join()
            self._proc = self._conn = None
        self._queued.clear()

    def __enter__(self) -> WarmProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
