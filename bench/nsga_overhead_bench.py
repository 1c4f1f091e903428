"""pymoo's per-individual overhead in run_nsga2: stock pymoo components against the array ones.

The default stage 1 (pop 100 x 100 gens, seed 1) and the default stage 2 on its GRA-C pivot (the
one `fivebar-synth run` tries first), each run with run_nsga2(stock=True) (pymoo's NSGA2,
RankAndCrowding, Evaluator) and run_nsga2() (synthesis/nsga_arrays.py: the same steps and
random draws on arrays), alternating, N rounds in this one process. Reported per stage: the
median wall time of each, the time in the problems' evaluate() (the same work in both), what
is left (pymoo's bookkeeping), and the ratios within this run. Checks that both give the same
front bit for bit (X, F, evaluation count). Writes bench/results/nsga_overhead.json with the
commit hash.

  .venv/bin/python bench/nsga_overhead_bench.py [--repeat N]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--repeat', type=int, default=5, help='rounds (each runs both stages both ways)')
    args = ap.parse_args()
    path = load_points(default_points_file())
    synth = SynthesisSettings()
    front1 = run_nsga2(Stage1Problem(path, synth), synth, 'stage1')
    s1 = Stage1Choice.from_eval(evaluate_stage1(path, front1.X, synth), gra_c(front1.X, front1.F).best)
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
    OUT.write_text(json.dumps(result, indent=1) + '\n')
    print('| stage | stock pymoo (s) | arrays (s) | speed-up | evaluate (s) | overhead stock / arrays (s) '
          '| same front |')
    print('|---|---|---|---|---|---|---|')
    for row in rows:
        w, ev, o = row['wall_s'], row['evaluate_s'], row['overhead_s']
        print(f"| {row['stage']} | {w['stock pymoo']:.2f} | {w['arrays']:.2f} | {row['speedup']:.2f} | "
              f"{ev['arrays']:.2f} | {o['stock pymoo']:.2f} / {o['arrays']:.2f} | {row['identical_fronts']} |")
    print(f'wrote {OUT.relative_to(ROOT)}')


if __name__ == '__main__':
    main()
