"""Whether the process a stage attempt recorded is still running: (host, pid, start time) names
one process even though pids are reused (`Catalog.stage_started` records it, `abandon_dead`
asks). Linux /proc where there is one; elsewhere a pid that answers a signal counts as alive."""

from __future__ import annotations

import os
import pathlib
import socket


def process_start(pid: int) -> int | None:
    """The start time of process ``pid`` in clock ticks since boot (/proc), None where unknown:
    with the pid it names one process, though pids are reused."""
    try:
        stat = pathlib.Path(f"/proc/{pid}/stat").read_text()
        return int(stat.rsplit(")", 1)[1].split()[19])
    except (OSError, ValueError, IndexError):
        return None


def this_process() -> tuple[str, int, int | None]:
    """(host, pid, start) of the calling process: what a stage attempt records of who runs it."""
    return socket.gethostname(), os.getpid(), process_start(os.getpid())


def pid_alive(pid: int, pid_start: int | None) -> bool:
    """Whether process ``pid`` (started at ``pid_start``, where known) on this host still runs."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # another user's process: alive
    now_start = process_start(pid)
    if pid_start is not None and now_start is not None and now_start != pid_start:
        return False  # the pid now names another process
    try:
        state = pathlib.Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return now_start is None  # no /proc here (alive by os.kill), or it has just exited
    except (OSError, IndexError):
        return True
    return state != "Z"  # a zombie runs nothing
