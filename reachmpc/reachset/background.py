"""The background local value update's plumbing (issue 10 item 3; docs/design.md sec. 9).

When an obstacle appears, :class:`reachmpc.reachset.controller.ReachSetController` runs its local
value update (:mod:`reachmpc.reachset.local_update`) in a worker thread beside the control loop and
swaps the new value in at a step boundary once it is usable. This module holds what that needs
besides the controller itself: the job record (:class:`BackgroundUpdate`) and the priority of the
threads doing the work (:class:`update_priority`: the worker and, while any update runs, XLA's CPU
pool threads yield to the control loop).
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass


#: Niceness added to the threads that run a background local value update (issue 10 item 3): the
#: worker thread and, while an update runs, XLA's CPU pool threads (``tf_XLA*``, which JAX creates
#: at its first use and which inherit the creating thread's nice, not the worker's), so the update
#: takes the cores the control loop leaves. Linux threads carry their own nice value.
UPDATE_NICE = 10
_PRIO = {"lowered": set(), "held": 0, "saved": {}, "restore_ok": True}
_PRIO_LOCK = threading.Lock()


def _xla_threads() -> list:
    import os

    out = []
    try:
        names = os.listdir("/proc/self/task")
    except OSError:
        return out
    for name in names:
        try:
            with open(f"/proc/self/task/{name}/comm") as f:
                if f.read().startswith("tf_XLA"):
                    out.append(int(name))
        except OSError:
            continue
    return out


class update_priority:
    """Context of one background update (Linux; elsewhere nothing): the calling worker thread's nice
    raised by ``delta`` (once: the thread serves only updates), XLA's pool threads raised by
    ``delta`` while any update runs and restored when the last one ends (where the restore is not
    permitted, e.g. without CAP_SYS_NICE, they are left alone from then on)."""

    def __init__(self, delta: int = UPDATE_NICE):
        import sys

        self.delta = delta if sys.platform.startswith("linux") else 0

    def __enter__(self):
        import os

        if self.delta <= 0:
            return self
        me = threading.get_native_id()
        with _PRIO_LOCK:
            if me not in _PRIO["lowered"]:
                try:
                    os.setpriority(os.PRIO_PROCESS, me, min(19, os.getpriority(os.PRIO_PROCESS, me) + self.delta))
                    _PRIO["lowered"].add(me)
                except OSError:
                    pass
            if _PRIO["held"] == 0 and _PRIO["restore_ok"]:
                for tid in _xla_threads():
                    try:
                        n = os.getpriority(os.PRIO_PROCESS, tid)
                        os.setpriority(os.PRIO_PROCESS, tid, min(19, n + self.delta))
                        _PRIO["saved"][tid] = n
                    except OSError:
                        continue
            _PRIO["held"] += 1
        return self

    def __exit__(self, *exc):
        import os

        if self.delta <= 0:
            return False
        with _PRIO_LOCK:
            _PRIO["held"] -= 1
            if _PRIO["held"] == 0:
                for tid, n in _PRIO["saved"].items():
                    try:
                        os.setpriority(os.PRIO_PROCESS, tid, n)
                    except PermissionError:
                        _PRIO["restore_ok"] = False
                    except OSError:
                        continue
                _PRIO["saved"].clear()
        return False


@dataclass(eq=False)
class BackgroundUpdate:
    """A local value update started at simulated time ``t_start`` (wall clock ``wall_start``):
    ``future`` while it runs in the worker (None when run inline), then ``value`` (the
    :class:`reachmpc.reachset.local_update.LocalValue`) or ``error``, and ``wall_s`` from start to
    finish (queueing behind another update of the same vehicle included)."""

    t_start: float
    wall_start: float
    future: object = None
    value: object = None
    error: BaseException | None = None
    wall_s: float = math.nan

    def run(self, updater, args, nice=0):
        try:
            with update_priority(nice):  # the worker and XLA's threads yield to the control loop
                self.value = updater.update(*args)
        except Exception as exc:  # reported by the step that would have swapped it in
            self.error = exc
        self.wall_s = time.perf_counter() - self.wall_start
        return self.value
