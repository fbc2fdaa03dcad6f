"""How a long-running amorph process (a module, the bridge) lives and stops: until SIGTERM or
SIGINT, or until whoever started it is gone, then it releases its session and exits 0; 3 when
zenoh cannot be reached."""
from __future__ import annotations

import os
import queue
import signal
import sys
import threading
from typing import Callable, Iterator


#: Seconds between two looks at whether the process that started this one is still there.
ORPHAN_CHECK = 0.5


def serve(run: Callable[[threading.Event], None], who: str) -> int:
    """Call ``run(stop)``; a signal sets ``stop``, and so does the end of the process that
    started this one. Returns the process's exit code."""
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    threading.Thread(target=stop_when_orphaned, args=(stop, os.getppid()), daemon=True,
                     name="orphan-check").start()
    try:
        run(stop)
    except ConnectionError as exc:
        print(f"{who}: {exc}", file=sys.stderr)
        return 3
    return 0


def stop_when_orphaned(stop: threading.Event, parent: int) -> None:
    """Set ``stop`` once ``parent`` is no longer this process's parent: whoever started us was
    killed without stopping us (SIGKILL, a crash), and nobody else will."""
    while not stop.wait(ORPHAN_CHECK):
        if os.getppid() != parent:
            stop.set()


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
