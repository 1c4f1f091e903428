"""Fuzzed inputs without ROS (issue 6): the points-file loader and fivebar-synth's options.

Properties:
* load_points: whatever the file holds, either a valid DesiredPath comes back or PointsError
  with a one-line message that names the file; never another exception.
* fivebar-synth: whatever the argv, main() ends with exit status 0 or 2 (or SystemExit 0 for
  --help), never a traceback, an internal error or a Python warning, and a refusal is one line
  "fivebar-synth: error: <what>". A `run` that gets past validation is stopped at the synthesis
  (a stub), so the fuzz costs no NSGA-II time; a few real tiny runs are fuzzed on their own.

Every test is derandomized: the same examples on every run.
"""

import json
import math
import re
import warnings
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, Phase, event, given, settings
from hypothesis import strategies as st

from fivebar_packing.cli import synth as synth_cli
from fivebar_packing.linkage.path import MIN_POINTS, SAME_POINT_MM, DesiredPath, PointsError, load_points

CONFIG = Path(__file__).resolve().parents[2] / 'config' / 'desired_path.yaml'
CONFIG_TEXT = CONFIG.read_text()
FUZZ = settings(derandomize=True, deadline=None, max_examples=150)


@pytest.fixture(scope='module')
def scratch(tmp_path_factory):
    return tmp_path_factory.mktemp('fuzz_inputs')


# -- the points-file loader -----------------------------------------------------------------------

def check_valid(p: DesiredPath) -> None:
    """What a DesiredPath promises to its users."""
    n = p.n
    assert n >= MIN_POINTS
    assert p.xy.shape == (n, 2) and np.isfinite(p.xy).all()
    assert p.key.shape == (n,) and p.key.dtype == bool
    assert np.hypot(*(p.xy[-1] - p.xy[0])) <= SAME_POINT_MM
    assert 2 <= p.boundary <= n - 4
    assert np.hypot(*(p.xy[p.boundary] - p.xy[0])) <= SAME_POINT_MM
    assert np.hypot(*(p.xy[p.boundary + 1] - p.xy[0])) <= SAME_POINT_MM
    assert all(p.key[i] for i in p.pick_indices)
    assert 0 < p.place_m < p.boundary < p.boundary + 1 < p.place_n < n - 1
    assert p.key[p.place_m] and p.key[p.place_n]
    kop, pok = p.knot_sequence()  # usable downstream
    assert kop.shape == (n,) and pok[0] == 0


def load_or_refuse(f: Path) -> str:
    """'ok' or 'refused'; anything but a DesiredPath or a one-line PointsError fails the test."""
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter('always')
            p = load_points(f)
        assert not caught, f'warnings reach the user: {[str(w.message) for w in caught]}'
    except PointsError as exc:
        assert not caught, f'warnings reach the user: {[str(w.message) for w in caught]}'
        msg = str(exc)
        assert msg.strip(), 'empty PointsError message'
        assert '\n' not in msg and '\r' not in msg, f'PointsError message over several lines: {msg!r}'
        assert msg.startswith(str(f)), f'message does not name the file: {msg!r}'
        return 'refused'
    check_valid(p)
    return 'ok'


def _write(scratch: Path, data: str | bytes, suffix: str) -> Path:
    f = scratch / f'points{suffix}'
    if isinstance(data, bytes):
        f.write_bytes(data)
    else:
        f.write_text(data, encoding='utf-8', errors='surrogatepass')
    return f


SUFFIXES = st.sampled_from(['.yaml', '.yml', '.csv', '.YAML', '.txt', ''])


@FUZZ
@given(text=st.text(max_size=400), suffix=SUFFIXES)
def test_random_text_is_a_path_or_points_error(scratch, text, suffix):
    load_or_refuse(_write(scratch, text, suffix))


@FUZZ
@given(data=st.one_of(st.binary(max_size=300),
                      st.binary(max_size=40).map(lambda b: b'\xff\xfe' + b),  # never UTF-8
                      st.binary(max_size=60).map(lambda b: CONFIG_TEXT[:300].encode() + b'\x80' + b)),
       suffix=SUFFIXES)
def test_random_bytes_and_non_utf8_are_refused_or_a_path(scratch, data, suffix):
    load_or_refuse(_write(scratch, data, suffix))


# YAML values of every type YAML can carry, numbers at their edges.
NUMBERS = st.one_of(st.sampled_from([0, 1, -1, 72, 10**30, 10**400, -10**400, 1e308, -1e308, math.nan, math.inf]),
                    st.integers(), st.integers(min_value=-10**400, max_value=10**400),
                    st.floats(allow_nan=True, allow_infinity=True))
SCALARS = st.one_of(st.none(), st.booleans(), NUMBERS, st.text(max_size=12))
VALUES = st.recursive(SCALARS, lambda kids: st.one_of(st.lists(kids, max_size=6),
                                                       st.dictionaries(st.text(max_size=5), kids, max_size=4)),
                      max_leaves=30)
KEYS = st.sampled_from(['points', 'key_points', 'place_points', 'subcycles', 'M', 'N', 'x'])


@FUZZ
@given(doc=st.one_of(VALUES, st.dictionaries(KEYS, VALUES, max_size=5)))
def test_yaml_of_wrong_shapes_and_types(scratch, doc):
    load_or_refuse(_write(scratch, yaml.safe_dump(doc, allow_unicode=True), '.yaml'))


def _table2() -> dict:
    return yaml.safe_load(CONFIG_TEXT)


@st.composite
def table2_variants(draw):
    """The shipped Table 2 document with a few of its fields broken in type-correct or type-wrong ways."""
    doc = _table2()
    pts = doc['points']
    for _ in range(draw(st.integers(0, 4))):
        op = draw(st.sampled_from(['value', 'drop', 'dup', 'swap', 'point', 'keys', 'place', 'sub', 'del', 'cut']))
        i = draw(st.integers(0, len(pts) - 1)) if pts else 0
        if op == 'value' and pts:
            pts[i] = list(pts[i]) if isinstance(pts[i], list) else [0, 0]
            if len(pts[i]) == 2:
                pts[i][draw(st.integers(0, 1))] = draw(st.one_of(NUMBERS, SCALARS))
        elif op == 'drop' and pts:
            del pts[i]
        elif op == 'dup' and pts:
            pts.insert(i, list(pts[i]))
        elif op == 'swap' and len(pts) > 1:
            j = draw(st.integers(0, len(pts) - 1))
            pts[i], pts[j] = pts[j], pts[i]
        elif op == 'point' and pts:
            pts[i] = draw(VALUES)
        elif op == 'keys':
            doc['key_points'] = draw(st.one_of(
                st.lists(st.integers(-3, 80), max_size=25), st.lists(st.sampled_from([1, 36, 37, 72]), max_size=6),
                VALUES))
        elif op == 'place':
            doc['place_points'] = draw(st.one_of(
                st.fixed_dictionaries({'M': st.one_of(st.integers(-2, 80), NUMBERS, SCALARS),
                                       'N': st.one_of(st.integers(-2, 80), SCALARS)}), VALUES))
        elif op == 'sub':
            doc['subcycles'] = draw(st.one_of(st.lists(st.lists(st.integers(0, 80), max_size=3), max_size=3), VALUES))
        elif op == 'del':
            doc.pop(draw(st.sampled_from(sorted(doc))), None)
        elif op == 'cut':
            del pts[draw(st.integers(0, len(pts))):]
    return doc


@FUZZ
@given(doc=table2_variants())
def test_broken_table2_documents(scratch, doc):
    load_or_refuse(_write(scratch, yaml.safe_dump(doc), '.yaml'))


TOKENS = st.sampled_from(['nan', '.nan', '.inf', '-.inf', '1e400', '-1e400', '1' + '0' * 400, '0x1F', 'null', '~',
                          'true', 'x', '', '[1, 2]', '{M: 1}', '[', ']', '{', ':', '- ', '&a', '*a', '!!binary',
                          '!!python/object:os.system', '"\\x00"', '\t', '#', '655.00', '60.00', '0', '-1', '1e-400'])


@st.composite
def text_mutations(draw, text):
    """Line-level and character-level edits of a real file's text."""
    lines = text.splitlines(keepends=True)
    for _ in range(draw(st.integers(1, 5))):
        op = draw(st.sampled_from(['del', 'dup', 'swap', 'token', 'char', 'cut']))
        i = draw(st.integers(0, len(lines) - 1)) if lines else 0
        if op == 'del' and lines:
            del lines[i]
        elif op == 'dup' and lines:
            lines.insert(i, lines[i])
        elif op == 'swap' and len(lines) > 1:
            j = draw(st.integers(0, len(lines) - 1))
            lines[i], lines[j] = lines[j], lines[i]
        elif op == 'token' and lines:
            line = lines[i]
            at = draw(st.integers(0, len(line)))
            width = draw(st.integers(0, 8))
            lines[i] = line[:at] + draw(TOKENS) + line[at + width:]
        elif op == 'char' and lines:
            line = lines[i]
            at = draw(st.integers(0, len(line)))
            lines[i] = line[:at] + draw(st.characters(codec='utf-8')) + line[at + 1:]
        elif op == 'cut':
            lines = lines[:i]
    return ''.join(lines)


@FUZZ
@given(text=text_mutations(CONFIG_TEXT))
def test_mutations_of_the_shipped_yaml(scratch, text):
    load_or_refuse(_write(scratch, text, '.yaml'))


def _table2_csv() -> str:
    doc = _table2()
    key = set(doc['key_points'])
    return 'x,y,key\n' + ''.join(f'{x},{y},{int(i + 1 in key)}\n' for i, (x, y) in enumerate(doc['points']))


CSV_TEXT = _table2_csv()


@FUZZ
@given(text=text_mutations(CSV_TEXT))
def test_mutations_of_a_table2_csv(scratch, text):
    load_or_refuse(_write(scratch, text, '.csv'))


@st.composite
def double_cycles(draw):
    """Paths shaped like a double cycle P -> ... -> P, P -> ... -> P with random points and keys,
    duplicates, missing P and too few points among them."""
    coord = st.one_of(st.floats(-1000, 1000, allow_nan=False), st.sampled_from([0.0, 655.0, 60.0, math.nan, math.inf]))
    p0 = [draw(coord), draw(coord)]
    first = draw(st.lists(st.tuples(coord, coord).map(list), min_size=0, max_size=8))
    second = draw(st.lists(st.tuples(coord, coord).map(list), min_size=0, max_size=8))
    shape = draw(st.sampled_from(['double', 'no_repeat', 'triple', 'open']))
    mid = {'double': [p0, p0], 'no_repeat': [p0], 'triple': [p0, p0, p0], 'open': []}[shape]
    pts = [p0, *first, *mid, *second, p0]
    if draw(st.booleans()) and len(pts) > 2:  # a duplicated point somewhere
        i = draw(st.integers(1, len(pts) - 2))
        pts.insert(i, list(pts[i]))
    n = len(pts)
    keys = sorted(set(draw(st.lists(st.integers(1, n), max_size=n))) | set(draw(st.sampled_from([(), (1, n)]))))
    return pts, keys


@FUZZ
@given(case=double_cycles(), fmt=st.sampled_from(['.yaml', '.csv']))
def test_random_double_cycles_with_duplicate_or_missing_points(scratch, case, fmt):
    pts, keys = case
    if fmt == '.yaml':
        text = yaml.safe_dump({'points': pts, 'key_points': keys})
    else:
        text = 'x,y,key\n' + ''.join(f'{x!r},{y!r},{int(i + 1 in keys)}\n' for i, (x, y) in enumerate(pts))
    load_or_refuse(_write(scratch, text, fmt))


def test_the_loader_fuzz_also_accepts(scratch):
    """The fuzzers above are not vacuous: the shipped file and its CSV load through the same check."""
    assert load_or_refuse(CONFIG) == 'ok'
    assert load_or_refuse(_write(scratch, CSV_TEXT, '.csv')) == 'ok'


@pytest.mark.parametrize('name, data', [
    ('huge_int', CONFIG_TEXT.replace('[655.00, 60.00]   # 1\n', '[1' + '0' * 400 + ', 60.00]   # 1\n')),
    ('place_text', CONFIG_TEXT.replace('{M: 19, N: 55}', '{M: a, N: 55}')),
    ('place_list', CONFIG_TEXT.replace('{M: 19, N: 55}', '{M: [19], N: 55}')),
    ('place_null', CONFIG_TEXT.replace('{M: 19, N: 55}', '{M: null, N: 55}')),
    ('place_inf', CONFIG_TEXT.replace('{M: 19, N: 55}', '{M: .inf, N: 55}')),
    ('place_nan', CONFIG_TEXT.replace('{M: 19, N: 55}', '{M: .nan, N: 55}')),
    ('place_fraction', CONFIG_TEXT.replace('{M: 19, N: 55}', '{M: 19.7, N: 55}')),
    ('deep', '[' * 5000 + ']' * 5000),
    ('sub_text', CONFIG_TEXT.replace('subcycles: [[1, 36], [37, 72]]', 'subcycles: "a\\nb"')),
])
def test_crashes_the_fuzz_found_are_points_errors(scratch, name, data):
    """Found while fuzzing the loader: by the fuzzers above (huge int, place_points of the wrong
    type) or reading the loader beside them (the rest). Each once escaped as OverflowError,
    TypeError, ValueError or RecursionError, or gave a message over two lines; fractions of a point
    number were silently cut to an integer."""
    assert load_or_refuse(_write(scratch, data, '.yaml')) == 'refused'


def test_coordinates_near_the_float_limit_load_without_warnings(scratch):
    """Steps of 2e308 mm overflowed in numpy and printed a RuntimeWarning on the user's terminal."""
    text = CONFIG_TEXT.replace('[639.43, 85.02]', '[1.0e+308, 0]').replace('[623.27, 108.65]', '[-1.0e+308, 0]')
    assert load_or_refuse(_write(scratch, text, '.yaml')) == 'ok'  # finite numbers: a (strange) valid path
    text = CONFIG_TEXT.replace('[655.00, 60.00]   # 72', '[-1.0e+308, 0]   # 72')
    assert load_or_refuse(_write(scratch, text, '.yaml')) == 'refused'


def test_unreadable_points_files_are_points_errors(scratch):
    big = _write(scratch, 'x,y,key\n' + 'a' * 200_000 + ',1,1\n', '.csv')  # over csv's field limit
    assert load_or_refuse(big) == 'refused'
    assert load_or_refuse(scratch / ('a' * 5000 + '.yaml')) == 'refused'  # a name too long for the OS
    assert load_or_refuse(scratch) == 'refused'  # a folder


# -- fivebar-synth options ------------------------------------------------------------------------

class _WouldSynthesize(BaseException):
    """Raised by the synthesis stub: the arguments got through every check of `run`."""


def _stub_synthesize(path, synth, profile, progress=None, selection='gra-c', cycle_time=None):
    raise _WouldSynthesize()


@pytest.fixture(scope='module')
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp('synth_files')
    (d / 'a_file').write_text('not a folder')
    (d / 'bad.yaml').write_text('points: [[1, 2]\n')
    (d / 'bad.csv').write_text('x,y,key\n1,2,1\noops,3,0\n')
    (d / 'binary.yaml').write_bytes(b'\xff\xfe\x00\x80')
    (d / 'short.csv').write_text('x,y,key\n0,0,1\n1,1,1\n0,0,1\n')
    (d / 'good.csv').write_text(CSV_TEXT)
    (d / 'dir.yaml').mkdir()
    return d


def _paths(d: Path) -> list[str]:
    return [str(d / 'out'), str(d / 'new' / 'deeper' / 'out'), str(d), str(d / 'a_file'),
            str(d / 'a_file' / 'sub'), str(d / 'bad.yaml'), str(d / 'bad.csv'), str(d / 'binary.yaml'),
            str(d / 'short.csv'), str(d / 'good.csv'), str(d / 'dir.yaml'), str(d / 'missing.yaml'),
            str(d / 'points.txt'), '/nonexistent/x.csv', '/proc/no_such_dir/out', str(d / ('n' * 5000)), '', '-']


RUN_OPTS = ['--out', '--points', '--seed', '--pop', '--gens', '--cycle-s', '--vel-std-limit', '--select',
            '--no-plots', '--quiet']
EVAL_OPTS = ['--xA', '--yA', '--L3', '--L6', '--alpha', '--beta', '--points', '--json']
OTHER_OPTS = ['-h', '--help', '--bogus', '--po', '--cyc', '--out=', '--pop=4', '--gens=1', '--', '-x']
WORDS = ['run', 'evaluate', 'compare', 'bogus', '', ' ', 'none', 'None', 'nan', '-nan', 'inf', '-inf', '1e309',
         '-1e309', '0', '-0', '1', '4', '8', '-3', '0x10', '1_000', '1e6', '1e-320', '3600', '3600.0001', 'abc',
         '12', '2', str(2**32), str(2**32 - 1), str(10**400), '1.5', '\t', 'é', 'gra-c', 'fastest', 'GRA-C']
NUMBER_TEXT = st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr), st.integers().map(str),
                        st.integers(-10**30, 10**30).map(str))


def _argv(files_dir: Path):
    token = st.one_of(st.sampled_from(RUN_OPTS + EVAL_OPTS + OTHER_OPTS), st.sampled_from(WORDS), NUMBER_TEXT,
                      st.sampled_from(_paths(files_dir)), st.text(st.characters(exclude_characters='\0'), max_size=6))
    free = st.tuples(st.sampled_from(['run', 'evaluate', 'compare', '', '-h', '--bogus']),
                     st.lists(token, max_size=10)).map(lambda t: [t[0], *t[1]])
    value = st.one_of(NUMBER_TEXT, st.sampled_from(WORDS), st.sampled_from(_paths(files_dir)))

    def structured(cmd_opts):
        cmd, opts = cmd_opts
        return st.lists(st.tuples(st.sampled_from(opts), st.one_of(value, st.none())), max_size=9).map(
            lambda pairs: [cmd] + [x for o, v in pairs for x in ((o,) if v is None else (o, v))])

    shaped = st.one_of(structured(('run', RUN_OPTS)), structured(('evaluate', EVAL_OPTS)))
    return st.one_of(free, shaped, full_runs(files_dir), full_runs(files_dir), full_evaluates(files_dir),
                     full_evaluates(files_dir))


# (in range, just out of range) values of each run option
RUN_EDGES = {'--pop': (['4', '8', '5000'], ['3', '5001']), '--gens': (['1', '2', '100000'], ['0', '100001']),
             '--seed': (['0', str(2**32 - 1)], ['-1', str(2**32)]),
             '--cycle-s': (['1', '1.0', '12', '3600'], ['0.999', '3600.5', 'nan', '-12']),
             '--vel-std-limit': (['none', 'NONE', ' none ', '1e-9', '0.91', '100'], ['0', '100.0001', 'nan', 'inf'])}


@st.composite
def full_runs(draw, files_dir):
    """A run with --out and any of its options: all in range, or at and past the edges."""
    paths = _paths(files_dir)
    clean = draw(st.booleans())
    argv = ['run', '--out', draw(st.sampled_from(paths[:3] if clean else paths))]
    for opt, (good, bad) in RUN_EDGES.items():
        if draw(st.booleans()):
            argv += [opt, draw(st.sampled_from(good) if clean else
                               st.one_of(st.sampled_from(good + bad), NUMBER_TEXT, st.sampled_from(WORDS)))]
    if draw(st.booleans()):
        argv += ['--points', draw(st.sampled_from(paths[9:10] if clean else paths))]
    return argv + draw(st.lists(st.sampled_from(['--no-plots', '--quiet']), unique=True))


@st.composite
def full_evaluates(draw, files_dir):
    """An evaluate with all six numbers (it runs the real, fast code), in range or at the edges."""
    edges = st.sampled_from(['0', '-0', '1e6', '-1e6', '1e-300', '5e-324', '1000000.0001'])
    valid = st.one_of(st.floats(-1e6, 1e6).map(repr), st.floats(-1000, 1000).map(repr), edges)
    number = valid if draw(st.booleans()) else st.one_of(valid, NUMBER_TEXT)
    argv = ['evaluate'] + [f'{o}={draw(number)}' for o in EVAL_OPTS[:6]]
    if draw(st.booleans()):
        paths = _paths(files_dir)
        argv += ['--points', draw(st.sampled_from(paths[9:10] if draw(st.booleans()) else paths))]
    return argv + (['--json'] if draw(st.booleans()) else [])


def run_main(argv, capfd):
    """main(argv) as the console script would run it: (exit status, stdout, stderr, warnings)."""
    with warnings.catch_warnings(record=True) as caught, pytest.MonkeyPatch.context() as mp:
        warnings.simplefilter('always')
        mp.setattr(synth_cli, 'synthesize', _stub_synthesize)
        mp.delenv('FIVEBAR_DEBUG', raising=False)
        try:
            rc = synth_cli.main(argv)
        except SystemExit as exc:  # argparse's --help
            rc = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        except _WouldSynthesize:
            rc = 'synthesize'
    out, err = capfd.readouterr()
    return rc, out, err, [str(w.message) for w in caught]


def _first_existing(p: Path) -> Path:
    while not p.exists():
        p = p.parent
    return p


@settings(derandomize=True, deadline=None, max_examples=400,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(data=st.data())
def test_synth_options_fuzz(files, capfd, data):
    argv = data.draw(_argv(files), label='argv')
    rc, out, err, caught = run_main(argv, capfd)
    event(f'{argv[0] if argv else ""} -> {rc}')
    assert 'Traceback' not in err and 'Traceback' not in out
    assert 'internal error' not in err, err
    assert not caught, f'Python warnings reached the user: {caught}'
    if rc == 'synthesize':
        # Everything a run checks before the (stubbed) synthesis passed: then the output folder can
        # be made, so the user does not lose a whole synthesis to a bad --out.
        args = synth_cli.build_parser().parse_args(argv)
        assert args.command == 'run'
        assert _first_existing(args.out.absolute()).is_dir(), f'--out {args.out} cannot be a folder'
        assert 4 <= args.pop <= 5000 and 1 <= args.gens <= 100000 and 1.0 <= args.cycle_s <= 3600.0
        assert err == ''
        return
    assert rc in (0, 2), (rc, err)
    if rc == 2:
        lines = err.splitlines()
        assert len(lines) == 1, err
        assert lines[0].startswith('fivebar-synth: error: ') and lines[0][len('fivebar-synth: error: '):].strip(), err
        assert not out
    elif argv[:1] == ['evaluate'] and '-h' not in argv and '--help' not in argv:
        assert out.strip() and err == ''
        if '--json' in argv:
            doc = json.loads(out)
            assert {'L1', 'L2', 'L4', 'L5', 'stage1', 'stage2'} <= set(doc)


@pytest.mark.parametrize('out', ['a_file', 'a_file/sub', 'n' * 5000])
def test_a_bad_out_folder_is_refused_before_the_synthesis(files, capfd, out):
    rc, _, err, _ = run_main(['run', '--out', str(files / out), '--pop', '4', '--gens', '1'], capfd)
    assert rc == 2 and '--out' in err and len(err.splitlines()) == 1, err


PROGRESS = re.compile(r'fivebar-synth: \w+ \d+/\d+')


@settings(derandomize=True, deadline=None, max_examples=3, phases=[Phase.explicit, Phase.generate],  # ~3 s each
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(pop=st.integers(4, 8), gens=st.integers(1, 2), seed=st.integers(0, 2**32 - 1),
       cycle=st.sampled_from(['1', '12', '3600', '7.5']), limit=st.sampled_from(['none', '0.91', '100', '1e-9']),
       plots=st.booleans(), quiet=st.booleans(), points=st.sampled_from([None, 'good.csv']))
@pytest.mark.slow  # a whole synthesis or more: left out of scripts/test --quick
def test_tiny_real_runs_end_cleanly(files, capfd, tmp_path_factory, pop, gens, seed, cycle, limit, plots, quiet,
                                    points):
    out = tmp_path_factory.mktemp('run') / 'o'
    argv = ['run', '--out', str(out), '--pop', str(pop), '--gens', str(gens), '--seed', str(seed), '--cycle-s', cycle,
            '--vel-std-limit', limit] + ([] if plots else ['--no-plots']) + (['--quiet'] if quiet else [])
    if points:
        argv += ['--points', str(files / points)]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter('always')
        rc = synth_cli.main(argv)
    _, err = capfd.readouterr()
    event(f'exit {rc}')
    assert 'Traceback' not in err and 'internal error' not in err
    assert rc in (0, 2, 3), err
    if rc in (0, 3):  # 3: a result that misses a requirement, written and each one named
        doc = json.loads((out / 'result.json').read_text())
        assert {'mechanism', 'metrics', 'profile', 'requirements'} <= set(doc)
        assert doc['requirements']['met'] == (rc == 0)
        unmet = [x for x in err.splitlines() if 'requirement not met' in x]
        assert len(unmet) == len(doc['requirements']['unmet']) and (rc == 0) == (not unmet), err
    else:
        lines = [x for x in err.splitlines() if not PROGRESS.fullmatch(x)]  # progress lines unless --quiet
        assert len(lines) == 1 and lines[0].startswith('fivebar-synth: error: '), err
        assert err.splitlines()[-1] == lines[0] and not (out / 'result.json').exists(), err
    assert not [w for w in caught if not issubclass(w.category, DeprecationWarning)], [str(w.message) for w in caught]
