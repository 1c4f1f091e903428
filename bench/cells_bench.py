"""Several packing cells side by side on one machine (issue 20): each `packing_cell --cycles N
--http off` in its own ROS_DOMAIN_ID and namespace, all started at once.

Per cell: the exit code, the packages placed (2N expected), the stream-stall stops recovered and
why, the seconds to synthesis_node's start-up profile, the wall time, the CPU seconds of each of
its processes, and where its logs are (each cell's own default folder, cleared first). Prints a
table and writes bench/results/cells.json with the commit and the load average. No deadline but
--timeout-s, a guard against a hang: a cell that cannot keep up shows as failed, not as slower.

  .venv/bin/python bench/cells_bench.py [--cells 4] [--cycles 5]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent

from fivebar_packing.cli.probe import cpu_by_process  # noqa: E402
from fivebar_packing.config import cell_dir  # noqa: E402

DONE = re.compile(r'packing_cell: (done|interrupted) after (\d+) cycles, (\d+) packages placed .*; '
                  r'(\d+) stream-stall recoveries; node exit codes (.*)$')
PROFILE = re.compile(r'crank profile received after ([\d.]+) s')


def summary(out: str, code: int | None, cycles: int) -> dict[str, Any]:
    """What one cell's output says: its last line, the profile's arrival, the recovered stops."""
    last = next((m for m in map(DONE.search, reversed(out.splitlines())) if m), None)
    profile = PROFILE.search(out)
    return dict(
        exit_code=code, placed=int(last.group(3)) if last else None,
        ok=code == 0 and last is not None and int(last.group(3)) == 2 * cycles,
        recoveries=int(last.group(4)) if last else None,
        stops=[line.split('from: ', 1)[1] for line in out.splitlines() if 'recovering (simulation) from: ' in line],
        node_exit_codes=last.group(5) if last else None,
        profile_after_s=float(profile.group(1)) if profile else None,
        errors=[line for line in out.splitlines() if line.startswith('packing_cell: ') and
                any(w in line for w in ('not cycling', 'no crank profile', 'exited with code', 'killed'))]
        + (['Traceback'] if 'Traceback (most recent call last)' in out else []),
    )


def run(cells: int, cycles: int, base_domain: int, timeout_s: float) -> list[dict[str, Any]]:
    procs: list[tuple[str, int, Path, subprocess.Popen[bytes], float]] = []
    for i in range(cells):
        ns, domain = f'bench_cell{i}', base_domain + i
        place = cell_dir(f'/{ns}', domain)
        shutil.rmtree(place, ignore_errors=True)  # this run's logs only; no saved state from before
        place.mkdir(parents=True)
        env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
        with (place / 'packing_cell.out').open('wb') as f:
            p = subprocess.Popen([str(BIN / 'packing_cell'), '--cycles', str(cycles), '--http', 'off', '--plain',
                                  '--namespace', ns], env=env, stdout=f, stderr=subprocess.STDOUT,
                                 start_new_session=True)
        procs.append((ns, domain, place, p, time.monotonic()))
    cpu: list[dict[int, tuple[str, float]]] = [{} for _ in procs]
    walls: list[float | None] = [None] * len(procs)
    end = time.monotonic() + timeout_s
    while any(w is None for w in walls) and time.monotonic() < end:
        for i, (_, _, _, p, t0) in enumerate(procs):
            if walls[i] is None:
                cpu[i].update(cpu_by_process(p.pid))  # the last sample of each process while it ran stays
                if p.poll() is not None:
                    walls[i] = time.monotonic() - t0
        time.sleep(1.0)
    rows = []
    for i, (ns, domain, place, p, t0) in enumerate(procs):
        if p.poll() is None:  # a hang: stopped as Ctrl-C would, and reported as such
            p.send_signal(signal.SIGINT)
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        by_name: dict[str, float] = {}
        for name, s in cpu[i].values():
            by_name[name] = round(by_name.get(name, 0.0) + s, 1)
        out = (place / 'packing_cell.out').read_text(errors='replace')
        rows.append(dict(namespace=f'/{ns}', domain=domain, wall_s=round(walls[i] or time.monotonic() - t0, 1),
                         hung=walls[i] is None, logs=str(place / 'logs'), output=str(place / 'packing_cell.out'),
                         cpu_s=by_name, **summary(out, p.returncode, cycles)))
    return rows


def table(rows: list[dict[str, Any]], cycles: int) -> str:
    head = (f'| cell | exit | placed (of {2 * cycles}) | stops recovered | profile after | wall | CPU | '
            'node exit codes | logs |')
    lines = [head, '|' + '---|' * (head.count('|') - 1)]
    for r in rows:
        lines.append(f"| {r['namespace']} (domain {r['domain']}) | {r['exit_code']} | {r['placed']} | "
                     f"{r['recoveries']} | {r['profile_after_s']} s | {r['wall_s']} s | "
                     f"{sum(r['cpu_s'].values()):.0f} s | {r['node_exit_codes']} | {r['logs']} |")
    return '\n'.join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--cells', type=int, default=4)
    ap.add_argument('--cycles', type=int, default=5, help='double cycles per cell (2 packages each)')
    ap.add_argument('--base-domain', type=int, default=150, help='cell i runs in ROS_DOMAIN_ID base + i')
    ap.add_argument('--timeout-s', type=float, default=900.0, help='a guard against a hang, not a goal')
    ap.add_argument('--out', type=Path, default=ROOT / 'bench' / 'results' / 'cells.json')
    args = ap.parse_args()
    if args.cells < 1 or args.cycles < 1:
        ap.error('--cells and --cycles must be 1 or more')
    commit = subprocess.run(['git', 'rev-parse', '--short', 'HEAD'], cwd=ROOT, capture_output=True,
                            text=True).stdout.strip()
    dirty = bool(subprocess.run(['git', 'status', '--porcelain', '--untracked-files=no'], cwd=ROOT,
                                capture_output=True, text=True).stdout.strip())
    load_before = os.getloadavg()
    t0 = time.monotonic()
    rows = run(args.cells, args.cycles, args.base_domain, args.timeout_s)
    doc = dict(commit=commit + ('-dirty' if dirty else ''), when=time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime()),
               machine=f'{platform.platform()}, {os.cpu_count()} cores, Python {platform.python_version()}',
               load_before=[round(x, 2) for x in load_before], load_after=[round(x, 2) for x in os.getloadavg()],
               cells=args.cells, cycles=args.cycles, wall_s=round(time.monotonic() - t0, 1),
               all_ok=all(r['ok'] for r in rows), rows=rows)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=1) + '\n')
    print(table(rows, args.cycles))
    print(f"{sum(r['ok'] for r in rows)} of {args.cells} cells placed {2 * args.cycles} packages and exited 0 "
          f"({commit}; load {doc['load_before']} -> {doc['load_after']}); {args.out}")
    for r in rows:
        for e in r['errors']:
            print(f"  {r['namespace']}: {e}")


if __name__ == '__main__':
    main()
