"""FMI status names and the one logger callback that every FMU instance in the process shares.

fmpy's native log proxy (which formats the FMU's printf-style arguments) keeps ONE static
pointer to the Python logger last registered, for every FMU in the process.  So all the
instances of :class:`~cosim.master.slaves.FMUSlave` share one logger function that is created
once and never freed (a freed ctypes callback would leave that pointer dangling), and it
dispatches on the component environment: a token per instance (:func:`register`), set in the
callbacks structure.
"""
from __future__ import annotations

import itertools
import logging
import weakref

__all__ = ["STATUS_NAMES", "LOG_LEVELS", "status_name", "register", "shared_logger"]

STATUS_NAMES = ("ok", "warning", "discard", "error", "fatal", "pending")
#: the Python logging level of an FMU message, by its status
LOG_LEVELS = (logging.DEBUG, logging.WARNING, logging.WARNING, logging.ERROR, logging.CRITICAL,
              logging.INFO)

_TARGETS: "weakref.WeakValueDictionary[int, object]" = weakref.WeakValueDictionary()
_TOKENS = itertools.count(1)
_SHARED_LOGGER: list = []


def status_name(status: int) -> str:
    """``ok``, ``warning``, ... for an FMI status; ``illegal status N`` for anything else."""
    return STATUS_NAMES[status] if 0 <= status < len(STATUS_NAMES) else f"illegal status {status}"


def register(slave) -> int:
    """A new token (the component environment) whose messages go to ``slave._log``."""
    token = next(_TOKENS)
    _TARGETS[token] = slave
    return token


def _dispatch(environment, instance_name, status, category, message) -> None:
    text = (message or b"").decode("utf-8", "replace")
    category_text = (category or b"").decode("utf-8", "replace")
    slave = _TARGETS.get(environment or 0)
    if slave is not None:
        slave._log(int(status), category_text, text)
    else:
        name = (instance_name or b"?").decode("utf-8", "replace")
        level = LOG_LEVELS[status] if 0 <= status < len(LOG_LEVELS) else logging.ERROR
        logging.getLogger(f"cosim.fmu.{name}").log(level, "[%s] %s", status_name(status).upper(), text)


def shared_logger():
    """The fmpy logger callback of every instance (created at the first call, never freed)."""
    if not _SHARED_LOGGER:
        from fmpy.fmi2 import fmi2CallbackLoggerTYPE

        _SHARED_LOGGER.append(fmi2CallbackLoggerTYPE(_dispatch))
    return _SHARED_LOGGER[0]
