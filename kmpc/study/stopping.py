"""Waiting on something that SIGINT or SIGTERM may end: a kernel, the prefetch's process."""
from __future__ import annotations

import signal
import threading

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def wait_or_stop(running, kill, poll=0.1):
    """Wait while ``running()``; a SIGINT or SIGTERM meanwhile ends the wait. ``kill()`` runs when the wait was
    stopped, and also when it ends by an exception (the handlers are restored either way). Returns whether a
    signal stopped it."""
    stop = threading.Event()
    handlers = {s: signal.signal(s, lambda *_: stop.set()) for s in STOP_SIGNALS}
    done = False
    try:
        while running() and not stop.wait(poll):
            pass
        done = True
    finally:
        for s, h in handlers.items():
            signal.signal(s, h)
        if stop.is_set() or not done:
            kill()
    return stop.is_set()
