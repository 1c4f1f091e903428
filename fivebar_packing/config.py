"""Where the shipped config files are (the source tree's config/, or share/fivebar_packing/config
of an installed package, found through the ament index when there is one), and where a cell
keeps its logs and state by default."""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path


def shipped_config(name: str) -> Path:
    """Path of config/<name>; FileNotFoundError names the places looked at."""
    candidates = [Path(__file__).resolve().parents[1] / 'config' / name]
    try:
        from ament_index_python.packages import get_package_share_directory

        candidates.append(Path(get_package_share_directory('fivebar_packing')) / 'config' / name)
    except Exception:
        pass
    for c in candidates:
        if c.is_file():
            return c
    raise FileNotFoundError(f'shipped config file {name} not found in ' + ', '.join(str(c.parent) for c in candidates))


# Every cell's own folder is under this one; a folder per (domain, namespace), so that cells side
# by side on one machine (each in its ROS_DOMAIN_ID, or each in its namespace) never share a log
# or a state file.
RUN_ROOT = Path('/tmp/fivebar_packing')


def domain_id(env: Mapping[str, str] | None = None) -> int:
    """The ROS domain id this process and its children use: ROS_DOMAIN_ID, 0 when unset or empty
    (as rmw takes it); ValueError for one that is no integer in 0..232."""
    text = (os.environ if env is None else env).get('ROS_DOMAIN_ID', '').strip()
    if not text:
        return 0
    if not text.isdigit() or int(text) > 232:
        raise ValueError(f'ROS_DOMAIN_ID must be an integer in 0..232, got {text!r}')
    return int(text)


def cell_dir(namespace: str, domain: int) -> Path:
    """The cell's own folder, RUN_ROOT/<namespace>-domain<D>: /fivebar in domain 7 ->
    /tmp/fivebar_packing/fivebar-domain7, /site/cell2 -> site.cell2-domain0. '.' and '-' are
    in no ROS name, so two cells never get one folder (the root namespace: domain<D>)."""
    tokens = [t for t in namespace.split('/') if t]
    return RUN_ROOT / (f"{'.'.join(tokens)}-domain{domain}" if tokens else f'domain{domain}')
