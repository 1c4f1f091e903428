"""Resynthesis in a tight loop while the cell cycles does not disturb the motor-rate paths.

packing_cell in simulation at 500 Hz; from outside, a CellProbe records the setpoint stream and the
CAN log gives the SYNC timing. A stretch with resynthesize called again the moment each call
returns is measured between two quiet stretches of the same run and compared with them.
"""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from std_srvs.srv import Trigger

from fivebar_packing.canbus.logstats import bus_timing, read_log
from fivebar_packing.cli.probe import CellProbe

BIN = Path(sys.executable).parent
RATE = 500
STRETCH_S = 15.0


def _stretch(probe, seconds, during=None):
    t0, w0 = time.monotonic(), time.time()
    n_events = len(probe.rec.events)
    (during or time.sleep)(seconds)
    t1, w1 = time.monotonic(), time.time()
    return dict(stream=probe.stream_stats(t0, t1, 1.0 / RATE), events=len(probe.rec.events) - n_events,
                window=(w0, w1))


@pytest.mark.slow
def test_resynthesis_in_a_tight_loop_leaves_the_stream_and_the_bus_timing_alone(tmp_path, monkeypatch):
    env = dict(os.environ, ROS_DOMAIN_ID=str(110 + os.getpid() % 20), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    monkeypatch.setenv('ROS_DOMAIN_ID', env['ROS_DOMAIN_ID'])  # the probe in this process joins the cell's domain
    log = tmp_path / 'can.log'
    cell = subprocess.Popen([str(BIN / 'packing_cell'), '--plain', '--log-dir', str(tmp_path / 'logs'), '--ros-args',
                             '-p', f'can_log_file:={log}', '-p', f'state_dir:={tmp_path / "state"}',
                             '-p', 'population:=40', '-p', 'generations:=30'],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    probe = CellProbe()
    client = probe.node.create_client(Trigger, '/fivebar/synthesis/resynthesize')
    answers = []

    def hammer(seconds):
        # at least two resyntheses done (the worker runs at nice 19: slow when the machine is busy)
        end, latest = time.monotonic() + seconds, time.monotonic() + 3 * seconds
        while time.monotonic() < end or (sum(a.success for a in answers) < 2 and time.monotonic() < latest):
            fut = client.call_async(Trigger.Request())
            while not fut.done():
                time.sleep(0.01)
            answers.append(fut.result())
    try:
        probe.wait(lambda r: len(r.events) >= 2, 90.0, 'cycling')
        assert client.wait_for_service(timeout_sec=10.0)
        # quiet stretches before and after: the host's own load drifts over a minute
        quiet_before = _stretch(probe, STRETCH_S)
        loaded = _stretch(probe, STRETCH_S, hammer)
        quiet_after = _stretch(probe, STRETCH_S)
    finally:
        probe.close()
        if cell.poll() is None:
            os.killpg(cell.pid, signal.SIGINT)
        out, _ = cell.communicate(timeout=30)
    assert cell.returncode == 0, out[-3000:]
    frames = read_log(log)
    for s in (quiet_before, loaded, quiet_after):
        s['bus'] = bus_timing(frames, 1.0 / RATE, (0x201, 0x202), t0=s['window'][0], t1=s['window'][1])
    done = [a for a in answers if a.success]
    print(f'{len(answers)} resynthesize calls, {len(done)} done: {[a.message for a in answers][:3]}')
    for name, s in (('quiet before', quiet_before), ('resynthesizing', loaded), ('quiet after', quiet_after)):
        b, st = s['bus'], s['stream']
        print(f"{name}: stream {st.rate_hz:.1f} Hz, p99 {st.source_p99_ms:.3f} ms; SYNC p99 "
              f"{b.period_error_p99_ms:.3f} ms, max {b.period_error_max_ms:.2f} ms, missed {b.missed_periods}; "
              f"{s['events']} cycle events")
    assert len(done) >= 2, [a.message for a in answers]
    assert loaded['events'] >= 2  # still cycling, new profiles swapped in at P
    # Not disturbed: the bus timing and the stream with resynthesis as without, in the same run,
    # against the worse of the quiet stretches around it. The margins are for this shared 2-core
    # VM, whose own stalls (10-100 ms, in quiet stretches too) come and go; the p99 must stay
    # within a period.
    quiet = (quiet_before, quiet_after)
    lb = loaded['bus']
    q_p99 = max(q['bus'].period_error_p99_ms for q in quiet)
    q_missed = max(q['bus'].missed_periods / q['bus'].syncs for q in quiet)
    assert lb.period_error_p99_ms <= max(2.0 * q_p99, q_p99 + 0.5)
    assert lb.period_error_p99_ms <= 1e3 / RATE
    assert lb.missed_periods / lb.syncs <= 2 * q_missed + 0.005
    assert loaded['stream'].rate_hz >= min(0.95 * min(q['stream'].rate_hz for q in quiet), 0.9 * RATE)
    assert loaded['stream'].source_p99_ms <= max(2.0 * max(q['stream'].source_p99_ms for q in quiet), 1e3 / RATE)
