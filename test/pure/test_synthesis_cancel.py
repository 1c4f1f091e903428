"""A real resynthesis worker cancelled by SIGTERM mid-synthesis: it reports the cancel, exits,
and takes its pool of processes (pipeline._Jobs) with it."""

import multiprocessing as mp
import os
import queue
import time
from pathlib import Path

from fivebar_packing.cell import state as cell


def _children(pid: int) -> set[int]:
    out: set[int] = set()
    for task in Path(f'/proc/{pid}/task').iterdir():
        out |= {int(c) for c in (task / 'children').read_text().split()}
    return out


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return Path(f'/proc/{pid}').is_dir() and 'zombie' not in Path(f'/proc/{pid}/status').read_text()


def test_sigterm_mid_synthesis_reports_cancelled_and_ends_the_pool(monkeypatch):
    # a pool of two whatever the run's default (scripts/test runs this tier with one worker each)
    monkeypatch.setenv('FIVEBAR_SYNTH_WORKERS', '2')
    ctx = mp.get_context('spawn')
    q = ctx.Queue()
    proc = ctx.Process(target=cell.worker_main, args=(cell.CellRequest(), q))
    proc.start()
    try:
        end = time.monotonic() + 300.0
        while True:  # until stage 1 is done: the pool is there and busy with stage 2s
            item = q.get(timeout=max(1.0, end - time.monotonic()))
            assert item[0] == 'progress', item
            if item[1] == 'stage1' and item[2] == item[3]:
                break
        pool = _children(proc.pid)
        assert pool, 'no pool processes under the worker'
        proc.terminate()
        outcome = None
        while outcome is None:
            item = q.get(timeout=60.0)
            if item[0] != 'progress':
                outcome = item
        assert outcome[0] == 'cancelled', outcome
        proc.join(60.0)
        assert proc.exitcode == 0
        deadline = time.monotonic() + 30.0
        while any(_alive(p) for p in pool) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not any(_alive(p) for p in pool), 'pool processes outlived the cancelled worker'
    except queue.Empty as exc:
        raise AssertionError('the worker went quiet') from exc
    finally:
        if proc.is_alive():
            proc.kill()
            proc.join()
