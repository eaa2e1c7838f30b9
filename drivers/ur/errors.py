"""The UR backend's faults, typed where the condition is known (no caller reads a message to classify it).

All are drivers.base.DriverError subclasses (connect-time faults, as before the split), so code that catches
DriverError keeps working. A worker process (drivers.ur.worker) sends the class name of its setup failure
with the message; the parent raises the same class.
ur-rtde reports its own faults only as C++ exception text: classify_rtde() is the one place that reads it.
"""

from __future__ import annotations

from drivers.base import DriverError


class HandshakeTimeout(DriverError):
    """The controller did not complete a handshake (RTDE probe, or a ur-rtde interface's setup) in time."""


class Unreachable(DriverError):
    """Nothing answers at the controller's address (refused, no route, reset during the handshake)."""


class ReceiveSilent(DriverError):
    """The controller accepted the RTDE receive link but sends no data."""


class ControlInUse(DriverError):
    """Another client holds the controller's RTDE input registers: one control client at a time."""


class ControlNotStarted(DriverError):
    """ur-rtde could not start its control script (power, brakes, remote control, or another reason)."""


class ScriptNotRunning(DriverError):
    """The controller did not run a move: its control script is not running (and no reconnect helped)."""


# what a worker's setup can fail with, by name (it cannot pickle exceptions across its JSON line)
WORKER_ERRORS: dict[str, type[DriverError]] = {
    cls.__name__: cls for cls in (ReceiveSilent, ControlInUse, ControlNotStarted)}


def from_worker(kind: str | None, message: str) -> DriverError:
    """The exception a worker reported by class name (DriverError for a name it does not know)."""
    return WORKER_ERRORS.get(kind or "", DriverError)(message)


def classify_rtde(exc: BaseException, text: str) -> DriverError:
    """An exception from ur-rtde's RTDEControlInterface constructor as a typed error carrying `text`.

    ur-rtde raises a bare RuntimeError whose text is all it says ("One of the RTDE input registers are
    already in use! ..."), so this one function, at the call, reads it; nothing downstream does.
    """
    if "in_use" in str(exc).lower().replace(" ", "_"):
        return ControlInUse(text)
    return ControlNotStarted(text)
