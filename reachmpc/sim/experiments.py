"""Reusable pieces of the Table 2.1 experiment (seed section 2.3, "Results").

A :class:`Cell` is one communication mode and one noise level of the table; :func:`run_cells`
runs cells times seeds in parallel (joblib) for any controller factory
``make_controllers(scenario) -> [Controller, ...]`` (picklable, e.g.
``reachmpc.control.registry.factory("lqmpc")``), and returns one :class:`CellResult` per cell:
the :class:`RunResult` of every seed and the mean and standard deviation over seeds of TM, FM,
CM and C (:mod:`reachmpc.sim.metrics`).
:func:`check_conclusions` tests the seed's three conclusions on such results, and
:func:`step_time_benchmark` times the upper-layer step for several horizons.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from reachmpc.sim.metrics import metrics
from reachmpc.mission.scenario import MPCSection, NoiseSection, load_scenario, scenario_path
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
class Cell:
    """One table cell: channel ``mode`` (none | ideal | delay), ``noise`` (mean, variance),
    ``predict`` (propagate neighbour data through the delay)."""

    mode: str
    noise: tuple = (0.0, 0.0)
    predict: bool = True

    @property
    def row(self) -> str:
        return self.mode if self.predict or self.mode != "delay" else "delay-nopred"

    @property
    def label(self) -> str:
        return f"{self.row} mean={self.noise[0]:g} var={self.noise[1]:g}"

    def scenario(self, base, duration: float | None = None):
        """``base`` with this cell's channel and noise (and optionally a shorter mission)."""
        ch = replace(base.channel, mode=self.mode, delay=0.1, predict=self.predict)
        sc = base.with_(noise=NoiseSection(*self.noise), channel=ch)
        return sc if duration is None else sc.with_(duration=float(duration))


def table_cells(no_prediction: bool = True) -> list[Cell]:
    """The no-noise no-delay cell, 3 modes x 3 noise levels, and the delay rows without
    prediction (to test the third conclusion)."""
    cells = [Cell("ideal", (0.0, 0.0))]
    cells += [Cell(mode, nz) for mode in ("none", "ideal", "delay") for nz in NOISES]
    if no_prediction:
        cells += [Cell("delay", nz, predict=False) for nz in NOISES]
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
        return {"cell": {"mode": c.mode, "noise": list(c.noise), "predict": c.predict, "row": c.row},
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


def step_time_benchmark(make_controllers, horizons=(10, 20, 40), duration: float = 60.0,
                        base=None, seed: int = 0) -> dict:
    """Upper-layer step time (whole :meth:`step`), median and p99 in ms per vehicle, for each
    prediction horizon, on the side-by-side pair with ideal communication and noise (0, 0.1)."""
    base = load_scenario(scenario_path("side_by_side")) if base is None else base
    out = {}
    for N in horizons:
        sc = Cell("ideal", NOISES[0]).scenario(base, duration)
        sc = sc.with_(mpc=MPCSection(horizon=int(N), control_horizon=1, T=sc.mpc.T))
        res = simulate(sc, make_controllers(sc), seed=seed)
        st = res.step_times[1:] * 1e3  # the first step includes one-off warm-up
        out[int(N)] = {f"vehicle_{i}": {"median_ms": float(np.median(st[:, i])),
                                        "p99_ms": float(np.percentile(st[:, i], 99))}
                       for i in range(st.shape[1])}
    return out
