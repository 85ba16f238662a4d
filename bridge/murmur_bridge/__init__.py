"""murmur_bridge: the world's side of a murmur swarm run, in Python.

Plays ``murmur world``'s part with iceoryx2's official Python bindings and numpy: opens the
run's services, waits for the agents' hellos, publishes frames in murmur's layout, wakes
the agents, collects their commands, brakes robots whose agent fell silent, and drives a
pluggable robot backend (a numpy double integrator, or a lab's motion capture and drones).
The protocol is specified in ``docs/protocol.md``.
"""

from .backend import Backend, DoubleIntegrator, MocapDrones, State
from .bridge import Bridge, Options
from .protocol import (
    HELLO_STEP,
    MSG_VERSION,
    N_SECTORS,
    STATUS_COLLIDED,
    STATUS_FAILED,
    STATUS_STOPPED,
    Command,
    FrameHeader,
    FrameLayout,
)
from .scenario import Run
from .transport import WorldPort, cleanup

__all__ = [
    "Backend",
    "Bridge",
    "Command",
    "DoubleIntegrator",
    "FrameHeader",
    "FrameLayout",
    "HELLO_STEP",
    "MSG_VERSION",
    "MocapDrones",
    "N_SECTORS",
    "Options",
    "Run",
    "STATUS_COLLIDED",
    "STATUS_FAILED",
    "STATUS_STOPPED",
    "State",
    "WorldPort",
    "cleanup",
]
