"""The solver's numerical settings as one frozen value (:class:`SolverSettings`).

A module of its own, free of JAX: a precompute config is checked (``reachmpc.reachset.job_config``)
and a table's digest compared without importing JAX (3.7 s of a process's start on the 2-core dev
box, measured 2026-12-24 with ``python -X importtime``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .hamiltonian import Dissipation
from .options import Scheme


@dataclass(frozen=True)
class SolverSettings:
    """Numerical settings (frozen, hashable).

    scheme : ``"upwind1" | "eno2" | "minmod2" | "eno3" | "weno5"`` (or :class:`Scheme`).
    hamiltonian : ``"local_lf" | "global_lf"`` (or :class:`Dissipation`).
    rk_order : TVD Runge-Kutta order, 1, 2 or 3.
    cfl : CFL number in (0, 1].
    dtype : ``"float32"`` (default) or ``"float64"`` (enables JAX x64 for this solve only).
    max_steps : safety cap on the total number of time steps.
    devices : number of JAX devices to split the solve over (``jax.sharding.Mesh`` of the first
        ``devices`` of ``jax.devices()``, V split along axis 0, which must not be periodic; see
        :mod:`.sharding`). 1 (default): one device, no mesh.
    """

    scheme: Scheme | str = Scheme.WENO5
    hamiltonian: Dissipation | str = Dissipation.LOCAL_LF
    rk_order: int = 3
    cfl: float = 0.75
    dtype: str = "float32"
    max_steps: int = 10_000_000
    devices: int = 1

    def __post_init__(self):
        object.__setattr__(self, "scheme", Scheme.parse(self.scheme))
        object.__setattr__(self, "hamiltonian", Dissipation.parse(self.hamiltonian))
        if self.rk_order not in (1, 2, 3) or isinstance(self.rk_order, bool):
            raise ValueError(f"rk_order: must be 1, 2 or 3 (TVD Runge-Kutta), got {self.rk_order!r}")
        if not (isinstance(self.cfl, (int, float)) and math.isfinite(self.cfl) and 0 < self.cfl <= 1):
            raise ValueError(f"cfl: must be a number in (0, 1], got {self.cfl!r}")
        dt = str(np.dtype(self.dtype)) if self.dtype in ("float32", "float64", np.float32, np.float64) else None
        if dt is None:
            raise ValueError(f"dtype: must be 'float32' or 'float64', got {self.dtype!r}")
        object.__setattr__(self, "dtype", dt)
        if not isinstance(self.max_steps, int) or self.max_steps < 1:
            raise ValueError(f"max_steps: must be a positive integer, got {self.max_steps!r}")
        if not isinstance(self.devices, int) or isinstance(self.devices, bool) or self.devices < 1:
            raise ValueError(f"devices: must be a positive integer (devices to shard over), got {self.devices!r}")

    @classmethod
    def with_accuracy(cls, accuracy: str, **kw) -> "SolverSettings":
        """``"low"`` (upwind1 + RK1), ``"medium"`` (ENO2 + RK2), ``"high"`` (ENO3 + RK3),
        ``"very_high"`` (WENO5 + RK3)."""
        table = {"low": ("upwind1", 1), "medium": ("eno2", 2), "high": ("eno3", 3), "very_high": ("weno5", 3)}
        if accuracy not in table:
            raise ValueError(f"accuracy: use one of {sorted(table)}, got {accuracy!r}")
        s, k = table[accuracy]
        return cls(scheme=s, rk_order=k, **kw)
