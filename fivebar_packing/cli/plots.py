"""PNG plots of a synthesis result (matplotlib, Agg backend: no display needed)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use('Agg')
import matplotlib.pyplot as plt
import numpy as np

# Fixed margins for the figures of every run (what tight_layout gives them, with room for longer
# tick labels): tight_layout renders the whole figure once more before the PNG's own render, a
# fifth of fivebar-synth run's plotting time.
FRONTS_MARGINS = dict(left=0.065, right=0.985, bottom=0.12, top=0.925, wspace=0.17)
PROFILES_MARGINS = dict(left=0.07, right=0.985, bottom=0.075, top=0.955, wspace=0.16, hspace=0.1)
PATH_MARGINS = dict(left=0.1, right=0.98, bottom=0.03, top=0.97)


def _save(fig: Any, path: Path, margins: dict[str, float] | None = None) -> Path:
    if margins is None:
        fig.tight_layout()
    else:
        fig.subplots_adjust(**margins)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _front(ax: Any, stage: dict[str, Any], rows: list[dict[str, Any]], title: str, f1: str, f2: str) -> None:
    F = np.array([p['f'] for p in stage['pareto']])
    ax.scatter(F[:, 0], F[:, 1], s=12, c='tab:blue', label='our Pareto front')
    g = stage['gra_c_best']
    ax.scatter(*F[g], s=90, marker='s', facecolors='none', edgecolors='tab:orange', label='GRA-C pick')
    sel = stage['selected']
    ax.scatter(*F[sel], s=140, marker='*', c='tab:red', label='selected (requirements met)')
    for r in rows:
        ax.scatter(*r['f'], s=40, marker='x', c='k')
        ax.annotate(r['name'].replace('_', ' '), r['f'], fontsize=7, xytext=(4, 4), textcoords='offset points')
    ax.scatter([], [], marker='x', c='k', label='paper (our objectives)')
    ax.set_xlabel(f1)
    ax.set_ylabel(f2)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)


def plot_fronts(res: dict[str, Any], comp: dict[str, Any], out: Path) -> Path:
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8))
    _front(axes[0], res['stage1'], comp['stage1_rows'], 'Stage 1: trajectory realisation',
           'f1 = max |dtheta1| (rad)', 'f2 = L1 + L2 (mm)')
    _front(axes[1], res['stage2'], comp['stage2_rows'], 'Stage 2: compensation (paper rows on its own pivot)',
           'f1 = max |dtheta5| (rad)', 'f2 = L3 + L4 + L5 + L6 (mm)')
    return _save(fig, out / 'pareto_fronts.png', FRONTS_MARGINS)


def plot_profiles(res: dict[str, Any], out: Path) -> Path:
    prof = res['profile']
    pts = res['points']
    t = np.array(prof['t'])
    fig, axes = plt.subplots(3, 2, figsize=(12, 8), sharex=True)
    for col, (name, th, om, al) in enumerate([('theta1 (crank AB)', 'theta1', 'omega1', 'alpha1'),
                                              ('theta5 (crank FE)', 'theta5', 'omega5', 'alpha5')]):
        axes[0, col].plot(t, prof[th], lw=1.2)
        key = np.array(pts['key'])
        pt = np.array(pts['t'])
        ang = np.array(pts[th])
        axes[0, col].scatter(pt[key], ang[key], s=14, c='tab:red', zorder=3, label='key points')
        axes[0, col].scatter(pt[~key], ang[~key], s=8, c='k', zorder=3, label='secondary points')
        axes[0, col].set_ylabel('angle (rad)')
        axes[0, col].set_title(name)
        axes[0, col].legend(fontsize=7)
        axes[1, col].plot(t, prof[om], lw=1.0, c='tab:green')
        axes[1, col].set_ylabel('velocity (rad/s)')
        axes[2, col].plot(t, prof[al], lw=1.0, c='tab:purple')
        axes[2, col].set_ylabel('acceleration (rad/s^2)')
        axes[2, col].set_xlabel(f"time (s), double cycle of {prof['cycle_s']:g} s")
        for ax in axes[:, col]:
            ax.grid(alpha=0.3)
    return _save(fig, out / 'crank_profiles.png', PROFILES_MARGINS)


def plot_path(res: dict[str, Any], rebuilt: np.ndarray, out: Path) -> Path:
    pts = res['points']
    x, y = np.array(pts['x']), np.array(pts['y'])
    key = np.array(pts['key'])
    fig, ax = plt.subplots(figsize=(8, 5.5))
    ax.plot(rebuilt[:, 0], rebuilt[:, 1], lw=1.0, c='tab:blue', label='rebuilt path (forward kinematics)')
    ax.scatter(x[~key], y[~key], s=10, c='k', label='secondary points')
    ax.scatter(x[key], y[key], s=22, c='tab:red', label='key points')
    for name, i in (('P', 0), ('M', pts['place_m']), ('N', pts['place_n'])):
        ax.annotate(name, (x[i], y[i]), fontsize=11, xytext=(6, -12), textcoords='offset points')
    ax.set_aspect('equal')
    ax.set_xlabel('x (mm, paper frame)')
    ax.set_ylabel('y (mm)')
    rmse = res['metrics']['rmse_mm']
    ax.set_title(f'Desired points and rebuilt path (RMSE {rmse:.2f} mm)')
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, out / 'path.png', PATH_MARGINS)


def plot_generated_path(generated: np.ndarray, key: np.ndarray, table2: np.ndarray, crate: tuple[float, float, float],
                        title: str, out: Path) -> Path:
    """A generated desired path against the paper's Table 2, with the crate (x0, x1, rim)."""
    fig, ax = plt.subplots(figsize=(8, 4.8))
    x0, x1, rim = crate
    ax.fill_between([x0, x1], rim - 120, rim, color='0.85', label='crate (below the rim)')
    ax.plot(*table2.T, 'o-', ms=3, lw=0.8, color='tab:gray', label='Table 2')
    ax.plot(*generated.T, '.-', ms=4, lw=1.0, color='tab:blue', label='fivebar-synth path')
    ax.plot(*generated[key].T, 'o', mfc='none', ms=7, color='tab:red', label='key points (generated)')
    ax.set_aspect('equal')
    ax.set_xlabel('x (mm)')
    ax.set_ylabel('y (mm)')
    ax.set_title(title)
    ax.legend(loc='lower right', fontsize=8)
    return _save(fig, out)
