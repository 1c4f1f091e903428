"""Where the cell's CPU goes, per process and thread: the cell bench's stretch with the threads'
CPU read from /proc (utime + stime of each task) at its start and end.

Every process of this bench's ROS domain counts (packing_cell's children: the nodes, the web
page's server, the recorder), each thread by its OS name (`bridge-feedback`, `setpoint-stream`,
...; `top -H` shows the same). With --observers the cell records and its page is open in
chromium, as for bench/cell_bench.py --observers. Prints the table and writes JSON.

  .venv/bin/python bench/cell_threads.py [--rate 500] [--duration 25] [--observers] [--out FILE]
                                         [--cell-bin OTHER_CHECKOUT/.venv/bin]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import cell_bench  # sets the domain and the discovery range first

ROOT = Path(__file__).resolve().parents[1]
TICK = os.sysconf('SC_CLK_TCK')


def _domain_pids(domain: str) -> dict[int, str]:
    """pid -> name of every process whose environment has this ROS_DOMAIN_ID, but this one."""
    want = f'ROS_DOMAIN_ID={domain}'.encode()
    found = {}
    for d in Path('/proc').iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            if want not in (d / 'environ').read_bytes().split(b'\0'):
                continue
            argv = (d / 'cmdline').read_bytes().split(b'\0')
        except OSError:
            continue
        found[int(d.name)] = _process_name([a.decode(errors='replace') for a in argv if a])
    return found


def _process_name(argv: list[str]) -> str:
    """A node's module (`python -m fivebar_packing.nodes.can_bridge_node`: can_bridge_node), else
    the script's or the command's name."""
    for i, a in enumerate(argv):
        base = Path(a).name
        if base in ('python', 'python3') or base.startswith('python3.') or (a.startswith('-') and a != '-m'):
            continue
        if a == '-m' and i + 1 < len(argv):
            return argv[i + 1].rsplit('.', 1)[-1]
        return base.removesuffix('.py')
    return argv[0] if argv else '?'


def _thread_seconds(domain: str) -> dict[tuple[str, str], float]:
    """(process, thread) -> CPU seconds so far, threads of one name summed."""
    out: dict[tuple[str, str], float] = {}
    for pid, proc in _domain_pids(domain).items():
        for task in Path(f'/proc/{pid}/task').glob('*'):
            try:
                comm = (task / 'comm').read_text().strip()
                fields = (task / 'stat').read_text().rsplit(')', 1)[1].split()
            except OSError:
                continue
            key = (proc, comm)
            out[key] = out.get(key, 0.0) + (int(fields[11]) + int(fields[12])) / TICK
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--rate', type=int, default=500)
    ap.add_argument('--duration', type=float, default=25.0)
    ap.add_argument('--observers', action='store_true', help='recording on and the operator page open in chromium')
    ap.add_argument('--out', type=Path, default=ROOT / 'bench' / 'results' / 'cell_threads.json')
    ap.add_argument('--cell-bin', type=Path, default=cell_bench.BIN,
                    help="the bin folder whose packing_cell is measured (another checkout's .venv/bin)")
    args = ap.parse_args()
    domain = os.environ['ROS_DOMAIN_ID']
    span: dict[str, Any] = {}

    @contextlib.contextmanager
    def observe(cell_out: Path) -> Iterator[None]:
        with contextlib.ExitStack() as stack:
            if args.observers:
                stack.enter_context(cell_bench.page_open(cell_out))
            t0, before = time.monotonic(), _thread_seconds(domain)
            yield
            t1, after = time.monotonic(), _thread_seconds(domain)
            pct = {f'{p}/{t}': round(100.0 * (s - before.get((p, t), 0.0)) / (t1 - t0), 2)
                   for (p, t), s in after.items()}
            span.update(seconds=t1 - t0, threads=pct)

    with tempfile.TemporaryDirectory(prefix='fivebar_threads_') as tmp:
        work = Path(tmp)
        cell_args = ('--record', str(work / 'cell.mcap')) if args.observers else ('--http', 'off')
        row = cell_bench.measure(args.rate, args.duration, work, cell_args=cell_args, observe=observe,
                                 cell_bin=args.cell_bin.resolve())
    threads = dict(sorted(span['threads'].items(), key=lambda kv: -kv[1]))
    commit = subprocess.run(['git', 'rev-parse', '--short', 'HEAD'], cwd=args.cell_bin.resolve().parents[1],
                            capture_output=True, text=True).stdout.strip()
    doc = dict(machine=cell_bench.machine(), commit=commit, cell_bin=str(args.cell_bin), rate_hz=args.rate,
               observers=args.observers,
               cpu_percent=row['cpu_percent'], cpu_percent_by_process=row['cpu_percent_by_process'],
               thread_span_s=span['seconds'], cpu_percent_by_thread=threads)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=1))
    print(f"tree {row['cpu_percent']:.1f} %  by process {row['cpu_percent_by_process']}")
    for name, pct in threads.items():
        if pct >= 0.1:
            print(f'  {pct:6.2f} %  {name}')


if __name__ == '__main__':
    main()
