"""A cell's namespace as the tools take it (--namespace): checked by rcl's own rules."""

from __future__ import annotations

from rclpy.exceptions import InvalidNamespaceException
from rclpy.validate_namespace import validate_namespace


def cell_namespace(text: str) -> str:
    """'cell2' or '/cell2' -> '/cell2'; ValueError naming the rule a bad name breaks.

    rcl's validation (rclpy.validate_namespace) rather than a pattern of our own: the nodes get
    this name through `-r __ns:=`, and rcl decides there what a namespace may be.
    """
    ns = text.strip()
    ns = ns if ns.startswith('/') else '/' + ns
    if ns == '/':
        raise ValueError(f'namespace {text!r}: the root namespace is no cell; give the cell a name, e.g. /cell2')
    try:
        validate_namespace(ns)
    except InvalidNamespaceException as exc:
        # rcl's message is three lines: the rule, the name and a caret under the bad character
        rule = str(exc).splitlines()[0].removeprefix('Invalid namespace: ').rstrip(':')
        raise ValueError(f'namespace {text!r}: {rule}') from None
    return ns
