"""config/nodes.yaml and config/can_bridge.yaml name only parameters the nodes declare, with the
declared types."""

from pathlib import Path

import pytest
import yaml
from rclpy.parameter import Parameter

from fivebar_packing.nodes.can_bridge_node import CanBridgeNode
from fivebar_packing.nodes.synthesis_node import SynthesisNode
from fivebar_packing.nodes.trajectory_node import TrajectoryNode

from .rclpy_harness import Harness

CONFIG_DIR = Path(__file__).resolve().parents[1] / 'config'


def _flatten(doc, prefix=''):
    """ROS parameter files nest dotted names (crank_ab: {node_id: 1} is crank_ab.node_id)."""
    out = {}
    for k, v in doc.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f'{prefix}{k}.'))
        else:
            out[f'{prefix}{k}'] = v
    return out


@pytest.mark.parametrize('file, key, cls', [('nodes.yaml', '/**/synthesis_node', SynthesisNode),
                                            ('nodes.yaml', '/**/trajectory_node', TrajectoryNode),
                                            ('can_bridge.yaml', '/**/can_bridge_node', CanBridgeNode)])
def test_config_matches_declared_parameters(tmp_path, file, key, cls):
    h = Harness()
    try:
        params = _flatten(yaml.safe_load((CONFIG_DIR / file).read_text())[key]['ros__parameters'])
        if 'state_dir' in params:
            params['state_dir'] = str(tmp_path)
        node = h.add(cls(context=h.context, parameter_overrides=[Parameter(k, value=v) for k, v in params.items()]))
        for k, v in params.items():
            assert node.has_parameter(k), k
            assert node.get_parameter(k).value == v, k
    finally:
        h.close()
