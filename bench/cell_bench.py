"""The packing cell in simulation at several motor rates: stream, bus timing and CPU.

For each rate it starts `packing_cell` (as the README's run command does, with motor_rate_hz
set on trajectory_node and can_bridge_node), waits until the cell cycles, and then for
--duration seconds records, from this separate process:
  * /fivebar/joint_trajectory: achieved rate, p50/p99/max period error (source timestamps and
    arrival times);
  * the CAN log of the same stretch: SYNC period error, missed periods, RPDOs missing or late,
    estimated bus load at 1 Mbit/s (worst-case bit stuffing) and the rate that would fill it;
  * the bridge's diagnostics: setpoint age at the RPDO (SYNC time - newest setpoint stamp);
  * CPU use of the whole packing_cell process tree (100 % = one core);
  * the machine's floor over the same stretch: a bare loop on the same absolute deadlines and
    SCHED_FIFO priority as the motor core (`_motor_core.testing.measure_floor`), doing nothing but wake.
    A host stall shows in both; what the core adds is the difference.
Prints a table and writes bench/results/cell.json.

  .venv/bin/python bench/cell_bench.py [--rates 250 500 1000] [--duration 30]
  .venv/bin/python bench/cell_bench.py --rates 500 --duration 600 --soak   # the 10-minute soak
"""

from __future__ import annotations

import argparse
import bisect
import contextlib
import json
import os
import platform
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent  # whose packing_cell is measured (--cell-bin)
CHROMIUM = '/usr/bin/chromium'

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', str(200 + os.getpid() % 30))

from fivebar_packing._motor_core.testing import measure_floor  # noqa: E402
from fivebar_packing.cli.probe import CellProbe, cpu_by_process, tree_usage  # noqa: E402
from fivebar_packing.drives.logstats import bus_timing, read_log  # noqa: E402


def per_process_cpu(pid: int) -> dict[str, float]:
    """CPU seconds so far of each process of the tree, by name (the node's module, or the command)."""
    out: dict[str, float] = {}
    for name, s in cpu_by_process(pid).values():
        out[name] = out.get(name, 0.0) + s
    return out


def _mode(values: list[int]) -> int | None:
    return max(set(values), key=values.count) if values else None


def measure(rate: int, duration: float, workdir: Path, soak: bool = False, params: tuple[str, ...] = (),
            cell_args: tuple[str, ...] = ('--http', 'off'), observe: Any = None, cell_bin: Path = BIN) -> dict:
    """One measured stretch of the cell at `rate`. cell_args: packing_cell's own options (by
    default no operator page, as before it had one); observe(out_path) -> context manager, entered
    once the cell cycles and held over the stretch (bench/observers_ab.py: a browser on the page)."""
    log = workdir / f'can_{rate}.log'
    cmd = [str(cell_bin / 'packing_cell'), '--plain', '--log-dir', str(workdir / f'logs_{rate}'), *cell_args,
           '--ros-args', '-p', f'motor_rate_hz:={rate}', '-p', f'can_log_file:={log}',
           '-p', f'state_dir:={workdir / "state"}']
    for p in params:
        cmd += ['-p', p]
    # its status lines go to a file: a pipe nobody reads fills in minutes and blocks packing_cell
    out = (workdir / f'cell_{rate}.out').open('w')
    cell = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    probe = CellProbe()
    watching = contextlib.ExitStack()
    try:
        probe.wait(lambda r: r.events, 90.0, f'{rate} Hz: first cycle event')
        if observe is not None:
            watching.enter_context(observe(workdir / f'cell_{rate}.out'))
        time.sleep(2.0)
        cpu0, rss0 = tree_usage(cell.pid)
        procs0 = per_process_cpu(cell.pid)
        bus0 = probe.bus_values()
        floor: list = []
        floor_thread = threading.Thread(target=lambda: floor.append(
            measure_floor(1.0 / rate, duration, 20)), daemon=True)
        floor_thread.start()
        t0, w0 = time.monotonic(), time.time()
        rss = [(0.0, rss0)]
        while time.monotonic() - t0 < duration:
            time.sleep(min(5.0, duration))
            rss.append((time.monotonic() - t0, tree_usage(cell.pid)[1]))
        t1, w1 = time.monotonic(), time.time()
        cpu1, _ = tree_usage(cell.pid)
        procs1 = per_process_cpu(cell.pid)
        floor_thread.join(duration + 10.0)
        bus1 = probe.bus_values()
        stream = probe.stream_stats(t0, t1, 1.0 / rate)
        events = [e for t, e in probe.rec.events if t0 <= t <= t1]
        before = [s for t, s in probe.rec.states if t <= t0]
        after = [s for t, s in probe.rec.states if t >= t1]
        follow = [f for t, f in probe.rec.following if t0 <= t <= t1]
        # packages_placed of every cycle_state message minus the place events received before
        # it: constant when no package is lost or doubled, but for a state that overtakes its
        # event (two topics) or an event that overtakes its state, +-1 for a moment
        place_t = [t for t, e in probe.rec.events if e.startswith('place')]
        offsets = [(t, s['packages_placed'] - bisect.bisect_right(place_t, t)) for t, s in probe.rec.states]
        faults = [b for t, b in probe.rec.bridge if t0 <= t <= t1 and b.get('state') == 'fault']
    finally:
        watching.close()
        probe.close()
        if cell.poll() is None:
            os.killpg(cell.pid, signal.SIGINT)
        cell.wait(timeout=30)
        out.close()
    bus = bus_timing(read_log(log), 1.0 / rate, (0x201, 0x202), t0=w0, t1=w1)
    row = dict(rate_hz=rate, duration_s=t1 - t0, stream=stream.__dict__, bus=bus.as_dict(),
               setpoint_age_p50_ms=float(bus1.get('setpoint_age_p50_ms', 'nan')),
               setpoint_age_p99_ms=float(bus1.get('setpoint_age_p99_ms', 'nan')),
               missed_syncs_loop=int(bus1.get('missed_syncs', 0)) - int(bus0.get('missed_syncs', 0)),
               late_syncs_loop=int(bus1.get('late_syncs', 0)) - int(bus0.get('late_syncs', 0)),
               realtime=bus1.get('realtime', ''), cpu_percent=100.0 * (cpu1 - cpu0) / (t1 - t0),
               cpu_percent_by_process={n: round(100.0 * (c - procs0.get(n, 0.0)) / (t1 - t0), 1)
                                       for n, c in procs1.items()},
               rss_start_mb=rss[0][1] / 2**20, rss_end_mb=rss[-1][1] / 2**20,
               pick_place_events=len(events), bridge_faults=[f.get('reason', '') for f in faults],
               exit_code=cell.returncode, floor=floor_stats(floor[0] if floor else [], 1.0 / rate))
    if soak:
        # counters against events: each place event is one package; the cycle_state counters
        # must move by exactly as many
        placed = sum(e.startswith('place') for e in events)
        first = before[-1] if before else {}
        last = after[0] if after else {}
        row.update(places_seen=placed, following_error_max_first_minute=max(follow[: len(follow) // 10] or [0.0]),
                   following_error_max_last_minute=max(follow[-(len(follow) // 10):] or [0.0]),
                   packages_counter_start=first.get('packages_placed'),
                   packages_counter_end=last.get('packages_placed'),
                   counter_minus_events_first_minute=_mode([o for t, o in offsets if t0 <= t <= t0 + 60.0]),
                   counter_minus_events_last_minute=_mode([o for t, o in offsets if t1 - 60.0 <= t <= t1]),
                   rss_samples_mb=[(round(t, 1), r / 2**20) for t, r in rss])
    return row


@contextlib.contextmanager
def page_open(cell_out: Path) -> Iterator[None]:
    """Headless chromium on the operator page whose URL packing_cell printed into cell_out."""
    from playwright.sync_api import sync_playwright

    end, url = time.monotonic() + 60.0, ''
    while not url and time.monotonic() < end:
        url = next((line.split(' at ', 1)[1].strip() for line in cell_out.read_text().splitlines()
                    if line.startswith('packing_cell: operator page at ')), '')
        time.sleep(0.2)
    if not url:
        raise RuntimeError(f'packing_cell printed no operator page URL into {cell_out}')
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True)
        try:
            page = browser.new_page(viewport={'width': 1280, 'height': 900})
            page.goto(url)
            page.wait_for_function("document.querySelector('#state') && "
                                   "document.querySelector('#state').textContent !== ''", timeout=30_000)
            yield
        finally:
            browser.close()


def floor_stats(late_ns, period: float) -> dict:
    """p50/p99/max wake-up lateness (ms) of the floor loop, and its periods missed (late by one or more)."""
    if len(late_ns) == 0:
        return dict(p50_ms=float('nan'), p99_ms=float('nan'), max_ms=float('nan'), missed_periods=0, periods=0)
    late = sorted(int(x) for x in late_ns)
    def q(p: float) -> float:
        return late[min(len(late) - 1, int(p * len(late)))] * 1e-6
    return dict(p50_ms=q(0.50), p99_ms=q(0.99), max_ms=late[-1] * 1e-6,
                missed_periods=sum(x // round(period * 1e9) for x in late), periods=len(late))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--rates', type=int, nargs='+', default=[250, 500, 1000])
    ap.add_argument('--duration', type=float, default=30.0, help='seconds measured per rate')
    ap.add_argument('--soak', action='store_true', help='also record counters, following error and memory')
    ap.add_argument('--out', type=Path, default=ROOT / 'bench' / 'results' / 'cell.json')
    ap.add_argument('--param', action='append', default=[], help='name:=value for the nodes (repeatable)')
    ap.add_argument('--observers', action='store_true',
                    help='the cell recording (--record) with its operator page open in headless chromium')
    ap.add_argument('--cell-bin', type=Path, default=BIN,
                    help="the bin folder whose packing_cell is measured (another checkout's .venv/bin: "
                    'bench/cell_ab.py), with this checkout\'s probe and floor loop')
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory(prefix='fivebar_bench_') as tmp:
        for rate in args.rates:
            work = Path(tmp) / str(rate)
            work.mkdir()
            extra: dict[str, Any] = {}
            if args.observers:
                extra = dict(cell_args=('--record', str(work / 'cell.mcap')), observe=page_open)
            rows.append(measure(rate, args.duration, work, soak=args.soak, params=tuple(args.param),
                                cell_bin=args.cell_bin.resolve(), **extra))
            rows[-1]['observers'] = args.observers
            print_row(rows[-1])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(dict(machine=machine(), rows=rows), indent=1))
    print(table(rows))


def machine() -> str:
    cpu = next((line.split(':', 1)[1].strip() for line in Path('/proc/cpuinfo').read_text().splitlines()
                if line.startswith('model name')), platform.processor())
    return f'{platform.platform()}, {os.cpu_count()} cores ({cpu}), Python {platform.python_version()}'


def print_row(r: dict) -> None:
    print(f"{r['rate_hz']} Hz: {json.dumps(r)}", flush=True)


def table(rows: list[dict]) -> str:
    head = ('| rate | stream rate | stream p50/p99/max (ms) | SYNC p50/p99/max (ms) | missed periods | '
            'RPDO missing/late | setpoint age p50/p99 (ms) | bus load | bus limit | CPU | '
            'floor p50/p99/max (ms) | floor missed | stops |')
    lines = [head, '|' + '---|' * (head.count('|') - 1)]
    for r in rows:
        s, b, f = r['stream'], r['bus'], r.get('floor') or floor_stats([], 1.0)
        lines.append(
            f"| {r['rate_hz']} Hz | {s['rate_hz']:.1f} Hz | {s['source_p50_ms']:.3f} / {s['source_p99_ms']:.3f} / "
            f"{s['source_max_ms']:.2f} | {b['period_error_p50_ms']:.3f} / {b['period_error_p99_ms']:.3f} / "
            f"{b['period_error_max_ms']:.2f} | {b['missed_periods']} in {b['syncs']} | {b['rpdo_missing']} / "
            f"{b['rpdo_late']} | {r['setpoint_age_p50_ms']:.2f} / {r['setpoint_age_p99_ms']:.2f} | "
            f"{100 * b['bus_load']:.1f} % | {b['max_rate_hz']:.0f} Hz | {r['cpu_percent']:.0f} % | "
            f"{f['p50_ms']:.3f} / {f['p99_ms']:.3f} / {f['max_ms']:.2f} | {f['missed_periods']} | "
            f"{len(r['bridge_faults'])} |")
    return '\n'.join(lines)


if __name__ == '__main__':
    main()
