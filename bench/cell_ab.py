"""The cell bench at one rate, two checkouts alternately in one run: before and after a change.

Each round runs this checkout's `bench/cell_bench.py --rates RATE --duration S` on the packing_cell
of checkout A and of B (each with its own .venv, bootstrapped; the probe, the floor loop and the
CPU reader are this checkout's for both), in the order A B, then B A, so both see the same hours
of this host; the table gives each figure per run and the ratio of the medians B / A. With
--observers, each cell records and has its operator page open in chromium. Writes
bench/results/cell_ab.json.

  .venv/bin/python bench/cell_ab.py --before /tmp/before [--after .] [--rate 500] [--duration 30] [--rounds 2]
                                    [--observers]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FIGURES = {  # name: path into a cell_bench row
    'cpu_percent': ('cpu_percent',),
    'trajectory_node_cpu': ('cpu_percent_by_process', 'trajectory_node'),
    'can_bridge_node_cpu': ('cpu_percent_by_process', 'can_bridge_node'),
    'sync_error_p99_ms': ('bus', 'period_error_p99_ms'),
    'missed_periods': ('bus', 'missed_periods'),
    'stream_rate_hz': ('stream', 'rate_hz'),
    'stream_receive_p99_ms': ('stream', 'receive_p99_ms'),
    'floor_p99_ms': ('floor', 'p99_ms'),
    'floor_missed_periods': ('floor', 'missed_periods'),
}


def run(checkout: Path, rate: int, duration: float, out: Path, observers: bool) -> dict:
    """This checkout's bench (probe, floor loop, CPU reader) on the other checkout's packing_cell."""
    subprocess.run([str(checkout / 'scripts' / 'bootstrap')], check=True)
    cmd = [sys.executable, str(ROOT / 'bench' / 'cell_bench.py'), '--rates', str(rate), '--duration', str(duration),
           '--out', str(out), '--cell-bin', str(checkout / '.venv' / 'bin'), *(['--observers'] if observers else [])]
    subprocess.run(['bash', '-c', 'source scripts/env.sh && exec "$@"', 'bash', *cmd], cwd=checkout, check=True)
    doc = json.loads(out.read_text())
    return dict(doc['rows'][0], machine=doc['machine'])


def figure(row: dict, path: tuple[str, ...]) -> float:
    v: object = row
    for k in path:
        v = v[k] if isinstance(v, dict) else None  # type: ignore[index]
    return float(v) if v is not None else float('nan')  # type: ignore[arg-type]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--before', type=Path, required=True, help='checkout A (e.g. a clone at the old commit)')
    ap.add_argument('--after', type=Path, default=ROOT, help='checkout B (default: this one)')
    ap.add_argument('--rate', type=int, default=500)
    ap.add_argument('--duration', type=float, default=30.0)
    ap.add_argument('--rounds', type=int, default=2)
    ap.add_argument('--observers', action='store_true', help='recording on and the operator page open in chromium')
    ap.add_argument('--out', type=Path, default=ROOT / 'bench' / 'results' / 'cell_ab.json')
    args = ap.parse_args()
    runs: dict[str, list[dict]] = {'before': [], 'after': []}
    commits = {}
    for side, where in (('before', args.before), ('after', args.after)):
        commits[side] = subprocess.run(['git', 'rev-parse', '--short', 'HEAD'], cwd=where, capture_output=True,
                                       text=True).stdout.strip()
    for k in range(args.rounds):
        order = (('before', args.before), ('after', args.after))
        for side, where in order if k % 2 == 0 else order[::-1]:  # ABBA: a drift of the host hits both
            runs[side].append(run(where.resolve(), args.rate, args.duration, Path(f'/tmp/cell_ab_{side}_{k}.json'),
                                  args.observers))
    table = {}
    print(f"{'figure':26s} {'before ' + commits['before']:>24s} {'after ' + commits['after']:>24s} {'B/A':>6s}")
    for name, path in FIGURES.items():
        a = [figure(r, path) for r in runs['before']]
        b = [figure(r, path) for r in runs['after']]
        ma, mb = statistics.median(a), statistics.median(b)
        ratio = mb / ma if ma else float('nan')
        table[name] = {'before': a, 'after': b, 'ratio_of_medians': ratio}
        print(f"{name:26s} {' '.join(f'{x:.3g}' for x in a):>24s} {' '.join(f'{x:.3g}' for x in b):>24s} {ratio:6.2f}")
    doc = {'rate_hz': args.rate, 'duration_s': args.duration, 'rounds': args.rounds, 'commits': commits,
           'observers': args.observers,
           'machine': runs['after'][0].get('machine', ''), 'figures': table, 'runs': runs}
    args.out.write_text(json.dumps(doc, indent=1) + '\n')
    print(f'wrote {args.out}')


if __name__ == '__main__':
    main()
