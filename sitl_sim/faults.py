"""A record of the exceptions the vehicles' message handlers raised.

A vehicle never lets a bad message take it down: the handler's exception becomes a STATUSTEXT
("error handling MSG: Exc") and the vehicle flies on. That is right for a ground station, but it
would hide a bug from a test, so each one is also recorded here (process-wide, with its
traceback): ``handler_errors()`` returns them, ``clear_handler_errors()`` starts afresh.

A SITL running in another process (``sitl-sim``) appends each record, traceback included, to
the file named by the environment variable ``SITL_SIM_HANDLER_ERRORS`` when it is set, so a test
harness sees those too.
"""
from __future__ import annotations

import os
import threading
import traceback
from dataclasses import dataclass

__all__ = ["HandlerError", "record_handler_error", "handler_errors", "clear_handler_errors", "ENV_FILE"]

#: environment variable: a file each handler error is appended to (for SITLs in child processes)
ENV_FILE = "SITL_SIM_HANDLER_ERRORS"
_MAX = 1000                      # kept in memory; a flood of one bug needs no more

_lock = threading.Lock()
_errors: list["HandlerError"] = []


@dataclass(frozen=True)
class HandlerError:
    """One exception a message handler raised (``sim_time`` in sim seconds)."""

    sysid: int
    msg_type: str
    sim_time: float
    exception: str               # "TypeName: message"
    traceback: str

    def __str__(self) -> str:
        return (f"system {self.sysid} at sim t={self.sim_time:.2f} s, handling {self.msg_type}: "
                f"{self.exception}\n{self.traceback}")


def record_handler_error(sysid: int, msg_type: str, sim_time: float, exc: BaseException) -> HandlerError:
    """Record ``exc`` (raised while handling ``msg_type``); call from the ``except`` block."""
    rec = HandlerError(sysid, msg_type, float(sim_time), f"{type(exc).__name__}: {exc}",
                       "".join(traceback.format_exception(exc)))
    with _lock:
        if len(_errors) < _MAX:
            _errors.append(rec)
    path = os.environ.get(ENV_FILE)
    if path:
        try:
            with open(path, "a", encoding="utf-8") as f:
                f.write(f"{rec}\n")
        except OSError:
            pass                 # the record in memory stands; the vehicle must fly on
    return rec


def handler_errors() -> list[HandlerError]:
    """Every handler exception recorded in this process since the last clear (oldest first)."""
    with _lock:
        return list(_errors)


def clear_handler_errors() -> None:
    """Forget the recorded handler exceptions."""
    with _lock:
        _errors.clear()
