"""Each cell's own folder (issue 20): one per (namespace, domain), never shared."""

import pytest
from hypothesis import given
from hypothesis import strategies as st

from fivebar_packing.config import RUN_ROOT, cell_dir, domain_id

TOKEN = st.from_regex(r'[A-Za-z_][A-Za-z0-9_]{0,8}', fullmatch=True)
NAMESPACE = st.lists(TOKEN, min_size=1, max_size=3).map(lambda t: '/' + '/'.join(t))
DOMAIN = st.integers(0, 232)


def test_the_default_cell_and_others_by_name_and_domain():
    assert cell_dir('/fivebar', 0) == RUN_ROOT / 'fivebar-domain0'
    assert cell_dir('/fivebar', 7) == RUN_ROOT / 'fivebar-domain7'
    assert cell_dir('/site/cell2', 3) == RUN_ROOT / 'site.cell2-domain3'
    assert cell_dir('/', 3) == RUN_ROOT / 'domain3'


@given(NAMESPACE, DOMAIN, NAMESPACE, DOMAIN)
def test_two_cells_never_share_a_folder(ns_a, dom_a, ns_b, dom_b):
    a, b = cell_dir(ns_a, dom_a), cell_dir(ns_b, dom_b)
    assert (a == b) == ((ns_a, dom_a) == (ns_b, dom_b))
    assert a.parent == RUN_ROOT  # one level: no cell's folder inside another's


def test_the_domain_comes_from_ros_domain_id():
    assert domain_id({}) == 0
    assert domain_id({'ROS_DOMAIN_ID': ''}) == 0
    assert domain_id({'ROS_DOMAIN_ID': ' 42 '}) == 42
    for bad in ('x', '-1', '233', '1.5'):
        with pytest.raises(ValueError, match=f'ROS_DOMAIN_ID .*{bad!r}'):
            domain_id({'ROS_DOMAIN_ID': bad})
