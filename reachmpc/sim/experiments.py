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
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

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


@dataclass(frozen=True)
class Interpretation:
    """How the seed's Table 2.1 experiment is read (issue 11): what a vehicle knows of its own
    position (``navigation``: fix | dead_reckoning | acoustic_fix, :mod:`reachmpc.sim.navigation`)
    and where the noise enters (``entry``: acceleration | velocity) and for how long one draw
    lasts (``hold``: period | step, :mod:`reachmpc.sim.noise`)."""

    navigation: str
    entry: str
    hold: str = "period"

    @property
    def label(self) -> str:
        return f"{self.navigation}/{self.entry}/{self.hold}"

    @classmethod
    def of(cls, sc) -> "Interpretation":
        """The interpretation a scenario uses."""
        return cls(sc.navigation.kind, sc.noise.entry, sc.noise.hold)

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
            nav = replace(nav, kind=self.interpretation.navigation)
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


def run_cells(make_controllers, cells, seeds, jobs: int = 2, base=None, duration=None,
              progress: bool = True) -> dict:
    """Run every cell for every seed: ``{cell label: CellResult}`` in the order of ``cells``.
    ``base`` defaults to the embedded ``side_by_side`` scenario."""
    from joblib import Parallel, delayed

    base = load_scenario(scenario_path("side_by_side")) if base is None else base
    cells, seeds = list(cells), [int(s) for s in seeds]
    if not cells or not seeds:
        raise ValueError("run_cells needs at least one cell and one seed")
    tasks = [(c, s) for c in cells for s in seeds]
    gen = Parallel(n_jobs=jobs, return_as="generator")(
        delayed(run_one)(make_controllers, c.scenario(base, duration), s) for c, s in tasks)
    if progress:
        from tqdm import tqdm

        gen = tqdm(gen, total=len(tasks), desc="Table 2.1 runs")
    runs = list(gen)
    return {c.label: CellResult.from_runs(c, seeds, [r for (cc, _), r in zip(tasks, runs) if cc == c])
            for c in cells}


def find_cell(results: dict, row: str, noise) -> CellResult | None:
    """The :class:`CellResult` of table row ``row`` and noise level ``noise`` (None if absent)."""
    for v in results.values():
        if v.cell.row == row and tuple(v.cell.noise) == tuple(noise):
            return v
    return None


def _get(results, row, noise, key="C"):
    v = find_cell(results, row, noise)
    return math.nan if v is None else v.mean(key)


def check_conclusions(results) -> list[dict]:
    """The seed's three conclusions on mean values (C is the total cost (2.3)).

    1a noise degrades: for every mode C grows from variance 0.1 to 0.25, and every noisy
       no-delay cell costs more than the noise-free one;
    1b the mean hurts far more than the variance: C(0.1, 0.02) > C(0, 0.25) in every mode;
    2  communication beats none: C and FM lower with (undelayed) communication, every noise;
    3a prediction mitigates the delay ("prevents performance degradation"): C with delay and
       prediction is closer to the undelayed C than C with delay and no prediction, every noise;
    3b and it is lower: C(delay, prediction) < C(delay, no prediction), every noise.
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
        out.append({"id": "3b", "text": "prediction lowers C under delay", "holds": all(d5),
                    "detail": f"{sum(d5)}/{len(d5)} noise levels"})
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
    per prediction horizon: per vehicle median / p99 / max (ms), the step's phases and OSQP's
    iterations. Warm: one short run per horizon first (numba compilation, OSQP set-up), and the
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
        per["first_step_ms"] = float(res.step_times[0].max() * 1e3)
        out[int(N)] = per
    return out
