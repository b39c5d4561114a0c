"""The rig's run state and the transitions an operator may ask for."""

from __future__ import annotations

import threading
from enum import StrEnum

from rig.errors import RigError


class RigState(StrEnum):
    IDLE = "idle"
    STARTING = "starting"
    STREAMING = "streaming"
    RECORDING = "recording"  # issue 4
    STOPPING = "stopping"


ALLOWED: dict[RigState, set[RigState]] = {
    RigState.IDLE: {RigState.STARTING},
    RigState.STARTING: {RigState.STREAMING, RigState.STOPPING},
    RigState.STREAMING: {RigState.STOPPING, RigState.RECORDING},
    RigState.RECORDING: {RigState.STREAMING, RigState.STOPPING},
    RigState.STOPPING: {RigState.IDLE},
}


class TransitionError(RigError):
    """An operator asked for a state change that is not possible from the current state."""

    def __init__(self, current: RigState, wanted: RigState, hint: str) -> None:
        super().__init__(f"cannot go from {current.value} to {wanted.value}: {hint}")
        self.current = current
        self.wanted = wanted


HINTS = {
    (RigState.STREAMING, RigState.STARTING): "the rig is already streaming",
    (RigState.STARTING, RigState.STARTING): "the rig is already starting",
    (RigState.IDLE, RigState.STOPPING): "the rig is not streaming",
    (RigState.STOPPING, RigState.STOPPING): "the rig is already stopping",
    (RigState.STOPPING, RigState.STARTING): "the rig is stopping; start again once it is idle",
}


class StateMachine:
    """Thread-safe current state; every change goes through ``transition``."""

    def __init__(self) -> None:
        self._state = RigState.IDLE
        self._lock = threading.Lock()

    @property
    def state(self) -> RigState:
        with self._lock:
            return self._state

    def transition(self, wanted: RigState) -> RigState:
        """Moves to ``wanted`` or raises TransitionError; returns the previous state."""
        with self._lock:
            if wanted not in ALLOWED[self._state]:
                hint = HINTS.get(
                    (self._state, wanted),
                    f"allowed from {self._state.value}: "
                    + ", ".join(s.value for s in sorted(ALLOWED[self._state], key=str)),
                )
                raise TransitionError(self._state, wanted, hint)
            previous, self._state = self._state, wanted
            return previous
