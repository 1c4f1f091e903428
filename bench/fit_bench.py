"""Crank-profile fits: this checkout's fit_profile against a base revision's (default: main).

The cases are the fits of the default `fivebar-synth run` (FIVEBAR_SYNTH_WORKERS=1, captured
from its calls to fit_profile) and the paper's mechanism (config/paper_mechanism.yaml, the cell
profile, as profile_for_mechanism fits it). The base revision is exported with `git archive` to
a scratch folder; both codes run as subprocesses of this one, alternately, each fitting and
verifying every case `--repeats` times; the base also with OPENBLAS_NUM_THREADS=1 (what the
code changes gain besides the fit's one-BLAS-thread limit). Reported per case: the best and
median fit (and verify) time of each, their ratio, and whether the fitted profiles agree to the
bit (else the largest difference, rad).
Then the default run itself, end to end, from each code, alternately `--rounds` times: its wall
and CPU time (CPU: less hit by other work on a shared machine), and whether result.json is the
same apart from the wall-clock figures (mechanism and metrics.selection named apart).

Writes bench/results/fit_bench.json with both commit hashes.

  .venv/bin/python bench/fit_bench.py [--base main] [--repeats 5] [--rounds 2] [--no-run] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import platform
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / 'bench' / 'results' / 'fit_bench.json'
WALL_KEYS = ('synthesis_wall_s', 'wall_s')  # result.json figures that are clock times, not results


def _git(*args: str) -> str:
    return subprocess.run(['git', *args], cwd=ROOT, check=True, capture_output=True, text=True).stdout.strip()


def capture_cases(scratch: Path) -> list[dict[str, Any]]:
    """The default run's fit_profile calls (in order) and the paper mechanism's fit, as inputs."""
    import yaml

    from fivebar_packing.cli import synth as synth_cli
    from fivebar_packing.linkage.kinematics import mechanism_from_dict
    from fivebar_packing.linkage.path import default_points_file, load_points
    from fivebar_packing.motion import splines
    from fivebar_packing.motion.fit import mechanism_angles
    from fivebar_packing.synthesis import pipeline

    cases: list[dict[str, Any]] = []
    real = pipeline.fit_profile

    def recording(path: Any, mech: Any, theta1: Any, theta5: Any, settings: Any) -> Any:
        kind = 'dwells' if settings.total_dwell_s > 0 else 'stops' if settings.stops else 'periodic'
        cases.append(dict(name=f'default run fit {len(cases) + 1} ({kind})',
                          args=(path, mech, theta1, theta5, settings)))
        return real(path, mech, theta1, theta5, settings)

    os.environ['FIVEBAR_SYNTH_WORKERS'] = '1'
    pipeline.fit_profile = recording  # type: ignore[assignment]
    try:
        rc = synth_cli.main(['run', '--out', str(scratch / 'capture'), '--quiet', '--no-plots'])
    finally:
        pipeline.fit_profile = real  # type: ignore[assignment]
    if rc != 0:
        raise SystemExit(f'the default run failed (exit {rc})')
    doc = yaml.safe_load((ROOT / 'config' / 'paper_mechanism.yaml').read_text())['mechanism']
    mech = mechanism_from_dict(doc)
    path = load_points(default_points_file())
    th1, th5 = mechanism_angles(path, mech, int(doc['branch_ab']), int(doc['branch_fe']))
    cases.append(dict(name='paper mechanism (cell profile)',
                      args=(path, mech, th1, th5, splines.ProfileSettings(stop_points=True))))
    return cases


def worker(cases_file: str, out_file: str, repeats: int) -> None:
    """Fit and verify every case repeats times with whichever fivebar_packing is on the path."""
    from fivebar_packing.motion.fit import fit_profile
    from fivebar_packing.synthesis.requirements import verify

    cases = pickle.loads(Path(cases_file).read_bytes())
    out = []
    for case in cases:
        path, mech = case['args'][0], case['args'][1]
        times, cpu = [], []
        for _ in range(repeats + 1):  # the first one warms up
            t0, c0 = time.perf_counter(), time.process_time()
            cp = fit_profile(*case['args'])
            metrics = verify(path, mech, cp)
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
        arrays = dict(h=cp.timeline.h, y=cp.y, point_t=cp.point_t, theta=cp.samples.theta,
                      omega=cp.samples.omega, alpha=cp.samples.alpha)
        out.append(dict(times=times[1:], cpu=cpu[1:], arrays=arrays, metrics=json.dumps(metrics, sort_keys=True)))
    Path(out_file).write_bytes(pickle.dumps(out))


def run_worker(root: Path, cases_file: Path, scratch: Path, tag: str, repeats: int,
               **env_extra: str) -> list[dict[str, Any]]:
    out_file = scratch / f'{tag}.pkl'
    env = dict(os.environ, PYTHONPATH=str(root), **env_extra)
    subprocess.run([sys.executable, str(Path(__file__).resolve()), '--worker', str(cases_file), str(out_file),
                    '--repeats', str(repeats)], cwd=root, env=env, check=True)
    return pickle.loads(out_file.read_bytes())


def default_run(root: Path, out: Path) -> tuple[float, float, dict[str, Any]]:
    """Wall and CPU seconds (all threads) of one default run with that code, and its result.json."""
    env = dict(os.environ, PYTHONPATH=str(root), FIVEBAR_SYNTH_WORKERS='1')
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run([sys.executable, '-m', 'fivebar_packing.cli.synth', 'run', '--out', str(out), '--quiet',
                    '--no-plots'], cwd=root, env=env, check=True)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    return wall, cpu, json.loads((out / 'result.json').read_text())


def _strip_walls(doc: Any) -> Any:
    if isinstance(doc, dict):
        return {k: _strip_walls(v) for k, v in doc.items() if k not in WALL_KEYS}
    if isinstance(doc, list):
        return [_strip_walls(v) for v in doc]
    return doc


def _max_diff(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> float:
    return max(float(np.abs(a[k] - b[k]).max()) if a[k].shape == b[k].shape else float('inf') for k in a)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--base', default='main', help='git revision to compare with (default: main)')
    ap.add_argument('--repeats', type=int, default=5, help='timed fits per case and round (default: 5)')
    ap.add_argument('--rounds', type=int, default=2, help='alternating rounds of base and this code (default: 2)')
    ap.add_argument('--no-run', action='store_true', help='skip the end-to-end default runs')
    ap.add_argument('--out', type=Path, default=OUT, help=f'result file (default: {OUT.relative_to(ROOT)})')
    ap.add_argument('--worker', nargs=2, metavar=('CASES', 'OUT'), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        worker(args.worker[0], args.worker[1], args.repeats)
        return 0
    base_rev = _git('rev-parse', args.base)
    head = _git('rev-parse', 'HEAD')
    dirty = bool(_git('status', '--porcelain', '--untracked-files=no'))
    with tempfile.TemporaryDirectory(prefix='fit_bench_') as tmp:
        scratch = Path(tmp)
        base_root = scratch / 'base'
        base_root.mkdir()
        archive = subprocess.run(['git', 'archive', base_rev], cwd=ROOT, check=True, capture_output=True).stdout
        subprocess.run(['tar', '-x', '-C', str(base_root)], input=archive, check=True)
        for so in (ROOT / 'fivebar_packing').glob('_motor_core*.so'):  # the native core is built, not tracked
            shutil.copy2(so, base_root / 'fivebar_packing' / so.name)
        cases = capture_cases(scratch)
        cases_file = scratch / 'cases.pkl'
        cases_file.write_bytes(pickle.dumps(cases))
        # base_1t: the base code on one BLAS thread throughout (OPENBLAS_NUM_THREADS=1), which
        # tells what this code's own changes gain apart from the fit's one-thread limit.
        runs: dict[str, list[list[dict[str, Any]]]] = {'base': [], 'base_1t': [], 'head': []}
        for _ in range(args.rounds):
            runs['base'].append(run_worker(base_root, cases_file, scratch, 'base', args.repeats))
            runs['base_1t'].append(run_worker(base_root, cases_file, scratch, 'base_1t', args.repeats,
                                              OPENBLAS_NUM_THREADS='1'))
            runs['head'].append(run_worker(ROOT, cases_file, scratch, 'head', args.repeats))
        rows = []
        for i, case in enumerate(cases):
            tb = [t for r in runs['base'] for t in r[i]['times']]
            th = [t for r in runs['head'] for t in r[i]['times']]
            b, h = runs['base'][0][i], runs['head'][0][i]
            same = all(np.array_equal(b['arrays'][k], h['arrays'][k]) for k in b['arrays'])
            t1 = [t for r in runs['base_1t'] for t in r[i]['times']]
            cb = [t for r in runs['base'] for t in r[i]['cpu']]
            ch = [t for r in runs['head'] for t in r[i]['cpu']]
            mb, mh = statistics.median(tb), statistics.median(th)
            rows.append(dict(case=case['name'], base_best_s=min(tb), head_best_s=min(th), base_median_s=mb,
                             head_median_s=mh, speedup_best=min(tb) / min(th), speedup_median=mb / mh,
                             base_cpu_median_s=statistics.median(cb), head_cpu_median_s=statistics.median(ch),
                             base_one_blas_thread_median_s=statistics.median(t1),
                             speedup_median_over_base_one_blas_thread=statistics.median(t1) / mh,
                             profile_identical=same,
                             profile_max_diff_rad=0.0 if same else _max_diff(b['arrays'], h['arrays']),
                             metrics_identical=b['metrics'] == h['metrics']))
        total_b = sum(statistics.median([t for r in runs['base'] for t in r[i]['times']]) for i in range(len(cases)))
        total_h = sum(statistics.median([t for r in runs['head'] for t in r[i]['times']]) for i in range(len(cases)))
        total_1 = sum(statistics.median([t for r in runs['base_1t'] for t in r[i]['times']]) for i in range(len(cases)))
        print(f'{"case":34s} {"base s":>8s} {"base 1t":>8s} {"this s":>8s} {"ratio":>6s}  identical')
        for r in rows:
            print(f'{r["case"]:34s} {r["base_median_s"]:8.3f} {r["base_one_blas_thread_median_s"]:8.3f} '
                  f'{r["head_median_s"]:8.3f} {r["speedup_median"]:6.2f}  '
                  f'{r["profile_identical"] and r["metrics_identical"]}'
                  + ('' if r['profile_identical'] else f' (max diff {r["profile_max_diff_rad"]:.3g} rad)'))
        print(f'{"all fits (sum of medians)":34s} {total_b:8.3f} {total_1:8.3f} {total_h:8.3f} '
              f'{total_b / total_h:6.2f}')
        result: dict[str, Any] = dict(
            base=dict(revision=args.base, commit=base_rev), head=dict(commit=head, uncommitted_changes=dirty),
            machine=dict(python=platform.python_version(), cpus=os.cpu_count(), node=platform.node()),
            repeats=args.repeats, rounds=args.rounds, cases=rows,
            fits_median_sum_s=dict(base=total_b, base_one_blas_thread=total_1, head=total_h, speedup=total_b / total_h,
                                   speedup_over_base_one_blas_thread=total_1 / total_h))
        if not args.no_run:
            walls: dict[str, list[float]] = {'base': [], 'head': []}
            cpus: dict[str, list[float]] = {'base': [], 'head': []}
            docs: dict[str, dict[str, Any]] = {}
            for r in range(args.rounds):  # alternately, so that a change in the machine's load hits both
                for tag, root in (('base', base_root), ('head', ROOT)):
                    wall, cpu, docs[tag] = default_run(root, scratch / f'run_{tag}_{r}')
                    walls[tag].append(wall)
                    cpus[tag].append(cpu)
            rb, rh = docs['base'], docs['head']
            wb, wh, cb, ch = min(walls['base']), min(walls['head']), min(cpus['base']), min(cpus['head'])
            result['default_run'] = dict(
                command='FIVEBAR_SYNTH_WORKERS=1 fivebar-synth run --out DIR --quiet --no-plots',
                base_wall_s=walls['base'], head_wall_s=walls['head'], base_cpu_s=cpus['base'], head_cpu_s=cpus['head'],
                speedup_wall_best=wb / wh, speedup_cpu_best=cb / ch,
                base_synthesis_wall_s=rb['metrics'].get('synthesis_wall_s'),
                head_synthesis_wall_s=rh['metrics'].get('synthesis_wall_s'),
                mechanism_identical=rb['mechanism'] == rh['mechanism'],
                selection_identical=rb['metrics'].get('selection') == rh['metrics'].get('selection'),
                result_identical_but_wall_times=_strip_walls(rb) == _strip_walls(rh))
            d = result['default_run']
            print(f'default run (FIVEBAR_SYNTH_WORKERS=1), best of {args.rounds}: wall base {wb:.2f} s, '
                  f'this {wh:.2f} s ({wb / wh:.2f}x); CPU base {cb:.2f} s, this {ch:.2f} s ({cb / ch:.2f}x); '
                  f'mechanism same: {d["mechanism_identical"]}, selection same: {d["selection_identical"]}, '
                  f'result.json same but wall times: {d["result_identical_but_wall_times"]}')
    args.out.write_text(json.dumps(result, indent=2) + '\n')
    print(f'wrote {args.out}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
