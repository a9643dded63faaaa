"""Thread priority: background work (bank builds, the detector's head fits) runs niced below the requests."""

from __future__ import annotations

import logging
import os
import threading

log = logging.getLogger(__name__)


def lower_thread_priority(nice: int) -> None:
    """Raise the calling thread's niceness by ``nice`` (Linux schedules threads one by one; threads it starts
    later inherit the value). Elsewhere, or where refused, the thread keeps the normal priority."""
    if nice <= 0 or not hasattr(os, "setpriority"):
        return
    try:
        thread_id = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, thread_id, os.getpriority(os.PRIO_PROCESS, thread_id) + nice)
    except OSError as exc:
        log.warning("a background thread keeps its priority: %s", exc)
