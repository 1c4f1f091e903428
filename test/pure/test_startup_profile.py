"""The start-up profile kept in state_dir/startup.json (issue 20): computed once per request,
mechanism, path, servo file and code; a bad or unwritable file costs only the computing."""

import json
import shutil

import pytest

from fivebar_packing.cell import state as cell
from fivebar_packing.config import shipped_config

MECH = shipped_config('paper_mechanism.yaml')


@pytest.fixture
def computed(monkeypatch):
    """paper_state, the real one, counted."""
    calls = []
    real = cell.paper_state

    def counted(req, mechanism_file):
        calls.append(req)
        return real(req, mechanism_file)
    monkeypatch.setattr(cell, 'paper_state', counted)
    return calls


def test_computed_once_then_kept_and_a_bad_file_is_computed_again(tmp_path, computed, caplog):
    req = cell.CellRequest(cycle_s=None)
    (tmp_path / cell.STARTUP_FILE).write_text('{"startup_key": "cut short')
    first, kept = cell.startup_state(req, MECH, tmp_path)
    assert not kept and len(computed) == 1 and 'unusable' in caplog.text
    again, kept = cell.startup_state(req, MECH, tmp_path)
    assert kept and len(computed) == 1
    assert again == first == json.loads((tmp_path / cell.STARTUP_FILE).read_text())
    assert cell.doc_profile(again).cycle_s == first['cycle_s']
    assert sorted(p.name for p in tmp_path.iterdir()) == [cell.STARTUP_FILE]  # no temporary left


def test_an_unwritable_state_dir_only_costs_the_computing(tmp_path, computed, caplog):
    blocked = tmp_path / 'a_file'
    blocked.write_text('not a folder')
    doc, kept = cell.startup_state(cell.CellRequest(cycle_s=None), MECH, blocked)
    assert not kept and len(computed) == 1 and doc['source'] == 'paper Table 11'
    assert 'cannot keep the start-up profile' in caplog.text


def test_the_key_follows_what_the_profile_depends_on(tmp_path):
    base = cell.CellRequest(cycle_s=None)
    key = cell.startup_key(base, MECH)
    assert cell.startup_key(cell.CellRequest(cycle_s=None), MECH) == key
    for other in (cell.CellRequest(cycle_s=12.0), cell.CellRequest(cycle_s=None, dwell_p_s=0.4),
                  cell.CellRequest(cycle_s=None, max_jerk=4000.0)):
        assert cell.startup_key(other, MECH) != key, other
    mech = tmp_path / 'mech.yaml'
    shutil.copy(MECH, mech)
    assert cell.startup_key(base, mech) == key
    mech.write_text(mech.read_text() + '\n# edited\n')
    assert cell.startup_key(base, mech) != key
    points = tmp_path / 'points.yaml'
    shutil.copy(shipped_config('desired_path.yaml'), points)
    assert cell.startup_key(cell.CellRequest(cycle_s=None, points_file=str(points)), MECH) != key  # its name too
