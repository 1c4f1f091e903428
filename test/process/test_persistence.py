"""Issue 6, persistence: a SIGKILL in the middle of a resynthesis never costs the last good result,
and no half-written state file is ever read.

The process-level test runs synthesis_node as its own process group (the node, its spawned
synthesis worker, multiprocessing's resource tracker), SIGKILLs the whole group at several moments
of a resynthesis, and starts it again. Two of the moments are made exact by a test-only
interposer (STALL, run with python -c) that stops the node inside save_state: half-way through
writing the temporary, or after writing it completely but before the rename. The unit-level
tests do the same to save_state alone, and check what load_state accepts.
"""

from __future__ import annotations

import functools
import json
import logging
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import String
from std_srvs.srv import Trigger

from fivebar_packing.cell import state as cell
from fivebar_packing.cell.state import CellRequest, load_state, paper_state, save_state
from fivebar_packing.nodes.synthesis_node import SynthesisNode

from ..support.rclpy_harness import Harness, outside_client, spin_for, wait_for

BIN = Path(sys.executable).parent
CONFIG = Path(__file__).resolve().parents[2] / 'config'
LATCHED = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL, reliability=ReliabilityPolicy.RELIABLE)
# The keys of the state that the node publishes as /fivebar/mechanism (it may add more).
PUBLISHED = ('source', 'mechanism', 'cycle_s', 'packages_per_minute', 'metrics')
SMALL = ('population:=16', 'generations:=4')  # a resynthesis of a few seconds
# Runs this small may miss the cell's requirements (then the node keeps the last good result,
# test_nodes checks that); these kill tests need resyntheses that succeed, and these seeds do at
# 16 x 4 (measured with cell.state.run_request on 2026-12-16, again after 8f001cf; seed 2 does not: its profile breaks
# the acceleration limit). A change of the synthesis may change them: measure again then.
SEEDS = (1, 3, 4, 5, 6, 7, 8)

# Test-only interposer: stop the process inside save_state, write a marker file, and wait there
# to be killed. FIVEBAR_TEST_STALL=dump: half the document is written and flushed to the
# temporary first; =fsync: all of it is written and flushed, the fsync (and so the rename) never
# comes. Only writes of a state temporary (.state.*.tmp) are held. Then runs the node's main(),
# or, with FIVEBAR_TEST_SAVE=doc.json, saves that document to FIVEBAR_TEST_DIR.
STALL = r'''
import json, os, sys, time
from pathlib import Path
stall, marker = os.environ['FIVEBAR_TEST_STALL'], Path(os.environ['FIVEBAR_TEST_MARKER'])
def hold():
    marker.write_text('stalled')
    time.sleep(600)
if stall == 'fsync':
    real_fsync = os.fsync
    def fsync(fd):
        if '.state.' in os.readlink(f'/proc/self/fd/{fd}'):
            hold()
        real_fsync(fd)
    os.fsync = fsync
elif stall == 'dump':
    real_dump = json.dump
    def dump(obj, fh, **kw):
        if '.state.' not in os.readlink(f'/proc/self/fd/{fh.fileno()}'):
            return real_dump(obj, fh, **kw)
        text = json.dumps(obj, **kw)
        fh.write(text[:len(text) // 2])
        fh.flush()
        hold()
    json.dump = dump
if os.environ.get('FIVEBAR_TEST_SAVE'):
    from fivebar_packing.cell.state import save_state
    save_state(Path(os.environ['FIVEBAR_TEST_DIR']), json.loads(Path(os.environ['FIVEBAR_TEST_SAVE']).read_text()))
else:
    from fivebar_packing.nodes.synthesis_node import main
    main()
'''


# -- processes ------------------------------------------------------------------------------------

def _group(pgid: int) -> list[tuple[int, str]]:
    """(pid, command line) of each live (not zombie) process in process group pgid."""
    live = []
    for d in Path('/proc').iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / 'stat').read_text()
            cmd = (d / 'cmdline').read_bytes().replace(b'\0', b' ').decode(errors='replace')
        except OSError:
            continue
        fields = stat[stat.rindex(')') + 2:].split()
        if int(fields[2]) == pgid and fields[0] not in ('Z', 'X'):
            live.append((int(d.name), cmd))
    return live


def _kill_group(proc: subprocess.Popen[Any]) -> list[tuple[int, str]]:
    """SIGKILL the whole process group of proc (it leads one); the processes still alive after 10 s."""
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    try:
        proc.wait(timeout=10.0)
    except subprocess.TimeoutExpired:
        pass
    end = time.monotonic() + 10.0
    while (left := _group(proc.pid)) and time.monotonic() < end:
        time.sleep(0.05)
    return left


def _env(**extra: str) -> dict[str, str]:
    # ROS_DOMAIN_ID: conftest's, one of this test process's own.
    return dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', **extra)


@contextmanager
def _synthesis_node(state_dir: Path, log: Path, *params: str, stall: str = '') -> Iterator[subprocess.Popen[Any]]:
    """synthesis_node (or, with stall, the STALL interposer around its main) in a new process group."""
    env = _env()
    if stall:
        cmd = [sys.executable, '-c', STALL]
        env.update(FIVEBAR_TEST_STALL=stall, FIVEBAR_TEST_MARKER=str(log.with_suffix('.stalled')))
    else:
        cmd = [str(BIN / 'synthesis_node')]
    cmd += ['--ros-args']
    for p in (f'state_dir:={state_dir}', *params):
        cmd += ['-p', p]
    with log.open('w') as out:
        proc = subprocess.Popen(cmd, env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
        try:
            yield proc
        finally:
            _kill_group(proc)


def _canon(doc: Any) -> str:
    return json.dumps(doc, sort_keys=True)


def _temps(state_dir: Path) -> set[str]:
    """The folder's files but state.json and the kept start-up profile (cell.state.STARTUP_FILE)."""
    return {p.name for p in state_dir.iterdir() if p.name not in ('state.json', 'startup.json')}


class Cell:
    """The outside client's view of the synthesis node: latched mechanism, progress, the service."""

    def __init__(self, node: Any, ex: Any):
        self.node, self.ex = node, ex
        self.mechs: list[dict[str, Any]] = []
        self.progress: list[str] = []
        node.create_subscription(String, '/fivebar/mechanism', lambda m: self.mechs.append(json.loads(m.data)),
                                 LATCHED)
        node.create_subscription(String, '/fivebar/synthesis/progress', lambda m: self.progress.append(m.data), 10)

    def started(self, proc: subprocess.Popen[Any], log: Path) -> dict[str, Any]:
        """The latched mechanism of a node process that has just been started."""
        self.mechs.clear()
        assert spin_for(self.ex, 60.0, lambda: self.mechs or proc.poll() is not None), 'no latched mechanism'
        assert proc.poll() is None, f'synthesis_node exited ({proc.returncode}):\n{log.read_text()}'
        return self.mechs[-1]

    def resynthesize(self) -> Any:
        """Call synthesis/resynthesize; the future of the request that got through.

        Just after a restart, discovery may still list the killed node's service: a request
        that neither starts a resynthesis nor gets an answer within 20 s is sent again.
        """
        client = self.node.create_client(Trigger, '/fivebar/synthesis/resynthesize')
        assert client.wait_for_service(timeout_sec=30.0), 'no resynthesize service'
        self.progress.clear()
        for _ in range(3):
            fut = client.call_async(Trigger.Request())
            if spin_for(self.ex, 20.0, lambda fut=fut: fut.done() or self.progress):
                return fut
        raise AssertionError('resynthesize: neither an answer nor progress')


def _check_restart(cellv: Cell, proc: subprocess.Popen[Any], log: Path, state_dir: Path,
                   good_pub: dict[str, Any]) -> None:
    """A node started on state_dir publishes what state.json holds, which is the last good result."""
    pub = cellv.started(proc, log)
    state = json.loads((state_dir / 'state.json').read_bytes())
    assert pub['source'] == 'synthesis', f"the node fell back to {pub['source']!r}:\n{log.read_text()}"
    assert {k: _canon(pub[k]) for k in PUBLISHED} == {k: _canon(state[k]) for k in PUBLISHED}
    assert _canon(pub) == _canon(good_pub), 'the restarted node publishes another mechanism than the last good one'
    assert 'loaded the last good result' in log.read_text()


def _check_after_kill(state_dir: Path, good: bytes, strict: bool) -> bytes:
    """state.json after a kill: complete and loadable, the last good one (strict) or a complete new result."""
    now = (state_dir / 'state.json').read_bytes()
    doc = json.loads(now)  # never half-written
    assert load_state(state_dir) == doc
    if strict or now == good:
        assert now == good, 'state.json changed though the kill came before the write'
    else:
        assert doc['source'] == 'synthesis'
    for name in _temps(state_dir):  # leftovers of the kill: allowed, never loaded
        assert name.startswith('.state.') and name.endswith('.tmp'), name
    return now


@pytest.mark.slow
def test_sigkill_mid_resynthesis_restarts_on_the_last_good_result(tmp_path):
    state_dir = tmp_path / 'state'
    logs = tmp_path / 'logs'
    logs.mkdir()
    timeline: list[str] = []
    t0 = time.monotonic()
    with outside_client(os.environ['ROS_DOMAIN_ID'], 'persistence_client') as (node, ex):
        c = Cell(node, ex)
        # 1. The first start has no state: the paper's mechanism. One resynthesis: state A.
        log = logs / '0-first.log'
        with _synthesis_node(state_dir, log, *SMALL, f'seed:={SEEDS[0]}') as proc:
            assert c.started(proc, log)['source'] == 'paper Table 11'
            fut = c.resynthesize()
            assert spin_for(ex, 300.0, fut.done), 'resynthesis took over 300 s'
            assert fut.result().success, fut.result().message
            assert spin_for(ex, 10.0, lambda: c.mechs and c.mechs[-1]['source'] == 'synthesis')
            pub_a = c.mechs[-1]
        good = (state_dir / 'state.json').read_bytes()
        doc_a = json.loads(good)
        assert {k: _canon(pub_a[k]) for k in PUBLISHED} == {k: _canon(doc_a[k]) for k in PUBLISHED}
        assert _temps(state_dir) == set()
        good_pub = pub_a
        timeline.append(f'A written after {time.monotonic() - t0:.1f} s')

        # 2. Resyntheses with other seeds, the whole group killed at a different moment each time;
        #    each start checks what the previous kill left.
        def after(stage: str) -> Callable[[], bool]:
            return lambda: any(p.startswith(stage) for p in c.progress)

        moments: list[tuple[str, Callable[[], bool], str, bool]] = [
            # (name, kill when, stall, state.json must be unchanged)
            ('first progress (stage1)', after('stage1'), '', True),
            ('stage2', after('stage2'), '', True),
            ('last progress stage (cell profile)', after('cell profile'), '', False),
            ('half-way through writing the temporary', lambda: False, 'dump', True),
            ('temporary complete, before fsync and rename', lambda: False, 'fsync', True),
            ('the temporary appears (natural timing)', after('cell profile'), '', False),
        ]
        for i, (name, when, stall, strict) in enumerate(moments, start=1):
            log = logs / f'{i}-kill.log'
            marker = log.with_suffix('.stalled')
            with _synthesis_node(state_dir, log, *SMALL, f'seed:={SEEDS[i]}', stall=stall) as proc:
                _check_restart(c, proc, log, state_dir, good_pub)
                before = _temps(state_dir)
                fut = c.resynthesize()
                if stall:
                    assert spin_for(ex, 300.0, marker.exists), f'never reached save_state:\n{log.read_text()}'
                    new = _temps(state_dir) - before
                    assert len(new) == 1, new
                    tmp = state_dir / new.pop()
                else:
                    assert spin_for(ex, 300.0, when), f'no {name} progress: {c.progress}'
                    assert not fut.done(), f'the resynthesis ended before the kill: {fut.result().message}'
                # the worker and its pool: forked from the node's fork server (the first, started
                # with the node), whose command line they share
                group = sorted(_group(proc.pid))
                workers = [cmd for _, cmd in group if 'forkserver' in cmd][1:]
                if name.startswith('the temporary appears'):
                    # Poll the folder and kill the moment a temporary shows (or state.json changes).
                    st_before = (state_dir / 'state.json').stat()
                    end = time.monotonic() + 60.0
                    while time.monotonic() < end:
                        if _temps(state_dir) - before:
                            break
                        st_now = (state_dir / 'state.json').stat()
                        if (st_now.st_ino, st_now.st_mtime_ns) != (st_before.st_ino, st_before.st_mtime_ns):
                            break
                    caught = bool(_temps(state_dir) - before)
                left = _kill_group(proc)
                assert not left, f'still alive after SIGKILL of the group: {left}'
                if not stall and strict:  # the others may come as the worker ends (its result may be written)
                    assert workers, f'the synthesis worker was not running when the group was killed: {name}, {group}'
            if stall == 'dump':
                with pytest.raises(ValueError):
                    json.loads(tmp.read_bytes())  # the half-written temporary is still there
            elif stall == 'fsync':
                complete = json.loads(tmp.read_bytes())  # a complete newer result, never renamed
                assert complete['source'] == 'synthesis' and _canon(complete['mechanism']) != _canon(doc_a['mechanism'])
            now = _check_after_kill(state_dir, good, strict)
            what = 'unchanged' if now == good else 'a complete new result'
            if name.startswith('the temporary appears'):
                what += ', killed with the temporary on disk' if caught else ', the write won the race'
            timeline.append(f'kill at {name}: state.json {what}, workers at kill {len(workers)}, '
                            f'{len(_temps(state_dir))} temporaries, t={time.monotonic() - t0:.1f} s')
            if now != good:  # the write completed before the kill: that is now the last good result
                good = now
                good_pub = dict(good_pub, **{k: json.loads(now)[k] for k in PUBLISHED})

        # 3. The last start after the last kill; then a state.json cut in half by hand: the node
        #    comes up on the paper's mechanism and says why.
        log = logs / '9-final.log'
        with _synthesis_node(state_dir, log, *SMALL) as proc:
            _check_restart(c, proc, log, state_dir, good_pub)
        (state_dir / 'state.json').write_bytes(good[:len(good) // 2])
        log = logs / '10-corrupt.log'
        with _synthesis_node(state_dir, log, *SMALL) as proc:
            assert c.started(proc, log)['source'] == 'paper Table 11'
            spin_for(ex, 1.0)
            assert proc.poll() is None, log.read_text()
            assert 'state.json unusable' in log.read_text(), log.read_text()
    print('\n'.join(timeline), f'\ntotal {time.monotonic() - t0:.1f} s')


# -- cell.state: save_state and load_state ---------------------------------------------------------

@functools.cache
def _doc(cycle_s: float = 12.0) -> dict[str, Any]:
    return json.loads(json.dumps(paper_state(CellRequest(cycle_s=cycle_s), CONFIG / 'paper_mechanism.yaml')))


@functools.cache
def _blob() -> bytes:
    with tempfile.TemporaryDirectory() as d:
        return save_state(Path(d), _doc()).read_bytes()


def _half_then(exc: BaseException) -> Callable[..., None]:
    def dump(obj: Any, fh: Any, **kw: Any) -> None:
        text = json.dumps(obj, **kw)
        fh.write(text[:len(text) // 2])
        fh.flush()
        raise exc
    return dump


def _raise(exc: BaseException) -> Callable[..., None]:
    def f(*_: Any) -> None:
        raise exc
    return f


@pytest.mark.parametrize('where', ['dump: disk full', 'dump: Ctrl-C', 'fsync', 'rename'])
def test_a_failed_save_leaves_the_previous_state_intact(tmp_path, monkeypatch, where):
    a, b = _doc(), _doc(14.0)
    save_state(tmp_path, a)
    before = (tmp_path / 'state.json').read_bytes()
    exc: BaseException = KeyboardInterrupt() if 'Ctrl-C' in where else OSError(28, 'No space left on device')
    if where.startswith('dump'):
        monkeypatch.setattr(cell.json, 'dump', _half_then(exc))
    elif where == 'fsync':
        monkeypatch.setattr(cell.os, 'fsync', _raise(exc))
    else:
        monkeypatch.setattr(cell.os, 'replace', _raise(exc))
    with pytest.raises(type(exc)):
        save_state(tmp_path, b)
    monkeypatch.undo()
    assert (tmp_path / 'state.json').read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ['state.json']  # the temporary is removed
    assert load_state(tmp_path) == a
    save_state(tmp_path, b)  # the next save works
    assert load_state(tmp_path) == b


@pytest.mark.parametrize('stall', ['dump', 'fsync'])
def test_sigkill_inside_save_state_leaves_the_previous_state(tmp_path, stall):
    state_dir = tmp_path / 'state'
    a, b = _doc(), _doc(14.0)
    save_state(state_dir, a)
    before = (state_dir / 'state.json').read_bytes()
    (tmp_path / 'b.json').write_text(json.dumps(b))
    marker = tmp_path / 'stalled'
    env = _env(FIVEBAR_TEST_STALL=stall, FIVEBAR_TEST_MARKER=str(marker), FIVEBAR_TEST_SAVE=str(tmp_path / 'b.json'),
               FIVEBAR_TEST_DIR=str(state_dir))
    proc = subprocess.Popen([sys.executable, '-c', STALL], env=env, start_new_session=True)
    try:
        wait_for(lambda: marker.exists() or proc.poll() is not None, 60.0, 'the saver to stall')
        assert proc.poll() is None, 'the saver exited'
    finally:
        assert not _kill_group(proc)
    temps = sorted(_temps(state_dir))
    assert len(temps) == 1 and temps[0].startswith('.state.') and temps[0].endswith('.tmp'), temps
    left = (state_dir / temps[0]).read_bytes()
    if stall == 'dump':
        assert 0 < len(left) < len(json.dumps(b))
    else:
        assert json.loads(left) == b  # complete, but never renamed: not the state
    assert (state_dir / 'state.json').read_bytes() == before
    assert load_state(state_dir) == a
    save_state(state_dir, b)  # a later save is not disturbed by the leftover
    assert load_state(state_dir) == b


def test_load_state_reads_state_json_only(tmp_path):
    a, b = _doc(), _doc(14.0)
    blob_b = json.dumps(b)
    (tmp_path / '.state.complete.tmp').write_text(blob_b)
    (tmp_path / '.state.partial.tmp').write_text(blob_b[:1000])
    assert load_state(tmp_path) is None  # no state.json: none, whatever the temporaries hold
    save_state(tmp_path, a)
    assert load_state(tmp_path) == a
    assert len(_temps(tmp_path)) == 2


def _corrupt(edit: Callable[[dict[str, Any]], Any]) -> bytes:
    doc = json.loads(json.dumps(_doc()))
    edit(doc)
    return json.dumps(doc).encode()


CORRUPT: dict[str, Callable[[], bytes]] = {
    'empty': lambda: b'',
    'truncated': lambda: _blob()[:-1],
    'zeros (a lost write)': lambda: b'\0' * 4096,
    'not utf-8': lambda: b'\xff\xfe{"version": 1}',
    'null': lambda: b'null',
    'a list': lambda: b'[]',
    'a string': lambda: b'"state"',
    'a number': lambda: b'1',
    'nested too deep': lambda: b'[' * 100000,
    'another version': lambda: _corrupt(lambda d: d.update(version=99)),
    'no mechanism': lambda: _corrupt(lambda d: d.pop('mechanism')),
    'mechanism a list': lambda: _corrupt(lambda d: d.update(mechanism=[1, 2])),
    'mechanism NaN': lambda: _corrupt(lambda d: d['mechanism'].update(L1=math.nan)),
    'profile NaN': lambda: _corrupt(lambda d: d['profile']['pos'][0].__setitem__(3, math.nan)),
    'profile short': lambda: _corrupt(lambda d: d['profile']['t'].pop()),
    'bad event': lambda: _corrupt(lambda d: d['profile']['events'].append({'what': 'x'})),
    **{f'no {k}': (lambda k=k: _corrupt(lambda d: d.pop(k))) for k in ('source', 'cycle_s', 'packages_per_minute',
                                                                        'metrics', 'profile')},
}


@pytest.mark.parametrize('what', list(CORRUPT))
def test_load_state_refuses_a_corrupt_file_and_says_why(tmp_path, caplog, what):
    (tmp_path / 'state.json').write_bytes(CORRUPT[what]())
    with caplog.at_level(logging.WARNING, logger='fivebar_packing.cell.state'):
        assert load_state(tmp_path) is None
    assert any('state.json unusable' in r.getMessage() for r in caplog.records), caplog.text


def test_load_state_without_a_file_is_quiet(tmp_path, caplog):
    with caplog.at_level(logging.WARNING, logger='fivebar_packing.cell.state'):
        assert load_state(tmp_path) is None
        (tmp_path / 'state.json').mkdir()
        assert load_state(tmp_path) is None  # a folder in its place: unusable, said
    assert len(caplog.records) == 1 and 'unusable' in caplog.records[0].getMessage()


@settings(derandomize=True, max_examples=300, deadline=None)
@given(st.data())
def test_a_state_file_cut_at_any_byte_is_never_accepted(data):
    blob = _blob()
    cut = data.draw(st.one_of(st.integers(0, len(blob) - 1), st.sampled_from([0, 1, len(blob) - 2, len(blob) - 1])))
    with tempfile.TemporaryDirectory() as d:
        (Path(d) / 'state.json').write_bytes(blob[:cut])
        assert load_state(Path(d)) is None
        (Path(d) / 'state.json').write_bytes(blob)
        assert load_state(Path(d)) == _doc()  # the whole file is


@pytest.mark.parametrize('what', ['null', 'truncated', 'no metrics'])
def test_the_node_falls_back_to_the_paper_on_a_corrupt_state_and_says_why(tmp_path, caplog, what):
    state_dir = tmp_path / 'state'
    state_dir.mkdir()
    (state_dir / 'state.json').write_bytes(CORRUPT[what]())
    h = Harness()
    try:
        with caplog.at_level(logging.WARNING, logger='fivebar_packing.cell.state'):
            node = h.add(SynthesisNode(context=h.context, parameter_overrides=[
                Parameter('state_dir', value=str(state_dir))]))
        assert node.state['source'] == 'paper Table 11'
        assert 'state.json unusable' in caplog.text
    finally:
        h.close()
