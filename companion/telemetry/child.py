"""Start a telemetry helper process (the telemetry child, the Foxglove relay) with two pipes.

A fresh interpreter (``python -m MODULE``), not multiprocessing: no forked numba/OpenMP/Zenoh
state, and the parent's ``__main__`` is not imported again (a user's script without a main guard
would otherwise run a second time in the child). The child gets the read end of the parent's
channel and the write end of its reply channel as its two arguments (file descriptors).
"""

from __future__ import annotations

import os
import subprocess
import sys
from multiprocessing.connection import Connection
from pathlib import Path


def spawn(module: str) -> tuple[subprocess.Popen, Connection, Connection]:
    """``(process, to_child, from_child)``: the child ``python -m module`` with the project on its
    path, and the parent's ends of the two pipes."""
    to_r, to_w = os.pipe()
    from_r, from_w = os.pipe()
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parents[2])  # where companion/ and protocols/ are
    env["PYTHONPATH"] = os.pathsep.join([root] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    try:
        proc = subprocess.Popen(
            [sys.executable, "-m", module, str(to_r), str(from_w)],
            pass_fds=(to_r, from_w),
            stdin=subprocess.DEVNULL,
            env=env,
        )
    except BaseException:
        os.close(to_w)
        os.close(from_r)
        raise
    finally:
        os.close(to_r)
        os.close(from_w)
    return proc, Connection(to_w, readable=False), Connection(from_r, writable=False)
