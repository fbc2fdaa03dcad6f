"""How a long-running amorph process (a module, the bridge) lives and stops: until SIGTERM or
SIGINT, then it releases its session and exits 0; 3 when zenoh cannot be reached."""
from __future__ import annotations

import queue
import signal
import sys
import threading
from typing import Callable, Iterator


def serve(run: Callable[[threading.Event], None], who: str) -> int:
    """Call ``run(stop)``; a signal sets ``stop``. Returns the process's exit code."""
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    try:
        run(stop)
    except ConnectionError as exc:
        print(f"{who}: {exc}", file=sys.stderr)
        return 3
    return 0


def drain(inbox: queue.SimpleQueue, timeout: float) -> Iterator:
    """What callbacks handed over: wait up to ``timeout`` for the first item, then take
    every item already there. (Callbacks only enqueue; the control loop owns the state.)"""
    try:
        item = inbox.get(timeout=timeout) if timeout > 0 else inbox.get_nowait()
    except queue.Empty:
        return
    while True:
        yield item
        try:
            item = inbox.get_nowait()
        except queue.Empty:
            return
