"""How a long-running amorph process (a module, the bridge) lives and stops: until SIGTERM or
SIGINT, then it releases its session and exits 0; 3 when zenoh cannot be reached."""
from __future__ import annotations

import signal
import sys
import threading
from typing import Callable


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
