"""CPU of trajectory_node's fill pass (the setpoint messages of many periods in one numpy pass,
SetpointBatcher.batch under the sequencer's setpoints) per pass length, as its thread runs it.

The fill thread wakes every BATCH_S (40 ms) and sleeps between; a pass right after such a sleep
runs with cold caches. This times passes of 20, 50, 100 and 200 periods on the cell's start-up
profile (config/packing_cell.yaml: 500 Hz, its look-ahead), each after a 40 ms sleep (cold) and
back to back (hot), by the thread's own CPU clock, and gives what the passes cost a second of the
stream at 500 Hz when the thread computes one pass each `pass` periods.

  .venv/bin/python bench/fill_bench.py [--passes 60] [--out bench/results/fill_passes.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import subprocess
import time
from pathlib import Path

import yaml

from fivebar_packing.cell.state import doc_profile, paper_state, shipped_cell_request
from fivebar_packing.config import shipped_config
from fivebar_packing.nodes.trajectory_node import BATCH_S, COMPUTE_S
from fivebar_packing.ros.setpoint_batch import SetpointBatcher

ROOT = Path(__file__).resolve().parents[1]
LENGTHS = (20, 50, 100, 200)


def _cell_params() -> dict:
    doc = yaml.safe_load(shipped_config('packing_cell.yaml').read_text())
    return next(v['ros__parameters'] for k, v in doc.items() if 'trajectory' in k)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--passes', type=int, default=60, help='passes timed per length and kind (default 60)')
    ap.add_argument('--out', type=Path, default=ROOT / 'bench' / 'results' / 'fill_passes.json')
    args = ap.parse_args()
    prm = _cell_params()
    rate, lookahead_s, stride = float(prm['motor_rate_hz']), float(prm['lookahead_s']), int(prm['lookahead_stride'])
    period = 1.0 / rate
    profile = doc_profile(paper_state(shipped_cell_request(), shipped_config('paper_mechanism.yaml')))

    def setpoints(ts):
        p, v, a = profile.sample(ts)
        return p.T, v.T, a.T

    batcher = SetpointBatcher('bench', 0)
    names = ('crank_ab', 'crank_fe')
    n = 0

    def one(k: int) -> float:
        nonlocal n
        t0 = time.thread_time()
        batcher.batch(setpoints, period, 0.0, n, k, lookahead_s, stride, names, 0, None)
        n += k
        return time.thread_time() - t0

    rows = []
    for k in LENGTHS:
        one(k)
        cold = []
        for _ in range(args.passes):
            time.sleep(BATCH_S)
            cold.append(one(k))
        hot = [one(k) for _ in range(args.passes)]
        c, h = statistics.mean(cold), statistics.mean(hot)
        rows.append(dict(periods=k, cold_us=round(c * 1e6), hot_us=round(h * 1e6),
                         cold_cpu_percent_at_rate=round(100 * c * rate / k, 2)))
        print(f'{k:4d} periods a pass: cold {c * 1e6:5.0f} us, hot {h * 1e6:5.0f} us; one cold pass each {k} '
              f'periods costs {100 * c * rate / k:.2f} % of a core at {rate:.0f} Hz')
    commit = subprocess.run(['git', 'rev-parse', '--short', 'HEAD'], cwd=ROOT, capture_output=True,
                            text=True).stdout.strip()
    doc = dict(commit=commit, machine=f'{platform.platform()}, Python {platform.python_version()}',
               command='.venv/bin/python bench/fill_bench.py', rate_hz=rate, lookahead_s=lookahead_s,
               lookahead_stride=stride, batch_s=BATCH_S, compute_s=COMPUTE_S, passes=args.passes, lengths=rows)
    args.out.write_text(json.dumps(doc, indent=1) + '\n')
    print(f'wrote {args.out}')


if __name__ == '__main__':
    main()
