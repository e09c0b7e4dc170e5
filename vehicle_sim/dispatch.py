"""The vehicle's message dispatch: one table, message type -> handler, that the capability modules fill (each
module's ``register(dispatch, vehicle)``, as MAVSDK's plugins register their message handlers with the system),
and the one place where a frame's addressing is checked; with the two other pieces of wiring between capabilities:
a capability's own wall-clock work (:class:`Timer`) and the one way a capability tells others of a change
(:class:`Listeners`).

A new protocol (parameters, missions) slots in as a module that registers its handlers; nothing here or in the
runtime's receive path changes.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

Handler = Callable[[float, object], None]    # (the kernel's receive stamp, wall s; the decoded message)


@dataclass(frozen=True)
class Timer:
    """A capability's own wall-clock work (the parameter stream, the mission protocol's re-requests and timeout),
    which the runtime ticks beside its telemetry streams: due at ``next_wall()`` (wall s, None: nothing due),
    ``fire(now)`` then does it and must move the deadline on; ``name`` names it in the runtime's error counts."""

    name: str
    next_wall: Callable[[], float | None]
    fire: Callable[[float], None]


class Listeners:
    """Who is told of a capability's changes (the action's arm and mode changes, the mission's current item), told
    in the order they subscribed: a second subscriber is added beside the first, never in its place."""

    def __init__(self):
        self._listeners: list[Callable[..., None]] = []

    def subscribe(self, listener: Callable[..., None]) -> None:
        self._listeners.append(listener)

    def unsubscribe(self, listener: Callable[..., None]) -> None:
        """ValueError if ``listener`` is not subscribed."""
        self._listeners.remove(listener)

    def notify(self, *args) -> None:
        for listener in tuple(self._listeners):    # one that unsubscribes while told does not skip the next
            listener(*args)


class Dispatch:
    """Hands each received message to the handler registered for its type, if it is addressed to us."""

    def __init__(self, sysid: int, compid: int):
        self.sysid = sysid
        self.compid = compid
        self.handlers: dict[str, Handler] = {}
        self.addressed_elsewhere = 0     # frames of a handled type whose target is another system or component

    def register(self, kind: str, handler: Handler) -> None:
        """``handler(stamp, msg)`` answers messages of type ``kind`` (pymavlink's name); one handler per type."""
        if kind in self.handlers:
            raise ValueError(f"a handler for {kind} is registered already")
        self.handlers[kind] = handler

    def for_us(self, msg) -> bool:
        """MAVLink's addressing, as ArduPilot routes a frame (MAVLink_routing::check_and_forward): a message with
        no target (SYSTEM_TIME), or whose target system is 0 (broadcast) or ours and whose target component, where
        it has one, is 0 or ours."""
        return getattr(msg, "target_system", 0) in (0, self.sysid) \
            and getattr(msg, "target_component", 0) in (0, self.compid)

    def __call__(self, stamp: float, msg) -> None:
        handler = self.handlers.get(msg.get_type())
        if handler is None:
            return                       # a type the vehicle does not answer: ignored, as an autopilot does
        if not self.for_us(msg):
            self.addressed_elsewhere += 1
            return
        handler(stamp, msg)
