"""Campaign episodes on a Dask distributed cluster (``companion campaign --scheduler tcp://HOST:PORT``).

The user starts the cluster (``dask scheduler``, ``dask worker ADDRESS --nthreads 1 --nworkers N``
on each machine, every worker able to import this project); this module only connects to it. On
connection it registers :class:`CampaignWorker` on every worker, present and future: the plugin
sets ``NUMBA_NUM_THREADS=1`` before numba is imported and runs one tiny episode, so each worker
loads (or compiles) the numba kernels once, not once per episode, and it fingerprints the worker's
copy of the code. A worker whose code differs from the client's is refused (its episodes would not
be the client's episodes).

Each episode is one task (``companion.commands.episode.run_one``, the function the local engine runs);
results come back in completion order (``distributed.as_completed``) and the campaign driver
writes them to the JSON-lines file as they arrive. When a worker dies mid-episode the scheduler
reruns its tasks elsewhere; a future yields its result once, and the driver also skips any
episode key it has already written, so a line is never duplicated. After
``distributed.scheduler.allowed-failures`` deaths of the same task (default 3) the campaign stops
with the error; the finished episodes are in the file and ``--resume`` continues.

``distributed`` is an optional dependency (the ``cluster`` extra); nothing imports this module
unless ``--scheduler`` is given.
"""

from __future__ import annotations

import asyncio
import os
import sys
import time
import uuid
from collections.abc import Callable, Generator, Iterable
from typing import Any

from distributed import Client, WorkerPlugin, as_completed

PLUGIN_NAME = "companion-campaign"
_FIRST_WARM_UP_S: float | None = None  # this worker process's first warm-up: loading the kernels


def _warm_up() -> dict[str, Any]:
    """One tiny episode: imports the core and loads the numba kernels in this process."""
    from companion.commands import episode
    from companion.core.config import Params, with_overrides

    t0 = time.perf_counter()
    params = with_overrides(Params(), {"estimator.n_particles": 16})
    episode.run_one(
        {
            "seed": 0,
            "controller": "pf",
            "params": params,
            "noise": 0.1,
            "laps": 1.0,
            "max_time": 0.3,
            "stall_s": None,
            "controller_kwargs": {},
            "scenario": "circle",
        }
    )
    import numba

    global _FIRST_WARM_UP_S
    if _FIRST_WARM_UP_S is None:
        _FIRST_WARM_UP_S = time.perf_counter() - t0
    return {
        "warm_up_s": _FIRST_WARM_UP_S,
        "fingerprint": episode.code_fingerprint(),
        "numba_threads": int(numba.config.NUMBA_NUM_THREADS),  # type: ignore[attr-defined]
        "pid": os.getpid(),
        "python": sys.version.split()[0],
    }


class CampaignWorker(WorkerPlugin):
    """Set up a Dask worker for campaign episodes: one numba thread, kernels loaded once."""

    name = PLUGIN_NAME

    def __init__(self) -> None:
        self.info: dict[str, Any] = {}

    async def setup(self, worker) -> None:
        if "numba" not in sys.modules:
            os.environ["NUMBA_NUM_THREADS"] = "1"  # read when numba is first imported
        try:
            info = await asyncio.get_running_loop().run_in_executor(None, _warm_up)
        except Exception as exc:  # reported to the client by worker_info (the plugin must not kill the worker)
            info = {"error": f"{type(exc).__name__}: {exc}"}
        info["nthreads"] = worker.state.nthreads
        self.info = info


def run_episode_task(job: dict) -> dict:
    """The task: ``episode.run_one`` with one numba thread in this worker thread."""
    nb = sys.modules.get("numba")
    if nb is not None and nb.get_num_threads() != 1:  # numba was imported before the plugin (a --preload)
        nb.set_num_threads(1)
    from companion.commands.episode import run_one

    return run_one(job)


def _worker_info(dask_worker) -> dict[str, Any]:
    plugin = dask_worker.plugins.get(PLUGIN_NAME)
    return dict(plugin.info) if plugin is not None else {"error": "plugin not set up"}


class ClusterError(RuntimeError):
    """The cluster cannot run this campaign (unreachable, no workers, wrong code on a worker)."""


def connect(address: str, *, timeout_s: float = 10.0, workers_timeout_s: float = 60.0) -> tuple[Client, dict]:
    """Connect to the scheduler at ``address``, set up every worker, check their code.

    Returns (client, {worker address: info}). Raises ClusterError with one line of explanation."""
    from companion.commands.episode import code_fingerprint

    try:
        client = Client(address, timeout=timeout_s, set_as_default=False)
    except (OSError, TimeoutError, ValueError) as exc:
        raise ClusterError(f"cannot connect to the Dask scheduler at {address}: {exc}") from None
    try:
        try:
            client.wait_for_workers(1, timeout=workers_timeout_s)
        except TimeoutError:
            raise ClusterError(
                f"the Dask scheduler at {address} has no workers after {workers_timeout_s:.0f} s "
                f"(start some: dask worker {address} --nthreads 1 --nworkers N)"
            ) from None
        try:
            client.register_plugin(CampaignWorker(), name=PLUGIN_NAME)
        except Exception as exc:  # a worker's error comes back as a bare Exception carrying its text
            if isinstance(exc, ImportError) or "ModuleNotFoundError" in str(exc) or "ImportError" in str(exc):
                raise ClusterError(
                    f"a Dask worker cannot import this project ({exc}): start the workers from the "
                    "project's checkout (or with it on PYTHONPATH), or install boundary-companion "
                    "there"
                ) from None
            raise ClusterError(f"setting up the Dask workers failed: {exc}") from None
        info = client.run(_worker_info)
        mine = code_fingerprint()
        for addr, wi in sorted(info.items()):
            if "error" in wi:
                raise ClusterError(f"Dask worker {addr} cannot run episodes: {wi['error']}")
            if wi["fingerprint"] != mine:
                raise ClusterError(
                    f"Dask worker {addr} runs different companion code (fingerprint "
                    f"{wi['fingerprint'][:12]}, here {mine[:12]}): its episodes would differ"
                )
        return client, info
    except BaseException:
        client.close()
        raise


def map_unordered(client: Client, fn: Callable[[dict], dict], jobs: Iterable[dict]) -> Generator[dict, None, None]:
    """Run ``fn(job)`` for every job on the cluster; yield the results as they finish.

    Closing the generator early (the driver's stop condition, an error, Ctrl-C) cancels the
    episodes not yet returned."""
    jobs = list(jobs)
    token = uuid.uuid4().hex[:10]
    futures = client.map(fn, jobs, key=[f"companion-episode-{token}-{i}" for i in range(len(jobs))])
    pending = set(futures)
    del futures
    try:
        for fut in as_completed(list(pending), loop=client.loop):
            res = fut.result()  # waits again if the task's worker died and it is being rerun
            pending.discard(fut)
            fut.release()
            yield res
    finally:
        if pending:
            client.cancel(list(pending))
