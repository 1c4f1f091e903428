"""The largest following error of a recorded cell run: each joint_states position against the
setpoint stream (the first point of every recorded JointTrajectory, interpolated to the
feedback's stamp), and the longest gap between setpoint stamps.

    .venv/bin/python bench/recording_following.py x.mcap

The recording needs the whole stream: `packing_cell --record x.mcap --record-args '--setpoints whole'`.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np
from mcap_ros2.reader import read_ros2_messages


def stamp(s: object) -> float:
    return float(s.sec) + float(s.nanosec) * 1e-9  # type: ignore[attr-defined]


def following(path: str) -> dict[str, object]:
    js: list[list[float]] = []
    sp: list[list[float]] = []
    for m in read_ros2_messages(path):
        topic = m.channel.topic
        if topic.endswith('/joint_states'):
            js.append([stamp(m.ros_msg.header.stamp), *m.ros_msg.position])
        elif topic.endswith('/joint_trajectory') and m.ros_msg.points:
            p = m.ros_msg.points[0]
            sp.append([stamp(m.ros_msg.header.stamp) + stamp(p.time_from_start), *p.positions])
    if len(js) < 2 or len(sp) < 2:
        raise SystemExit(f'{path}: needs joint_states and the whole setpoint stream (got {len(js)}, {len(sp)})')
    fb, st = np.array(js), np.array(sp)
    err = [np.interp(fb[:, 0], st[:, 0], st[:, 1 + k]) - fb[:, 1 + k] for k in (0, 1)]
    return dict(file=path, joint_states=len(fb), setpoints=len(st),
                max_following_error_rad=[float(np.abs(e).max()) for e in err],
                p99_following_error_rad=[float(np.percentile(np.abs(e), 99)) for e in err],
                longest_setpoint_gap_ms=float(np.diff(st[:, 0]).max() * 1e3))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('recordings', nargs='+')
    args = ap.parse_args(argv)
    for f in args.recordings:
        print(json.dumps(following(f)))
    return 0


if __name__ == '__main__':
    sys.exit(main())
