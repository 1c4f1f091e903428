"""packing_cell's --namespace and the cell's own folders (issue 20): refusals before anything
starts (exit 2, naming the bad name), and the parameters the nodes end up with."""

import os
from pathlib import Path

import pytest
import rclpy
from rclpy.context import Context

from fivebar_packing.cli import cell as packing_cell
from fivebar_packing.cli import monitor, record, web
from fivebar_packing.config import RUN_ROOT, cell_dir
from fivebar_packing.ros.names import cell_namespace

SHIPPED = Path(__file__).resolve().parents[2] / 'config' / 'packing_cell.yaml'


@pytest.mark.parametrize('given, ns', [('cell2', '/cell2'), ('/cell2', '/cell2'), ('/site/cell_2', '/site/cell_2'),
                                       (' fivebar ', '/fivebar')])
def test_a_good_name_is_made_absolute(given, ns):
    assert cell_namespace(given) == ns


@pytest.mark.parametrize('bad, rule', [('a-b', 'alphanumerics'), ('2cell', 'starts with a number'),
                                       ('/a/', "end with a '/'"), ('/a//b', 'repeated'), ('/', 'root'), ('', 'root')])
def test_a_bad_name_is_refused_with_the_rule(bad, rule):
    with pytest.raises(ValueError, match=rule) as err:
        cell_namespace(bad)
    assert repr(bad) in str(err.value) and '\n' not in str(err.value)


def _refused(main, argv, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    err = capsys.readouterr().err
    assert exit_.value.code == 2, err
    assert 'Traceback' not in err
    return err.strip().splitlines()[-1]


def test_packing_cell_refuses_a_bad_namespace_before_it_starts_anything(capsys, tmp_path):
    logs = tmp_path / 'logs'
    last = _refused(packing_cell.main, ['--namespace', 'cell-2', '--log-dir', str(logs)], capsys)
    assert last.startswith('packing_cell: error: ') and "'cell-2'" in last and 'alphanumerics' in last, last
    assert not logs.exists()  # no node was started
    last = _refused(packing_cell.main, ['--ros-args', '-r', '__ns:=/9'], capsys)
    assert "'/9'" in last, last
    # two names for one cell: neither is guessed
    last = _refused(packing_cell.main, ['--namespace', 'a', '--ros-args', '-r', '__ns:=/b'], capsys)
    assert '--namespace /a' in last and '__ns:=/b' in last, last


def test_packing_cell_refuses_a_bad_domain_id(capsys, monkeypatch):
    monkeypatch.setenv('ROS_DOMAIN_ID', 'seven')
    last = _refused(packing_cell.main, ['--namespace', 'a'], capsys)
    assert 'ROS_DOMAIN_ID' in last and "'seven'" in last, last


def test_the_monitor_the_page_and_the_recorder_refuse_a_bad_namespace(capsys, tmp_path):
    for main, prog in ((monitor.main, 'fivebar-monitor'), (web.main, 'fivebar-web')):
        last = _refused(main, ['--namespace', 'a.b'], capsys)
        assert last.startswith(f'{prog}: error: ') and "'a.b'" in last, last
    out = tmp_path / 'x.mcap'
    last = _refused(record.main, [str(out), '--namespace', 'a.b'], capsys)
    assert "'a.b'" in last and not out.exists(), last


def _state_dir_of(cmd):
    """synthesis_node's state_dir as rcl gives it from that command line (the node not built)."""
    ctx = Context()
    rclpy.init(args=['synthesis_node', *cmd[cmd.index('--ros-args'):]], context=ctx)
    try:
        node = rclpy.create_node('synthesis_node', namespace='fivebar', context=ctx)
        try:
            return node.get_namespace(), node.declare_parameter('state_dir', '').value
        finally:
            node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)


def test_each_cell_gets_its_own_state_dir_unless_the_file_or_the_user_says(tmp_path):
    place = cell_dir('/cell7', 5)
    assert place == RUN_ROOT / 'cell7-domain5'
    own = tmp_path / 'own.yaml'
    own.write_text(f'/**/synthesis_node:\n  ros__parameters:\n    state_dir: "{tmp_path / "file"}"\n')
    other_key = tmp_path / 'other_key.yaml'
    other_key.write_text(f'/cell7/synthesis_node:\n  ros__parameters:\n    state_dir: "{tmp_path / "file"}"\n')
    cli = ['--ros-args', '-p', f'state_dir:={tmp_path / "cli"}']
    cases = [(SHIPPED, [], place / 'state'),  # the shipped file leaves it to packing_cell
             (own, [], tmp_path / 'file'),  # a file of the user's wins
             (other_key, [], tmp_path / 'file'),  # whichever way it names the node
             (own, cli, tmp_path / 'cli'),  # and -p over both
             (SHIPPED, cli, tmp_path / 'cli')]
    for params_file, ros_args, expected in cases:
        defaults = packing_cell.cell_defaults('/cell7', place, place / 'logs', params_file, ros_args)
        cmd = packing_cell.Cell(params_file, ros_args, place / 'logs', defaults=defaults).command('synthesis_node')
        assert _state_dir_of(cmd) == ('/cell7', str(expected)), (params_file.name, ros_args)
        # the start-up line names the same place
        assert packing_cell._given_or(params_file, ros_args, '/cell7', 'synthesis_node', 'state_dir',
                                      place / 'state') == str(expected)
    assert not os.path.exists(place)  # nothing was made there


def test_the_can_log_goes_into_the_cells_log_folder_and_autostart_stays_off(tmp_path):
    place, logs = cell_dir('/cell7', 5), tmp_path / 'logs'
    defaults = packing_cell.cell_defaults('/cell7', place, logs, SHIPPED, [])
    cmd = packing_cell.Cell(SHIPPED, [], logs, defaults=defaults).command('can_bridge_node')
    args = cmd[cmd.index('--ros-args'):]
    assert args[args.index('-p', args.index('--params-file')):][-4:] == \
        ['-p', f'can_log_file:={logs / "can.log"}', '-p', 'autostart:=false']
    off = packing_cell.cell_defaults('/cell7', place, logs, SHIPPED, ['--ros-args', '-p', 'can_log_file:='])
    assert not any(a.startswith('can_log_file') for a in off)  # "" (off) is a choice too
