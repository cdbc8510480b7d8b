"""companion campaign on a Dask cluster (--scheduler), parameter sweeps (--sweep, --plot), the writer's dedup.

The cluster tests start a real scheduler and real workers as separate processes on loopback
(ports chosen by the OS) and run small campaigns through them: few particles, short episodes.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from companion.cli import main
from companion.commands import campaign

ROOT = Path(__file__).resolve().parent.parent
PY = sys.executable
TIMING = {"wall_time_s", "update_ms_p50", "update_ms_p99", "obstacle_file"}  # differ run to run
SMALL = ["--particles", "100", "--max-time", "8"]
OBSTACLE = "gentle-spline.json"


def _records(path: Path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines()]


def _by_key(recs: list[dict]) -> dict:
    out = {}
    for r in recs:
        key = campaign.episode_key(r)
        assert key not in out, f"episode {key} recorded twice"
        out[key] = {k: v for k, v in r.items() if k not in TIMING}
    return out


def _campaign(args, capsys) -> tuple[int, dict | None]:
    rc = main(["campaign", *args])
    lines = capsys.readouterr().out.strip().splitlines()
    return rc, (json.loads(lines[-1]) if rc == 0 else None)


# ---------------------------------------------------------------------------------------------
# the cluster: a scheduler and two workers, each its own process


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env.pop("NUMBA_NUM_THREADS", None)  # the plugin sets it in each worker
    return env


def _start_worker(sched_file: Path, name: str, log: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [
            PY,
            "-m",
            "distributed.cli.dask_worker",
            "--scheduler-file",
            str(sched_file),
            "--nthreads",
            "1",
            "--no-nanny",
            "--no-dashboard",
            "--host",
            "127.0.0.1",
            "--name",
            name,
        ],
        cwd=ROOT,
        env=_env(),
        stdout=log.open("w"),
        stderr=subprocess.STDOUT,
    )


class Cluster:
    def __init__(self, tmp: Path):
        self.tmp = tmp
        self.file = tmp / "scheduler.json"
        self.procs: list[subprocess.Popen] = []
        self.procs.append(
            subprocess.Popen(
                [
                    PY,
                    "-m",
                    "distributed.cli.dask_scheduler",
                    "--host",
                    "127.0.0.1",
                    "--port",
                    "0",
                    "--no-dashboard",
                    "--scheduler-file",
                    str(self.file),
                ],
                cwd=ROOT,
                env=_env(),
                stdout=(tmp / "scheduler.log").open("w"),
                stderr=subprocess.STDOUT,
            )
        )
        t0 = time.monotonic()
        while not (self.file.exists() and self.file.stat().st_size):
            if time.monotonic() - t0 > 60 or self.procs[0].poll() is not None:
                raise RuntimeError("the Dask scheduler did not start: " + (tmp / "scheduler.log").read_text()[-2000:])
            time.sleep(0.1)
        time.sleep(0.2)
        self.address = json.loads(self.file.read_text())["address"]
        self.workers = [self.add_worker(f"w{i}") for i in range(2)]
        from distributed import Client

        self.client = Client(self.address, timeout=30, set_as_default=False)
        self.client.wait_for_workers(2, timeout=60)

    def add_worker(self, name: str) -> subprocess.Popen:
        p = _start_worker(self.file, name, self.tmp / f"worker-{name}.log")
        self.procs.append(p)
        return p

    def close(self) -> None:
        self.client.close()
        for p in reversed(self.procs):
            if p.poll() is None:
                p.terminate()
        for p in self.procs:
            try:
                p.wait(timeout=3)  # a worker whose scheduler went first can wait on it for long
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    pytest.importorskip("distributed")
    c = Cluster(tmp_path_factory.mktemp("dask"))
    try:
        yield c
    finally:
        c.close()


def test_dask_engine_gives_the_local_engines_episodes_and_resumes_across_engines(cluster, tmp_path, capsys):
    common = ["--episodes", "6", "--seed", "20", *SMALL, "--json"]
    local, dask_out, mixed = tmp_path / "local.jsonl", tmp_path / "dask.jsonl", tmp_path / "mixed.jsonl"
    rc, s_local = _campaign([*common, "--workers", "2", "--out", str(local)], capsys)
    assert rc == 0 and s_local["engine"] == "local"
    rc, s_dask = _campaign([*common, "--scheduler", cluster.address, "--out", str(dask_out)], capsys)
    assert rc == 0 and s_dask["engine"] == "dask" and s_dask["workers"] == 2 and s_dask["worker_threads"] == 2
    ref = _by_key(_records(local))
    assert len(ref) == 6 and _by_key(_records(dask_out)) == ref  # every field of every episode, timings aside
    for key in ("completion_rate", "collisions", "min_clearance_m", "lap_time_s_p50", "path_length_m_p50", "fallbacks"):
        assert s_dask[key] == s_local[key]
    # the workers loaded the kernels once, with one numba thread each
    info = cluster.client.run(lambda dask_worker: dask_worker.plugins["companion-campaign"].info)
    assert len(info) == 2
    assert all(w["numba_threads"] == 1 and w["fingerprint"] == campaign.code_fingerprint() for w in info.values())
    # resume across engines: half locally, the rest on the cluster, then nothing left locally
    rc, s = _campaign(
        ["--episodes", "3", "--seed", "20", *SMALL, "--json", "--workers", "1", "--out", str(mixed)], capsys
    )
    assert rc == 0 and s["ran"] == 3
    rc, s = _campaign([*common, "--scheduler", cluster.address, "--out", str(mixed), "--resume"], capsys)
    assert rc == 0 and s["ran"] == 3 and s["resumed"] == 3 and s["min_clearance_m"] == s_local["min_clearance_m"]
    rc, s = _campaign([*common, "--workers", "2", "--out", str(mixed), "--resume"], capsys)
    assert rc == 0 and s["ran"] == 0 and s["resumed"] == 6
    assert _by_key(_records(mixed)) == ref
    # an obstacle file travels with the job (the workers need not see the client's disk)
    obst = [
        "--obstacle",
        str(ROOT / "tests" / "obstacles" / OBSTACLE),
        "--episodes",
        "2",
        "--seed",
        "1",
        *SMALL,
        "--json",
    ]
    a, b = tmp_path / "oa.jsonl", tmp_path / "ob.jsonl"
    rc_a, _ = _campaign([*obst, "--workers", "1", "--out", str(a)], capsys)
    rc_b, _ = _campaign([*obst, "--scheduler", cluster.address, "--out", str(b)], capsys)
    assert rc_a == rc_b == 0 and _by_key(_records(a)) == _by_key(_records(b)) and len(_records(b)) == 2


def test_a_worker_killed_mid_episode_loses_and_duplicates_nothing(cluster, tmp_path):
    from distributed import Client

    victim = cluster.add_worker("victim")
    client = Client(cluster.address, timeout=30, set_as_default=False)
    try:
        client.wait_for_workers(3, timeout=60)
        addr = next(a for a, w in client.scheduler_info(n_workers=-1)["workers"].items() if w.get("name") == "victim")
        out = tmp_path / "killed.jsonl"
        n, seed = 14, 40
        proc = subprocess.Popen(
            [
                PY,
                "-m",
                "companion",
                "campaign",
                "--scheduler",
                cluster.address,
                "--episodes",
                str(n),
                "--seed",
                str(seed),
                *SMALL,
                "--out",
                str(out),
                "--json",
            ],
            cwd=ROOT,
            env=_env(),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        in_flight: list[str] = []
        t0 = time.monotonic()
        while time.monotonic() - t0 < 90 and proc.poll() is None:  # wait until the victim is inside an episode
            lines = len(out.read_text().splitlines()) if out.exists() else 0
            if lines >= 1:
                in_flight = client.run(
                    lambda dask_worker: [str(ts.key) for ts in dask_worker.state.executing], workers=[addr]
                )[addr]
                if in_flight:
                    os.kill(victim.pid, signal.SIGKILL)
                    break
            time.sleep(0.05)
        assert in_flight, "the victim worker never ran an episode"
        victim.wait(timeout=10)
        stdout, stderr = proc.communicate(timeout=120)
        assert proc.returncode == 0, stderr[-3000:]
    finally:
        client.close()
    recs = _records(out)
    seeds = sorted(r["seed"] for r in recs)
    assert seeds == list(range(seed, seed + n))  # none lost, none twice
    killed = {seed + int(k.rsplit("-", 1)[1]) for k in in_flight}
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["ran"] == n and summary["episodes"] == n
    # the episode the killed worker was running ran again elsewhere and gave its own result
    from companion.core.config import Params, with_overrides

    params = with_overrides(Params(), {"estimator.n_particles": 100})
    for s in killed:
        job = {
            "seed": s,
            "controller": "pf",
            "params": params,
            "noise": 0.1,
            "laps": 1.0,
            "max_time": 8.0,
            "stall_s": campaign.STALL_S,
            "controller_kwargs": {},
            "scenario": None,
        }
        again = {k: v for k, v in campaign.run_one(job).items() if k not in TIMING | {"_obstacle"}}
        got = next(r for r in recs if r["seed"] == s)
        assert {k: v for k, v in got.items() if k not in TIMING} == again


def test_bad_scheduler_arguments(capsys):
    assert main(["campaign", "--scheduler", "tcp://127.0.0.1:9", "--workers", "2"]) == 2
    assert "--workers is for the local engine" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------
# sweeps (local engine; the engine is the same code path as a plain campaign)


def test_sweep_combinations_summary_plot_and_resume(tmp_path, capsys):
    out, png = tmp_path / "sw.jsonl", tmp_path / "sw.png"
    args = [
        "--episodes",
        "2",
        "--seed",
        "3",
        "--particles",
        "100",
        "--max-time",
        "6",
        "--workers",
        "2",
        "--sweep",
        "d_des=1.2,1.6",
        "--sweep",
        "noise=0.05,0.1",
        "--out",
        str(out),
        "--plot",
        str(png),
        "--json",
    ]
    rc, s = _campaign(args, capsys)
    assert rc == 0
    recs = _records(out)
    assert len(recs) == 8 and len(_by_key(recs)) == 8
    rows = s["sweep"]["combinations"]
    assert s["sweep"]["keys"] == ["planner.d_des", "noise"]
    assert [r["values"] for r in rows] == [{"planner.d_des": d, "noise": n} for d in (1.2, 1.6) for n in (0.05, 0.1)]
    for row in rows:
        mine = [r for r in recs if r["sweep"] == row["values"]]
        assert row["episodes"] == 2 and sorted(r["seed"] for r in mine) == [3, 4]
        assert all(r["noise_m"] == row["values"]["noise"] for r in mine)
        for key in ("completion_rate", "collisions", "min_clearance_m", "lap_time_s_p50"):
            assert row[key] == campaign.summarize(mine)[key]
    d12 = {r["seed"]: r["path_length_m"] for r in recs if r["sweep"] == {"planner.d_des": 1.2, "noise": 0.05}}
    d16 = {r["seed"]: r["path_length_m"] for r in recs if r["sweep"] == {"planner.d_des": 1.6, "noise": 0.05}}
    assert d12 != d16  # d_des reached the planner
    assert png.stat().st_size > 10_000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # one combination run alone (--set, --noise) is the same episode
    single = tmp_path / "one.jsonl"
    rc, _ = _campaign(
        [
            "--episodes",
            "2",
            "--seed",
            "3",
            "--particles",
            "100",
            "--max-time",
            "6",
            "--workers",
            "1",
            "--set",
            "planner.d_des=1.6",
            "--noise",
            "0.05",
            "--out",
            str(single),
            "--json",
        ],
        capsys,
    )
    alone = {r["seed"]: {k: v for k, v in r.items() if k not in TIMING} for r in _records(single)}
    swept = {
        r["seed"]: {k: v for k, v in r.items() if k not in TIMING | {"sweep"}}
        for r in recs
        if r["sweep"] == {"planner.d_des": 1.6, "noise": 0.05}
    }
    assert rc == 0 and alone == swept
    # resume: nothing to run, the file unchanged
    rc, again = _campaign([*args, "--resume"], capsys)
    assert rc == 0 and again["ran"] == 0 and again["resumed"] == 8 and len(_records(out)) == 8
    assert again["sweep"]["combinations"][3]["min_clearance_m"] == rows[3]["min_clearance_m"]


@pytest.mark.parametrize(
    "bad, message",
    [
        (["--sweep", "d_des=0.2,1.4"], "planner.d_des: must be > vehicle.d0"),
        (["--sweep", "d_dez=1,2"], "not a parameter"),
        (["--sweep", "d_des"], "expected KEY=V1,V2"),
        (["--sweep", "d_des=1.2,"], "an empty value"),
        (["--sweep", "d_des=1.2,1.2"], "a value given twice"),
        (["--sweep", "n_particles=100,1.5"], "estimator.n_particles: must be an integer"),
        (["--sweep", "noise=0.1,-1"], "noise: must be a number >= 0"),
        (["--sweep", "direction=cw,ccw"], "own travel direction"),
        (["--sweep", "d_des=1.2", "--sweep", "planner.d_des=1.4"], "given twice"),
        (["--set", "j_max=3"], "planner.j_max: Assumption 3.1"),
        (["--set", "j_max"], "expected KEY=VALUE"),
        (["--plot", "x.png"], "needs --sweep"),
        (["--sweep", "d_des=1.2,1.4", "--tune-speed", "--controller", "sliding-mode"], "exclude each other"),
    ],
)
def test_bad_sweep_and_set_arguments_are_one_clear_error(bad, message, capsys):
    assert main(["campaign", "--episodes", "1", *bad]) == 2
    assert message in capsys.readouterr().err


def test_sweep_values_parse_like_set():
    assert campaign.parse_sweep(["d_des=1,1.5", "lambdas=[-1,0,1],[0]", "distance_cost=paper,symmetric"]) == [
        ("planner.d_des", [1, 1.5]),
        ("planner.lambdas", [[-1, 0, 1], [0]]),
        ("planner.distance_cost", ["paper", "symmetric"]),
    ]
    assert campaign.parse_set(["estimator.n_particles=300", "recovery=false"]) == {
        "estimator.n_particles": 300,
        "planner.recovery": False,
    }


# ---------------------------------------------------------------------------------------------
# the writer


def test_the_writer_records_an_episode_key_once(tmp_path):
    from companion.core.config import Params, with_overrides

    params = with_overrides(Params(), {"estimator.n_particles": 50})
    job = {
        "seed": 7,
        "controller": "pf",
        "params": params,
        "noise": 0.1,
        "laps": 1.0,
        "max_time": 0.5,
        "stall_s": None,
        "controller_kwargs": {},
        "scenario": "circle",
    }
    out = tmp_path / "w.jsonl"
    # the same episode delivered twice (as a rescheduled task could be) is written once
    recs, _ = campaign.run_campaign([job, dict(job)], 1, out)
    assert len(recs) == 1 and len(_records(out)) == 1
    # a key already in the file (resume) is not written again; another sweep combination is
    other = {**job, "sweep": {"planner.d_des": 1.4}}
    recs, _ = campaign.run_campaign([job, other], 1, out, written={campaign.episode_key(job)})
    assert [r.get("sweep") for r in recs] == [{"planner.d_des": 1.4}]
    assert [campaign.episode_key(r) for r in _records(out)] == [(7, "{}"), (7, '{"planner.d_des": 1.4}')]


def test_two_campaigns_cannot_append_to_one_file(tmp_path, capsys):
    out = tmp_path / "busy.jsonl"
    import fcntl

    with open(out, "a") as fh:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert main(["campaign", "--episodes", "1", "--workers", "1", "--out", str(out)]) == 2
    assert "another campaign is writing to this file" in capsys.readouterr().err
