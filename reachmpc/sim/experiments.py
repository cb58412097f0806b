"""Reusable pieces of the Table 2.1 experiment (seed section 2.3, "Results").

A :class:`Cell` is one communication mode and one noise level of the table; :func:`run_cells`
runs cells times seeds in parallel (joblib) for any controller factory
``make_controllers(scenario) -> [Controller, ...]`` (picklable, e.g.
``reachmpc.control.registry.factory("lqmpc")``), and returns one :class:`CellResult` per cell:
the :class:`RunResult` of every seed and the mean and standard deviation over seeds of TM, FM,
CM and C (:mod:`reachmpc.sim.metrics`).
:func:`check_conclusions` tests the seed's conclusions on such results, :func:`ratio_comparison`
compares the seed's ratios with ours, :class:`Interpretation` says how the experiment is read
(navigation, where the noise enters; issue 11) and :func:`step_time_benchmark` times the
upper-layer step for several horizons.

Monte Carlo sweeps (issue 15 item 4): :func:`run_tasks` runs any list of keyed tasks on joblib,
streams one JSON line per finished run to a :class:`RunLog` (flushed and fsync'ed, so a killed
sweep keeps every finished run), with ``resume`` skips the runs already in the log, and runs on
joblib's default (loky) backend or on Dask (``backend="dask"``: a ``dask.distributed``
``LocalCluster`` of ``jobs`` single-threaded worker processes, or the scheduler at ``scheduler``).
Records are plain JSON (floats written with ``repr``, so read back bit for bit): a resumed or
Dask sweep gives the same results as one uninterrupted loky sweep.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from reachmpc.sim.metrics import metrics
from reachmpc.mission.scenario import MPCSection, load_scenario, scenario_path
from reachmpc.sim.simulate import simulate

METRICS = ("TM", "FM", "CM", "C")
#: The seed's noise levels (mean, variance) of Table 2.1.
NOISES = ((0.0, 0.1), (0.0, 0.25), (0.1, 0.02))
#: The seed's Table 2.1 (TM, FM, CM, C), by row and noise level.
SEED_TABLE = {
    "none": {NOISES[0]: (11.8, 2.8, 40.6, 524.9), NOISES[1]: (33.5, 4.8, 48.2, 1158.0),
             NOISES[2]: (211.7, 39.6, 57.7, 8197.0)},
    "ideal": {NOISES[0]: (0.8, 0.3, 14.7, 48.4), NOISES[1]: (1.0, 0.4, 25.9, 70.3),
              NOISES[2]: (1.1, 0.4, 17.6, 81.3)},
    "delay": {NOISES[0]: (0.9, 0.3, 24.5, 52.5), NOISES[1]: (1.2, 0.4, 34.7, 74.9),
              NOISES[2]: (1.6, 0.8, 18.3, 105.5)},
}
#: The seed's no-noise, no-delay values.
SEED_NOMINAL = (0.7, 0.2, 0.2, 34.4)
ROW_TITLES = {
    "none": "no communication",
    "ideal": "communication, no delay",
    "delay": "0.1 s delay, with prediction",
    "delay-nopred": "0.1 s delay, no prediction",
}


#: an interpretation's navigation with the current estimate (``acoustic_fix+current``)
CURRENT_SUFFIX = "+current"


@dataclass(frozen=True)
class Interpretation:
    """How the seed's Table 2.1 experiment is read (issue 11): what a vehicle knows of its own
    position (``navigation``: fix | dead_reckoning | acoustic_fix, :mod:`reachmpc.sim.navigation`)
    and where the noise enters (``entry``: acceleration | velocity) and for how long one draw
    lasts (``hold``: period | step, :mod:`reachmpc.sim.noise`). ``acoustic_fix+current``: the
    fixes also estimate the unseen current (``[navigation] estimate_current``), which both MPCs'
    models then carry."""

    navigation: str
    entry: str
    hold: str = "period"

    @property
    def label(self) -> str:
        return f"{self.navigation}/{self.entry}/{self.hold}"

    @property
    def navigation_kind(self) -> str:
        """The ``[navigation] kind`` (the label without ``+current``)."""
        return self.navigation.removesuffix(CURRENT_SUFFIX)

    @property
    def estimates_current(self) -> bool:
        return self.navigation.endswith(CURRENT_SUFFIX)

    @classmethod
    def of(cls, sc) -> "Interpretation":
        """The interpretation a scenario uses."""
        est = CURRENT_SUFFIX if getattr(sc.navigation, "estimate_current", False) else ""
        return cls(sc.navigation.kind + est, sc.noise.entry, sc.noise.hold)

    @classmethod
    def parse(cls, text: str) -> "Interpretation":
        """``"navigation/entry[/hold]"``, e.g. ``"acoustic_fix/velocity/step"``."""
        parts = text.split("/")
        if len(parts) not in (2, 3):
            raise ValueError(f"interpretation {text!r}: write navigation/entry[/hold], "
                             "e.g. acoustic_fix/velocity/step")
        return cls(*parts)


#: The interpretations benchmarks/table_2_1.py compares. Left out: pure dead reckoning (never
#: reset, it drifts with communication too, so communication cannot help) and ``fix`` with
#: ``hold = "step"`` (with the true state always known, communication only adds the neighbour's
#: data, as with ``fix``/period).
INTERPRETATIONS = tuple(Interpretation(*t) for t in (
    ("fix", "acceleration", "period"), ("fix", "velocity", "period"),
    ("acoustic_fix", "acceleration", "period"), ("acoustic_fix", "velocity", "period"),
    ("acoustic_fix", "acceleration", "step"), ("acoustic_fix", "velocity", "step")))


@dataclass(frozen=True)
class Cell:
    """One table cell: channel ``mode`` (none | ideal | delay), ``noise`` (mean, variance),
    ``predict`` (propagate neighbour data and delayed position fixes through the delay) and
    optionally an :class:`Interpretation` (None: the base scenario's)."""

    mode: str
    noise: tuple = (0.0, 0.0)
    predict: bool = True
    interpretation: Interpretation | None = None

    @property
    def row(self) -> str:
        return self.mode if self.predict or self.mode != "delay" else "delay-nopred"

    @property
    def label(self) -> str:
        pre = f"{self.interpretation.label} " if self.interpretation else ""
        return f"{pre}{self.row} mean={self.noise[0]:g} var={self.noise[1]:g}"

    def scenario(self, base, duration: float | None = None):
        """``base`` with this cell's channel, noise and interpretation (and optionally a shorter
        mission)."""
        ch = replace(base.channel, mode=self.mode, delay=0.1, predict=self.predict)
        nz = replace(base.noise, mean=float(self.noise[0]), variance=float(self.noise[1]))
        nav = replace(base.navigation, predict=self.predict)
        if self.interpretation is not None:
            nz = replace(nz, entry=self.interpretation.entry, hold=self.interpretation.hold)
            nav = replace(nav, kind=self.interpretation.navigation_kind,
                          estimate_current=self.interpretation.estimates_current)
        sc = base.with_(noise=nz, channel=ch, navigation=nav)
        return sc if duration is None else sc.with_(duration=float(duration))


def table_cells(no_prediction: bool = True, interpretation: Interpretation | None = None) -> list[Cell]:
    """The no-noise no-delay cell, 3 modes x 3 noise levels, and the delay rows without
    prediction (to test the third conclusion), under ``interpretation`` (None: the base's)."""
    ip = interpretation
    cells = [Cell("ideal", (0.0, 0.0), interpretation=ip)]
    cells += [Cell(mode, nz, interpretation=ip) for mode in ("none", "ideal", "delay") for nz in NOISES]
    if no_prediction:
        cells += [Cell("delay", nz, predict=False, interpretation=ip) for nz in NOISES]
    return cells


@dataclass(frozen=True)
class RunResult:
    """One closed-loop run of one cell: its ``seed``, ``metrics`` (TM, FM, CM, C), the number of
    upper-layer steps that fell back (:attr:`SimResult.fallback_count`) and whether states and
    inputs stayed finite."""

    seed: int
    metrics: dict
    fallbacks: int
    finite: bool


@dataclass(frozen=True)
class MetricStats:
    """One metric over the seeds of a cell: ``mean``, ``std`` and the per-seed ``values``."""

    mean: float
    std: float
    values: list

    def to_json(self) -> dict:
        return {"mean": self.mean, "std": self.std, "values": list(self.values)}


@dataclass(frozen=True)
class CellResult:
    """Every seed of one :class:`Cell`: ``runs`` (:class:`RunResult`), ``metrics`` (name ->
    :class:`MetricStats`), the fallback total and whether every run stayed finite."""

    cell: Cell
    seeds: list
    runs: list
    metrics: dict = field(default_factory=dict)
    fallbacks: int = 0
    finite: bool = True

    @classmethod
    def from_runs(cls, cell: Cell, seeds, runs) -> "CellResult":
        return cls(
            cell=cell, seeds=list(seeds), runs=list(runs),
            metrics={k: MetricStats(float(np.mean([r.metrics[k] for r in runs])),
                                    float(np.std([r.metrics[k] for r in runs])),
                                    [float(r.metrics[k]) for r in runs]) for k in METRICS},
            fallbacks=int(sum(r.fallbacks for r in runs)),
            finite=all(r.finite for r in runs),
        )

    def mean(self, key: str = "C") -> float:
        return self.metrics[key].mean

    def to_json(self) -> dict:
        """The result format of the benchmarks' JSON: ``{"cell", "seeds", "metrics", "fallbacks",
        "finite"}``."""
        c = self.cell
        ip = c.interpretation
        return {"cell": {"mode": c.mode, "noise": list(c.noise), "predict": c.predict, "row": c.row,
                         "interpretation": None if ip is None else
                         {"navigation": ip.navigation, "entry": ip.entry, "label": ip.label}},
                "seeds": list(self.seeds),
                "metrics": {k: m.to_json() for k, m in self.metrics.items()},
                "fallbacks": self.fallbacks, "finite": self.finite}


def run_one(make_controllers, scenario, seed: int) -> RunResult:
    """One closed-loop run: metrics plus fallback count and a finiteness check."""
    res = simulate(scenario, make_controllers(scenario), seed=seed)
    return RunResult(int(seed), metrics(res), res.fallback_count,
                     bool(np.all(np.isfinite(res.x)) and np.all(np.isfinite(res.tau))))


def _run_record(make_controllers, scenario, seed: int) -> dict:
    return asdict(run_one(make_controllers, scenario, seed))


# --------------------------------------------------------------------------------------------
# Sweeps: streamed records, resume, backends (issue 15 item 4)
# --------------------------------------------------------------------------------------------

#: joblib backends :func:`run_tasks` accepts (``loky``: joblib's default process pool).
BACKENDS = ("loky", "dask")


def scenario_hash(sc) -> str:
    """A short fingerprint of everything a run's scenario says (its TOML-able content)."""
    from reachmpc.mission.config import as_dict

    text = json.dumps(as_dict(sc), sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def controller_id(make) -> str:
    """``name`` of a controller factory, with its options and, for the reach-set MPC, its table
    folder (so a run log never hands one table's runs to another)."""
    opts = tuple(getattr(make, "options", ()))
    if getattr(make, "table", None) is not None:
        opts = (("table", str(make.table)),) + opts
    name = getattr(make, "name", type(make).__name__)
    return name if not opts else f"{name}(" + ", ".join(f"{k}={v}" for k, v in opts) + ")"


def run_key(mission: str, controller: str, seed: int, scenario=None) -> dict:
    """The identity of one run in a :class:`RunLog`: mission, controller, seed, the hash of the
    scenario actually run (so a record of another duration or channel is never reused) and the
    digest of the package's source (``code``, :func:`reachmpc._source_fingerprint`): a controller's
    options name only what was given, so a record made before a default changed (session 27: the
    formation term's weight, docs/design.md 10.27) is not handed to the code after it; a resumed
    sweep on the same code reuses every record."""
    from reachmpc import _source_fingerprint

    key = {"mission": str(mission), "controller": str(controller), "seed": int(seed),
           "code": _source_fingerprint()}
    if scenario is not None:
        key["scenario"] = scenario_hash(scenario)
    return key


def _key_text(key: dict) -> str:
    return json.dumps(key, sort_keys=True)


class RunLog:
    """A JSONL file of finished runs, one line ``{"key": {...}, "record": {...}}`` per run.

    Opened with ``resume=False`` it refuses an existing non-empty file (nothing is overwritten:
    resume it or choose another path); with ``resume=True`` it loads the records already there
    (a last line cut short by a kill is ignored and later overwritten) and appends. Each
    :meth:`append` is flushed and fsync'ed before it returns.
    """

    def __init__(self, path, resume: bool = False):
        from reachmpc.mission.config import ConfigError

        self.path = Path(path)
        self.records: dict[str, dict] = {}
        good = 0
        if self.path.exists() and self.path.stat().st_size > 0:
            if not resume:
                raise ConfigError(f"run log {self.path} already exists; pass --resume to continue that sweep "
                                  "or choose another path (the file is left untouched)")
            with open(self.path, "rb") as f:
                for line in f:
                    try:
                        item = json.loads(line)
                        self.records[_key_text(item["key"])] = item["record"]
                    except (ValueError, KeyError, TypeError):
                        break  # a line cut short by a kill: drop it and everything after
                    good += len(line)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "r+b" if self.path.exists() else "wb")
        self._f.truncate(good)
        self._f.seek(good)

    def get(self, key: dict):
        """The record of ``key`` (None if that run is not in the log)."""
        return self.records.get(_key_text(key))

    def append(self, key: dict, record: dict) -> None:
        """Write one finished run (durably) and remember it."""
        line = json.dumps({"key": key, "record": record}, allow_nan=True) + "\n"
        self._f.write(line.encode())
        self._f.flush()
        os.fsync(self._f.fileno())
        self.records[_key_text(key)] = record

    def close(self) -> None:
        self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def use_jax_compilation_cache() -> str:
    """JAX's persistent compilation cache for this process and the worker processes it starts
    (inherited through the environment; call it before anything imports JAX; a user's own
    ``JAX_COMPILATION_CACHE_DIR`` wins): ``$XDG_CACHE_HOME/reachmpc/jax`` (default
    ``~/.cache/reachmpc/jax``), every compilation kept. Returns the folder. The reach-set MPC's
    local value update compiles in every process that meets an obstacle (about 5 s of the 13.7 s
    of a cold triangle + obstacle run on the 2-core dev box, 8.5 s with the cache); a cached
    executable is the same XLA program, so no result changes. The benchmarks that run missions
    use it; those that report compile times do not."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(base, "reachmpc", "jax"))
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
    return os.environ["JAX_COMPILATION_CACHE_DIR"]


@contextlib.contextmanager
def parallel_backend(backend: str = "loky", jobs: int = 2, scheduler: str | None = None):
    """joblib's backend for the sweeps: ``loky`` (default) or ``dask`` on a ``LocalCluster`` of
    ``jobs`` single-threaded worker processes, or on the scheduler at ``scheduler`` (e.g. one
    started by ``dask-jobqueue``, docs/design.md). Yields the ``n_jobs`` to pass to joblib."""
    from reachmpc.mission.config import ConfigError

    if backend not in BACKENDS:
        raise ConfigError(f"--backend: unknown backend {backend!r}, choose one of {', '.join(BACKENDS)}")
    if backend == "loky":
        if scheduler:
            raise ConfigError("--scheduler: only with --backend dask")
        from joblib import parallel_config

        # the same initializer every call: joblib then reuses one executor (its workers, with
        # their loaded tables and compiled kernels) for every sweep of a process
        with parallel_config(backend="loky", initializer=_worker_init):
            yield jobs
        return
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError:
        raise ConfigError("--backend dask: dask.distributed is not installed; "
                          "pip install 'reachmpc[cluster]' (or \"dask[distributed]\")") from None
    from joblib import parallel_config

    with contextlib.ExitStack() as stack:
        if scheduler:
            stack.enter_context(Client(scheduler))
        else:
            cluster = stack.enter_context(LocalCluster(n_workers=jobs, threads_per_worker=1, processes=True,
                                                       dashboard_address=None))
            stack.enter_context(Client(cluster))
        with parallel_config(backend="dask", wait_for_workers_timeout=60):
            yield -1  # as many tasks at once as the cluster has worker threads


def add_sweep_arguments(ap) -> None:
    """The benchmarks' sweep options: ``--runs PATH.jsonl``, ``--resume``, ``--backend``,
    ``--scheduler`` (:func:`sweep_options` turns them into :func:`run_tasks` keywords)."""
    ap.add_argument("--runs", default=None, metavar="PATH.jsonl",
                    help="stream one JSON line per finished run (mission, controller, seed, metrics) here")
    ap.add_argument("--resume", action="store_true", help="with --runs: skip the runs already in that file")
    ap.add_argument("--backend", choices=BACKENDS, default="loky",
                    help="joblib backend: loky (default) or dask (dask.distributed, extra 'cluster')")
    ap.add_argument("--scheduler", default=None, metavar="ADDRESS",
                    help="with --backend dask: a running scheduler (default: a LocalCluster of --jobs workers)")


def sweep_options(args) -> dict:
    """``{"log", "backend", "scheduler"}`` from :func:`add_sweep_arguments`' options (the log
    opened, or None without ``--runs``)."""
    from reachmpc.mission.config import ConfigError

    if args.resume and not args.runs:
        raise ConfigError("--resume: needs --runs PATH.jsonl (the log of the sweep to continue)")
    if args.scheduler and args.backend != "dask":
        raise ConfigError("--scheduler: only with --backend dask")
    log = RunLog(args.runs, resume=args.resume) if args.runs else None
    return {"log": log, "backend": args.backend, "scheduler": args.scheduler}


#: RSS growth (bytes) a loky worker may show over its size after its first task before loky
#: takes it for a leak and restarts it (loky's own default is 300 MB).
WORKER_MEMORY_ALLOWANCE = int(8e9)


def _worker_init() -> None:
    """Initializer of the loky workers of :func:`run_tasks`.

    Loky measures a worker's RSS after its first task and restarts the worker once it has grown
    by more than 300 MB since, taking that for a leak. Here the growth is the per-process caches
    by design (the reach-set tables, :func:`reachmpc.control.registry.online_table`, about 330 MB
    for a default table and its formation tables; JAX and its compiled local update, about
    180 MB): a worker whose first task was an LQ MPC run was restarted at its first reach-set
    run, and again at each new table family, and the new worker paid the start, the imports, the
    kernels and the tables again (1.5-7 s each on the 2-core box). The allowance is raised in the
    worker's own copy of loky's module (:data:`WORKER_MEMORY_ALLOWANCE`); nothing else changes.
    """
    try:
        from joblib.externals.loky import process_executor
    except ImportError:  # pragma: no cover - a joblib without the vendored loky
        return
    if getattr(process_executor, "_MAX_MEMORY_LEAK_SIZE", None) is not None:
        process_executor._MAX_MEMORY_LEAK_SIZE = max(process_executor._MAX_MEMORY_LEAK_SIZE,
                                                     WORKER_MEMORY_ALLOWANCE)


#: Warm run time per vehicle and simulated second, by controller (ms; 200 s side-by-side runs
#: of the Table 2.1 cells, 2-core dev box, docs/design.md sec. 4), and the extra seconds of the
#: reach-set MPC's local value update per obstacle: only the order of a sweep's runs reads them.
RUN_MS_PER_VEHICLE_S = {"lqmpc": 2.4, "reachset": 1.2, "los": 0.35}
LOCAL_UPDATE_S = 4.0


def expected_run_s(make, sc, *rest) -> float:
    """The expected wall time of one run of controller factory ``make`` on scenario ``sc`` (s),
    from :data:`RUN_MS_PER_VEHICLE_S`: the ``cost`` of :func:`run_tasks` for the benchmarks'
    sweeps (argument tuples ``(make, sc, ...)``)."""
    name = getattr(make, "name", "")
    est = 1e-3 * RUN_MS_PER_VEHICLE_S.get(name, 2.4) * sc.n * sc.duration
    if name == "reachset" and dict(getattr(make, "options", ())).get("local_updates", True):
        est += LOCAL_UPDATE_S * len(getattr(sc, "obstacles", ()) or ())
    return est


def _call(i, fn, args):
    return i, fn(*args)


def run_tasks(fn, tasks, jobs: int = 2, log: RunLog | None = None, backend: str = "loky",
              scheduler: str | None = None, progress: str | None = None, cost=None) -> list:
    """``[fn(*args) for key, args in tasks]`` in parallel, in the order of ``tasks``.

    ``fn`` returns a JSON-able record (a dict). With ``log`` each finished run is appended to it
    as soon as it finishes and runs already in it are not run again (their logged record is
    returned). ``backend`` / ``scheduler``: :func:`parallel_backend`. ``progress``: a tqdm bar
    of that name (None: none). ``cost``: ``args -> expected run time`` (any unit); the runs are
    then handed out longest first (the classic LPT schedule: the short ones fill the end of the
    sweep on every worker), the results still come back in the order of ``tasks``."""
    from joblib import Parallel, delayed

    tasks = list(tasks)
    out: list = [None] * len(tasks)
    todo = []
    order = range(len(tasks))
    if cost is not None:
        est = [float(cost(*args)) for _, args in tasks]
        order = sorted(order, key=lambda i: -est[i])  # stable: equal costs keep their order
    for i in order:
        key, args = tasks[i]
        rec = log.get(key) if log is not None else None
        if rec is None:
            todo.append(i)
        else:
            out[i] = rec
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(tasks), initial=len(tasks) - len(todo), desc=progress)
    try:
        if todo:
            with parallel_backend(backend, jobs, scheduler) as n_jobs:
                gen = Parallel(n_jobs=n_jobs, return_as="generator_unordered")(
                    delayed(_call)(i, fn, tasks[i][1]) for i in todo)
                for i, rec in gen:
                    out[i] = rec
                    if log is not None:
                        log.append(tasks[i][0], rec)
                    if bar is not None:
                        bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    return out


def run_cells(make_controllers, cells, seeds, jobs: int = 2, base=None, duration=None,
              progress: bool = True, log: RunLog | None = None, backend: str = "loky",
              scheduler: str | None = None) -> dict:
    """Run every cell for every seed: ``{cell label: CellResult}`` in the order of ``cells``.
    ``base`` defaults to the embedded ``side_by_side`` scenario; ``log``, ``backend`` and
    ``scheduler``: :func:`run_tasks` (records keyed by cell label, controller, seed and scenario)."""
    return run_cells_many({"_": make_controllers}, cells, seeds, jobs, base, duration, progress, log, backend,
                          scheduler)["_"]


def run_cells_many(makers: dict, cells, seeds, jobs: int = 2, base=None, duration=None,
                   progress: bool = True, log: RunLog | None = None, backend: str = "loky",
                   scheduler: str | None = None) -> dict:
    """:func:`run_cells` for several controller factories (``{name: factory}``) in one sweep:
    ``{name: {cell label: CellResult}}``, the same records as one :func:`run_cells` per factory.

    One pool of tasks instead of one per factory: no worker waits at a barrier between two
    controllers' sweeps. Tasks are handed out in the order of ``makers`` (put the slowest
    controller first: the short runs then fill the end of the sweep on both cores)."""
    base = load_scenario(scenario_path("side_by_side")) if base is None else base
    cells, seeds = list(cells), [int(s) for s in seeds]
    if not cells or not seeds:
        raise ValueError("run_cells needs at least one cell and one seed")
    pairs = [(c, s) for c in cells for s in seeds]
    tasks = []
    for make in makers.values():
        ctrl = controller_id(make)
        for c, s in pairs:
            sc = c.scenario(base, duration)
            tasks.append((run_key(c.label, ctrl, s, sc), (make, sc, s)))
    recs = run_tasks(_run_record, tasks, jobs, log, backend, scheduler,
                     progress="Table 2.1 runs" if progress else None, cost=expected_run_s)
    out = {}
    for k, name in enumerate(makers):
        part = recs[k * len(pairs):(k + 1) * len(pairs)]
        runs = [RunResult(int(r["seed"]), dict(r["metrics"]), int(r["fallbacks"]), bool(r["finite"])) for r in part]
        out[name] = {c.label: CellResult.from_runs(c, seeds, [r for (cc, _), r in zip(pairs, runs) if cc == c])
                     for c in cells}
    return out


def find_cell(results: dict, row: str, noise) -> CellResult | None:
    """The :class:`CellResult` of table row ``row`` and noise level ``noise`` (None if absent)."""
    for v in results.values():
        if v.cell.row == row and tuple(v.cell.noise) == tuple(noise):
            return v
    return None


def _get(results, row, noise, key="C"):
    v = find_cell(results, row, noise)
    return math.nan if v is None else v.mean(key)


def mean_and_se(d) -> tuple[float, float]:
    """Mean of the per-seed differences ``d`` and its standard error ``std(d, ddof=1) / sqrt(n)``
    (NaN for one seed): the paired statistic every benchmark reports."""
    d = np.asarray(d, float)
    se = float(np.std(d, ddof=1) / math.sqrt(d.size)) if d.size > 1 else math.nan
    return float(np.mean(d)), se


def paired_difference(results, row_a: str, row_b: str, noise, key: str = "C") -> dict:
    """``key`` of row ``row_a`` minus row ``row_b`` at ``noise``, paired by seed.

    The cells of one table run the same seeds, and a seed fixes the noise, channel and fix
    realisations whatever the cell (:func:`reachmpc.sim.simulate.simulate`), so the per-seed
    differences remove the noise both rows share. Returns ``{"mean", "se", "n", "seeds",
    "values"}``: the mean difference, its standard error ``std(d, ddof=1) / sqrt(n)`` (NaN for one
    seed) and the per-seed differences. Raises ValueError if the cells are missing or their seeds
    differ (never silently unpaired)."""
    a, b = find_cell(results, row_a, noise), find_cell(results, row_b, noise)
    if a is None or b is None:
        raise ValueError(f"paired_difference: no {row_a if a is None else row_b} cell at noise {tuple(noise)}")
    if list(a.seeds) != list(b.seeds):
        raise ValueError(f"paired_difference: seeds differ ({list(a.seeds)} vs {list(b.seeds)}); "
                         "run both rows with the same seeds")
    d = np.subtract(a.metrics[key].values, b.metrics[key].values)
    mean, se = mean_and_se(d)
    return {"mean": mean, "se": se, "n": int(d.size), "seeds": list(a.seeds),
            "values": [float(v) for v in d]}


def check_conclusions(results) -> list[dict]:
    """The seed's three conclusions on mean values (C is the total cost (2.3)).

    1a noise degrades: for every mode C grows from variance 0.1 to 0.25, and every noisy
       no-delay cell costs more than the noise-free one;
    1b the mean hurts far more than the variance: C(0.1, 0.02) > C(0, 0.25) in every mode;
    2  communication beats none: C and FM lower with (undelayed) communication, every noise;
    3a prediction mitigates the delay ("prevents performance degradation"): C with delay and
       prediction is closer to the undelayed C than C with delay and no prediction, every noise;
    3b and it is lower: C(delay, prediction) < C(delay, no prediction), every noise.

    3b also reports, per noise level, the seed-paired difference C(prediction) - C(no
    prediction) and its standard error (:func:`paired_difference`) under ``"paired"``: how many
    standard errors separate the two rows.
    """
    rows = ("none", "ideal", "delay")
    nominal = _get(results, "ideal", (0.0, 0.0))
    a, b, c = NOISES
    out = []
    d1 = [_get(results, r, a) < _get(results, r, b) for r in rows]
    d1 += [_get(results, "ideal", nz) > nominal for nz in NOISES]
    out.append({"id": "1a", "text": "noise degrades performance", "holds": all(d1),
                "detail": f"{sum(d1)}/{len(d1)} comparisons"})
    d2 = [_get(results, r, c) > _get(results, r, b) for r in rows]
    out.append({"id": "1b", "text": "noise mean hurts more than its variance", "holds": all(d2),
                "detail": ", ".join(f"{r}: C(0.1,0.02)={_get(results, r, c):.1f} vs C(0,0.25)="
                                    f"{_get(results, r, b):.1f}" for r in rows)})
    d3 = [_get(results, "ideal", nz, k) < _get(results, "none", nz, k) for nz in NOISES for k in ("C", "FM")]
    out.append({"id": "2", "text": "communication beats no communication (C and FM)", "holds": all(d3),
                "detail": f"{sum(d3)}/{len(d3)} comparisons"})
    if any(v.cell.row == "delay-nopred" for v in results.values()):
        ideal = {nz: _get(results, "ideal", nz) for nz in NOISES}
        pred = {nz: _get(results, "delay", nz) for nz in NOISES}
        nopred = {nz: _get(results, "delay-nopred", nz) for nz in NOISES}
        d4 = [abs(pred[nz] - ideal[nz]) < abs(nopred[nz] - ideal[nz]) for nz in NOISES]
        d5 = [pred[nz] < nopred[nz] for nz in NOISES]
        detail = "; ".join(f"({m:g},{v:g}): C no delay {ideal[(m, v)]:.1f}, prediction "
                           f"{pred[(m, v)]:.1f}, none {nopred[(m, v)]:.1f}" for m, v in NOISES)
        out.append({"id": "3a", "text": "prediction keeps C closer to the undelayed C", "holds": all(d4),
                    "detail": detail})
        paired = {}
        for nz in NOISES:
            with contextlib.suppress(ValueError):
                paired[f"{nz[0]:g},{nz[1]:g}"] = paired_difference(results, "delay", "delay-nopred", nz)
        pd = "; ".join(f"({k}) {v['mean']:+.1f} +- {v['se']:.1f}" for k, v in paired.items())
        out.append({"id": "3b", "text": "prediction lowers C under delay", "holds": all(d5),
                    "detail": f"{sum(d5)}/{len(d5)} noise levels; paired C(prediction) - C(none), "
                              f"mean +- SE over seeds: {pd}",
                    "paired": paired})
    return out


def _seed_c(row, noise):
    return SEED_TABLE[row][noise][3]


def ratio_comparison(results) -> dict:
    """The seed's ratios against ours (mean C): ``comm``: C(no comm) / C(comm, no delay) per
    noise level; ``mean_vs_var``: C(mean 0.1, var 0.02) / C(mean 0, var 0.25) per row. Each entry
    ``{"ours", "seed", "log10_error"}``; ``score`` is the mean ``|log10(ours / seed)|`` (0: the
    seed's ratios exactly)."""
    out = {"comm": {}, "mean_vs_var": {}}
    for nz in NOISES:
        ours = _get(results, "none", nz) / _get(results, "ideal", nz)
        seed = _seed_c("none", nz) / _seed_c("ideal", nz)
        out["comm"][f"{nz[0]:g},{nz[1]:g}"] = {"ours": ours, "seed": seed,
                                                "log10_error": float(np.log10(ours / seed))}
    for row in ("none", "ideal", "delay"):
        ours = _get(results, row, NOISES[2]) / _get(results, row, NOISES[1])
        seed = _seed_c(row, NOISES[2]) / _seed_c(row, NOISES[1])
        out["mean_vs_var"][row] = {"ours": ours, "seed": seed, "log10_error": float(np.log10(ours / seed))}
    errs = [abs(v["log10_error"]) for d in out.values() for v in d.values()]
    out["score"] = float(np.mean(errs))
    return out


def rank_interpretations(per_interpretation: dict) -> list:
    """Labels ordered best first: most of the seed's conclusions held, then the lowest ratio
    ``score`` (:func:`ratio_comparison`). ``per_interpretation``: ``{label: results}``."""
    def key(label):
        res = per_interpretation[label]
        return (-sum(c["holds"] for c in check_conclusions(res)), ratio_comparison(res)["score"])

    return sorted(per_interpretation, key=key)


#: Phases of the LQ MPC step (reachmpc.lqmpc.controller.LQMPC._solve info), ms.
PHASES = ("t_linearise_ms", "t_update_ms", "t_solve_ms", "t_osqp_ms", "t_osqp_update_ms")


def _stats(v):
    v = np.asarray(v, float)
    return {"median_ms": float(np.median(v)), "p99_ms": float(np.percentile(v, 99)), "max_ms": float(np.max(v))}


def step_time_benchmark(make, horizons=(10, 20, 40), duration: float = 60.0, seed: int = 0) -> dict:
    """Upper-layer step time (the whole :meth:`step`) of the pair, ideal channel, noise (0, 0.1),
    per prediction horizon: per vehicle median / p99 / max (ms), the step's phases and the QP
    solver's iterations (``osqp_iters``, the key kept: DAQP's where ``qp_solvers`` names it, i.e.
    ``LQMPC(solver="auto")`` on a condensed QP of at most 80 inputs). Warm: one short run per horizon first (numba compilation, OSQP set-up), and the
    first step of the timed run (controller set-up) is reported apart as ``first_step_ms``."""
    base = load_scenario(scenario_path("side_by_side"))
    out = {}
    for N in horizons:
        sc = Cell("ideal", NOISES[0]).scenario(base, duration)
        sc = sc.with_(mpc=MPCSection(horizon=int(N), control_horizon=1, T=sc.mpc.T))
        simulate(sc.with_(duration=2.0), make(sc), seed=seed)
        res = simulate(sc, make(sc), seed=seed)
        st = res.step_times[1:] * 1e3
        per = {f"vehicle_{i}": _stats(st[:, i]) for i in range(st.shape[1])}
        infos = [inf for row in res.infos[1:] for inf in row if "t_solve_ms" in inf]
        per["phases"] = {k: _stats([inf[k] for inf in infos]) for k in PHASES}
        per["osqp_iters"] = {"median": float(np.median([inf["iters"] for inf in infos])),
                             "p99": float(np.percentile([inf["iters"] for inf in infos], 99))}
        per["qp_solvers"] = sorted({inf.get("qp_solver", "osqp") for inf in infos})
        per["first_step_ms"] = float(res.step_times[0].max() * 1e3)
        out[int(N)] = per
    return out
