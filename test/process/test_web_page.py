"""The operator page (fivebar-web) from outside: its refusals and a bounded fuzz of its endpoints
against the real process, and the page itself in headless Debian chromium against a running
simulated cell (issue 17, done list items 3 and 7).

The browser is /usr/bin/chromium (Debian's package; scripts/test installs it), driven by
playwright with executable_path: nothing is downloaded.
"""

import http.client
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ..support.domains import process_domain
from ..support.rclpy_harness import outside_client, spin_for, stop_process

ROOT = Path(__file__).resolve().parents[2]
CHROMIUM = Path('/usr/bin/chromium')
TOKEN = 'fuzz-test-token-0123456789abcdef'
COMMANDS = ('start', 'stop', 'resume', 'recover')


def _env(offset, **more):
    env = {k: v for k, v in os.environ.items() if not k.startswith('FIVEBAR_WEB_TOKEN')}
    return dict(env, ROS_DOMAIN_ID=process_domain(offset), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
                PYTHONPATH=str(ROOT), **more)


def _wait_line(path, pattern, proc, timeout=60.0):
    """The first match of pattern in the file a process writes; fails on a hang or an early exit."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        text = path.read_text(errors='replace') if path.exists() else ''
        m = re.search(pattern, text)
        if m:
            return m
        assert proc.poll() is None, f'exited with {proc.returncode}:\n{text[-3000:]}'
        time.sleep(0.1)
    raise AssertionError(f'no {pattern!r} after {timeout} s:\n{path.read_text(errors="replace")[-3000:]}')


def _start_web(tmp_path, name, env, http):
    out = tmp_path / f'{name}.out'
    with out.open('w') as f:
        proc = subprocess.Popen([sys.executable, '-m', 'fivebar_packing.cli.web', '--http', http], env=env,
                                stdout=f, stderr=subprocess.STDOUT, start_new_session=True)
    port = int(_wait_line(out, r'fivebar-web: serving http://\S+:(\d+)/', proc).group(1))
    return proc, port, out


def _request(port, method, path, body=b'', headers=None, timeout=10.0):
    conn = http.client.HTTPConnection('127.0.0.1', port, timeout=timeout)
    try:
        conn.request(method, path, body=body, headers=headers or {})
        r = conn.getresponse()
        data = r.read()
        return r.status, data
    finally:
        conn.close()


def _command(port, name, token=None, **more):
    headers = {'Content-Type': 'application/json', **more}
    if token:
        headers['Authorization'] = f'Bearer {token}'
    status, data = _request(port, 'POST', f'/api/command/{name}', b'{}', headers)
    return status, json.loads(data)


def test_off_loopback_commands_refuse_without_the_token_and_the_server_survives_a_fuzz(tmp_path):
    # read-only: bound off loopback with no token, every command is refused, token or not
    ro, port, out = _start_web(tmp_path, 'readonly', _env(40), '0.0.0.0:0')
    try:
        assert 'read-only' in out.read_text()
        for name in COMMANDS:
            assert _command(port, name)[0] == 403
            assert _command(port, name, TOKEN)[0] == 403
        status, data = _request(port, 'GET', '/api/state')
        assert status == 200 and json.loads(data)['meta']['commands_enabled'] is False
    finally:
        stop_process(ro)
    assert ro.returncode == 0, out.read_text()

    # a token that cannot be used stops the page before it serves, naming the variable
    bad = subprocess.run([sys.executable, '-m', 'fivebar_packing.cli.web', '--http', '0.0.0.0:0'],
                         env=_env(40, FIVEBAR_WEB_TOKEN_FILE=str(tmp_path / 'missing')), capture_output=True,
                         text=True, timeout=60)
    assert bad.returncode == 2 and 'FIVEBAR_WEB_TOKEN_FILE' in bad.stderr, bad.stderr

    token_file = tmp_path / 'token'
    token_file.write_text(TOKEN + '\n')
    web, port, out = _start_web(tmp_path, 'token', _env(40, FIVEBAR_WEB_TOKEN_FILE=str(token_file)), '0.0.0.0:0')
    try:
        for name in COMMANDS:
            assert _command(port, name)[0] == 401
            assert _command(port, name, 'wrong-token-wrong-token')[0] == 401
        # the right token gets through to the service, which is not there (no cell runs)
        status, answer = _command(port, 'stop', TOKEN)
        assert status == 503 and answer['success'] is False and 'not available' in answer['message'], answer
        # malformed requests: 4xx, each with its reason
        assert _request(port, 'POST', '/api/command/nope', b'{}', {'Content-Type': 'application/json'})[0] == 404
        assert _request(port, 'GET', '/api/command/stop')[0] == 405
        auth = {'Authorization': f'Bearer {TOKEN}'}
        assert _request(port, 'POST', '/api/command/stop', b'{}', {'Content-Type': 'text/plain', **auth})[0] == 415
        assert _request(port, 'POST', '/api/command/stop', b'{', {'Content-Type': 'application/json', **auth})[0] \
            == 400
        assert _request(port, 'POST', '/api/command/stop', b'{"x": 1}',
                        {'Content-Type': 'application/json', **auth})[0] == 400
        assert _request(port, 'POST', '/api/command/stop', b'{}' + b' ' * 5000,
                        {'Content-Type': 'application/json', **auth})[0] == 413
        assert _request(port, 'GET', '/api/state?since=-1')[0] == 400
        assert _request(port, 'GET', '/static/../setup.py')[0] in (403, 404)

        _fuzz(port)

        # the stream's decimated copy is followed only while a page is updated (and 5 s after), not
        # otherwise; the 500 Hz stream itself never
        with outside_client(_env(40)['ROS_DOMAIN_ID']) as (node, ex):
            def web_reads(topic):
                return any(i.node_name == 'fivebar_web' for i in node.get_subscriptions_info_by_topic(topic))

            def web_reads_stream():
                assert not web_reads('/fivebar/joint_trajectory'), 'the page takes the 500 Hz stream'
                return web_reads('/fivebar/joint_trajectory/decimated')
            assert spin_for(ex, 30.0, lambda: not web_reads_stream()), 'the stream is read with no page open'
            assert _request(port, 'GET', '/api/state')[0] == 200
            assert spin_for(ex, 30.0, web_reads_stream), 'a page is open but the stream is not read'
            assert spin_for(ex, 30.0, lambda: not web_reads_stream()), 'the stream is still read 30 s on'

        # alive, and as strict as before
        assert web.poll() is None, out.read_text()[-3000:]
        assert _request(port, 'GET', '/api/state')[0] == 200
        assert _command(port, 'start')[0] == 401
        assert _command(port, 'start', TOKEN)[0] == 503
    finally:
        stop_process(web)
    assert web.returncode == 0, out.read_text()[-3000:]
    assert 'Traceback' not in out.read_text(), out.read_text()[-3000:]


_PATHS = st.one_of(
    st.sampled_from(['/', '/api/state', '/api/scene', '/api/events', '/static/app.js', '/static/vendor/',
                     '/api/command/', *(f'/api/command/{c}' for c in COMMANDS)]),
    st.builds(lambda a, b: a + b, st.sampled_from(['/api/command/', '/static/', '/api/state?since=', '/']),
              st.text(st.characters(min_codepoint=33, max_codepoint=126), max_size=40)),
)
_HEADERS = st.dictionaries(
    st.sampled_from(['Content-Type', 'Authorization', 'Origin', 'Host', 'Accept', 'X-Junk']),
    st.one_of(st.sampled_from(['application/json', 'text/plain', f'Bearer {TOKEN[:-1]}', 'Bearer ', 'http://x',
                               '', '[::1']),
              st.text(st.characters(min_codepoint=32, max_codepoint=126), max_size=40)),
    max_size=4)


METHODS = ['GET', 'POST', 'PUT', 'DELETE', 'HEAD', 'OPTIONS', 'PATCH', 'TRACE', 'FOO']


def _fuzz(port):
    """A bounded, seeded fuzz: parsed requests with odd methods, paths, headers and bodies, and raw
    bytes that are no HTTP at all. Every answer is a 2xx-4xx (never a 5xx), or a closed connection
    for bytes that are no request."""
    seen = {}

    @settings(max_examples=250, derandomize=True, deadline=None, database=None,
              suppress_health_check=list(HealthCheck))
    @given(method=st.one_of(st.just('POST'), st.sampled_from(METHODS)),
           path=_PATHS, headers=_HEADERS, body=st.one_of(st.just(b'{}'), st.binary(max_size=300)),
           raw=st.one_of(st.none(), st.binary(min_size=1, max_size=200)))
    def one(method, path, headers, body, raw):
        if raw is not None:
            with socket.create_connection(('127.0.0.1', port), timeout=10.0) as s:
                s.sendall(raw + b'\r\n\r\n')
                s.shutdown(socket.SHUT_WR)
                reply = s.recv(64)
            if reply:
                status = int(reply.split(b' ')[1]) if reply.startswith(b'HTTP/1.') else 0
                assert 400 <= status < 500, reply
            return
        if path == '/api/events' and method == 'GET':
            return  # a stream, not an answer (the browser test reads it)
        status, _ = _request(port, method, path, body, headers)
        seen[status] = seen.get(status, 0) + 1
        assert 200 <= status < 500, (method, path, headers, body, status)

    one()
    assert any(400 <= s < 500 for s in seen), seen


# -- the page in a browser -------------------------------------------------------------------------
def _number(text):
    return int(text.split('/')[0])


@pytest.mark.slow
def test_operator_page_in_chromium_against_the_simulated_cell(tmp_path):
    assert CHROMIUM.is_file(), 'no /usr/bin/chromium: scripts/test installs it (apt-get install chromium)'
    from playwright.sync_api import expect, sync_playwright
    from std_srvs.srv import SetBool

    env = _env(80)
    out = tmp_path / 'cell.out'
    with out.open('w') as f:
        cell = subprocess.Popen([sys.executable, '-m', 'fivebar_packing.cli.cell', '--plain', '--http', '127.0.0.1:0',
                                 '--log-dir', str(tmp_path / 'logs'), '--ros-args', '-p',
                                 f'state_dir:={tmp_path / "state"}'], env=env, stdout=f, stderr=subprocess.STDOUT,
                                start_new_session=True)
    shot = tmp_path / 'operator-page.png'
    try:
        url = _wait_line(out, r'packing_cell: operator page at (\S+)', cell, 120.0).group(1)
        with sync_playwright() as p, outside_client(env['ROS_DOMAIN_ID']) as (node, ex):
            browser = p.chromium.launch(executable_path=str(CHROMIUM), args=['--no-sandbox'])
            page = browser.new_page(viewport={'width': 1300, 'height': 950})
            errors = []
            page.on('pageerror', lambda e: errors.append(str(e)))
            page.goto(url)
            expect(page.locator('#link')).to_have_text('live', timeout=30_000)
            # the state changes from nothing known to the cycle, and the crate fills
            expect(page.locator('#state')).to_have_text('cycling', timeout=120_000)
            fill0 = _number(page.inner_text('#crate'))
            page.wait_for_function(f"parseInt(document.getElementById('crate').textContent) > {fill0}",
                                   timeout=120_000)
            # the linkage and the plots are drawn from the cell's topics
            page.wait_for_function("document.getElementById('namespace').textContent === '/fivebar'")
            page.wait_for_function('() => window.uPlot !== undefined')

            # stop: the service's answer, then the cell holds, placing nothing more
            page.click('#btn-stop')
            expect(page.locator('#answer')).to_contain_text('stop (/fivebar/trajectory/stop): done', timeout=30_000)
            expect(page.locator('#state')).to_have_text('holding', timeout=60_000)
            held = page.inner_text('#packages')
            page.wait_for_timeout(3000)
            assert page.inner_text('#packages') == held and page.inner_text('#state') == 'holding'

            # start: it cycles again and places more
            page.click('#btn-start')
            expect(page.locator('#answer')).to_contain_text('start (/fivebar/trajectory/start): done',
                                                            timeout=30_000)
            expect(page.locator('#state')).to_have_text(re.compile('starting|cycling'), timeout=60_000)
            page.wait_for_function(f"parseInt(document.getElementById('packages').textContent) > {int(held)}",
                                   timeout=120_000)

            # a drive fault: its reason on the page; then the drive is repaired and recover pressed
            fault = node.create_client(SetBool, '/fivebar/sim/crank_fe/fault')
            assert fault.wait_for_service(timeout_sec=30.0)
            fut = fault.call_async(SetBool.Request(data=True))
            assert spin_for(ex, 30.0, fut.done) and fut.result().success
            expect(page.locator('#bridge')).to_have_text('fault', timeout=30_000)
            expect(page.locator('#fault-reason')).to_contain_text('crank_fe', timeout=30_000)
            expect(page.locator('#fault-time')).to_contain_text('at 20')
            page.screenshot(path=str(tmp_path / 'operator-page-fault.png'), full_page=True)
            fut = fault.call_async(SetBool.Request(data=False))
            assert spin_for(ex, 30.0, fut.done) and fut.result().success
            page.click('#btn-recover')
            expect(page.locator('#answer')).to_contain_text('recover (/fivebar/can_bridge/recover): done',
                                                            timeout=30_000)
            expect(page.locator('#bridge')).to_have_text('following', timeout=60_000)
            expect(page.locator('#state')).to_have_text('cycling', timeout=60_000)
            page.wait_for_timeout(3000)  # some cycling in the plots after the fault
            page.screenshot(path=str(shot), full_page=True)  # cycling again, the last fault still shown
            if os.environ.get('FIVEBAR_DOCS_IMG'):  # refresh the README's picture: FIVEBAR_DOCS_IMG=1
                shutil.copyfile(shot, ROOT / 'docs' / 'img' / 'operator-page.png')
            assert not errors, errors
            browser.close()
        cell.send_signal(signal.SIGINT)
        cell.wait(timeout=60)
    finally:
        stop_process(cell, timeout=30.0)
    # the cell's own exit code and its nodes' are test_packing_cell's to judge: on a loaded 2-core
    # machine (this test runs a browser beside the cell) a node may miss packing_cell's stop deadline
    assert cell.returncode is not None and 'packing_cell: interrupted after' in out.read_text(), \
        out.read_text()[-3000:]
    # the artifacts, kept in the test's tmp dir
    assert shot.stat().st_size > 10_000 and (tmp_path / 'operator-page-fault.png').stat().st_size > 10_000
    log = (tmp_path / 'logs' / 'fivebar_web.log').read_text()
    assert 'fivebar-web: stopped (3 commands served)' in log, log[-2000:]
