"""One writer per run directory: ``runs/<name>/run.lock``, held with ``fcntl.flock``.

The file names its holder (pid, host, start time). The kernel releases a flock when its
process ends, however it ends (kill -9 included), so a file whose holder is gone is taken
over with a message naming the old holder; a second live writer is refused at once.
Readers (evaluate, render) take no lock.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import sys
import time

LOCK_FILE = "run.lock"


class RunLockedError(RuntimeError):
    """The run directory is held by another live process."""


def _holder(text: str) -> str:
    try:
        h = json.loads(text)
        return f"pid {h['pid']} on host {h['host']} (since {h['since']})"
    except (ValueError, KeyError, TypeError):
        return "an unknown process"


class RunLock:
    """``with RunLock(run_dir):`` holds ``run_dir`` for this process."""

    def __init__(self, run_dir: str, out=sys.stderr):
        self.path, self.out, self._f = os.path.join(run_dir, LOCK_FILE), out, None

    def __enter__(self) -> RunLock:
        f = open(self.path, "a+")  # noqa: SIM115  (held open until release)
        f.seek(0)
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = _holder(f.read())
            f.close()
            raise RunLockedError(f"{os.path.dirname(self.path)} is in use by {holder}: stop "
                                 "that run first, or choose another run.name") from None
        previous = f.read().strip()
        if previous:  # its writer ended without releasing (killed): the kernel freed the lock
            print(f"[run lock] taking over {self.path} from {_holder(previous)}, "
                  "which is no longer running", file=self.out)
        f.seek(0)
        f.truncate()
        f.write(json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                            "since": time.strftime("%Y-%m-%d %H:%M:%S")}))
        f.flush()
        self._f = f
        return self

    def __exit__(self, *exc) -> None:
        if self._f is not None:  # emptied: released cleanly (the file stays: no unlink race)
            self._f.seek(0)
            self._f.truncate()
            fcntl.flock(self._f, fcntl.LOCK_UN)
            self._f.close()
            self._f = None
