"""fivebar-synth: synthesise the five-bar packing mechanism and compare it with the paper.

  fivebar-synth path --out FILE.yaml|.csv [--geometry FILE] [--crate-width MM ...]
  fivebar-synth run --out DIR [--points FILE] [--seed N] [--pop N] [--gens N] [--cycle-s S]
                    [--select gra-c|fastest]
  fivebar-synth evaluate --xA .. --yA .. --L3 .. --L6 .. --alpha .. --beta .. [--points FILE] [--json]
  fivebar-synth animate --result DIR/result.json --out cycle.gif [--frames N] [--fps N] [--still FILE.png]

Exit status: 0 done; 2 bad input (points or geometry file, option values, a geometry that cannot
work, points that no crank pivot in the search area can follow at all), one line naming the
problem; 3 (run) no candidate meets the requirements, or no mechanism can serve the layout:
result.json is written and records them, each unmet one is printed with its figure.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import sys
import threading
import time
from pathlib import Path
from typing import Any, NoReturn

import numpy as np

from ..cell.state import CycleTimer, shipped_cell_request, throughput_doc
from ..linkage.kinematics import forward
from ..linkage.layout import (
    GEOMETRY_FIELDS,
    GeometryError,
    curve_distance,
    generate_path,
    load_geometry,
    path_csv,
    path_yaml,
)
from ..linkage.path import DesiredPath, PointsError, default_points_file, load_points
from ..motion.splines import ProfileSettings
from ..synthesis import paper
from ..synthesis.compare import comparison
from ..synthesis.pipeline import InfeasibleLayoutError, default_workers, profile_for_mechanism, synthesize, to_json
from ..synthesis.problems import Stage1Choice, SynthesisError, SynthesisSettings, evaluate_stage1, evaluate_stage2
from ..synthesis.selection import SELECTIONS
from .warm import WarmProcess

PROG = 'fivebar-synth'
EXIT_REQUIREMENTS = 3  # no candidate meets the requirements (result.json says which are unmet)


class UsageError(Exception):
    """Bad command-line input: reported in one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:  # one line, no usage dump
        raise UsageError(message)


def _int_in(lo: int, hi: int, what: str) -> Any:
    def conv(s: str) -> int:
        try:
            v = int(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f'{what} must be an integer, got {s!r}') from None
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f'{what} must lie in {lo}..{hi}, got {v}')
        return v

    return conv


def _float_in(lo: float, hi: float, what: str, lo_open: bool = False) -> Any:
    def conv(s: str) -> float:
        try:
            v = float(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f'{what} must be a number, got {s!r}') from None
        if not math.isfinite(v) or v > hi or v < lo or (lo_open and v == lo):
            bound = f'({lo}, {hi}]' if lo_open else f'[{lo}, {hi}]'
            raise argparse.ArgumentTypeError(f'{what} must be finite and in {bound}, got {s}')
        return v

    return conv


def _limit(s: str) -> float | None:
    if s.strip().lower() == 'none':
        return None
    return _float_in(0.0, 100.0, '--vel-std-limit', lo_open=True)(s)


def _suffix(suffix: str, what: str) -> Any:
    def conv(s: str) -> Path:
        p = Path(s)
        if p.suffix.lower() != suffix:
            raise argparse.ArgumentTypeError(f'{what} must name a {suffix} file, got {s!r}')
        return p

    return conv


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog=PROG, description='Five-bar packing mechanism synthesis (NSGA-II + GRA-C).')
    sub = p.add_subparsers(dest='command', required=True, parser_class=_Parser)
    run = sub.add_parser('run', help='both stages, selection, crank profiles, plots and result.json')
    run.add_argument('--out', required=True, type=Path, help='output folder (created if missing)')
    run.add_argument('--points', type=Path, help='points file (.yaml or .csv); default: Table 2')
    run.add_argument('--seed', type=_int_in(0, 2**32 - 1, '--seed'), default=1)
    run.add_argument('--pop', type=_int_in(4, 5000, '--pop'), default=100, help='population (default 100)')
    run.add_argument('--gens', type=_int_in(1, 100000, '--gens'), default=100, help='generations (default 100)')
    run.add_argument('--cycle-s', type=_float_in(1.0, 3600.0, '--cycle-s'), default=12.0,
                     help='time of the whole double cycle P->M->P->N->P in s (default 12: 6 s per pick-and-place)')
    run.add_argument('--vel-std-limit', type=_limit, default=0.91,
                     help="largest crank velocity std (rad/s at a 12 s double cycle) a selected mechanism may "
                          "have; default 0.91 (the paper's); 'none' switches the limit off. A preference: where it "
                          "admits no mechanism, the run goes on without it (metrics.selection.vel_std_limit_lifted)")
    run.add_argument('--select', choices=SELECTIONS, default='gra-c',
                     help="how the mechanism is picked among the stage-2 candidates that meet every requirement: "
                          "'gra-c' (default) the first in G-C order; 'fastest' the one with the shortest "
                          "time-optimal double cycle (cycle_s: auto under the cell's caps and config/servo.yaml), "
                          "every candidate up to the requirements' stage2_tries fitted and timed")
    run.add_argument('--no-plots', action='store_true', help='skip the PNG plots')
    run.add_argument('--quiet', action='store_true', help='no progress and no table')
    pa = sub.add_parser('path', help="the desired path from the cell's geometry (Section 2.1), as a points file")
    pa.add_argument('--out', required=True, type=Path, help='points file to write (.yaml with comments, or .csv)')
    pa.add_argument('--geometry', type=Path, help='geometry YAML (default: config/cell_geometry.yaml)')
    for field in GEOMETRY_FIELDS:
        opt = '--' + field.removesuffix('_mm').removesuffix('_deg').replace('_', '-')
        pa.add_argument(opt, dest=field, type=_float_in(-1e6, 1e6, opt), help=f'override {field}')
    ev = sub.add_parser('evaluate', help='derived links, objectives and constraints of one mechanism')
    for name, what in (('--xA', 'mm'), ('--yA', 'mm'), ('--L3', 'mm'), ('--L6', 'mm'), ('--alpha', 'rad'),
                       ('--beta', 'rad')):
        ev.add_argument(name, required=True, type=_float_in(-1e6, 1e6, name), help=what)
    ev.add_argument('--points', type=Path)
    ev.add_argument('--json', action='store_true', help='print JSON')
    an = sub.add_parser('animate', help='GIF of one double cycle P->M->P->N->P of a result (no ROS needed)')
    an.add_argument('--result', required=True, type=Path, help='result.json written by run')
    an.add_argument('--out', required=True, type=_suffix('.gif', '--out'),
                    help='GIF to write (folder created if missing; replaced atomically)')
    an.add_argument('--frames', type=_int_in(8, 600, '--frames'), default=72, help='frames (default 72)')
    an.add_argument('--fps', type=_int_in(1, 50, '--fps'), default=12, help='frames per second (default 12)')
    an.add_argument('--still', type=_suffix('.png', '--still'),
                    help='also write one representative frame (on the way from P to M) as PNG')
    return p


def _load(path: Path | None) -> DesiredPath:
    return load_points(path if path is not None else default_points_file())


def evaluate_mechanism(path: DesiredPath, xA: float, yA: float, L3: float, L6: float, alpha: float,
                       beta: float, synth: SynthesisSettings | None = None) -> dict[str, Any]:
    """L1, L2, L4, L5, both stages' objectives and constraint values of one mechanism."""
    synth = synth or SynthesisSettings()
    ev1 = evaluate_stage1(path, np.array([[xA, yA]]), synth)
    s1 = Stage1Choice.from_eval(ev1, 0)
    ev2 = evaluate_stage2(path, s1, np.array([[L3, L6, alpha, beta]]), synth)
    g1, g2 = ev1.G[0], ev2.G[0]
    return dict(
        L1=float(ev1.L1[0]), L2=float(ev1.L2[0]), L4=float(ev2.L4[0]), L5=float(ev2.L5[0]),
        stage1=dict(
            f=ev1.F[0].tolist(), branch_ab=int(ev1.branch[0]), reversals=int(ev1.reversals[0]),
            constraints={'reversals_minus_max': float(g1[0]), 'clearance_mm_minus_yA_plus_L1': float(g1[1]),
                         'min_link_mm_minus_shortest': float(g1[2])},
            feasible=bool((g1 <= 0).all()),
        ),
        stage2=dict(
            f=ev2.F[0].tolist(), branch_fe=int(ev2.branch[0]), reversals=int(ev2.reversals[0]),
            constraints={'reversals_minus_max': float(g2[0]), 'be_max_minus_L3_plus_L4_mm': float(g2[1]),
                         'abs_L3_minus_L4_minus_be_min_mm': float(g2[2]), 'assembly_side_changes': float(g2[3]),
                         'min_link_mm_minus_shortest': float(g2[4])},
            be_margin_mm=float(ev2.be_margin[0]), feasible=bool((g2 <= 0).all()),
        ),
    )


def _cmd_evaluate(args: argparse.Namespace) -> int:
    path = _load(args.points)
    res = evaluate_mechanism(path, args.xA, args.yA, args.L3, args.L6, args.alpha, args.beta)
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        print(f"L1 = {res['L1']:.4f} mm  L2 = {res['L2']:.4f} mm  L4 = {res['L4']:.4f} mm  L5 = {res['L5']:.4f} mm")
        for st in ('stage1', 'stage2'):
            d = res[st]
            print(f"{st}: f1 = {d['f'][0]:.5f} rad  f2 = {d['f'][1]:.3f} mm  reversals {d['reversals']}  "
                  f"{'feasible' if d['feasible'] else 'INFEASIBLE'}  " +
                  '  '.join(f'{k}={v:.4g}' for k, v in d['constraints'].items()))
    return 0


def _atomic_write(target: Path, text: str) -> None:
    tmp = target.with_name(f'.{target.name}.{os.getpid()}.tmp')
    tmp.write_text(text)
    os.replace(tmp, target)


class _Progress:
    """A progress bar on a terminal, plain lines otherwise (or nothing when quiet)."""

    def __init__(self, quiet: bool):
        self.quiet = quiet
        self.tty = sys.stderr.isatty()
        self._bar: Any = None
        self._tasks: dict[str, Any] = {}
        self._last: dict[str, int] = {}

    def __enter__(self) -> _Progress:
        if not self.quiet and self.tty:
            from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

            self._bar = Progress(TextColumn('{task.description:>8}'), BarColumn(),
                                 TextColumn('{task.completed}/{task.total}'), TimeElapsedColumn())
            self._bar.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        if self._bar is not None:
            self._bar.__exit__(None, None, None)

    def __call__(self, stage: str, k: int, n: int) -> None:
        if self.quiet:
            return
        if self._bar is not None:
            if stage not in self._tasks:
                self._tasks[stage] = self._bar.add_task(stage, total=n)
            self._bar.update(self._tasks[stage], completed=k, total=n)
        elif k == n or k - self._last.get(stage, -10**9) >= max(1, n // 4):
            self._last[stage] = k
            print(f'{PROG}: {stage} {k}/{n}', file=sys.stderr)


def _plot(doc: dict[str, Any], comp: dict[str, Any], dense: np.ndarray, out: Path) -> None:
    from . import plots

    plots.plot_fronts(doc, comp, out)
    plots.plot_profiles(doc, out)
    plots.plot_path(doc, dense, out)


def _plot_async(doc: dict[str, Any], comp: dict[str, Any], dense: np.ndarray, out: Path) -> Any:
    """The PNG plots, in one forked process while this one goes on; returns the wait for them,
    which raises what a plot raised. One process, not one a plot: beside it the warm process
    retimes the cycle and this one fits the paper-style profile, and on two cores a second plot
    process only slowed the retiming, which result.json waits for. Where this process runs
    threads (a fork could inherit a held lock) or there is one core: here."""
    if threading.active_count() > 1 or default_workers() < 2 or 'fork' not in mp.get_all_start_methods():
        _plot(doc, comp, dense, out)
        return lambda: None
    pool = mp.get_context('fork').Pool(1)
    job = pool.apply_async(_plot, (doc, comp, dense, out))
    pool.close()

    def wait() -> None:
        try:
            job.get()
        finally:
            pool.terminate()
            pool.join()
    return wait


def _table(comp: dict[str, Any], res: dict[str, Any]) -> str:
    m = res['mechanism']
    t5, t8 = paper.TABLE5['gra_c'], paper.TABLE8['gra_c']
    rows = [('', 'paper (GRA-C)', 'ours (selected)')]
    rows.append(('Table 5', '', ''))
    for k in ('xA', 'yA', 'L1', 'L2'):
        rows.append((f'  {k} (mm)', f'{t5[k]:.2f}', f'{m[k]:.2f}'))
    rows.append(('Table 8', '', ''))
    for k, u in (('L3', 'mm'), ('L4', 'mm'), ('L5', 'mm'), ('L6', 'mm'), ('alpha', 'rad'), ('beta', 'rad')):
        rows.append((f'  {k} ({u})', f'{t8[k]:.4f}', f'{m[k]:.4f}'))
    rows.append(('  L1+...+L6 (mm)', f"{comp['total_length']['paper']:.0f}", f"{comp['total_length']['ours']:.1f}"))
    met = res['metrics'].get('paper_style', res['metrics'])['crank_at_paper_timing']
    v9, a10 = paper.TABLE9['gra_c'], paper.TABLE10['gra_c']
    for crank in ('theta1', 'theta5'):
        st = met[crank]
        rows.append((f'Table 9, {crank} (rad/s)', f'{v9[0]:.2f} / {v9[1]:.2f} / {v9[2]:.2f}',
                     f"{st['vel_min']:.2f} / {st['vel_max']:.2f} / {st['vel_std']:.2f}"))
        rows.append((f'Table 10, {crank} (rad/s^2)', f'{a10[0]:.2f} / {a10[1]:.2f} / {a10[2]:.2f}',
                     f"{st['acc_min']:.2f} / {st['acc_max']:.2f} / {st['acc_std']:.2f}"))
    rows.append(('RMSE (mm)', f"{comp['rmse']['paper']:.2f}", f"{comp['rmse']['ours']:.3f}"))
    dom = 'yes' if comp['fronts_dominate_paper'] else 'NO'
    w = [max(len(r[i]) for r in rows) for i in range(3)]
    lines = ['  '.join(c.ljust(w[i]) for i, c in enumerate(r)) for r in rows]
    lines.append('(velocity/acceleration: lowest / highest / std at 6 s per pick-and-place, 12 s per double cycle, '
                 'of the paper-style profile, which never stops; the cell profile stops at P, M and N)')
    lines.append(f'Our fronts weakly dominate every NSGA-II row of Tables 5 and 8 (our objectives): {dom}')
    return '\n'.join(lines)


def _throughput_line(tp: dict[str, Any]) -> str:
    if 'error' in tp:
        return f"cell cycle (auto): none within the limits ({tp['error']})"
    tq = tp['torques']
    binds = ', '.join(f'{k} {100 * v:.0f} %' for k, v in tp['binding'].items() if v >= 0.005) or 'none'
    return (f"cell cycle (auto, {tp['servo']}): {tp['cycle_s']:.2f} s, {tp['packages_per_minute']:.1f} packages a "
            f"minute; peak torque {100 * max(tq['peak_use']):.0f} % of the usable curve, RMS "
            f"{100 * max(tq['rms_use']):.0f} % of continuous; at >= 90 % of a limit: {binds} of the moving time"
            + ('; the RMS torque binds (slowed until within the continuous rating)'
               if tp.get('thermal', {}).get('binds') else ''))


def _fastest_table(sel: dict[str, Any]) -> str:
    """The candidates of --select fastest: stage-2 index, G-C index, cycle, packages a minute,
    whether each meets every requirement, and which one was taken."""
    rows = [('stage-2 #', 'G-C index', 'cycle (s)', 'packages/min', 'met', '')]
    for t in sel['stage2_tried']:
        timed = t.get('cycle_s') is not None
        rows.append((str(t['index']), f"{t['gc_index']:.4f}", f"{t['cycle_s']:.3f}" if timed else '-',
                     f"{t['packages_per_minute']:.2f}" if timed else '-', 'no' if t['failures'] else 'yes',
                     'selected' if t['index'] == sel['stage2'] else t.get('timing_error', '')))
    w = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ['--select fastest: the candidates of the stage-1 pivot taken, in G-C order',
             *('  '.join(c.ljust(w[i]) for i, c in enumerate(r)).rstrip() for r in rows)]
    if 'gra_c_with_cycle' in sel:
        g = sel['gra_c_with_cycle']
        wts = ', '.join(f'{n} {v:.3f}' for n, v in zip(g['objectives'], g['weights'], strict=True))
        lines.append(f"GRA-C with the cycle as a third objective: CRITIC weights {wts}; its pick #{g['best']}")
    if 'fastest_fallback' in sel:
        lines.append(sel['fastest_fallback'])
    return '\n'.join(lines)


def _check_out(out: Path) -> None:
    """Refuse an --out that cannot become a folder now, not after the whole synthesis."""
    try:
        if out.exists() and not out.is_dir():
            raise UsageError(f'--out {out} exists and is not a folder')
        base = out.absolute()
        while not base.exists():
            base = base.parent
    except OSError as exc:  # a name too long for the OS
        raise UsageError(f'--out {out}: {exc.strerror or exc}') from None
    if not base.is_dir():
        raise UsageError(f'--out {out}: {base} is not a folder')


_plotting: list[Any] = []  # the wait for the plots under way (in the process that started them)


def _start_plots(doc: dict[str, Any], comp: dict[str, Any], dense: np.ndarray, out: Path) -> None:
    _plotting.append(_plot_async(doc, comp, dense, out))


def _finish_plots() -> None:
    _plotting.pop()()


def _cmd_run(args: argparse.Namespace) -> int:
    path = _load(args.points)
    synth = SynthesisSettings(pop_size=args.pop, n_gen=args.gens, seed=args.seed, vel_std_limit=args.vel_std_limit)
    # The cranks stop at P, M and N: the suction cup grasps and releases vertically and never
    # rounds the corner at P below the conveyor plane.
    profile = ProfileSettings(cycle_s=args.cycle_s, stop_points=True)
    out: Path = args.out
    _check_out(out)
    # The throughput's retiming and the plots in a process forked now (before the progress bar's
    # thread), which imports toppra and matplotlib while stage 1 keeps this one busy and works
    # beside the paper-style profile once the synthesis is done. One worker: all of it here.
    with WarmProcess(('fivebar_packing.motion.timescale', 'fivebar_packing.cli.plots'),
                     fork=default_workers() >= 2) as side:
        return _run(args, path, synth, profile, out, side)


def _run(args: argparse.Namespace, path: DesiredPath, synth: SynthesisSettings, profile: ProfileSettings, out: Path,
         side: WarmProcess) -> int:
    t0 = time.perf_counter()
    try:
        with _Progress(args.quiet) as progress:
            # 'fastest' times each candidate as doc['throughput'] below times the selected one.
            timer = CycleTimer(path, shipped_cell_request()) if args.select == 'fastest' else None
            res = synthesize(path, synth, profile, progress=progress, selection=args.select, cycle_time=timer)
    except InfeasibleLayoutError as exc:
        # Valid points that no mechanism of this kind can serve: what the user must change is
        # the layout, not the input's form (exit 3, like unmet requirements; result.json says why).
        text = f'no feasible mechanism for this layout ({exc})'
        out.mkdir(parents=True, exist_ok=True)
        doc_fail = dict(mechanism=None, profile=None, metrics=dict(requirements_met=False, requirement_failures=[text]),
                        requirements=dict(met=False, unmet=[text],
                                          checks=[dict(name='feasible_mechanism', value=0.0, limit=1.0, unit='',
                                                       met=False, text=text)]),
                        synthesis_wall_s=time.perf_counter() - t0)
        _atomic_write(out / 'result.json', json.dumps(doc_fail, indent=1))
        print(f'{PROG}: requirement not met: {text}', file=sys.stderr)
        return EXIT_REQUIREMENTS
    elapsed = time.perf_counter() - t0
    doc = to_json(res)
    comp = comparison(path, doc, synth)
    out.mkdir(parents=True, exist_ok=True)
    if not args.no_plots:  # first: they take longest
        mech = res.mechanism
        dense = forward(mech, res.profile.samples.theta[0], res.profile.samples.theta[1]).C
        side.submit(_start_plots, doc, comp, dense, out)
    # What the selected mechanism gives in the cell: its fastest double cycle under the shipped
    # cell's caps and dwells (config/packing_cell.yaml) and config/servo.yaml, the torques against
    # the curve, and what binds where.
    side.submit(throughput_doc, path, res.mechanism, res.branch_ab, res.branch_fe, shipped_cell_request())
    if not args.no_plots:
        side.submit(_finish_plots)
    # The paper's Tables 9 and 10 describe a profile that never stops; the cell's stops at P, M
    # and N for vertical grasp and release. The comparison uses the paper-style profile of the
    # same mechanism; the requirements are checked on the cell profile (metrics, requirements).
    _, paper_style = profile_for_mechanism(path, res.mechanism, res.branch_ab, res.branch_fe,
                                           ProfileSettings(cycle_s=args.cycle_s))
    doc['metrics']['paper_style'] = {k: paper_style[k] for k in ('rmse_mm', 'reversals', 'crank_at_paper_timing')}
    doc['comparison'] = comp
    doc['metrics']['synthesis_wall_s'] = elapsed
    if not args.no_plots:
        side.result()  # the plots started
    doc['throughput'] = side.result()
    _atomic_write(out / 'result.json', json.dumps(doc, indent=1))
    if not args.no_plots:
        side.result()  # the plots done
    met = doc['metrics']
    if not args.quiet:
        print(_table(comp, doc))
        status = 'met' if met['requirements_met'] else 'NOT met: ' + '; '.join(met['requirement_failures'])
        print(f'requirements {status}')
        print(_throughput_line(doc['throughput']))
        if met['selection']['criterion'] == 'fastest':
            print(_fastest_table(met['selection']))
        print(f'synthesis took {elapsed:.2f} s; wrote {out / "result.json"}')
    if not met['requirements_met']:
        # Even when quiet: a caller must see why the result is not to be used.
        for text in met['requirement_failures']:
            print(f'{PROG}: requirement not met: {text}', file=sys.stderr)
        return EXIT_REQUIREMENTS
    return 0


def _cmd_path(args: argparse.Namespace) -> int:
    from ..config import shipped_config

    out: Path = args.out
    if out.suffix.lower() not in ('.yaml', '.yml', '.csv'):
        raise UsageError(f'--out must name a .yaml or .csv file, got {str(out)!r}')
    src = args.geometry if args.geometry is not None else shipped_config('cell_geometry.yaml')
    g = load_geometry(src, **{f: getattr(args, f) for f in GEOMETRY_FIELDS})
    gen = generate_path(g)
    text = path_csv(gen) if out.suffix.lower() == '.csv' else path_yaml(g, gen)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        _atomic_write(out, text)
    except OSError as exc:
        raise UsageError(f'--out {out}: {exc.strerror or exc}') from None
    n_key = int(gen.key.sum())
    print(f'wrote {out}: {gen.xy.shape[0]} points, {n_key} key, M = {gen.xy[gen.place[0]].round(3).tolist()}, '
          f'N = {gen.xy[gen.place[1]].round(3).tolist()}')
    table2 = load_points(default_points_file())
    if gen.xy.shape == table2.xy.shape:
        print(f'largest distance from Table 2 (either path from the other\'s polyline): '
              f'{curve_distance(gen.xy, table2.xy):.1f} mm')
    return 0


def _cmd_animate(args: argparse.Namespace) -> int:
    from . import animate

    cycle = animate.as_cycle(args.result, '--result')
    out = animate.prepare_out(args.out, '.gif', '--out')
    still = animate.prepare_out(args.still, '.png', '--still') if args.still is not None else None
    info = animate.render_cycle_gif(cycle, out, fps=args.fps, frames=args.frames)
    w, h = info.size_px
    print(f'wrote {info.path} ({info.frames} frames, {w}x{h} px, {info.bytes / 1e6:.2f} MB, {info.seconds:.1f} s)')
    if still is not None:
        print(f'wrote {animate.save_still(cycle, still)}')
    return 0


def main(argv: list[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
        if args.command == 'evaluate':
            return _cmd_evaluate(args)
        if args.command == 'animate':
            return _cmd_animate(args)
        if args.command == 'path':
            return _cmd_path(args)
        return _cmd_run(args)
    except (UsageError, PointsError, GeometryError, SynthesisError, ValueError) as exc:
        print(f'{PROG}: error: {exc}', file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f'{PROG}: interrupted', file=sys.stderr)
        return 130
    except Exception as exc:  # an internal fault: one line, the traceback only on request
        if os.environ.get('FIVEBAR_DEBUG'):
            raise
        print(f'{PROG}: internal error: {type(exc).__name__}: {exc} (set FIVEBAR_DEBUG=1 for a traceback)',
              file=sys.stderr)
        return 1


if __name__ == '__main__':
    sys.exit(main())
