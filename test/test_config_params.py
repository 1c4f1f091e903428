"""config/nodes.yaml names only parameters the nodes declare, with the declared types."""

from pathlib import Path

import pytest
import yaml
from rclpy.parameter import Parameter

from fivebar_packing.nodes.synthesis_node import SynthesisNode
from fivebar_packing.nodes.trajectory_node import TrajectoryNode

from .rclpy_harness import Harness

CONFIG = yaml.safe_load((Path(__file__).resolve().parents[1] / 'config' / 'nodes.yaml').read_text())


@pytest.mark.parametrize('key, cls', [('/**/synthesis_node', SynthesisNode), ('/**/trajectory_node', TrajectoryNode)])
def test_config_matches_declared_parameters(tmp_path, key, cls):
    h = Harness()
    try:
        params = dict(CONFIG[key]['ros__parameters'])
        if 'state_dir' in params:
            params['state_dir'] = str(tmp_path)
        node = h.add(cls(context=h.context, parameter_overrides=[Parameter(k, value=v) for k, v in params.items()]))
        for k, v in params.items():
            assert node.has_parameter(k), k
            assert node.get_parameter(k).value == v, k
    finally:
        h.close()
