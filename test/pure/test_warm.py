"""cli/warm.WarmProcess: calls run in a process forked ahead, with its imports done there; the
same outcomes as here, errors raised here, and nothing left running."""

import multiprocessing as mp
import os
import sys
import threading
import time

import pytest

from fivebar_packing.cli.warm import POLL_S, WarmProcess, can_fork


def _modules_loaded(*names: str) -> tuple[bool, ...]:
    return tuple(n in sys.modules for n in names)


def _fail(text: str) -> None:
    raise ValueError(text)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f'/proc/{pid}/status') as f:
        return 'zombie' not in f.read()


def _run(q, fn, args):
    try:
        q.put(('ok', fn(*args)))
    except BaseException as exc:  # reported to the test
        q.put(('error', f'{type(exc).__name__}: {exc}'))


def _clean(fn, *args):
    """fn(*args) in a fresh interpreter (spawn): one thread, so WarmProcess forks there (under
    pytest a plugin's server thread keeps it from forking in this process)."""
    ctx = mp.get_context('spawn')
    q = ctx.Queue()
    proc = ctx.Process(target=_run, args=(q, fn, args))
    proc.start()
    try:
        kind, value = q.get(timeout=120.0)
    finally:
        proc.join(timeout=60.0)
    assert kind == 'ok', value
    return value


def _in_order(probe_dir: str, probe: str):
    sys.path.insert(0, probe_dir)
    here_before = probe in sys.modules
    with WarmProcess((probe,)) as w:
        w.submit(os.getpid)
        w.submit(_modules_loaded, probe)
        w.submit(sum, [1, 2, 3])
        out = (w.forked, here_before, w.result() != os.getpid(), w.result(), w.result(), probe in sys.modules)
    return out


def test_calls_run_in_order_in_the_forked_process_after_its_imports(tmp_path):
    probe = 'warm_probe_module'
    (tmp_path / f'{probe}.py').write_text('VALUE = 42\n')
    forked, before, elsewhere, loaded_there, total, loaded_here = _clean(_in_order, str(tmp_path), probe)
    assert forked and elsewhere and total == 6
    assert not before and loaded_there == (True,) and not loaded_here  # imported there, not here


def _error_then_more():
    with WarmProcess(()) as w:
        w.submit(_fail, 'no timing within the limits')
        w.submit(sum, [2, 2])
        try:
            w.result()
        except ValueError as exc:
            err = str(exc)
        else:
            err = None
        return w.forked, err, w.result()


def test_an_error_in_the_call_is_raised_here_and_the_process_serves_on():
    assert _clean(_error_then_more) == (True, 'no timing within the limits', 4)


def _close_mid_call():
    w = WarmProcess(())
    w.submit(os.getpid)
    pid = w.result()
    w.submit(time.sleep, 60.0)
    t0 = time.monotonic()
    w.close()
    return pid, _alive(pid), time.monotonic() - t0


def test_close_ends_the_process_even_mid_call():
    pid, alive, took = _clean(_close_mid_call)
    assert pid != os.getpid() and not alive and took < 30.0


def _orphaned():
    r, wfd = os.pipe()
    child = os.fork()
    if child == 0:  # a parent that forks a worker, reports its pid and dies without closing it
        try:
            os.close(r)
            w = WarmProcess(())
            w.submit(os.getpid)
            os.write(wfd, str(w.result()).encode())
        finally:
            os._exit(0)
    os.close(wfd)
    with os.fdopen(r) as f:
        pid = int(f.read())
    os.waitpid(child, 0)
    deadline = time.monotonic() + 20 * POLL_S + 10.0
    while _alive(pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    return _alive(pid)


def test_the_process_ends_when_its_parent_dies_without_closing():
    assert _clean(_orphaned) is False


def test_without_fork_each_call_runs_here_when_its_result_is_asked():
    with WarmProcess(('colorsys',), fork=False) as w:
        assert not w.forked
        w.submit(os.getpid)
        w.submit(_fail, 'bad')
        assert w.result() == os.getpid()
        with pytest.raises(ValueError, match='bad'):
            w.result()


def test_a_running_thread_keeps_the_calls_here():
    stop = threading.Event()
    t = threading.Thread(target=stop.wait)
    t.start()
    try:
        assert not can_fork()
        with WarmProcess(()) as w:
            assert not w.forked
            w.submit(os.getpid)
            assert w.result() == os.getpid()
    finally:
        stop.set()
        t.join()
