"""What watching and recording cost the motor path: the cell bench with and without the operator
page open in a browser and the recorder on, A/B in one run (issue 17, done-means 4).

  .venv/bin/python bench/observers_ab.py [--rate 500] [--duration 30] [--rounds 2]

Rounds in ABBA order, each a fresh packing_cell measured as bench/cell_bench.py does:
  A  `packing_cell --http off`: no page, no recording;
  B  `packing_cell --record FILE.mcap` with its operator page (127.0.0.1, the next free port), and
     headless Debian chromium (playwright, /usr/bin/chromium) showing the page over the whole
     stretch.
Prints each round and the B/A ratios of the medians: CPU of the three nodes (the motor path),
CPU of the whole process tree (the page's and the recorder's processes included), stream and
SYNC p99, setpoint age p99, and the floor loop's p99 beside them (the host's own noise). Writes
bench/results/observers_ab.json.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from cell_bench import ROOT, machine, measure, page_open

NODES = ('synthesis_node', 'trajectory_node', 'can_bridge_node')


def condition(name: str, rate: int, duration: float, tmp: Path, k: int) -> dict:
    work = tmp / f'{name}{k}'
    work.mkdir()
    if name == 'A':
        row = measure(rate, duration, work, cell_args=('--http', 'off'))
    else:
        row = measure(rate, duration, work, cell_args=('--record', str(work / 'cell.mcap')), observe=page_open)
        row['recording_bytes'] = sum(f.stat().st_size for f in work.glob('cell*.mcap'))
    row['condition'] = name
    row['cpu_percent_nodes'] = sum(row['cpu_percent_by_process'].get(n, 0.0) for n in NODES)
    return row


FIGURES = {
    'CPU, the three nodes (%)': lambda r: r['cpu_percent_nodes'],
    'CPU, the whole tree (%)': lambda r: r['cpu_percent'],
    'stream p99 (ms)': lambda r: r['stream']['source_p99_ms'],
    'SYNC p99 (ms)': lambda r: r['bus']['period_error_p99_ms'],
    'setpoint age p99 (ms)': lambda r: r['setpoint_age_p99_ms'],
    'floor p99 (ms)': lambda r: r['floor']['p99_ms'],
}


def table(rows: list[dict]) -> str:
    lines = ['| figure | A: no page, no recording | B: page in chromium, recording | B / A |', '|---|---|---|---|']
    for label, f in FIGURES.items():
        a = statistics.median(f(r) for r in rows if r['condition'] == 'A')
        b = statistics.median(f(r) for r in rows if r['condition'] == 'B')
        lines.append(f'| {label} | {a:.3f} | {b:.3f} | {b / a if a else float("nan"):.2f} |')
    stops = {c: sum(len(r['bridge_faults']) for r in rows if r['condition'] == c) for c in 'AB'}
    lines.append(f"| bridge stops | {stops['A']} | {stops['B']} | |")
    return '\n'.join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--rate', type=int, default=500)
    ap.add_argument('--duration', type=float, default=30.0)
    ap.add_argument('--rounds', type=int, default=2, help='ABBA rounds')
    ap.add_argument('--out', type=Path, default=ROOT / 'bench' / 'results' / 'observers_ab.json')
    args = ap.parse_args()
    rows: list[dict] = []
    with tempfile.TemporaryDirectory(prefix='fivebar_observers_') as tmp:
        for _ in range(args.rounds):
            for name in ('A', 'B', 'B', 'A'):
                rows.append(condition(name, args.rate, args.duration, Path(tmp), len(rows)))
                r = rows[-1]
                print(f"{name}: nodes {r['cpu_percent_nodes']:.1f} %, tree {r['cpu_percent']:.1f} %, "
                      f"stream p99 {r['stream']['source_p99_ms']:.3f} ms, "
                      f"SYNC p99 {r['bus']['period_error_p99_ms']:.3f} ms, "
                      f"stops {len(r['bridge_faults'])}", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(dict(machine=machine(), rate_hz=args.rate, duration_s=args.duration,
                                        rows=rows, table=table(rows)), indent=1))
    print(table(rows))


if __name__ == '__main__':
    main()
