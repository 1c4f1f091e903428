"""pymoo's per-individual overhead in run_nsga2: stock pymoo components against the array ones.

The default stage 1 (pop 100 x 100 gens, seed 1) and the default stage 2 on its GRA-C pivot (the
one `fivebar-synth run` tries first), each run with run_nsga2(stock=True) (pymoo's NSGA2,
RankAndCrowding, Evaluator) and run_nsga2() (synthesis/nsga_arrays.py: the same steps and
random draws on arrays), alternating, N rounds in this one process. Reported per stage: the
median wall time of each, the time in the problems' evaluate() (the same work in both), what
is left (pymoo's bookkeeping), and the ratios within this run. Checks that both give the same
front bit for bit (X, F, evaluation count). Writes bench/results/nsga_overhead.json with the
commit hash.

--baseline COMMIT: also the same two run_nsga2 calls as that commit makes them (its fivebar_packing
extracted with git archive) against this tree's, each in a fresh process, alternating, N rounds;
stored under "baseline" with both commit hashes and whether the fronts are the same.

  .venv/bin/python bench/nsga_overhead_bench.py [--repeat N] [--baseline COMMIT]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import numpy as np
from synthesis_bench import _Timed

from fivebar_packing.linkage.path import default_points_file, load_points
from fivebar_packing.synthesis.problems import (
    Front,
    Stage1Choice,
    Stage1Problem,
    Stage2Problem,
    SynthesisSettings,
    evaluate_stage1,
    run_nsga2,
)
from fivebar_packing.synthesis.selection import gra_c

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / 'bench' / 'results' / 'nsga_overhead.json'
KINDS = ('stock pymoo', 'arrays')


def _git(*args: str) -> str:
    return subprocess.run(['git', *args], cwd=ROOT, check=True, capture_output=True, text=True).stdout.strip()


def timed_run(problem, synth: SynthesisSettings, stage: str, stock: bool) -> tuple[Front, float, float]:
    """(front, wall time, time in problem.evaluate) of one run_nsga2, in s."""
    timer = _Timed()
    t0 = time.perf_counter()
    front = run_nsga2(timer.wrap(problem), synth, stage, stock=stock)
    return front, time.perf_counter() - t0, timer.seconds


def same(a: Front, b: Front) -> bool:
    return a.n_evals == b.n_evals and np.array_equal(a.X, b.X) and np.array_equal(a.F, b.F)


def default_stages():
    """The default settings, the stage-1 front and the stage-2 pivot that the synthesis tries first."""
    path = load_points(default_points_file())
    synth = SynthesisSettings()
    front1 = run_nsga2(Stage1Problem(path, synth), synth, 'stage1')
    s1 = Stage1Choice.from_eval(evaluate_stage1(path, front1.X, synth), gra_c(front1.X, front1.F).best)
    return path, synth, front1, s1


def worker() -> None:
    """One timing of both stages with whatever fivebar_packing is on the path, as JSON on stdout."""
    path, synth, _, s1 = default_stages()
    out = {}
    for st, problem in (('stage1', Stage1Problem(path, synth)), ('stage2', Stage2Problem(path, s1, synth))):
        t0 = time.perf_counter()
        front = run_nsga2(problem, synth, st)  # no stock=: the baseline's run_nsga2 has none
        wall = time.perf_counter() - t0
        digest = hashlib.sha256(front.X.tobytes() + front.F.tobytes() + str(front.n_evals).encode()).hexdigest()
        out[st] = dict(wall_s=wall, digest=digest)
    print(json.dumps(out))


def against(baseline: str, repeat: int) -> dict:
    """Median wall times of both stages here and at baseline, fresh processes, alternating."""
    base = _git('rev-parse', '--short', baseline)
    runs: dict[str, list[dict]] = {'this tree': [], base: []}
    with tempfile.TemporaryDirectory() as tmp:
        archive = subprocess.run(['git', 'archive', baseline, 'fivebar_packing', 'config'], cwd=ROOT, check=True,
                                 capture_output=True).stdout
        subprocess.run(['tar', '-x', '-C', tmp], input=archive, check=True)
        trees = {'this tree': ROOT, base: Path(tmp)}
        for r in range(repeat):
            for name in (list(trees) if r % 2 == 0 else list(trees)[::-1]):
                env = dict(os.environ, PYTHONPATH=str(trees[name]))
                proc = subprocess.run([sys.executable, __file__, '--worker'], env=env, check=True,
                                      capture_output=True, text=True)
                runs[name].append(json.loads(proc.stdout.splitlines()[-1]))
                print(f"round {r + 1} {name}: " + ', '.join(f"{st} {v['wall_s']:.2f} s"
                                                            for st, v in runs[name][-1].items()), flush=True)
    rows = []
    for st in ('stage1', 'stage2'):
        med = {name: statistics.median(run[st]['wall_s'] for run in rr) for name, rr in runs.items()}
        digests = {run[st]['digest'] for rr in runs.values() for run in rr}
        rows.append(dict(stage=st, wall_s=med, speedup=med[base] / med['this tree'], identical_fronts=len(digests) == 1,
                         runs_s={name: [run[st]['wall_s'] for run in rr] for name, rr in runs.items()}))
    return dict(commit=base, repeat=repeat, rows=rows,
                note='run_nsga2 of both default stages, each tree in a fresh process, medians')


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--repeat', type=int, default=5, help='rounds (each runs both stages both ways)')
    ap.add_argument('--baseline', help='also time the stages against this commit (e.g. 8ef6e20)')
    ap.add_argument('--worker', action='store_true', help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        worker()
        return
    path, synth, front1, s1 = default_stages()
    problems = {'stage1': lambda: Stage1Problem(path, synth), 'stage2': lambda: Stage2Problem(path, s1, synth)}
    wall = {(st, k): [] for st in problems for k in KINDS}
    evals = {(st, k): [] for st in problems for k in KINDS}
    identical = {st: True for st in problems}
    for r in range(args.repeat):
        for st, make in problems.items():
            fronts = {}
            for k in (KINDS if r % 2 == 0 else KINDS[::-1]):  # alternate which goes first
                fronts[k], w, e = timed_run(make(), synth, st, stock=k == 'stock pymoo')
                wall[st, k].append(w)
                evals[st, k].append(e)
            identical[st] &= same(fronts['stock pymoo'], fronts['arrays'])
            print(f'round {r + 1} {st}: ' + ', '.join(f'{k} {wall[st, k][-1]:.2f} s' for k in KINDS), flush=True)
    rows = []
    for st in problems:
        med = {k: statistics.median(wall[st, k]) for k in KINDS}
        ev = {k: statistics.median(evals[st, k]) for k in KINDS}
        over = {k: med[k] - ev[k] for k in KINDS}
        rows.append(dict(
            stage=st, wall_s=med, evaluate_s=ev, overhead_s=over,
            speedup=med['stock pymoo'] / med['arrays'], overhead_ratio=over['arrays'] / over['stock pymoo'],
            identical_fronts=identical[st], front_size=int(front1.X.shape[0]) if st == 'stage1' else None,
            runs_s={k: wall[st, k] for k in KINDS}))
    head = _git('rev-parse', '--short', 'HEAD') + ('+dirty' if _git('status', '--porcelain', '--', 'fivebar_packing')
                                                  else '')
    result = dict(
        machine=platform.platform(), cpus=os.cpu_count(), python=platform.python_version(), commit=head,
        date=time.strftime('%Y-%m-%d %H:%M'), repeat=args.repeat,
        settings=dict(pop_size=synth.pop_size, n_gen=synth.n_gen, seed=synth.seed),
        stage2_pivot=dict(xA=s1.xA, yA=s1.yA), rows=rows,
        note='medians of alternating runs in one process; overhead = wall - time in problem.evaluate')
    if args.baseline:
        result['baseline'] = against(args.baseline, args.repeat)
    OUT.write_text(json.dumps(result, indent=1) + '\n')
    print('| stage | stock pymoo (s) | arrays (s) | speed-up | evaluate (s) | overhead stock / arrays (s) '
          '| same front |')
    print('|---|---|---|---|---|---|---|')
    for row in rows:
        w, ev, o = row['wall_s'], row['evaluate_s'], row['overhead_s']
        print(f"| {row['stage']} | {w['stock pymoo']:.2f} | {w['arrays']:.2f} | {row['speedup']:.2f} | "
              f"{ev['arrays']:.2f} | {o['stock pymoo']:.2f} / {o['arrays']:.2f} | {row['identical_fronts']} |")
    if args.baseline:
        b = result['baseline']
        print(f"| stage | {b['commit']} (s) | this tree (s) | speed-up | same front |")
        print('|---|---|---|---|---|')
        for row in b['rows']:
            print(f"| {row['stage']} | {row['wall_s'][b['commit']]:.2f} | {row['wall_s']['this tree']:.2f} | "
                  f"{row['speedup']:.2f} | {row['identical_fronts']} |")
    print(f'wrote {OUT.relative_to(ROOT)}')


if __name__ == '__main__':
    main()
