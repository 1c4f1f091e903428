"""The operator page's ROS-free parts: the plot's pairing and downsampling, the frames, the scene,
and who may command (web.view, web.access)."""

import json
import math

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from fivebar_packing.cell.scene import linkage_pose, path_doc
from fivebar_packing.config import shipped_config
from fivebar_packing.linkage.kinematics import mechanism_from_dict
from fivebar_packing.linkage.path import default_points_file, load_points
from fivebar_packing.web.access import (
    MIN_TOKEN_CHARS,
    TOKEN_ENV,
    TOKEN_FILE_ENV,
    Access,
    TokenError,
    is_loopback,
    load_token,
    parse_http,
)
from fivebar_packing.web.view import MAX_WAIT_S, SAMPLE_COLUMNS, CellView, PlotJoiner

TOKEN = 'k3y-for-the-page-0123456789'


def _mechanism_doc():
    mech = yaml.safe_load(shipped_config('paper_mechanism.yaml').read_text())['mechanism']
    return {'mechanism': mech, 'desired_path': path_doc(load_points(default_points_file())), 'cycle_s': 12.0}


# -- the plot ------------------------------------------------------------------------------------
def test_feedback_is_paired_with_the_setpoint_at_its_own_time_and_downsampled():
    j = PlotJoiner(plot_dt=0.02)
    t0 = 1000.0
    for k in range(101):  # setpoints every 10 ms over 1 s: ab = t - t0, fe = -2 (t - t0)
        t = t0 + 0.01 * k
        if j.wants_setpoint(t):
            j.setpoint(t, t - t0, -2 * (t - t0))
    for k in range(125):  # feedback at 125 Hz, lagging 5 mrad on ab
        t = t0 + 0.008 * k
        j.feedback(t, t - t0 - 0.005, -2 * (t - t0))
    j.flush(t0 + 1.0)
    rows = j.since(0)
    t = np.array([r[0] for r in rows])
    # one sample per 20 ms at most, none lost between
    assert np.all(np.diff(t) >= 0.02 - 1e-9) and np.all(np.diff(t) <= 0.024 + 1e-9), np.diff(t)
    err_ab = np.array([r[SAMPLE_COLUMNS.index('err_ab')] for r in rows])
    err_fe = np.array([r[SAMPLE_COLUMNS.index('err_fe')] for r in rows])
    assert np.allclose(err_ab, 0.005, atol=1e-6) and np.allclose(err_fe, 0.0, atol=1e-6)
    assert j.since(j.seq) == [] and len(j.since(j.seq - 3)) == 3


def test_a_sample_waits_for_its_setpoint_then_goes_without_one():
    j = PlotJoiner()
    j.setpoint(10.0, 1.0, 2.0)
    j.feedback(10.05, 0.9, 1.9)  # after the newest setpoint: may still come
    j.flush(10.06)
    assert j.since(0) == []
    j.setpoint(10.1, 1.1, 2.1)
    j.flush(10.1)
    (row,) = j.since(0)
    assert row[1:3] == pytest.approx([1.05, 2.05])
    j.feedback(10.2, 1.0, 2.0)  # the stream stopped
    j.flush(10.2 + MAX_WAIT_S + 0.01)
    last = j.since(1)
    assert len(last) == 1 and last[0][1] is None and last[0][5] is None and last[0][3] == 1.0


def test_a_clock_that_goes_back_starts_the_setpoints_again():
    j = PlotJoiner()
    j.setpoint(100.0, 1.0, 1.0)
    j.setpoint(5.0, 2.0, 2.0)
    assert j.wants_setpoint(4.0)
    j.feedback(5.0, 2.0, 2.0)
    j.flush(5.0)
    assert j.since(0)[0][1:3] == [2.0, 2.0]


def test_since_gives_the_samples_after_a_number_in_order_over_a_full_window():
    """since(seq) reads from the newest end: the same rows as a scan of the whole window, for a
    number before the window, inside it, at its end and past it."""
    j = PlotJoiner(plot_dt=0.02, window_s=1.0)  # 50 samples kept
    for k in range(400):
        t = 0.01 * k
        j.setpoint(t, math.sin(t), math.cos(t))
        j.feedback(t, math.sin(t) - 0.01, math.cos(t))
        if k % 7 == 0:
            j.flush(t)
    j.flush(10.0)
    assert len(j.samples) == 50 and j.seq > 50
    for seq in (-1, 0, j.seq - 50, j.seq - 17, j.seq - 1, j.seq, j.seq + 5):
        assert j.since(seq) == [s.row() for n, s in j.samples if n > seq]


# -- frames and the scene ----------------------------------------------------------------------
def test_frame_draws_the_linkage_at_the_fed_back_angles_over_the_scene():
    view = CellView()
    doc = _mechanism_doc()
    view.take_mechanism(doc)
    assert view.scene_version == 1 and view.scene_error == ''
    scene = view.scene
    path = load_points(default_points_file())
    assert scene['points']['P'] == pytest.approx(path.xy[0].tolist(), abs=0.01)
    assert scene['points']['M'] == pytest.approx(path.xy[path.place_m].tolist(), abs=0.01)
    assert scene['points']['N'] == pytest.approx(path.xy[path.place_n].tolist(), abs=0.01)
    assert scene['coupler'] == []  # no profile yet
    view.take_profile(np.array([np.linspace(0, 1, 50), np.linspace(0, -1, 50)]))
    assert view.scene_version == 2 and len(view.scene['coupler']) > 10
    view.take_feedback(50.0, 0.3, -0.4)
    status = {'state': 'cycling', 'bridge': 'following', 'packages_placed': 7, 'cycles': 3, 'crate_fill': 7,
              'crate_capacity': 20, 'last_fault': 'crank_fe: EMCY 0x8611', 'last_fault_time': 0.0,
              'motor_rate_hz': 499.96, 'stream_rate_hz': 500.0, 'silent': []}
    frame = view.frame(status, 0, wall_now=50.0)
    json.dumps(frame, allow_nan=False)  # what the server sends
    pose = linkage_pose(mechanism_from_dict(doc['mechanism']), 0.3, -0.4)
    assert frame['linkage']['C'] == pytest.approx(pose.C.tolist(), abs=0.01)
    assert frame['fault'] == {'reason': 'crank_fe: EMCY 0x8611', 'time': '1970-01-01T00:00:00+00:00'}
    assert (frame['state'], frame['packages'], frame['crate_fill'], frame['crate_capacity']) == ('cycling', 7, 7, 20)
    assert view.frame(dict(status, last_fault='none'), 0)['fault'] is None


def test_a_malformed_mechanism_keeps_the_last_scene_and_says_why():
    view = CellView()
    view.take_mechanism(_mechanism_doc())
    good = view.scene
    view.take_mechanism({'mechanism': {'xA': 1.0}, 'desired_path': {}})
    assert view.scene is good and 'mechanism message unusable' in view.scene_error
    assert view.frame({}, 0)['scene_error'] == view.scene_error


def test_a_pose_that_does_not_assemble_is_drawn_without_nan():
    view = CellView()
    view.take_mechanism(_mechanism_doc())
    for a, b in ((0.0, math.pi), (2.0, 5.0), (1.0, -2.5)):
        view.take_feedback(1.0, a, b)
        json.dumps(view.frame({}, 0), allow_nan=False)


# -- who may command -----------------------------------------------------------------------------
@pytest.mark.parametrize('host, loopback', [
    ('127.0.0.1', True), ('127.5.0.1', True), ('::1', True), ('[::1]', True), ('localhost', True),
    ('LOCALHOST', True), ('0.0.0.0', False), ('::', False), ('192.168.1.10', False), ('cell.example', False),
    ('', False)])
def test_loopback_is_127_8_and_ipv6_one_and_localhost(host, loopback):
    assert is_loopback(host) is loopback


def test_parse_http_names_what_is_wrong():
    assert parse_http('127.0.0.1:8080') == ('127.0.0.1', 8080)
    assert parse_http('[::1]:0') == ('::1', 0)
    for bad in ('127.0.0.1', ':80', 'host:', 'host:65536', 'host:-1', 'host:8o', 'host:\u0663'):
        with pytest.raises(ValueError, match='HOST:PORT'):
            parse_http(bad)


def test_the_token_comes_from_the_environment_or_a_file(tmp_path):
    assert load_token({}) is None
    assert load_token({TOKEN_ENV: TOKEN}) == TOKEN
    f = tmp_path / 'token'
    f.write_text(TOKEN + '\n# the rest is not read\n')
    assert load_token({TOKEN_FILE_ENV: str(f)}) == TOKEN
    with pytest.raises(TokenError, match='set one'):
        load_token({TOKEN_ENV: TOKEN, TOKEN_FILE_ENV: str(f)})
    with pytest.raises(TokenError, match='cannot read'):
        load_token({TOKEN_FILE_ENV: str(tmp_path / 'missing')})
    (tmp_path / 'empty').write_text('')
    with pytest.raises(TokenError, match='empty'):
        load_token({TOKEN_FILE_ENV: str(tmp_path / 'empty')})
    with pytest.raises(TokenError, match=str(MIN_TOKEN_CHARS)):
        load_token({TOKEN_ENV: 'short'})


def _headers(host='127.0.0.1:8080', **more):
    return {'Host': host, **more}


def test_loopback_commands_need_no_token_but_refuse_other_sites():
    a = Access('127.0.0.1', None)
    assert a.check(_headers()) is None
    assert a.check(_headers('localhost:8080', Origin='http://localhost:8080')) is None
    assert a.check(_headers(Origin='http://evil.example')).status == 403  # cross-site request
    assert a.check(_headers('evil.example:8080', Origin='http://evil.example:8080')).status == 403  # rebinding


def test_off_loopback_commands_refuse_without_the_token():
    ro = Access('0.0.0.0', None)
    assert not ro.commands_enabled and 'read-only' in ro.describe()
    assert ro.check(_headers('10.0.0.5:8080')).status == 403
    assert ro.check(_headers('10.0.0.5:8080', Authorization=f'Bearer {TOKEN}')).status == 403
    a = Access('0.0.0.0', TOKEN)
    assert a.check(_headers('10.0.0.5:8080')).status == 401
    assert a.check(_headers('10.0.0.5:8080', Authorization='Bearer wrong')).status == 401
    assert a.check(_headers('10.0.0.5:8080', Authorization=TOKEN)).status == 401  # no scheme
    assert a.check(_headers('10.0.0.5:8080', Authorization=f'Bearer {TOKEN}')) is None
    assert a.check(_headers('10.0.0.5:8080', Authorization=f'bearer {TOKEN}')) is None
    # a token set on loopback is required there too
    assert Access('127.0.0.1', TOKEN).check(_headers()).status == 401


_text = st.text(st.characters(codec='latin-1'), max_size=60)


@settings(max_examples=300, derandomize=True, deadline=None)
@given(host=st.sampled_from(['127.0.0.1', '0.0.0.0', '::1']), token=st.sampled_from([None, TOKEN]),
       headers=st.dictionaries(st.sampled_from(['Host', 'Origin', 'Authorization', 'X-Other']),
                               st.one_of(_text, st.just(f'Bearer {TOKEN}'), st.just('[::1'),
                                         st.just('http://[x')), max_size=4))
def test_any_headers_get_a_decision_and_only_the_token_opens_off_loopback(host, token, headers):
    a = Access(host, token)
    refusal = a.check(headers)
    assert refusal is None or refusal.status in (401, 403)
    if refusal is None and (token is not None or not a.loopback):
        assert headers.get('Authorization', '').split(' ', 1)[-1].strip() == TOKEN
