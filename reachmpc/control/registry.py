"""The one list of controllers: picklable ``scenario -> [Controller, ...]`` factories by name.

Every stage that needs "one controller per vehicle" (the command line, the Table 2.1 experiment,
the benchmarks, the notebooks) gets it here::

    from reachmpc.control.registry import factory, make_controllers

    make = factory("reachset", table="tables/default")   # picklable: fine for process pools
    ctrls = make(scenario)                                # one controller per vehicle
    ctrls = make_controllers("lqmpc", scenario, plan_steps=4)

A factory is a frozen dataclass holding the controller's options (``options``: sorted
``(name, value)`` pairs, passed to the controller's constructor), so it pickles by value and two
factories with the same options compare equal. The reach-set factory also holds its table folder;
loaded tables are cached per process (:func:`online_table`), so the controllers of one process
share one table. Adding a controller is one entry in :data:`CONTROLLERS`.
"""

from __future__ import annotations

from dataclasses import dataclass

#: The table folder the command line and the benchmarks use by default.
DEFAULT_TABLE = "tables/default"

_TABLES: dict = {}  # per-process cache: table folder (as given) -> OnlineTable


def online_table(folder):
    """The :class:`OnlineTable` of ``folder``, loaded once per process."""
    key = str(folder)
    if key not in _TABLES:
        from reachmpc.reachset.online_table import OnlineTable

        _TABLES[key] = OnlineTable.from_tables(key)
    return _TABLES[key]


@dataclass(frozen=True)
class ControllerFactory:
    """Base of the factories: ``factory(scenario)`` -> one fresh controller per vehicle."""

    options: tuple = ()  # sorted (name, value) pairs: the controller's constructor keywords

    name = "controller"

    @classmethod
    def from_options(cls, **options) -> "ControllerFactory":
        return cls(options=tuple(sorted(options.items())))

    @property
    def kwargs(self) -> dict:
        return dict(self.options)

    @classmethod
    def controller_class(cls) -> type:
        """The controller class this factory builds (imported on first use)."""
        raise NotImplementedError

    @classmethod
    def option_names(cls) -> tuple:
        """The controller's constructor keywords: the options a factory may hold (the reach-set
        MPC's table is the factory's own ``table``, not among them)."""
        import inspect

        sig = inspect.signature(cls.controller_class().__init__)
        return tuple(n for n, p in list(sig.parameters.items())[1:]
                     if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY) and n != "table")

    def build(self):
        """One controller (a fresh instance)."""
        return self.controller_class()(**self.kwargs)

    def __call__(self, scenario) -> list:
        return [self.build() for _ in range(scenario.n)]


@dataclass(frozen=True)
class LQMPCFactory(ControllerFactory):
    """The seed's decentralised LQ MPC (:class:`reachmpc.lqmpc.controller.LQMPC`)."""

    name = "lqmpc"

    @classmethod
    def controller_class(cls) -> type:
        from reachmpc.lqmpc.controller import LQMPC

        return LQMPC


@dataclass(frozen=True)
class LOSFactory(ControllerFactory):
    """The line-of-sight slot tracker baseline (:class:`reachmpc.control.los.SlotTracker`)."""

    name = "los"

    @classmethod
    def controller_class(cls) -> type:
        from reachmpc.control.los import SlotTracker

        return SlotTracker


@dataclass(frozen=True)
class ReachSetFactory(ControllerFactory):
    """The HJB reach-set MPC (:class:`reachmpc.reachset.controller.ReachSetController`) on the
    table in ``table`` (loaded once per process, shared by the controllers of that process)."""

    table: str = DEFAULT_TABLE

    name = "reachset"

    @classmethod
    def from_options(cls, table=DEFAULT_TABLE, **options) -> "ReachSetFactory":
        return cls(options=tuple(sorted(options.items())), table=str(table))

    @classmethod
    def controller_class(cls) -> type:
        from reachmpc.reachset.controller import ReachSetController

        return ReachSetController

    def build(self):
        return self.controller_class()(online_table(self.table), **self.kwargs)

    def __call__(self, scenario) -> list:
        online_table(self.table)  # load before building: a bad folder fails once, early
        return super().__call__(scenario)


#: Every controller, by registry name.
CONTROLLERS: dict[str, type[ControllerFactory]] = {
    "lqmpc": LQMPCFactory,
    "reachset": ReachSetFactory,
    "los": LOSFactory,
}


class UnknownController(ValueError):
    """A name that is not in :data:`CONTROLLERS`."""


def factory(name: str, **options) -> ControllerFactory:
    """The picklable factory of controller ``name`` with constructor ``options`` (reach-set MPC:
    also ``table``, the table folder)."""
    try:
        cls = CONTROLLERS[name]
    except KeyError:
        raise UnknownController(f"unknown controller '{name}', choose one of {list(CONTROLLERS)}") from None
    return cls.from_options(**options)


def make_controllers(name: str, scenario, **options) -> list:
    """One controller per vehicle of ``scenario``: ``factory(name, **options)(scenario)``."""
    return factory(name, **options)(scenario)
