"""Parameter declarations with descriptors and ranges, shared by the nodes."""

from __future__ import annotations

from typing import Any

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType
from rclpy.node import Node


def float_param(node: Node, name: str, default: float, lo: float, hi: float, text: str,
                read_only: bool = False) -> None:
    node.declare_parameter(name, float(default), ParameterDescriptor(
        description=text, type=ParameterType.PARAMETER_DOUBLE, read_only=read_only,
        floating_point_range=[FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)]))


def int_param(node: Node, name: str, default: int, lo: int, hi: int, text: str, read_only: bool = False) -> None:
    node.declare_parameter(name, int(default), ParameterDescriptor(
        description=text, type=ParameterType.PARAMETER_INTEGER, read_only=read_only,
        integer_range=[IntegerRange(from_value=int(lo), to_value=int(hi), step=1)]))


def str_param(node: Node, name: str, default: str, text: str, read_only: bool = False) -> None:
    node.declare_parameter(name, default, ParameterDescriptor(
        description=text, type=ParameterType.PARAMETER_STRING, read_only=read_only))


def bool_param(node: Node, name: str, default: bool, text: str, read_only: bool = False) -> None:
    node.declare_parameter(name, bool(default), ParameterDescriptor(
        description=text, type=ParameterType.PARAMETER_BOOL, read_only=read_only))


def str_list_param(node: Node, name: str, default: list[str], text: str, read_only: bool = True) -> None:
    node.declare_parameter(name, list(default), ParameterDescriptor(
        description=text, type=ParameterType.PARAMETER_STRING_ARRAY, read_only=read_only))


def cycle_param(node: Node, default: str | float) -> None:
    """cycle_s: a number of seconds for the whole double cycle, or 'auto'."""
    node.declare_parameter('cycle_s', default, ParameterDescriptor(
        description="double cycle P->M->P->N->P in s (1..3600), or 'auto': the shortest within the servo limits",
        dynamic_typing=True))


def parse_cycle(value: Any) -> float | None:
    """None for 'auto'; raises ValueError with the reason otherwise."""
    if isinstance(value, str):
        if value.strip().lower() == 'auto':
            return None
        try:
            value = float(value)
        except ValueError:
            raise ValueError(f"cycle_s must be a number of seconds or 'auto', got {value!r}") from None
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"cycle_s must be a number of seconds or 'auto', got {value!r}")
    if not 1.0 <= float(value) <= 3600.0:
        raise ValueError(f'cycle_s must lie in 1..3600 s, got {value}')
    return float(value)


def values(node: Node, names: list[str]) -> dict[str, Any]:
    return {n: node.get_parameter(n).value for n in names}
