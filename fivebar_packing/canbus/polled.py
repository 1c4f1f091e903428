"""Reading a canopen network's bus from the caller's thread instead of python-can's notifier.

The CAN bridge's cyclic loop does this for its own network (one thread fewer asking for the GIL,
and every frame of the last period handled before the next SYNC); the simulated drives do it
too when the loop steps them (SimulatedDrives.step), so they answer each SYNC at once, the way
hardware does, instead of on a notifier thread that a busy machine can starve.
"""

from __future__ import annotations

import can
import canopen


def take_over_notifier(network: canopen.Network) -> list[can.Listener]:
    """Stop the network's notifier and return its listeners, for `poll` to feed from now on."""
    notifier = network.notifier
    assert notifier is not None, 'network not connected'
    listeners = [x for x in notifier.listeners if isinstance(x, can.Listener)]
    for listener in list(notifier.listeners):
        notifier.remove_listener(listener)
    notifier.stop()  # with no listeners left: none of them is stopped (a log stays open)
    return listeners


def poll(bus: can.BusABC, listeners: list[can.Listener]) -> None:
    """Hand every frame that has arrived to the listeners; CanError goes to the caller."""
    while (msg := bus.recv(0.0)) is not None:
        for listener in listeners:
            listener.on_message_received(msg)
