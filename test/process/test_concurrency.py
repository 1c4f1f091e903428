"""Resynthesis in a tight loop while the cell cycles leaves the cycle going.

packing_cell in simulation; from outside, a CellProbe (listening before the cell starts) records
the cycle events, trajectory_node's counters and the CAN bridge's state while resynthesize is
called again the moment each call returns. What is judged is behaviour: the events go on in
order, the counters match them exactly, new profiles are swapped in, and the bridge never
faults. How the stream's and the bus's timing compare with and without resynthesis is bench's
(bench/cell_bench.py), not a test's: this shared host's own stalls come and go.
"""

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from std_srvs.srv import Trigger

from fivebar_packing.cli.probe import CellProbe

from ..support.domains import process_domain
from ..support.rclpy_harness import STREAM_SLACK, ros_params, stop_process

BIN = Path(sys.executable).parent
DOUBLE = ['pick:P', 'place:M', 'pick:P', 'place:N']


@pytest.mark.slow
def test_resynthesis_in_a_tight_loop_leaves_the_cycle_going(tmp_path, monkeypatch):
    env = dict(os.environ, ROS_DOMAIN_ID=process_domain(110), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    monkeypatch.setenv('ROS_DOMAIN_ID', env['ROS_DOMAIN_ID'])  # the probe in this process joins the cell's domain
    probe = CellProbe(watch_stream=False)
    answers = []
    out = ''
    try:
        client = probe.node.create_client(Trigger, '/fivebar/synthesis/resynthesize')
        # STREAM_SLACK: a host stall no longer stops the cell, a resynthesis that held the stream
        # up for seconds still would
        with (tmp_path / 'cell.out').open('w') as f:  # a file: a pipe nobody reads fills and blocks the cell
            cell = subprocess.Popen([str(BIN / 'packing_cell'), '--plain', '--log-dir', str(tmp_path / 'logs'),
                                     '--ros-args', '-p', f'can_log_file:={tmp_path / "can.log"}',
                                     '-p', f'state_dir:={tmp_path / "state"}', '-p', 'population:=40',
                                     '-p', 'generations:=30', *ros_params(STREAM_SLACK)],
                                    env=env, stdout=f, stderr=subprocess.STDOUT, start_new_session=True)
        try:
            probe.wait(lambda r: len(r.events) >= 2, 120.0, 'cycling')
            assert client.wait_for_service(timeout_sec=30.0)
            n_before = len(probe.rec.events)
            # back to back for at least 15 s and until two resyntheses are done (the worker runs at
            # niced: slower on a busy host); the deadline is for a hang
            t_end, deadline = time.monotonic() + 15.0, time.monotonic() + 300.0
            while time.monotonic() < t_end or sum(a.success for a in answers) < 2:
                assert time.monotonic() < deadline, [a.message for a in answers]
                fut = client.call_async(Trigger.Request())
                while not fut.done():
                    assert time.monotonic() < deadline, 'resynthesize did not answer'
                    time.sleep(0.01)
                answers.append(fut.result())
            n_during = len(probe.rec.events) - n_before
            # and after: the new profile in force at P, the cycle still going
            probe.wait(lambda r: len(r.events) >= n_before + n_during + 4, 120.0, 'cycling after resynthesis')
        finally:
            stop_process(cell, timeout=60.0)
            out = (tmp_path / 'cell.out').read_text()
        time.sleep(0.5)
        events = [e for _, e in probe.rec.events]
        states = [s for _, s in probe.rec.states]
        bridge = [b for _, b in probe.rec.bridge]
    finally:
        probe.close()
    done = [a for a in answers if a.success]
    print(f'{len(answers)} resynthesize calls, {len(done)} done, {n_during} cycle events meanwhile')
    assert cell.returncode == 0, out[-3000:]
    assert len(done) >= 2, [a.message for a in answers]
    assert all(a.success or 'busy' in a.message for a in answers), [a.message for a in answers]
    assert n_during >= 2, events  # still cycling while resynthesizing, new profiles swapped in at P
    # no bridge fault: the stream never stalled, no drive stopped
    faults = [b for b in bridge if b['state'] == 'fault']
    assert not faults, faults
    assert ' 0 stream-stall recoveries' in out, out[-2000:]
    # the events in order throughout (a profile swap starts the new cycle at P), the probe having
    # listened from before the cell started (discovery may still lose the race with the first pick)
    seq = ['pick:P', *events] if events[:1] == ['place:M'] else events
    n = len(seq) // 4 * 4
    assert seq[:n] == DOUBLE * (n // 4) and seq[n:] == DOUBLE[:len(seq) - n], events
    # counters exact: packing_cell's count, trajectory_node's and the places seen are one number
    placed = sum(e.startswith('place') for e in events)
    last = out.strip().splitlines()[-1]
    assert last.startswith(f'packing_cell: interrupted after {placed // 2} cycles, {placed} packages placed'), last
    # trajectory_node's own count, as packing_cell read it once the stop was holding (this probe's
    # last cycle_state may be older: the node goes right after)
    assert f"(trajectory_node's cycle_state: {placed // 2} cycles, {placed} packages)" in last, last
    assert max(s['packages_placed'] for s in states) <= placed, (states[-1], placed)
    logs = (tmp_path / 'logs' / 'trajectory_node.log').read_text()
    assert 'taken at the next cycle boundary at P' in logs
