"""fivebar-synth: evaluate against the paper's tables, bad input, and full runs checked from outside."""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fivebar_packing.cli.synth import main
from fivebar_packing.linkage.path import default_points_file, load_points
from fivebar_packing.synthesis import paper

pytestmark = pytest.mark.cpu_only  # no ROS, no clock: run on both cores (scripts/test)

SCRIPT = Path(sys.executable).with_name('fivebar-synth')


def _evaluate_json(capsys, t5, t8):
    rc = main(['evaluate', '--xA', str(t5['xA']), '--yA', str(t5['yA']), '--L3', str(t8['L3']), '--L6', str(t8['L6']),
               '--alpha', str(t8['alpha']), '--beta', str(t8['beta']), '--json'])
    assert rc == 0
    return json.loads(capsys.readouterr().out)


@pytest.mark.parametrize('row', paper.NSGA2_ROWS)
def test_evaluate_reproduces_tables_5_and_8(capsys, row):
    t5, t8 = paper.TABLE5[row], paper.TABLE8[row]
    out = _evaluate_json(capsys, t5, paper.TABLE8[row])
    assert abs(out['L1'] - t5['L1']) <= 0.05 and abs(out['L2'] - t5['L2']) <= 0.05
    # Table 8 was computed on the GRA-C pivot of Table 5.
    out = _evaluate_json(capsys, paper.TABLE5['gra_c'], t8)
    assert abs(out['L4'] - t8['L4']) <= 0.05 and abs(out['L5'] - t8['L5']) <= 0.05
    assert set(out['stage1']) >= {'f', 'constraints', 'feasible'}


def test_evaluate_as_a_process_prints_json():
    t5, t8 = paper.TABLE5['gra_c'], paper.TABLE8['gra_c']
    proc = subprocess.run([str(SCRIPT), 'evaluate', '--xA', '270.2977', '--yA', '381.3713', '--L3', '343.7272',
                           '--L6', '200.0990', '--alpha', '2.5842', '--beta', '1.4603', '--json'],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert abs(out['L4'] - t8['L4']) <= 0.05 and abs(out['L1'] - t5['L1']) <= 0.05


BAD_ARGS = [
    (['run', '--out', 'x', '--pop', '0'], '--pop'),
    (['run', '--out', 'x', '--gens', 'ten'], '--gens'),
    (['run', '--out', 'x', '--seed', '-3'], '--seed'),
    (['run', '--out', 'x', '--cycle-s', 'nan'], '--cycle-s'),
    (['run', '--out', 'x', '--cycle-s', '-12'], '--cycle-s'),
    (['run'], '--out'),
    (['evaluate', '--xA', '1'], 'required'),
    (['evaluate', '--xA', 'inf', '--yA', '1', '--L3', '1', '--L6', '1', '--alpha', '1', '--beta', '1'], '--xA'),
    (['bogus'], 'invalid choice'),
    (['run', '--out', 'x', '--vel-std-limit', '0'], '--vel-std-limit'),
]


@pytest.mark.parametrize('argv, word', BAD_ARGS)
def test_bad_options_exit_2_with_one_line(capsys, argv, word):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and word in err[0] and 'Traceback' not in err[0]


def test_a_bad_select_exits_2_naming_the_choices(capsys):
    assert main(['run', '--out', 'x', '--select', 'quickest']) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and '--select' in err[0] and 'gra-c' in err[0] and 'fastest' in err[0]


@pytest.mark.slow  # ten candidates fitted and timed
def test_select_fastest_prints_its_candidates_and_its_throughput_is_the_selected_cycle(tmp_path, capsys):
    out = tmp_path / 'out'
    rc = main(['run', '--out', str(out), '--pop', '24', '--gens', '10', '--no-plots', '--select', 'fastest'])
    doc = json.loads((out / 'result.json').read_text())
    _rc_matches_requirements(rc, doc)
    sel = doc['metrics']['selection']
    assert sel['criterion'] == 'fastest'
    chosen = next(t for t in sel['stage2_tried'] if t['index'] == sel['stage2'])
    # The selection's timing is the one result.json's throughput reports for the mechanism.
    assert doc['throughput']['cycle_s'] == pytest.approx(chosen['cycle_s'], rel=1e-9)
    assert chosen['cycle_s'] == min(t['cycle_s'] for t in sel['stage2_tried'] if t.get('cycle_s') is not None)
    text = capsys.readouterr().out
    assert '--select fastest' in text and 'packages/min' in text and 'selected' in text
    assert text.count('\n' + str(chosen['index']) + ' ') == 1  # a row per candidate


def _csv(tmp_path, rows):
    f = tmp_path / 'pts.csv'
    f.write_text('\n'.join(['x,y,key'] + rows) + '\n')
    return f


def test_bad_points_files_exit_2(tmp_path, capsys):
    malformed = _csv(tmp_path, ['1,2,1', 'oops,3,0'])
    for argv in (['run', '--out', str(tmp_path / 'o'), '--points', str(malformed)],
                 ['run', '--out', str(tmp_path / 'o'), '--points', str(tmp_path / 'missing.csv')],
                 ['evaluate', '--xA', '1', '--yA', '1', '--L3', '1', '--L6', '1', '--alpha', '1', '--beta', '1',
                  '--points', str(malformed)]):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and 'Traceback' not in err[0]
    assert not (tmp_path / 'o').exists()  # nothing written on bad input


def _rc_matches_requirements(rc, doc):
    # A run this small may miss the cell's requirements: then it exits 3 (result.json still
    # written, the unmet ones recorded), otherwise 0.
    assert rc == (0 if doc['requirements']['met'] else 3)
    assert bool(doc['requirements']['unmet']) == (rc == 3)


def test_smoothness_limit_can_be_switched_off(tmp_path):
    out = tmp_path / 'o'
    rc = main(['run', '--out', str(out), '--pop', '20', '--gens', '5', '--vel-std-limit', 'none', '--quiet',
               '--no-plots'])
    doc = json.loads((out / 'result.json').read_text())
    _rc_matches_requirements(rc, doc)
    assert doc['settings']['synthesis']['vel_std_limit'] is None


def test_unreachable_points_exit_2(tmp_path, capsys):
    # A path 5 m tall: no pivot in the 1 m square keeps crank AB 60 mm above the crate.
    ring = [(3000 * math.cos(a), 3000 + 3000 * math.sin(a)) for a in np.linspace(0, 2 * math.pi, 8, endpoint=False)]
    pts = [ring[0]] + ring[1:4] + [ring[0], ring[0]] + ring[4:] + [ring[0]]
    rows = [f'{x:.3f},{y:.3f},1' for x, y in pts]
    f = _csv(tmp_path, rows)
    assert main(['run', '--out', str(tmp_path / 'o'), '--points', str(f), '--pop', '20', '--gens', '5',
                 '--no-plots', '--quiet']) == 2
    err = capsys.readouterr().err
    assert 'no feasible mechanism' in err and 'Traceback' not in err


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(argv=st.lists(st.sampled_from(['run', 'evaluate', '--out', '--pop', '--gens', '--seed', '--cycle-s', '--xA',
                                      '-1', '0', '1e309', 'nan', 'abc', '--points', '/nonexistent', '--json']),
                     max_size=8))
def test_option_fuzz_never_tracebacks(argv, capsys, tmp_path_factory):
    if 'run' in argv and '--out' not in argv:
        argv = argv + ['--out', str(tmp_path_factory.mktemp('o'))]
    if argv[:1] == ['run'] and not any(a in argv for a in ('--pop', '--gens')):
        return  # a valid full run is what the slow tests cover
    try:
        rc = main(argv + ['--quiet', '--no-plots'] if argv[:1] == ['run'] else argv)
    except SystemExit as exc:  # --help
        rc = exc.code
    err = capsys.readouterr().err
    assert 'Traceback' not in err
    assert rc in (0, 2, 3)


REQUIRED = {'mechanism', 'stage1', 'stage2', 'profile', 'points', 'metrics'}


def test_quick_run_writes_result_json_and_plots(tmp_path):
    out = tmp_path / 'out'
    rc = main(['run', '--out', str(out), '--pop', '24', '--gens', '10', '--quiet'])
    doc = json.loads((out / 'result.json').read_text())
    _rc_matches_requirements(rc, doc)
    assert REQUIRED <= set(doc)
    assert set(doc['mechanism']) >= {'xA', 'yA', 'L1', 'L2', 'L3', 'L4', 'L5', 'L6', 'alpha', 'beta'}
    for st_ in ('stage1', 'stage2'):
        assert {'pareto', 'selected', 'gc_index'} <= set(doc[st_])
        assert len(doc[st_]['gc_index']) == len(doc[st_]['pareto'])
        assert set(doc[st_]['pareto'][0]) == {'x', 'f'}
    assert len(doc['profile']['t']) >= 720
    assert len(doc['points']['t']) == 72
    for png in ('pareto_fronts.png', 'crank_profiles.png', 'path.png'):
        assert (out / png).stat().st_size > 10_000
    # The selected mechanism in the cell: its fastest cycle under the default caps and servo.
    tp = doc['throughput']
    assert tp['packages_per_minute'] == pytest.approx(120.0 / tp['cycle_s'])
    assert 2.0 < tp['cycle_s'] < 12.0 and 'SGM7J' in tp['servo']
    # The retiming keeps the peak within the curve less its margin; the RMS is reported, not
    # planned for (a tiny run's heavy mechanism may overheat its motors at its fastest cycle).
    assert max(tp['torques']['peak_use']) <= 1.0 + 1e-6 and len(tp['torques']['rms_use']) == 2
    assert set(tp['binding']) == {'velocity', 'acceleration', 'jerk', 'torque'}
    assert set(tp['binding_where']) == {'P->M', 'M->P', 'P->N', 'N->P'}
    # the fastest cycle leans on some limit: a cap or the peak curve somewhere, or the motor's heat
    assert max(tp['binding'].values()) > 0.1 or tp['thermal']['binds'], tp


def test_result_json_is_the_same_serial_or_with_workers(tmp_path):
    """With workers, the retiming and the plots run in a process forked ahead (cli/warm.py) and
    the synthesis in a pool; with one, all in one process: the same result.json but for timings."""
    docs = {}
    for workers in ('1', '2'):
        out = tmp_path / f'w{workers}'
        proc = subprocess.run([sys.executable, '-m', 'fivebar_packing.cli.synth', 'run', '--out', str(out), '--pop',
                               '16', '--gens', '4', '--quiet'], capture_output=True, text=True, timeout=300,
                              env=dict(os.environ, FIVEBAR_SYNTH_WORKERS=workers))
        doc = json.loads((out / 'result.json').read_text())
        _rc_matches_requirements(proc.returncode, doc)
        for png in ('pareto_fronts.png', 'crank_profiles.png', 'path.png'):
            assert (out / png).stat().st_size > 10_000
        assert doc['metrics'].pop('synthesis_wall_s') > 0
        docs[workers] = doc
    assert 'cycle_s' in docs['2']['throughput'] and 'paper_style' in docs['2']['metrics']
    assert docs['1'] == docs['2']


def _independent_check(doc):
    """Rebuild C from result.json alone with a plain scalar five-bar forward kinematics."""
    m = doc['mechanism']
    A = np.array([m['xA'], m['yA']])
    F = A + m['L6'] * np.array([math.cos(m['alpha']), math.sin(m['alpha'])])

    def fk(t1, t5, side):
        B = A + m['L1'] * np.array([math.cos(t1), math.sin(t1)])
        E = F + m['L5'] * np.array([math.cos(t5), math.sin(t5)])
        d = float(np.hypot(*(E - B)))
        if not abs(m['L3'] - m['L4']) < d < m['L3'] + m['L4']:
            return None, B, E
        a = (m['L3'] ** 2 - m['L4'] ** 2 + d * d) / (2 * d)
        h = math.sqrt(max(m['L3'] ** 2 - a * a, 0.0))
        ex = (E - B) / d
        D = B + a * ex + side * h * np.array([-ex[1], ex[0]])
        th3 = math.atan2(D[1] - B[1], D[0] - B[0])
        return B + m['L2'] * np.array([math.cos(th3 - m['beta']), math.sin(th3 - m['beta'])]), B, E

    pts = doc['points']
    xy = np.column_stack([pts['x'], pts['y']])
    # The assembly side is whichever rebuilds point 1; it must then hold all cycle long.
    side = min((1, -1), key=lambda s: np.hypot(*(fk(pts['theta1'][0], pts['theta5'][0], s)[0] - xy[0])))
    prof = doc['profile']
    assembles = all(fk(a, b, side)[0] is not None for a, b in zip(prof['theta1'], prof['theta5'], strict=True))
    # Angles at the point times, read off the dense profile by interpolation.
    t = np.array(prof['t'] + [prof['cycle_s']])
    th1 = np.interp(pts['t'], t, prof['theta1'] + [prof['theta1'][0] + prof['winding'][0]])
    th5 = np.interp(pts['t'], t, prof['theta5'] + [prof['theta5'][0] + prof['winding'][1]])
    C = np.array([fk(a, b, side)[0] for a, b in zip(th1, th5, strict=True)])
    err = np.hypot(*(C - xy).T)
    key = np.array(pts['key'])

    def reversals(theta):  # theta includes the closing sample, so the count is cyclic
        d = np.diff(theta)
        s = np.sign(d[np.abs(d) > 1e-12])
        return int((s[1:] != s[:-1]).sum() + (s[0] != s[-1]))

    return dict(assembles=assembles, key_max=float(err[key].max()), rmse=float(np.sqrt((err**2).mean())),
                rev1=reversals(np.array(prof['theta1'] + [prof['theta1'][0] + prof['winding'][0]])),
                rev5=reversals(np.array(prof['theta5'] + [prof['theta5'][0] + prof['winding'][1]])), xy=xy)


@pytest.mark.slow
def test_default_run_meets_the_paper_and_beats_it(tmp_path):
    out = tmp_path / 'out'
    proc = subprocess.run([str(SCRIPT), 'run', '--out', str(out)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    doc = json.loads((out / 'result.json').read_text())
    chk = _independent_check(doc)
    assert chk['assembles']
    # The dense profile is sampled every 8.3 ms: interpolating it costs a few um at the points.
    assert chk['key_max'] <= 0.05
    assert chk['rmse'] <= paper.RMSE_MM
    assert chk['rev1'] <= 4 and chk['rev5'] <= 4
    np.testing.assert_array_equal(chk['xy'], load_points(default_points_file()).xy)
    m = doc['mechanism']
    total = sum(m[k] for k in ('L1', 'L2', 'L3', 'L4', 'L5', 'L6'))
    assert total < paper.TOTAL_LENGTH_MM
    assert doc['requirements']['met'] and all(c['met'] for c in doc['requirements']['checks'])
    for crank in ('theta1', 'theta5'):
        # Tables 9 and 10 describe a profile that never stops: compared on the paper-style one.
        stats = doc['metrics']['paper_style']['crank_at_paper_timing'][crank]
        assert stats['vel_std'] <= paper.TABLE9['gra_c'][2]
        assert stats['acc_std'] <= paper.TABLE10['gra_c'][2]


def test_a_layout_no_mechanism_can_serve_exits_3_with_the_reason(tmp_path, capsys, monkeypatch):
    # Valid points whose stage 1 finds pivots but no stage-2 mechanism: the layout, not the
    # input's form, is what the user must change (exit 3, the reason printed and in result.json).
    from fivebar_packing.cli import synth as cli
    from fivebar_packing.synthesis.pipeline import InfeasibleLayoutError

    def infeasible(*args, **kwargs):
        raise InfeasibleLayoutError('stage2: no feasible mechanism on any stage-1 candidate tried: #3: none')

    monkeypatch.setattr(cli, 'synthesize', infeasible)
    out = tmp_path / 'o'
    assert main(['run', '--out', str(out), '--no-plots', '--quiet']) == 3
    err = capsys.readouterr().err
    assert 'requirement not met: no feasible mechanism for this layout' in err and 'Traceback' not in err
    doc = json.loads((out / 'result.json').read_text())
    assert doc['requirements']['met'] is False and doc['mechanism'] is None and doc['profile'] is None
    assert 'no feasible mechanism' in doc['requirements']['unmet'][0]


@pytest.mark.slow
def test_tiny_runs_meet_the_requirements_or_exit_3_naming_them_for_seeds_1_to_10(tmp_path, capsys):
    """Population 16 x 4 generations, every seed 1..10 (none picked): each either meets every
    requirement (and the independent check agrees) or exits 3 with each unmet one named."""
    outcomes = {}
    for seed in range(1, 11):
        out = tmp_path / f'seed{seed}'
        rc = main(['run', '--out', str(out), '--pop', '16', '--gens', '4', '--seed', str(seed), '--quiet',
                   '--no-plots'])
        err = capsys.readouterr().err
        doc = json.loads((out / 'result.json').read_text())
        _rc_matches_requirements(rc, doc)
        if rc == 0:
            chk = _independent_check(doc)
            assert chk['assembles'] and chk['key_max'] <= 0.05 and chk['rmse'] <= paper.RMSE_MM, (seed, chk)
            assert chk['rev1'] <= 4 and chk['rev5'] <= 4, (seed, chk)
        else:
            for text in doc['requirements']['unmet']:
                assert f'requirement not met: {text}' in err, (seed, text, err)
        outcomes[seed] = rc
    assert set(outcomes.values()) <= {0, 3}, outcomes
