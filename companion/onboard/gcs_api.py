"""What the ground station uses of the service, written down as an interface (``CompanionService`` is the one
implementation; tests and the replay give the same members). The ground station's parts hold this, never the
service's private members."""

from __future__ import annotations

from collections.abc import Callable, MutableMapping
from typing import TYPE_CHECKING, Any, Protocol

from companion.nav.types import AidStatus
from companion.onboard.health import VisionActivity
from companion.onboard.reset_counter import ResetCounterStore

if TYPE_CHECKING:  # the navigator's import is the navigation core's: the ground station loads before it
    from companion.nav.navigator import Navigator


class ServiceHooks(Protocol):
    counters: MutableMapping[str, int]
    nav: Navigator  # read, and changed only through its own operations (reset, parameters)
    rec: Any  # companion.onboard.recording.Recorder, or None: where the changes to the navigator are recorded
    vision: VisionActivity
    reset_counter: ResetCounterStore
    target_system: int | None

    @property
    def conn(self) -> Any: ...  # the autopilot connection (None while closed)

    @property
    def link_up(self) -> bool: ...

    def send(self, msg: Any) -> None: ...  # one of our messages, to the autopilot and (at its rates) here

    def say(self, text: str, severity: int = ..., logged: bool = ...) -> None: ...  # STATUSTEXT and the log

    def drain_events(self) -> None: ...  # hand the navigator's events and status records on

    def add_status_listener(self, listener: Callable[[AidStatus], None]) -> None: ...
