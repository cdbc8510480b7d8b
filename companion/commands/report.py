"""``companion report``: run the measurement suite and write it up as ``logs/results/RESULTS.md``.

The report is the only author of measured figures: every number in RESULTS.md, and the headline
table between the ``results:headline`` markers in README.md, comes from a run of the project's own
commands (``companion bench``, ``simulate``, ``campaign``, ``demo``; ArduPilot's SITL through
``sim.ardupilot``). Each command runs as a subprocess (``python -m companion ...``) from the
repository's root, so its numbers are exactly what the command line gives; its JSON output is kept
under ``<out>/data/`` with the command, the UTC time, the host and the git commit.

Sections (``--only`` runs some of them; the others keep their last data, so one can be refreshed):

- ``bench``: ``companion bench`` over the particle counts.
- ``baselines``: the 13 obstacles (7 library scenarios, the 6 files in ``tests/obstacles/``) for
  ``pf`` (the defaults), ``sliding-mode``, ``pid-wall`` and ``--paper-literal``; and the same
  controllers on random obstacles (``companion campaign``).
- ``ablations``: every entry of ``companion.core.config.departures()`` on its own against the
  defaults, and the ``--unfiltered`` preset.
- ``campaigns``: ``companion campaign --episodes 1000`` and ``--faults --episodes 50``.
- ``demo``: ``companion demo --seed N --json --no-zenoh`` and the plot of seed 0.
- ``ardupilot``: laps against ArduPilot's SITL when ``ARDUPILOT_ROVER`` / ``ARDUPILOT_COPTER``
  are set (``sim/ardupilot.py``); otherwise the section says why it was skipped.
- ``response``: ``companion response --model M`` for each model of the scale: the response test
  flown by ArduPilot's SITL model M and by ``companion sim --model M``, both fitted, one figure per
  model (``response-M.png``, drawn from ``data/response-M.json``). It flies only where
  ``ARDUPILOT_ROVER`` / ``ARDUPILOT_COPTER`` are set; elsewhere a model keeps its stored comparison
  (and says so) or says why it was skipped.

Layout of ``--out`` (default ``logs/results/``): ``RESULTS.md``, the figures (``*.png``),
``data/<section>.json`` (one per section: provenance and every run's command and JSON),
``data/*.jsonl`` (campaign records) and ``data/configs/*.toml`` (the ablations' parameter files).
The document is rendered from the data files alone, so it always matches them.

``simulate`` runs go ``--jobs`` at a time (default: the core count) with ``NUMBA_NUM_THREADS=1``
each (the setpoints do not depend on the thread count); ``bench``, ``demo`` and the campaigns run
alone, as their commands show.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from companion.commands.results_doc import (  # noqa: F401  (HEADLINE_*, TITLES, render_headline: the report's API)
    CONTROLLERS,
    HEADLINE_END,
    HEADLINE_START,
    SECTIONS,
    TITLES,
    _get,
    load_sections,
    read_jsonl,
    render_document,
    render_headline,
    short_name,
    write_headline,
)
from sim.ardupilot import HELD_OUT

LIBRARY = ("simple", "complex", "circle", "ellipse", "rounded-l", "wall", "small-circle")
FILES = tuple(
    f"tests/obstacles/{n}.json" for n in ("cross", "u-shape", "star", "thin-wall", "gentle-spline", "tiny-circle-ccw")
)
DEFAULT_OUT = Path("logs") / "results"
DEMO_FIGURE = "demo-complex.png"


@dataclass(frozen=True)
class Scale:
    """How much of the suite runs. ``None`` leaves a command's own default in place."""

    name: str  # "full", "quick" (labelled in the document), or a test's own
    bench_particles: tuple[int, ...]
    bench_steps: int | None
    bench_reference_steps: int | None
    obstacles: tuple[str, ...]  # library names or obstacle files (relative to the repository)
    particles: int | None  # --particles of the pf runs
    max_time: float | None  # --max-time of simulate, campaign and demo
    random_episodes: int  # episodes per controller on random obstacles
    ablation_obstacles: tuple[str, ...]
    campaign_episodes: int
    fault_episodes: int
    demo_seeds: tuple[int, ...]
    ardupilot: tuple[str, ...]  # vehicles flown against ArduPilot's SITL ("rover", "copter")
    response: tuple[str, ...] = ()  # models compared with ArduPilot's SITL ("rover", "rover-skid", "quad")
    ardupilot_obstacles: tuple[str, ...] = ()  # concave obstacles flown on ArduPilot (sim.ardupilot.OBSTACLE_LAPS)


FULL = Scale(
    name="full",
    bench_particles=(1000, 5000, 20000, 50000, 100000),
    bench_steps=None,
    bench_reference_steps=None,
    obstacles=LIBRARY + FILES,
    particles=None,
    max_time=None,
    random_episodes=100,
    ablation_obstacles=LIBRARY + FILES,
    campaign_episodes=1000,
    fault_episodes=50,
    demo_seeds=(0, 1, 2, 3, 4),
    ardupilot=("rover", "copter"),
    response=("rover", "rover-skid", "quad"),
    ardupilot_obstacles=(
        "rover",
        "rover-skid",
        "copter",
        "copter-wind",
        *(f"{v} {o}" for o in HELD_OUT for v in ("rover-skid", "copter")),
    ),
)
QUICK = Scale(
    name="quick",
    bench_particles=(1000, 5000),
    bench_steps=100,
    bench_reference_steps=5,
    obstacles=("small-circle", "rounded-l", "tests/obstacles/tiny-circle-ccw.json"),
    particles=1000,
    max_time=None,
    random_episodes=4,
    ablation_obstacles=("rounded-l",),
    campaign_episodes=10,
    fault_episodes=4,
    demo_seeds=(0,),
    ardupilot=("rover",),
    response=("rover",),
)


# ---------------------------------------------------------------------------------------------
# provenance: time, host, commit


def utc_now() -> str:
    return datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def repo_root() -> Path:
    """The repository the commands run in: the working directory when it holds the obstacle files,
    else the checkout this package was imported from."""
    cwd = Path.cwd()
    if (cwd / "tests" / "obstacles").is_dir():
        return cwd
    here = Path(__file__).resolve().parents[2]
    return here if (here / "tests" / "obstacles").is_dir() else cwd


def host_info() -> dict[str, Any]:
    """CPU model, cores, the numba target and threads, Python, and the load when asked."""
    cpu: dict[str, str] = {}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, val = line.partition(":")
            key = key.strip()
            if key in ("model name", "cpu family", "model", "flags") and key not in cpu:
                cpu[key] = val.strip()
    except OSError:
        pass
    flags = set(cpu.get("flags", "").split())
    info: dict[str, Any] = {
        "cpu_model": cpu.get("model name") or platform.processor() or platform.machine(),
        "cpu_family": cpu.get("cpu family"),
        "cpu_model_number": cpu.get("model"),
        "vector_isa": next((isa for isa in ("avx512f", "avx2", "avx", "sse4_2") if isa in flags), None),
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "loadavg": _loadavg(),
    }
    try:
        import llvmlite.binding as llvm
        import numba

        info["numba"] = numba.__version__
        info["numba_target"] = llvm.get_host_cpu_name()
        info["numba_threads"] = int(numba.config.NUMBA_NUM_THREADS)  # type: ignore[attr-defined]
    except Exception as exc:  # numba is a dependency; a broken install is still reported, not fatal
        info["numba"] = f"unavailable: {exc}"
    return info


def _loadavg() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def git_info(root: Path) -> dict[str, Any]:
    """The commit and whether the code that produces results (companion/, sim/, protocols/,
    pyproject.toml, tests/obstacles/) differs from it."""

    def git(*a: str) -> str:
        return subprocess.run(["git", "-C", str(root), *a], capture_output=True, text=True, check=True).stdout

    try:
        commit = git("rev-parse", "HEAD").strip()
        status = git(
            "status", "--porcelain", "--", "companion", "sim", "protocols", "pyproject.toml", "tests/obstacles"
        )
    except (OSError, subprocess.CalledProcessError) as exc:
        return {"commit": None, "dirty": None, "note": f"not a git checkout ({exc.__class__.__name__})"}
    dirty = [ln[3:] for ln in status.splitlines() if ln.strip()]
    return {"commit": commit, "dirty": bool(dirty), "dirty_files": dirty[:20]}


def code_sha256() -> str:
    from companion.commands.episode import code_fingerprint

    return code_fingerprint()


# ---------------------------------------------------------------------------------------------
# running the commands


@dataclass
class Cmd:
    """One command line: ``companion <argv>`` with ``env`` added; ``shown`` replaces argv items
    for the document (a temporary directory becomes ``"$(mktemp -d)"``)."""

    argv: list[str]
    env: dict[str, str] = field(default_factory=dict)
    shown_as: dict[str, str] = field(default_factory=dict)
    timeout_s: float | None = None

    @property
    def key(self) -> str:
        return json.dumps([self.argv, self.env])

    def shown(self) -> str:
        words = [self.shown_as.get(a, shlex.quote(a)) for a in self.argv]
        env = " ".join(f"{k}={shlex.quote(v)}" for k, v in sorted(self.env.items()))
        return (env + " " if env else "") + "companion " + " ".join(words)


def run_cmd(cmd: Cmd, root: Path) -> dict[str, Any]:
    """Run ``cmd`` from ``root`` and return its record: the command, times, exit code, and the
    JSON object its last JSON line printed (``result``; None with ``error`` when there is none)."""
    started = utc_now()
    t0 = time.perf_counter()
    env = dict(os.environ, **cmd.env)
    try:
        proc = subprocess.run(
            [sys.executable, "-m", "companion", *cmd.argv],
            cwd=root,
            env=env,
            capture_output=True,
            text=True,
            timeout=cmd.timeout_s,
        )
        rc, out, err = proc.returncode, proc.stdout, proc.stderr
    except subprocess.TimeoutExpired as exc:
        rc, out, err = None, _text(exc.stdout), _text(exc.stderr) + f"\ntimed out after {cmd.timeout_s:g} s"
    wall = time.perf_counter() - t0
    result = None
    for line in reversed(out.splitlines()):
        if line.startswith("{"):
            try:
                result = json.loads(line)
            except json.JSONDecodeError:
                continue
            break
    rec: dict[str, Any] = {
        "command": cmd.shown(),
        "argv": cmd.argv,
        "env": cmd.env,
        "started_utc": started,
        "finished_utc": utc_now(),
        "wall_s": round(wall, 3),
        "returncode": rc,
        "result": result,
    }
    if rc != 0 or result is None:
        tail = [ln for ln in err.strip().splitlines() if ln.strip()][-3:]
        rec["error"] = f"exit code {rc}: " + (" | ".join(tail) if tail else "no output")
    return rec


def _text(b: bytes | str | None) -> str:
    if b is None:
        return ""
    return b.decode(errors="replace") if isinstance(b, bytes) else b


class Context:
    """What every section needs: where to write, how much to run, and the runs so far."""

    def __init__(self, out: Path, scale: Scale, jobs: int, log: Callable[[str], None]) -> None:
        self.out = out
        self.data = out / "data"
        self.scale = scale
        self.jobs = max(1, jobs)
        self.root = repo_root()
        self.log = log
        self._cache: dict[str, dict] = {}

    def rel(self, path: Path) -> str:
        """``path`` as a command argument: relative to the repository when inside it."""
        p = Path(path).resolve()
        try:
            return str(p.relative_to(self.root.resolve()))
        except ValueError:
            return str(p)

    def run(self, cmds: Sequence[Cmd], parallel: bool = False, label: str = "") -> list[dict]:
        """Run ``cmds`` (``parallel``: ``jobs`` at a time) and return their records in order; a
        command already run by this report is not run again."""
        todo = [c for c in dict.fromkeys(c.key for c in cmds) if c not in self._cache]
        by_key = {c.key: c for c in cmds}
        done = [0]

        def one(key: str) -> None:
            rec = run_cmd(by_key[key], self.root)
            self._cache[key] = rec
            done[0] += 1
            status = "ok" if "error" not in rec else rec["error"]
            self.log(f"{label} {done[0]}/{len(todo)} ({rec['wall_s']:.0f} s): {rec['command']}: {status}")

        if parallel and self.jobs > 1:
            with ThreadPoolExecutor(self.jobs) as pool:
                list(pool.map(one, todo))
        else:
            for key in todo:
                one(key)
        return [self._cache[c.key] for c in cmds]


def obstacle_args(obstacle: str) -> list[str]:
    return ["--obstacle", obstacle] if obstacle.endswith(".json") else ["--scenario", obstacle]


def simulate_cmd(ctx: Context, obstacle: str, extra: Sequence[str], pf: bool = True) -> Cmd:
    argv = ["simulate", *obstacle_args(obstacle), *extra]
    if pf and ctx.scale.particles is not None:
        argv += ["--particles", str(ctx.scale.particles)]
    if ctx.scale.max_time is not None:
        argv += ["--max-time", f"{ctx.scale.max_time:g}"]
    return Cmd([*argv, "--json", "--no-log"], env={"NUMBA_NUM_THREADS": "1"}, timeout_s=3600)


def simulate_template(ctx: Context, options: str) -> str:
    """The shape of this scale's simulate commands, for a table's provenance line."""
    shown = simulate_cmd(ctx, "NAME", ["OPTIONS"]).shown()
    return shown.replace("--scenario NAME", "(--scenario NAME | --obstacle FILE)").replace("OPTIONS", options)


def campaign_cmd(
    ctx: Context, episodes: int, extra: Sequence[str], out_name: str, pf: bool = True, remove: bool = True
) -> Cmd:
    path = ctx.data / out_name
    if remove:  # a campaign appends: the file holds this run's records only
        path.unlink(missing_ok=True)
        shutil.rmtree(path.with_name(path.name + ".obstacles"), ignore_errors=True)
    argv = ["campaign", "--episodes", str(episodes), "--seed", "0", *extra]
    if pf and ctx.scale.particles is not None:
        argv += ["--particles", str(ctx.scale.particles)]
    if ctx.scale.max_time is not None:
        argv += ["--max-time", f"{ctx.scale.max_time:g}"]
    return Cmd([*argv, "--json", "--out", ctx.rel(path)])


# ---------------------------------------------------------------------------------------------
# the sections: each runs its commands and returns its data (written as data/<section>.json)


def section_bench(ctx: Context) -> dict[str, Any]:
    s = ctx.scale
    argv = ["bench", "--particles", *map(str, s.bench_particles)]
    if s.bench_steps is not None:
        argv += ["--steps", str(s.bench_steps)]
    if s.bench_reference_steps is not None:
        argv += ["--reference-steps", str(s.bench_reference_steps)]
    (run,) = ctx.run([Cmd([*argv, "--json"], timeout_s=7200)], label="bench")
    data = {"runs": [run]}
    _figure(ctx, "bench.png", _plot_bench, data)
    return data


def section_baselines(ctx: Context) -> dict[str, Any]:
    cmds, where = [], []
    for obstacle in ctx.scale.obstacles:
        for name, opts in CONTROLLERS.items():
            cmds.append(simulate_cmd(ctx, obstacle, opts, pf=name in ("pf", "paper-literal")))
            where.append({"obstacle": obstacle, "controller": name})
    runs = ctx.run(cmds, parallel=True, label="baselines")
    templates = {
        "simulate": simulate_template(ctx, "[--controller sliding-mode | --controller pid-wall | --paper-literal]")
        + (" (--particles for pf and paper-literal only)" if ctx.scale.particles is not None else ""),
        "campaign": campaign_cmd(ctx, ctx.scale.random_episodes, ["OPTIONS"], "random-NAME.jsonl", remove=False)
        .shown()
        .replace("OPTIONS", "[--controller sliding-mode | --controller pid-wall | --paper-literal]"),
    }
    random = []
    for name, opts in CONTROLLERS.items():
        pf = name in ("pf", "paper-literal")
        cmd = campaign_cmd(ctx, ctx.scale.random_episodes, opts, f"random-{name}.jsonl", pf=pf)
        (run,) = ctx.run([cmd], label=f"baselines (random, {name})")
        random.append({"controller": name, "records": f"random-{name}.jsonl", **run})
    data = {"runs": [{**w, **r} for w, r in zip(where, runs)], "random": random, "templates": templates}
    _figure(ctx, "baselines.png", _plot_baselines, data)
    return data


def departures_registry() -> tuple[list[Any] | None, str]:
    """``companion.core.config.departures()``, or None and the reason it is not there."""
    from companion.core import config

    fn = getattr(config, "departures", None)
    if fn is None:
        return None, "companion.core.config has no departures() registry in this checkout"
    return list(fn()), ""


# The value an ablation (a switch off by default) is measured at, when the registry does not give
# one: the value its parameter's comment in companion/core/config.py names. The registry's own
# (an ``ablation`` attribute of the Departure) wins.
ABLATION_ON: dict[str, Any] = {"vehicle.rest_speed": 0.05}


def ablation_value(dep: Any) -> tuple[bool, Any, str]:
    """(usable, value, note): the paper's value for kind "default", the switched-on value for kind
    "ablation" (the registry's ``ablation`` attribute, :data:`ABLATION_ON`, or True for a switch
    off by default)."""
    if dep.kind == "default":
        return True, dep.paper, "the paper's value"
    if getattr(dep, "ablation", None) is not None:
        return True, dep.ablation, "switched on"
    if dep.field in ABLATION_ON:
        return True, ABLATION_ON[dep.field], "switched on (the value companion/core/config.py names)"
    if isinstance(dep.default, bool):
        return True, not dep.default, "switched on"
    return False, None, f"the registry gives no switched-on value for {dep.field} (default {dep.default!r})"


def _toml_value(field_name: str, value: Any) -> str:
    if value is None:
        if field_name.endswith("distance_quantile"):
            return '"mean"'  # the parameters file's word for None (the mean over particles)
        raise ValueError("None has no TOML form")
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(_toml_value(field_name, v) for v in value) + "]"
    raise ValueError(f"{type(value).__name__} has no TOML form")


def _toml(values: dict[str, Any]) -> str:
    sections: dict[str, list[str]] = {}
    for dotted, v in values.items():
        section, _, name = dotted.partition(".")
        sections.setdefault(section, []).append(f"{name} = {_toml_value(dotted, v)}")
    return "".join(f"[{sec}]\n" + "\n".join(lines) + "\n" for sec, lines in sections.items())


def write_ablation_config(
    ctx: Context, dep: Any, value: Any, registry: Sequence[Any] = ()
) -> tuple[Path | None, dict[str, Any], str]:
    """A parameters file that sets ``dep.field`` to ``value`` on the defaults, checked by loading it
    back. When that alone breaks a rule of another departure (``steer_at_hold`` needs a first-step
    change of 0), that departure goes to its paper value too and the note says so. Returns (path or
    None, every value set, note)."""
    from companion.core import config

    papers = {d.field: d.paper for d in registry}
    values = {dep.field: value}
    notes = []
    path = ctx.data / "configs" / f"{dep.field}.toml"
    path.parent.mkdir(parents=True, exist_ok=True)
    for _ in range(len(papers) + 1):
        try:
            body = _toml(values)
        except ValueError as exc:
            return None, values, f"{dep.field} = {value!r}: {exc}"
        changed = ", ".join(f"{k} = {v!r}" for k, v in values.items())
        head = f"# companion report, ablations: {changed}; the rest the defaults\n"
        path.write_text(head + body, encoding="utf-8")
        try:
            p = config.load(path)
        except config.ConfigError as exc:
            if exc.field in papers and exc.field not in values:
                values[exc.field] = papers[exc.field]
                notes.append(f"with {exc.field} at its paper value too ({exc.field}: {exc.rule})")
                continue
            path.unlink()
            return None, values, f"not valid alone: {exc}"
        for dotted, want in values.items():
            section, _, name = dotted.partition(".")
            got = getattr(getattr(p, section), name)
            if _norm(got) != _norm(want):
                return None, values, f"{path.name} loads {dotted} as {got!r}, not {want!r}"
        return path, values, "; ".join(notes)
    return None, values, "no valid combination"


def _norm(v: Any) -> Any:
    return list(v) if isinstance(v, (tuple, list)) else v


def section_ablations(ctx: Context) -> dict[str, Any]:
    obstacles = ctx.scale.ablation_obstacles
    deps, reason = departures_registry()
    rows: list[dict[str, Any]] = [
        {"name": "defaults", "kind": "reference", "options": []},
        {"name": "--unfiltered", "kind": "preset", "options": ["--unfiltered"]},
        {"name": "--paper-literal", "kind": "preset", "options": ["--paper-literal"]},
    ]
    if ctx.data.joinpath("configs").is_dir():
        shutil.rmtree(ctx.data / "configs")
    for dep in deps or []:
        ok, value, note = ablation_value(dep)
        row: dict[str, Any] = {
            "name": dep.field,
            "kind": dep.kind,
            "paper": _jsonable(dep.paper),
            "default": _jsonable(dep.default),
            "value": _jsonable(value),
            "why": dep.why,
            "note": note,
        }
        if ok:
            try:
                row["value_text"] = _toml_value(dep.field, value)
            except ValueError:
                row["value_text"] = repr(value)
            path, values, why = write_ablation_config(ctx, dep, value, deps or [])
            if path is None:
                row["skipped"] = why
            else:
                row["options"] = ["--config", ctx.rel(path)]
                row["also"] = {k: _jsonable(v) for k, v in values.items() if k != dep.field}
                if why:
                    row["note"] = why
        else:
            row["skipped"] = note
        rows.append(row)
    cmds, where = [], []
    for i, row in enumerate(rows):
        if "options" not in row:
            continue
        for obstacle in obstacles:
            cmds.append(simulate_cmd(ctx, obstacle, row["options"]))
            where.append((i, obstacle))
    runs = ctx.run(cmds, parallel=True, label="ablations")
    template = simulate_template(ctx, "[--config data/configs/SWITCH.toml | --unfiltered | --paper-literal]")
    for row in rows:
        row["runs"] = {}
    for (i, obstacle), run in zip(where, runs):
        rows[i]["runs"][obstacle] = run
    data: dict[str, Any] = {"obstacles": list(obstacles), "rows": rows, "template": template}
    if deps is None:
        data["registry_missing"] = reason
    # the unfiltered planner's own plot (its turn rate chatters among eq. (8)'s few values)
    plot_on = "complex" if "complex" in obstacles else obstacles[0]
    plot = ctx.out / f"unfiltered-{short_name(plot_on)}.png"
    cmd = simulate_cmd(ctx, plot_on, ["--unfiltered", "--plot", ctx.rel(plot)])
    (run,) = ctx.run([cmd], label="ablations (plot)")
    data["unfiltered_plot"] = {"file": plot.name, "obstacle": plot_on, **run}
    _figure(ctx, "ablations.png", _plot_ablations, data)
    return data


def section_campaigns(ctx: Context) -> dict[str, Any]:
    s = ctx.scale
    plain = campaign_cmd(ctx, s.campaign_episodes, [], "campaign.jsonl")
    faults = campaign_cmd(ctx, s.fault_episodes, ["--faults"], "campaign-faults.jsonl")
    runs = ctx.run([plain], label="campaigns") + ctx.run([faults], label="campaigns (faults)")
    data = {
        "runs": [
            {"name": "random", "records": "campaign.jsonl", **runs[0]},
            {"name": "faults", "records": "campaign-faults.jsonl", **runs[1]},
        ]
    }
    _figure(ctx, "campaign.png", _plot_campaign, data)
    return data


def section_demo(ctx: Context) -> dict[str, Any]:
    runs = []
    with tempfile.TemporaryDirectory(prefix="companion-report-") as tmp:
        for seed in ctx.scale.demo_seeds:
            argv = ["demo", "--seed", str(seed), "--json", "--no-zenoh", "--log-dir", tmp]
            if ctx.scale.particles is not None:
                argv += ["--particles", str(ctx.scale.particles)]
            if ctx.scale.max_time is not None:
                argv += ["--max-time", f"{ctx.scale.max_time:g}"]
            if seed == ctx.scale.demo_seeds[0]:
                argv += ["--plot", ctx.rel(ctx.out / DEMO_FIGURE)]
            cmd = Cmd(argv, shown_as={tmp: '"$(mktemp -d)"'}, timeout_s=1800)
            runs += ctx.run([cmd], label=f"demo (seed {seed})")
    data = {"runs": runs, "figure": DEMO_FIGURE if runs and "error" not in runs[0] else None}
    return data


def section_ardupilot(ctx: Context) -> dict[str, Any]:
    from sim import ardupilot

    laps: list[dict[str, Any]] = []
    for vehicle in ctx.scale.ardupilot:
        setup = ardupilot.setup_from_env(vehicle)
        if isinstance(setup, str):
            laps.append({"vehicle": vehicle, "skipped": setup})
            continue
        service_args, budget = ardupilot.CIRCLE_LAPS[vehicle]
        started = utc_now()
        t0 = time.perf_counter()
        with tempfile.TemporaryDirectory(prefix=f"companion-ardupilot-{vehicle}-") as tmp:
            try:
                lap = ardupilot.run_lap(setup, Path(tmp), service_args, budget)
            except OSError as exc:
                laps.append({"vehicle": vehicle, "skipped": f"could not start: {exc}"})
                continue
            commands = [c.replace(tmp, '"$WORKDIR"') for c in lap.commands]
        obstacle = f"{ardupilot.CIRCLE_RADIUS_M:g} m circle, {ardupilot.CIRCLE_CLEARANCE_M:g} m to the left"
        laps.append(_lap_record(ctx, vehicle, setup, lap, obstacle, commands, started, t0))
    for name in ctx.scale.ardupilot_obstacles:
        laps.append(_obstacle_lap(ctx, name))
    if not ctx.scale.ardupilot:
        laps.append({"vehicle": "-", "skipped": f"the {ctx.scale.name} scale flies no ArduPilot laps"})
    return {"laps": laps}


def _obstacle_lap(ctx: Context, name: str) -> dict[str, Any]:
    """One lap against ArduPilot (sim.ardupilot.OBSTACLE_LAPS ``name``) and the same preset's lap
    of the same obstacle in ``companion simulate`` (the same particles, wind and seed 0)."""
    from sim import ardupilot

    spec = ardupilot.OBSTACLE_LAPS[name]
    available = ardupilot.response_setup(spec.model)
    if isinstance(available, str):
        return {"vehicle": name, "skipped": available}
    if ardupilot.free_instance() is None:
        return {"vehicle": name, "skipped": "no free ArduPilot instance ports on loopback"}
    extra = ["--model", spec.model, "--seed", "0", "--particles", str(ardupilot.LAP_PARTICLES)]
    extra += ["--wind", spec.wind] if spec.wind else []
    (ref,) = ctx.run([simulate_cmd(ctx, spec.obstacle, extra)], label=f"ardupilot (simulate {name})")
    started = utc_now()
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix=f"companion-ardupilot-{name}-") as tmp:
        try:
            setup, lap = ardupilot.run_obstacle_lap(name, Path(tmp))
        except OSError as exc:
            return {"vehicle": name, "skipped": f"could not start: {exc}"}
        assert lap is not None and not isinstance(setup, str)
        commands = [c.replace(tmp, '"$WORKDIR"') for c in lap.commands]
    obstacle = spec.obstacle + (f", wind {spec.wind}" if spec.wind else "")
    rec = _lap_record(ctx, name, setup, lap, obstacle, commands, started, t0)
    rec["commands"].append(ref["command"])
    rec["simulate"] = {k: (ref.get("result") or {}).get(k) for k in ("lap_time_s", "laps", "max_stall_s")}
    return rec


def _lap_record(
    ctx: Context, vehicle: str, setup: Any, lap: Any, obstacle: str, commands: list[str], started: str, t0: float
) -> dict[str, Any]:
    """The record of one ArduPilot lap (sim.ardupilot.LapResult), with an error when the service
    failed or the rangefinder printed no truth; logged."""
    rec: dict[str, Any] = {
        "vehicle": vehicle,
        "model": setup.model,
        "binary": str(setup.binary),
        "speedup": setup.speedup,
        "obstacle": obstacle,
        "commands": list(commands),
        "command": " && ".join(commands),
        "started_utc": started,
        "finished_utc": utc_now(),
        "wall_s": round(time.perf_counter() - t0, 1),
        "service_returncode": lap.service_returncode,
        "result": lap.truth,
        "flight": lap.flight,
    }
    if lap.truth is None or lap.service_returncode != 0:
        rec["error"] = f"service exit code {lap.service_returncode}; attach: {lap.attach_stderr.strip()[-300:]}"
    ctx.log(f"ardupilot {vehicle}: {'ok' if 'error' not in rec else rec['error']}")
    return rec


RESPONSE_SPEEDUP = 2.0  # both SITLs' speed-up in the response comparison


def response_figure(model: str) -> str:
    return f"response-{model}.png"


def _draw_response(ctx: Context, rec: dict[str, Any]) -> None:
    """The comparison's figure, from its data file; ``rec["figure"]`` names it when drawn."""
    from companion.commands.response import plot

    name = response_figure(rec["model"])
    try:
        drawn = plot(json.loads((ctx.data / rec["data"]).read_text(encoding="utf-8")), ctx.out / name)
    except Exception as exc:  # a figure must not lose the section's numbers
        ctx.log(f"figure {name} failed: {exc}")
        drawn = False
    if drawn:
        rec["figure"] = name
    else:
        rec.pop("figure", None)
        (ctx.out / name).unlink(missing_ok=True)


def section_response(ctx: Context) -> dict[str, Any]:
    from sim import ardupilot

    try:
        stored = json.loads((ctx.data / "response.json").read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        stored = {}
    kept = {c["model"]: (c, stored["provenance"]) for c in stored.get("comparisons", []) if c.get("result")}
    comparisons: list[dict[str, Any]] = []
    for model in ctx.scale.response:
        setup = ardupilot.response_setup(model)
        if isinstance(setup, str):
            if model in kept:
                old, prov = kept[model]
                old_prov = old.get("kept_provenance") or {k: prov[k] for k in ("host", "git", "scale")}
                comparisons.append({**old, "kept": setup, "kept_provenance": old_prov})
            else:
                comparisons.append({"model": model, "skipped": setup})
            continue
        data_file = f"response-{model}.json"
        with tempfile.TemporaryDirectory(prefix=f"companion-response-{model}-") as tmp:
            argv = ["response", "--model", model, "--speedup", f"{RESPONSE_SPEEDUP:g}", "--log-dir", tmp]
            argv += ["--data", ctx.rel(ctx.data / data_file)]
            cmd = Cmd(argv, shown_as={tmp: '"$(mktemp -d)"'}, timeout_s=3600)
            rec = {"model": model, "data": data_file, **ctx.run([cmd], label=f"response ({model})")[0]}
        if rec.get("result"):
            _draw_response(ctx, rec)
        comparisons.append(rec)
    if not ctx.scale.response:
        comparisons.append({"model": "-", "skipped": f"the {ctx.scale.name} scale compares no responses"})
    return {"speedup": RESPONSE_SPEEDUP, "comparisons": comparisons}


RUNNERS: dict[str, Callable[[Context], dict[str, Any]]] = {
    "bench": section_bench,
    "baselines": section_baselines,
    "ablations": section_ablations,
    "campaigns": section_campaigns,
    "demo": section_demo,
    "ardupilot": section_ardupilot,
    "response": section_response,
}


def _jsonable(v: Any) -> Any:
    if isinstance(v, tuple):
        return [_jsonable(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


# ---------------------------------------------------------------------------------------------
# figures (drawn when a section runs, from the data it stores)


def _figure(ctx: Context, name: str, draw: Callable[[Context, dict, Path], bool], data: dict) -> None:
    path = ctx.out / name
    try:
        import matplotlib

        matplotlib.use("Agg")
        drawn = draw(ctx, data, path)
    except Exception as exc:  # a figure must not lose the section's numbers
        ctx.log(f"figure {name} failed: {exc}")
        drawn = False
    if drawn:
        data["figure"] = name
    elif path.exists():
        path.unlink()


def _plot_bench(ctx: Context, data: dict, path: Path) -> bool:
    import matplotlib.pyplot as plt

    res = (data["runs"][0].get("result") or {}).get("results") or []
    if not res:
        return False
    n = [r["particles"] for r in res]
    fig, ax = plt.subplots(figsize=(7, 4.2), constrained_layout=True)
    ax.loglog(n, [r["update_ms_p50"] for r in res], "o-", label="update p50")
    ax.loglog(n, [r["update_ms_p99"] for r in res], "s--", label="update p99")
    ref = [(r["particles"], r["reference_ms_p50"]) for r in res if r.get("reference_ms_p50")]
    if ref:
        ax.loglog(*zip(*ref), "^:", label="numpy reference p50")
    ax.axhline(100.0, color="0.5", lw=1, ls="-.", label="control period (100 ms)")
    ax.set_xlabel("particles")
    ax.set_ylabel("ms per control update")
    ax.set_title("companion bench: one control update (estimator + planner)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def _plot_baselines(ctx: Context, data: dict, path: Path) -> bool:
    import matplotlib.pyplot as plt
    import numpy as np

    obstacles = list(dict.fromkeys(r["obstacle"] for r in data["runs"]))
    names = list(CONTROLLERS)
    lap = {(r["obstacle"], r["controller"]): _get(r, "lap_time_s") for r in data["runs"]}
    fig, ax = plt.subplots(figsize=(max(7, 0.9 * len(obstacles) + 3), 4.5), constrained_layout=True)
    x = np.arange(len(obstacles))
    w = 0.8 / len(names)
    for k, name in enumerate(names):
        vals = [lap.get((o, name)) for o in obstacles]
        ax.bar(x + (k - 1.5) * w, [v if v is not None else 0 for v in vals], w, label=name)
    ax.set_xticks(x, [short_name(o) for o in obstacles], rotation=30, ha="right")
    ax.set_ylabel("lap time (s); no bar: no full lap")
    ax.set_title("companion simulate: one lap, seed 0")
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=8)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def _plot_ablations(ctx: Context, data: dict, path: Path) -> bool:
    import matplotlib.pyplot as plt
    import numpy as np

    rows = [r for r in data["rows"] if r.get("runs") and r["kind"] != "reference"]
    obstacles = data["obstacles"]
    ref = next(r for r in data["rows"] if r["kind"] == "reference")
    if not rows:
        return False
    m = np.full((len(rows), len(obstacles)), np.nan)
    for i, r in enumerate(rows):
        for j, o in enumerate(obstacles):
            a, b = _get(r["runs"].get(o), "lap_time_s"), _get(ref["runs"].get(o), "lap_time_s")
            if a is not None and b:
                m[i, j] = a / b
    fig, ax = plt.subplots(figsize=(max(7, 0.6 * len(obstacles) + 4), 0.32 * len(rows) + 2), constrained_layout=True)
    im = ax.imshow(np.log2(m), cmap="RdBu_r", vmin=-1, vmax=1, aspect="auto")
    for i in range(len(rows)):
        for j in range(len(obstacles)):
            dark = not np.isnan(m[i, j]) and abs(np.log2(m[i, j])) > 0.6
            label = "x" if np.isnan(m[i, j]) else f"{m[i, j]:.2f}"
            ax.text(j, i, label, ha="center", va="center", fontsize=6, color="white" if dark else "black")
    ax.set_xticks(range(len(obstacles)), [short_name(o) for o in obstacles], rotation=30, ha="right")
    ax.set_yticks(range(len(rows)), [r["name"] for r in rows], fontsize=7)
    fig.colorbar(im, ax=ax, label="log2(lap / defaults' lap); x: no full lap", shrink=0.8)
    ax.set_title("one switch at a time against the defaults: lap-time ratio")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def _plot_campaign(ctx: Context, data: dict, path: Path) -> bool:
    import matplotlib.pyplot as plt

    recs = read_jsonl(ctx.data / data["runs"][0]["records"])
    if not recs:
        return False
    laps = [r["lap_time_s"] for r in recs if r.get("completed") and r.get("lap_time_s") is not None]
    clear = [r["min_clearance_m"] for r in recs if r.get("min_clearance_m") is not None]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.8), constrained_layout=True)
    a1.hist(laps, bins="auto", color="tab:blue")
    a1.set_xlabel("lap time (s)")
    a1.set_ylabel("episodes")
    a2.hist(clear, bins="auto", color="tab:green")
    a2.axvline(0.3, color="tab:red", lw=1.5, label="d0 = 0.3 m")
    a2.set_xlabel("min clearance over the lap (m)")
    a2.legend(fontsize=8)
    fig.suptitle(f"companion campaign: {len(recs)} random obstacles")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


FIGURES: dict[str, tuple[str, Callable[[Context, dict, Path], bool]]] = {
    "bench": ("bench.png", _plot_bench),
    "baselines": ("baselines.png", _plot_baselines),
    "ablations": ("ablations.png", _plot_ablations),
    "campaigns": ("campaign.png", _plot_campaign),
}


def redraw_figures(ctx: Context) -> None:
    """Draw every section's figure again from its stored data (``--render-only``)."""
    for name, data in load_sections(ctx.out).items():
        if data is not None and data.get("figure") and name in FIGURES:
            _figure(ctx, *FIGURES[name], dict(data))
        if name == "response" and data is not None:
            for rec in data.get("comparisons", []):
                if rec.get("figure"):
                    _draw_response(ctx, dict(rec))


# ---------------------------------------------------------------------------------------------
# the driver


def build(
    out: Path,
    scale: Scale,
    only: Sequence[str] = SECTIONS,
    jobs: int | None = None,
    log: Callable[[str], None] | None = None,
    readme: Path | None = None,
    redraw: bool = False,
) -> Path:
    """Run the sections in ``only`` at ``scale`` into ``out``, render ``out/RESULTS.md`` from every
    section's data there (``redraw``: the figures too), and (``readme``) rewrite the README's
    headline. Returns the document's path."""
    out = Path(out)
    (out / "data").mkdir(parents=True, exist_ok=True)
    say = log or (lambda line: print(f"companion report: {line}", file=sys.stderr, flush=True))
    ctx = Context(out, scale, jobs or os.cpu_count() or 1, say)
    git = git_info(ctx.root)
    code = code_sha256()
    for name in SECTIONS:
        if name not in only:
            continue
        say(f"section {name} ({scale.name})")
        started, t0 = utc_now(), time.perf_counter()
        host = host_info()
        data = RUNNERS[name](ctx)
        host["loadavg_end"] = _loadavg()
        data = {
            "section": name,
            "provenance": {
                "scale": asdict(scale),
                "started_utc": started,
                "finished_utc": utc_now(),
                "duration_s": round(time.perf_counter() - t0, 1),
                "host": host,
                "git": git,
                "code_sha256": code,
                "report_command": "companion report " + " ".join(_report_args(scale, only)),
            },
            **data,
        }
        (out / "data" / f"{name}.json").write_text(json.dumps(data, indent=1) + "\n", encoding="utf-8")
        (out / "RESULTS.md").write_text(render_document(out), encoding="utf-8")
        say(f"section {name} done in {data['provenance']['duration_s']:.0f} s")
    if redraw:
        redraw_figures(ctx)
    doc = out / "RESULTS.md"
    doc.write_text(render_document(out), encoding="utf-8")
    if readme is not None:
        if not write_headline(readme, render_headline(out)):
            say(f"{readme}: no {HEADLINE_START} ... {HEADLINE_END} markers; headline not written")
    return doc


def _report_args(scale: Scale, only: Sequence[str]) -> list[str]:
    args = [f"--{scale.name}"] if scale.name == "quick" else []
    if tuple(only) != SECTIONS:
        args += ["--only", ",".join(only)]
    return args


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quick", action="store_true", help="a reduced suite (a few minutes), labelled as such")
    p.add_argument("--out", metavar="DIR", help=f"where RESULTS.md, figures and data go (default {DEFAULT_OUT}/)")
    p.add_argument(
        "--only",
        metavar="SECTION,...",
        help=f"run only these sections ({', '.join(SECTIONS)}); the others keep their last data",
    )
    p.add_argument("--jobs", type=int, help="simulate runs at a time (default: the core count)")
    p.add_argument(
        "--render-only",
        action="store_true",
        help="run nothing: write RESULTS.md, its figures (and the README's headline) again from the data in --out",
    )
    p.add_argument(
        "--no-readme",
        action="store_true",
        help="do not rewrite README.md's headline table (written only when --out is the default)",
    )


def run(args: argparse.Namespace) -> int:
    from companion.cli import UsageError

    only: tuple[str, ...] = SECTIONS
    if args.only:
        only = tuple(s.strip() for s in args.only.split(",") if s.strip())
        bad = [s for s in only if s not in SECTIONS]
        if bad or not only:
            raise UsageError(f"--only: unknown section {', '.join(bad) or '(none)'} (known: {', '.join(SECTIONS)})")
    if args.jobs is not None and args.jobs < 1:
        raise UsageError("--jobs must be >= 1")
    root = repo_root()
    out = Path(args.out) if args.out else root / DEFAULT_OUT
    readme = root / "README.md"
    default_out = out.resolve() == (root / DEFAULT_OUT).resolve()
    t0 = time.perf_counter()
    doc = build(
        out,
        QUICK if args.quick else FULL,
        only=() if args.render_only else only,
        jobs=args.jobs,
        redraw=args.render_only,
        readme=readme if (default_out and not args.no_readme and readme.is_file()) else None,
    )
    print(f"companion report: {doc} in {time.perf_counter() - t0:.0f} s")
    return 0
