"""Builds run at a lower CPU priority than /pose (Settings.build_nice), in their own model session."""

from __future__ import annotations

import os
import threading

import pytest
from service_helpers import box_ply, register, wait_status

from service.threads import lower_thread_priority


@pytest.mark.skipif(not hasattr(os, "setpriority"), reason="thread priorities are set on Linux only")
def test_lower_thread_priority_changes_only_the_calling_thread_and_its_children():
    seen = {}

    def build_thread():
        lower_thread_priority(7)
        seen["self"] = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
        child = threading.Thread(target=lambda: seen.__setitem__(
            "child", os.getpriority(os.PRIO_PROCESS, threading.get_native_id())))
        child.start()
        child.join()

    before = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    thread = threading.Thread(target=build_thread)
    thread.start()
    thread.join()
    assert seen == {"self": min(before + 7, 19), "child": min(before + 7, 19)}
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == before
    lower_thread_priority(0)  # no-op
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == before


@pytest.mark.skipif(not hasattr(os, "setpriority"), reason="thread priorities are set on Linux only")
def test_the_build_thread_runs_niced_with_its_own_session(app_factory):
    client = app_factory(build_nice=5)
    runtime = client.app.state.runtime
    info = wait_status(client, register(client, box_ply(), "box")["id"])
    assert info["status"] == "ready", info
    build_thread = next(t for t in threading.enumerate() if t.name == "posebank-build")
    main_nice = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    assert os.getpriority(os.PRIO_PROCESS, build_thread.native_id) == min(main_nice + 5, 19)
    assert runtime.objects.builds_model is not None and runtime.objects.builds_model is not runtime.engine.model
    assert runtime.objects.builds_model.hash == runtime.engine.model.hash
