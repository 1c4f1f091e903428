"""The candump log's writers, A/B in one run (issue 20, point 3): what writing the CAN log costs
per frame, python-can's writer fed from a Python thread (A, the path before; still the one for
.asc/.blf) against the core's own native writer (B).

  .venv/bin/python bench/canlog_bench.py [--frames 400000] [--rounds 2]

Each round: a fresh core on a ScriptedBus, 500 Hz periods of the cell's traffic (2 RPDOs and the
SYNC sent, 2 TPDO1 and 2 TPDO2 received: 7 frames), drained into `can.log` every 1000 periods
(as a 50 ms drain would at 20 kHz frames; well inside the 16384-frame ring): A with
`FrameLog.drain()` (core.pop_log + python-can's CanutilsLogWriter), B with `core.flush_log()` (the
native writer, on the calling thread here so that its CPU is this thread's). Only the drains are
timed (thread CPU and wall); making the frames is the same for both. Rounds in ABBA order; the
two files of a round pair must be byte for byte equal (the same frames, the same lines). Prints
each round and the medians, writes bench/results/canlog.json with the commit.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from cell_bench import ROOT, machine

import fivebar_packing._motor_core as mc
from fivebar_packing._motor_core.testing import ScriptedBus
from fivebar_packing.drives.corebus import CandumpLog, FrameLog

PERIOD_NS = 2_000_000
PERIODS_PER_DRAIN = 1000
WALL = 1734430000.123456789
TX = [(0x201, 6), (0x202, 6), (0x080, 1)]  # (id, data bytes); the data changes every period
RX = [(0x181, 6), (0x182, 6), (0x281, 4), (0x282, 4)]
FRAMES_PER_PERIOD = len(TX) + len(RX)


def one_round(native: bool, frames: int, path: Path) -> dict:
    bus = ScriptedBus()
    core = mc.Core(bus, mc.Config())
    log = CandumpLog(core, str(path), WALL, 'can0', 0.0) if native else FrameLog(core, str(path), WALL, 'can0')
    periods = frames // FRAMES_PER_PERIOD
    cpu = wall = 0.0
    t = 1_000_000_000
    for k in range(periods):
        data = (k * 0x9E3779B1).to_bytes(8, 'little')
        for cob, n in TX:
            core.send_frame(cob, data[:n])
        for cob, n in RX:
            bus.push_rx(cob, data[8 - n:])
        t += PERIOD_NS
        core.flush(t)
        if (k + 1) % PERIODS_PER_DRAIN == 0 or k + 1 == periods:
            c0, w0 = time.thread_time(), time.perf_counter()
            log.drain()
            cpu += time.thread_time() - c0
            wall += time.perf_counter() - w0
    c0, w0 = time.thread_time(), time.perf_counter()
    log.stop()
    cpu += time.thread_time() - c0
    wall += time.perf_counter() - w0
    written = periods * FRAMES_PER_PERIOD
    assert core.snapshot(False).log_dropped == 0
    return {'writer': 'native' if native else 'python-can', 'frames': written,
            'cpu_s_per_1e6_frames': cpu / written * 1e6, 'frames_per_s': written / wall, 'bytes': path.stat().st_size}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--frames', type=int, default=400_000, help='frames per round')
    ap.add_argument('--rounds', type=int, default=2, help='ABBA pairs')
    ap.add_argument('--out', type=Path, default=ROOT / 'bench' / 'results' / 'canlog.json')
    args = ap.parse_args()
    commit = subprocess.run(['git', 'rev-parse', '--short', 'HEAD'], cwd=ROOT, capture_output=True, text=True,
                            check=True).stdout.strip()
    dirty = bool(subprocess.run(['git', 'status', '--porcelain', '--untracked-files=no'], cwd=ROOT,
                                capture_output=True, text=True, check=True).stdout.strip())
    rows = []
    with tempfile.TemporaryDirectory(prefix='fivebar-canlog-') as tmp:
        order = [False, True, True, False] * args.rounds  # ABBA
        for i, native in enumerate(order):
            path = Path(tmp) / f'{i}.log'
            row = one_round(native, args.frames, path)
            rows.append(row)
            print(f"{row['writer']:>10s}: {row['frames']} frames, {row['cpu_s_per_1e6_frames']:7.3f} CPU s per 10^6 "
                  f"frames, {row['frames_per_s']:12.0f} frames/s")
        texts = {Path(tmp, f'{i}.log').read_bytes() for i in range(len(order))}
        assert len(texts) == 1, 'the two writers wrote different files for the same frames'
    med = {w: {k: statistics.median(r[k] for r in rows if r['writer'] == w)
               for k in ('cpu_s_per_1e6_frames', 'frames_per_s')} for w in ('python-can', 'native')}
    ratio = med['native']['cpu_s_per_1e6_frames'] / med['python-can']['cpu_s_per_1e6_frames']
    print(f"median CPU s per 10^6 frames: python-can {med['python-can']['cpu_s_per_1e6_frames']:.3f}, "
          f"native {med['native']['cpu_s_per_1e6_frames']:.3f} (native/python-can {ratio:.3f}); "
          f"frames/s {med['python-can']['frames_per_s']:.0f} vs {med['native']['frames_per_s']:.0f}")
    doc = {'machine': machine(), 'commit': commit + ('+dirty' if dirty else ''), 'frames_per_round': args.frames,
           'order': 'ABBA', 'rows': rows, 'median': med, 'native_over_python_cpu': ratio,
           'files_identical': True}
    args.out.write_text(json.dumps(doc, indent=1) + '\n')
    print(f'wrote {args.out}')


if __name__ == '__main__':
    main()
