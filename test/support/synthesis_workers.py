"""Stand-in synthesis workers for synthesis_node tests: the node's real worker protocol
(cell.worker_main: progress, outcome, SIGTERM to cancel) around a run that reports the stages of
a resynthesis and then either waits to be cancelled (seed 1) or returns the paper's state (else).
Module-level functions: the node starts them in a spawned process."""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

from fivebar_packing.cell import state as cell
from fivebar_packing.config import shipped_config

STAGES = (('stage1', 50, 100), ('stage1', 100, 100), ('screen', 1, 2), ('stage2', 100, 100), ('profile', 1, 10))


def _run(req: cell.CellRequest, progress: Any) -> dict[str, Any]:
    pidfile = os.environ.get('FIVEBAR_TEST_WORKER_PIDFILE')
    if pidfile:
        Path(pidfile).write_text(str(os.getpid()))
    for stage, k, n in STAGES:
        progress(stage, k, n)
    if req.seed == 1:
        while True:  # a resynthesis that takes long: until cancelled
            time.sleep(0.05)
    return cell.paper_state(req, shipped_config('paper_mechanism.yaml'))


def staged_worker(req: cell.CellRequest, queue: Any) -> None:
    cell.worker_main(req, queue, run=_run)


def nice_worker(req: cell.CellRequest, queue: Any) -> None:
    """Reports the nice value and one environment variable it runs with, as the outcome."""
    queue.put(('error', f"worker nice {os.nice(0)}, FIVEBAR_TEST_MARK={os.environ.get('FIVEBAR_TEST_MARK')}"))
