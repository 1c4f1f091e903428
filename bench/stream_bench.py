"""CPU of trajectory_node's process while it streams at the motor rate to a subscriber.

Starts synthesis_node and trajectory_node as processes (config/packing_cell.yaml: 500 Hz, 0.1 s
look-ahead every 5 periods), with a raw subscriber to /fivebar/joint_trajectory and a 125 Hz
joint_states publisher (the CAN bridge's rate) in this process. Once the cell cycles it reads
utime + stime of trajectory_node from /proc/<pid>/stat over --duration s (100 % = one core), and
counts the messages received. The result goes, under --label, into bench/results/stream.json.

  .venv/bin/python bench/stream_bench.py --label after [--duration 20] [--source DIR]

--source runs trajectory_node from another copy of the package (e.g. `git archive HEAD fivebar_packing
| tar -x -C /tmp/before`, then --source /tmp/before) to measure before and after alike.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / 'bench' / 'results' / 'stream.json'

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', str(170 + os.getpid() % 20))

import rclpy  # noqa: E402
from rclpy.context import Context  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import String  # noqa: E402
from trajectory_msgs.msg import JointTrajectory  # noqa: E402


def cpu_s(pid: int) -> float:
    """utime + stime of a process, s."""
    fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def measure(duration: float, source: Path, workdir: Path, timeout: float) -> dict:
    args = ['--ros-args', '--params-file', str(ROOT / 'config' / 'packing_cell.yaml'),
            '-p', f'state_dir:={workdir / "state"}']
    procs = {}
    for name, src in (('synthesis_node', ROOT), ('trajectory_node', source)):
        env = dict(os.environ, PYTHONPATH=f'{src}{os.pathsep}{os.environ.get("PYTHONPATH", "")}')
        procs[name] = subprocess.Popen([sys.executable, '-m', f'fivebar_packing.nodes.{name}', *args], env=env,
                                       cwd=src, stdout=(workdir / f'{name}.log').open('w'),
                                       stderr=subprocess.STDOUT, start_new_session=True)
    ctx = Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node('stream_bench', context=ctx)
    received, states = [0], [{}]
    node.create_subscription(JointTrajectory, '/fivebar/joint_trajectory',
                             lambda _raw: received.__setitem__(0, received[0] + 1),
                             QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE), raw=True)
    node.create_subscription(String, '/fivebar/cycle_state', lambda m: states.__setitem__(0, json.loads(m.data)), 10)
    feedback = node.create_publisher(JointState, '/fivebar/joint_states', 10)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    stop = threading.Event()

    def publish_feedback() -> None:
        msg = JointState(name=['crank_ab', 'crank_fe'], position=[0.0, 0.0], velocity=[0.0, 0.0])
        while not stop.wait(1 / 125):
            feedback.publish(msg)

    feeder = threading.Thread(target=publish_feedback, daemon=True)
    feeder.start()
    try:
        end = time.monotonic() + timeout
        while states[0].get('state') != 'cycling':
            if time.monotonic() > end or any(p.poll() is not None for p in procs.values()):
                raise SystemExit(f'not cycling after {timeout} s; logs in {workdir}')
            ex.spin_once(timeout_sec=0.05)
        pid = procs['trajectory_node'].pid
        c0, n0, w0 = cpu_s(pid), received[0], time.monotonic()
        while time.monotonic() - w0 < duration:
            ex.spin_once(timeout_sec=0.05)
        c1, n1, w1 = cpu_s(pid), received[0], time.monotonic()
    finally:
        stop.set()
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in procs.values():
            try:
                p.wait(5.0)
            except subprocess.TimeoutExpired:
                p.kill()
        ex.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    return dict(cpu_percent=round(100 * (c1 - c0) / (w1 - w0), 1), received_hz=round((n1 - n0) / (w1 - w0), 1),
                duration_s=round(w1 - w0, 1), state=states[0].get('state'))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--label', required=True, help='the key in bench/results/stream.json (e.g. before, after)')
    ap.add_argument('--duration', type=float, default=20.0, help='measured stretch, s')
    ap.add_argument('--source', type=Path, default=ROOT, help="trajectory_node's fivebar_packing: its folder")
    ap.add_argument('--timeout', type=float, default=180.0, help='give up if the cell is not cycling by then, s')
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix='stream_bench_'))
    result = measure(args.duration, args.source.resolve(), tmp, args.timeout)
    shutil.rmtree(tmp, ignore_errors=True)  # kept when it failed: the nodes' logs
    result.update(source=str(args.source), command=' '.join(sys.argv), host=platform.node(),
                  cpus=os.cpu_count(), loadavg_1min=round(os.getloadavg()[0], 2),
                  time=time.strftime('%Y-%m-%d %H:%M:%S'))
    doc = json.loads(RESULTS.read_text()) if RESULTS.is_file() else {}
    doc[args.label] = result
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(doc, indent=2) + '\n')
    print(json.dumps({args.label: result}, indent=2))
    return 0


if __name__ == '__main__':
    sys.exit(main())
