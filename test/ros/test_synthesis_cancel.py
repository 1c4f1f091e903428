"""synthesis_node's cancel service and progress fraction, on a stand-in worker (the node's real
worker protocol around a run that reports stages, then waits to be cancelled or returns)."""

import os
import re
from itertools import pairwise

from rclpy.parameter import Parameter
from std_msgs.msg import String
from std_srvs.srv import Trigger

from fivebar_packing.nodes.synthesis_node import SynthesisNode

from ..support import synthesis_workers
from ..support.rclpy_harness import wait_for


class StagedSynthesisNode(SynthesisNode):
    worker_target = staticmethod(synthesis_workers.staged_worker)


def _fractions(msgs):
    return [float(m) for m in re.findall(r'fraction=([0-9.]+)', ' '.join(x.data for x in msgs))]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_cancel_stops_the_worker_and_keeps_the_mechanism_then_a_resynthesis_runs(harness, tmp_path, monkeypatch):
    pidfile = tmp_path / 'worker.pid'
    monkeypatch.setenv('FIVEBAR_TEST_WORKER_PIDFILE', str(pidfile))
    overrides = [Parameter('state_dir', value=str(tmp_path / 'state')), Parameter('seed', value=1)]
    node = harness.add(StagedSynthesisNode(context=harness.context, parameter_overrides=overrides))
    probe = harness.probe('caller')
    progress: list[String] = []
    probe.create_subscription(String, '/fivebar/synthesis/progress', progress.append, 10)
    idle = harness.call(probe, Trigger, '/fivebar/synthesis/cancel')
    assert not idle.success and 'no resynthesis' in idle.message

    first = harness.call_async(probe, Trigger, '/fivebar/synthesis/resynthesize')
    wait_for(lambda: any(m.data.startswith('profile 1/10') for m in progress), 120.0, 'progress up to the fits')
    texts = [m.data for m in progress]
    assert texts[0].startswith('stage1 50/100 fraction=')  # the old "stage k/N" form leads
    fr = _fractions(progress)
    assert len(fr) == len(synthesis_workers.STAGES)
    assert all(0.0 < a <= b < 1.0 for a, b in pairwise(fr))  # grows, and is not done yet
    pid = int(wait_for(lambda: pidfile.is_file() and pidfile.read_text(), 30.0, 'worker pid'))
    assert _alive(pid) and not first.done()

    stop = harness.call(probe, Trigger, '/fivebar/synthesis/cancel')
    assert stop.success, stop.message
    wait_for(first.done, 60.0, 'the resynthesize answer after the cancel')
    res = first.result()
    assert not res.success and 'cancelled' in res.message
    wait_for(lambda: not _alive(pid), 30.0, 'the worker to end')
    assert node.state['source'] == 'paper Table 11'  # the previous mechanism stays
    assert not (tmp_path / 'state' / 'state.json').exists()
    again = harness.call(probe, Trigger, '/fivebar/synthesis/cancel')
    assert not again.success and 'no resynthesis' in again.message

    # Not busy any more: the next resynthesis runs to its end, with fraction 1 at the end.
    assert node.set_parameters([Parameter('seed', value=2)])[0].successful
    progress.clear()
    done = harness.call(probe, Trigger, '/fivebar/synthesis/resynthesize', timeout=300.0)
    assert done.success, done.message
    wait_for(lambda: _fractions(progress) and _fractions(progress)[-1] == 1.0, 30.0, 'fraction 1 at the end')
    assert (tmp_path / 'state' / 'state.json').is_file()


class NiceReportingNode(SynthesisNode):
    worker_target = staticmethod(synthesis_workers.nice_worker)


def test_the_worker_runs_niced_with_the_nodes_environment_of_the_call(harness, tmp_path, monkeypatch):
    """Workers come from a fork server started with the (first) node: each still runs at
    WORKER_NICE below the node and sees the environment as it is at the call, not at the start."""
    from fivebar_packing.nodes.synthesis_node import worker_nice

    overrides = [Parameter('state_dir', value=str(tmp_path / 'state'))]
    harness.add(NiceReportingNode(context=harness.context, parameter_overrides=overrides))
    probe = harness.probe('caller')
    for mark in ('first', 'second'):
        monkeypatch.setenv('FIVEBAR_TEST_MARK', mark)
        res = harness.call(probe, Trigger, '/fivebar/synthesis/resynthesize', timeout=120.0)
        assert not res.success
        assert f'worker nice {min(19, os.nice(0) + worker_nice())}, FIVEBAR_TEST_MARK={mark}' in res.message
