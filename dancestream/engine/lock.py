"""One writer per store: a lock file that a killed run does not leave stuck.

The lock holds the writer's host, pid, start time and command. It is stale (and taken over)
when its process no longer exists on this host, or when its heartbeat (the file's mtime,
refreshed every few seconds by the holder) is older than ``STALE_AFTER`` seconds.
"""
from __future__ import annotations

import json
import os
import socket
import threading
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from dancestream.errors import StoreError

LOCK_SUFFIX = ".lock"
HEARTBEAT = 5.0
STALE_AFTER = 60.0


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:  # a zombie is not alive
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return True


def lock_path(store: str | Path) -> Path:
    """The lock file beside the store folder (inside it, zarr would take it for a node)."""
    p = Path(str(store).removeprefix("file://").rstrip("/"))
    return p.with_name(p.name + LOCK_SUFFIX)


def holder(store: str | Path) -> dict | None:
    """The live lock's content, or None when the store is free (or the lock is stale)."""
    path = lock_path(store)
    try:
        info = json.loads(path.read_text())
        age = time.time() - path.stat().st_mtime
    except (OSError, ValueError):
        return None
    if info.get("host") == socket.gethostname():
        return info if _alive(int(info.get("pid", -1))) else None
    return info if age < STALE_AFTER else None


@contextmanager
def store_lock(store: str | Path, command: str = "") -> Iterator[None]:
    """Hold the store's writer lock for the duration of the block.

    Stores given as URLs (not local folders) are not locked: their sharing is up to the user.
    """
    if "://" in str(store) and not str(store).startswith("file://"):
        yield
        return
    path = lock_path(store)
    info = {"host": socket.gethostname(), "pid": os.getpid(), "started": time.strftime("%Y-%m-%d %H:%M:%S"), "command": command}
    for _ in range(3):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            h = holder(store)
            if h is not None:
                raise StoreError(
                    f"{store}: in use by another run (pid {h.get('pid')} on {h.get('host')}, since {h.get('started')}: {h.get('command')})"
                ) from None
            try:  # stale: a killed run left it
                path.unlink()
            except FileNotFoundError:
                pass
            continue
        with os.fdopen(fd, "w") as f:
            json.dump(info, f)
        break
    else:  # pragma: no cover - a race lost three times
        raise StoreError(f"{store}: could not take the store lock")
    stop = threading.Event()

    def beat() -> None:
        while not stop.wait(HEARTBEAT):
            try:
                os.utime(path)
            except OSError:
                return

    t = threading.Thread(target=beat, daemon=True)
    t.start()
    try:
        yield
    finally:
        stop.set()
        t.join(timeout=1)
        try:
            if json.loads(path.read_text()).get("pid") == os.getpid():
                path.unlink()
        except (OSError, ValueError):
            pass
