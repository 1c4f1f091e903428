"""The shipped cell's caps: one set for the three nodes in every shipped parameter file, the one
fivebar-synth times the cycle under, and at least 30 packages a minute within the servo's curve
(issue 19)."""

from __future__ import annotations

import pytest
import yaml

from fivebar_packing.cell import state as cell
from fivebar_packing.config import shipped_config
from fivebar_packing.motion.timescale import packages_per_minute

CAPS = ('max_velocity', 'max_acceleration')


def params(file: str, node: str) -> dict:
    return yaml.safe_load(shipped_config(file).read_text())[f'/**/{node}']['ros__parameters']


def test_the_three_nodes_share_one_set_of_caps_in_every_shipped_file():
    req = cell.shipped_cell_request()
    syn = params('packing_cell.yaml', 'synthesis_node')
    assert (req.max_velocity, req.max_acceleration, req.max_jerk) == (
        syn['max_velocity'], syn['max_acceleration'], syn['max_jerk'])
    for file, node, keys in [('packing_cell.yaml', 'trajectory_node', CAPS + ('max_jerk',)),
                             ('packing_cell.yaml', 'can_bridge_node', CAPS),
                             ('nodes.yaml', 'synthesis_node', CAPS + ('max_jerk',)),
                             ('nodes.yaml', 'trajectory_node', CAPS + ('max_jerk',)),
                             ('can_bridge.yaml', 'can_bridge_node', CAPS)]:
        p = params(file, node)
        assert {k: p[k] for k in keys} == {k: syn[k] for k in keys}, (file, node)
    # the moves keep within the caps, and a quick stop brakes at least as hard as a stop move
    for file in ('packing_cell.yaml', 'nodes.yaml'):
        tr = params(file, 'trajectory_node')
        assert tr['move_max_acceleration'] <= tr['max_acceleration'] and tr['move_max_jerk'] <= tr['max_jerk']
    for file in ('packing_cell.yaml', 'can_bridge.yaml'):
        assert params(file, 'can_bridge_node')['quick_stop_deceleration'] >= \
            params('packing_cell.yaml', 'trajectory_node')['move_max_acceleration']


def test_the_calibration_gear_is_the_servo_models():
    """config/servo.yaml's gearbox is the drives' calibration too: with 1:1 the targets came in
    counts ten times coarser than the motor's encoder gives, and each count's step asked the
    simulated load for a burst of torque past the curve."""
    gear = yaml.safe_load(shipped_config('servo.yaml').read_text())['servo']['gear_ratio']
    for file in ('packing_cell.yaml', 'can_bridge.yaml'):
        p = params(file, 'can_bridge_node')
        assert p['crank_ab']['gear_ratio'] == p['crank_fe']['gear_ratio'] == gear, file


def test_the_shipped_cell_packs_30_a_minute_within_the_servo_curve():
    doc = cell.paper_state(cell.shipped_cell_request(), shipped_config('paper_mechanism.yaml'))
    profile = cell.doc_profile(doc)
    assert packages_per_minute(profile) >= 30.0, profile.cycle_s
    drive = doc['metrics']['drive']
    assert drive['within'], drive


def test_a_bad_cell_file_is_refused_naming_it(tmp_path):
    f = tmp_path / 'cell.yaml'
    f.write_text(yaml.safe_dump({'/**/synthesis_node': {'ros__parameters': {'max_velocity': 'fast'}}}))
    with pytest.raises(ValueError, match=r'cell\.yaml: synthesis_node parameters'):
        cell.shipped_cell_request(f)
    f.write_text(yaml.safe_dump({'/**/synthesis_node': {'ros__parameters': {'max_velocity': -1.0}}}))
    with pytest.raises(ValueError, match=r'cell\.yaml: synthesis_node parameters: max_velocity must be positive'):
        cell.shipped_cell_request(f)
