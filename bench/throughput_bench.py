"""Throughput: packages a minute from the retiming, before and after the servo model (issue 19).

The baseline is main's `time_optimal` as of 98fd969..fa49e54 (toppra under velocity and
acceleration, then jerk read by finite differences of its acceleration steps and the acceleration
limit lowered while that read high), kept only in this file. Both run in this one process on the
same cell profiles:

- the paper's mechanism (the cell's start state) and the mechanism `fivebar-synth run` selects by
  default, each with the cell's dwells (0.3 s at P twice, 0.2 s at M and N);
- today's caps (6 rad/s, 40 rad/s^2, 5000 rad/s^3), the same with no jerk limit, and raised caps,
  all under config/servo.yaml;
- the bound: toppra under the same velocity, acceleration and torque limits with no jerk limit
  and no safety factor, on a 4000-point grid per stretch.

Prints a table and writes bench/results/throughput.json (with the commit it ran at).

  .venv/bin/python bench/throughput_bench.py
"""

from __future__ import annotations

import json
import platform
import subprocess
import time
from pathlib import Path
from typing import Any

import numpy as np
import toppra as ta
import toppra.algorithm as talgo
import toppra.constraint as tcon

from fivebar_packing.cell.state import CellRequest, doc_mechanism, doc_profile, paper_state, run_request
from fivebar_packing.config import shipped_config
from fivebar_packing.linkage.path import default_points_file, load_points
from fivebar_packing.motion import timescale
from fivebar_packing.motion.fit import cycle_profile
from fivebar_packing.motion.servo import drive_model
from fivebar_packing.motion.trajectory import CycleEvent, CycleProfile, LimitError, ServoLimits, check_profile
from fivebar_packing.synthesis.pipeline import profile_for_mechanism

OUT = Path(__file__).resolve().parent / 'results' / 'throughput.json'
SAFETY = 0.98
# Today's caps; the same without a jerk limit (what the jerk costs); raised caps for the servo's own reach.
CAPS = [ServoLimits(6.0, 40.0, 5000.0), ServoLimits(6.0, 40.0, 1e9), ServoLimits(10.0, 150.0, 15000.0),
        ServoLimits(12.0, 200.0, 20000.0)]


def _stretch_bounds(profile: CycleProfile) -> list[tuple[float, float]]:
    return timescale._stretch_bounds(profile)


def legacy_time_optimal(profile: CycleProfile, limits: ServoLimits, samples: int = 1440,
                 max_rounds: int = 12) -> CycleProfile:
    """The same path, retimed as fast as the limits allow (dwells kept). Raises LimitError."""
    events = sorted(profile.events, key=lambda e: e.t)
    spans = _stretch_bounds(profile)
    # toppra meets its constraints at its grid points; between them, and in jerk, the result can
    # overshoot. So plan a little inside the limits and tighten where the check finds a peak.
    vel_limit = SAFETY * limits.max_velocity
    acc_limit = SAFETY * limits.max_acceleration
    for _ in range(max_rounds):
        pieces = []
        for t0, t1 in spans:
            m = max(int((t1 - t0) / profile.cycle_s * 400), 24)
            wp = profile.sample(np.linspace(t0, t1, m))[0].T
            # Parametrise by joint-space arc length: at the stops the original timing has zero
            # speed, a singular parametrisation for toppra.
            arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(wp, axis=0), axis=1))])
            keep = np.concatenate([[True], np.diff(arc) > 1e-9])
            path = ta.SplineInterpolator(arc[keep], wp[keep])
            vlim = np.array([[-1.0, 1.0]] * 2) * vel_limit
            alim = np.array([[-1.0, 1.0]] * 2) * acc_limit
            inst = talgo.TOPPRA([tcon.JointVelocityConstraint(vlim), tcon.JointAccelerationConstraint(alim)], path,
                                parametrizer='ParametrizeConstAccel')
            traj = inst.compute_trajectory(0.0, 0.0)
            if traj is None:
                raise LimitError('time scaling failed: toppra found no feasible timing for the limits')
            pieces.append(traj)
        moving = sum(float(p.duration) for p in pieces)
        dwell = sum(e.dwell_s for e in events)
        cycle = moving + dwell
        t = np.linspace(0.0, cycle, samples + 1)
        pos = np.empty((2, t.size))
        vel = np.zeros((2, t.size))
        acc = np.zeros((2, t.size))
        new_events = []
        clock = 0.0
        fill = np.zeros(t.size, dtype=bool)
        for ev, piece in zip(events, [*pieces, None][:len(events)], strict=True):
            new_events.append(CycleEvent(t=clock, name=ev.name, dwell_s=ev.dwell_s))
            stop_pos = profile.sample(ev.t)[0][:, 0]
            in_dwell = (t >= clock) & (t < clock + ev.dwell_s)
            pos[:, in_dwell] = stop_pos[:, None]
            fill |= in_dwell
            clock += ev.dwell_s
            if piece is None:
                continue
            d = float(piece.duration)
            moving_now = (t >= clock) & (t <= clock + d) & ~fill
            tt = np.clip(t[moving_now] - clock, 0.0, d)
            pos[:, moving_now] = piece(tt).T
            vel[:, moving_now] = piece(tt, 1).T
            acc[:, moving_now] = piece(tt, 2).T
            fill |= moving_now
            clock += d
        # The closing sample is the start one cycle on.
        pos[:, -1] = pos[:, 0] + profile.winding
        vel[:, -1] = vel[:, 0]
        acc[:, -1] = acc[:, 0]
        out = CycleProfile(t=t, pos=pos, vel=vel, acc=acc, events=tuple(new_events))
        vel_peak = np.abs(vel).max()
        acc_peak = np.abs(acc).max()
        jerk = np.abs(np.diff(acc, axis=1) / np.diff(t)).max()
        if vel_peak <= limits.max_velocity and acc_peak <= limits.max_acceleration and jerk <= limits.max_jerk:
            return out
        if vel_peak > limits.max_velocity:
            vel_limit *= SAFETY * limits.max_velocity / vel_peak
        if acc_peak > limits.max_acceleration:
            acc_limit *= SAFETY * limits.max_acceleration / acc_peak
        if jerk > limits.max_jerk:
            acc_limit *= max(0.3, 0.9 * np.sqrt(limits.max_jerk / jerk))
    raise LimitError(f'time scaling: no timing within the limits after {max_rounds} rounds (last peaks: '
                     f'{vel_peak:.3g} rad/s, {acc_peak:.3g} rad/s^2, {jerk:.3g} rad/s^3)')



def row(name: str, base: CycleProfile, mech: Any, limits: ServoLimits) -> dict[str, Any]:
    drive = drive_model(mech)
    out: dict[str, Any] = dict(mechanism=name, limits=[limits.max_velocity, limits.max_acceleration, limits.max_jerk])
    t = time.perf_counter()
    try:
        old = legacy_time_optimal(base, limits)
        out['before_cycle_s'] = old.cycle_s
    except LimitError as exc:
        out['before_cycle_s'] = None
        out['before_error'] = str(exc)
    out['before_wall_s'] = time.perf_counter() - t
    t = time.perf_counter()
    new = timescale.time_optimal(base, limits, drive=drive)
    out['after_wall_s'] = time.perf_counter() - t
    check_profile(new, limits)
    out['after_cycle_s'] = new.cycle_s
    out['bound_cycle_s'] = timescale.time_optimal_bound(base, limits, drive)
    out['torques'] = drive.torque_check(new.t, new.pos, new.vel, new.acc)
    out['binding'] = timescale.throughput_report(new, limits, drive)['binding']
    return out


def plot_torque_speed(cases: list[tuple[str, CycleProfile, Any, ServoLimits]], out: Path) -> None:
    """Torque against speed of both cranks over the cycle, on the servo's curves (crank side)."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(cases), figsize=(6 * len(cases), 4.5), sharey=True)
    for ax, (title, base, mech, limits) in zip(np.atleast_1d(axes), cases, strict=True):
        drive = drive_model(mech)
        prof = timescale.time_optimal(base, limits, drive=drive)
        tau = drive.drive_torques(prof.pos, prof.vel, prof.acc)
        sp = np.linspace(0.0, 1.1 * max(limits.max_velocity, np.abs(prof.vel).max()), 200)
        srv = drive.servo
        ax.plot(sp, srv.peak_at(sp), 'k-', label='peak (curve)')
        ax.plot(sp, srv.peak_at(sp) * (1 - srv.torque_margin), 'k--', label=f'peak less {srv.torque_margin:.0%} margin')
        ax.plot(sp, srv.continuous_at(sp), 'k:', label='continuous')
        for j, name in enumerate(('crank AB', 'crank FE')):
            ax.plot(np.abs(prof.vel[j]), np.abs(tau[j]), '.', ms=2, label=f'{name} over the cycle')
        rms = drive.torque_check(prof.t, prof.pos, prof.vel, prof.acc)['rms_torque_nm']
        ax.set_title(f'{title}: {prof.cycle_s:.2f} s, {120 / prof.cycle_s:.1f} packages/min\n'
                     f'caps {limits.max_velocity:g} rad/s, {limits.max_acceleration:g} rad/s^2, '
                     f'{limits.max_jerk:g} rad/s^3; RMS {rms[0]:.1f}, {rms[1]:.1f} N m', fontsize=9)
        ax.set_xlabel('crank speed |omega| (rad/s)')
        ax.grid(alpha=0.3)
    np.atleast_1d(axes)[0].set_ylabel('torque at the crank |tau| (N m)')
    np.atleast_1d(axes)[0].legend(fontsize=8, loc='upper right')
    fig.suptitle(f'{srv.name}: torque against speed over the double cycle (gearbox output)', fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def _commit() -> str:
    return subprocess.run(['git', 'rev-parse', '--short', 'HEAD'], capture_output=True, text=True,
                          cwd=Path(__file__).resolve().parent).stdout.strip()


def main() -> None:
    t = time.perf_counter()
    synth = run_request(CellRequest(cycle_s=None))
    synth_wall = time.perf_counter() - t
    paper = paper_state(CellRequest(cycle_s=12.0), shipped_config('paper_mechanism.yaml'))
    # The synthesised mechanism's cell profile at the paper's 12 s: the retimings' common input.
    m = synth['mechanism']
    path = load_points(default_points_file())
    cp, _ = profile_for_mechanism(path, doc_mechanism(synth), int(m['branch_ab']), int(m['branch_fe']),
                                  CellRequest(cycle_s=12.0).profile_settings())
    prof12 = cycle_profile(path, cp)
    cases = [('paper Table 11', doc_profile(paper), doc_mechanism(paper)), ('synthesised (default run)', prof12,
                                                                           doc_mechanism(synth))]
    rows = [row(name, base, mech, lim) for name, base, mech in cases for lim in CAPS]
    print(f'servo: {drive_model(cases[0][2]).servo.name}; default synthesis {synth_wall:.1f} s, '
          f'its auto cycle {synth["cycle_s"]:.3f} s')
    print('| mechanism | caps (rad/s, rad/s^2, rad/s^3) | before (s) | pkg/min | after (s) | pkg/min | bound (s) '
          '| after / bound | peak torque use | RMS / continuous | max motor rpm | limits at >= 90 % (share of moving '
          'time) |')
    print('|---|---|---|---|---|---|---|---|---|---|---|---|')
    for r in rows:
        b = r['before_cycle_s']
        tq = r['torques']
        bind = ', '.join(f'{k} {100 * v:.0f} %' for k, v in r['binding'].items() if v > 0.005) or 'none'
        print(f"| {r['mechanism']} | {', '.join(f'{x:g}' for x in r['limits'])} | "
              f"{f'{b:.3f}' if b else 'fails'} | {f'{120 / b:.1f}' if b else '-'} | {r['after_cycle_s']:.3f} | "
              f"{120 / r['after_cycle_s']:.1f} | {r['bound_cycle_s']:.3f} | "
              f"{r['after_cycle_s'] / r['bound_cycle_s']:.3f} | "
              f"{max(tq['peak_use']):.2f} | {max(tq['rms_use']):.2f} | {max(tq['max_motor_rpm']):.0f} | {bind} |")
    OUT.parent.mkdir(exist_ok=True)
    OUT.write_text(json.dumps(dict(machine=platform.platform(), processor=platform.processor(),
                                   python=platform.python_version(), date=time.strftime('%Y-%m-%d'),
                                   commit=_commit(), synthesis_auto_cycle_s=synth['cycle_s'], rows=rows), indent=2)
                   + '\n')
    print(f'wrote {OUT}')
    img = Path(__file__).resolve().parents[1] / 'docs' / 'img' / 'torque_speed.png'
    name, base, mech = cases[0]
    plot_torque_speed([(name, base, mech, CAPS[0]), (name, base, mech, CAPS[2])], img)
    print(f'wrote {img}')


if __name__ == '__main__':
    main()
