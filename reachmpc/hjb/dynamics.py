"""Dynamics objects: what the solver needs to know about ``xdot = f(x, u, d)`` and the cost.

The solver only talks to the :class:`Dynamics` interface:

``coefficients(x)``
    tabulate whatever depends on the state only (evaluated **once** per solve on the grid, since
    the dynamics are time-invariant as in seed sec. 2.4);
``hamiltonian(coef, p)``
    ``H(x, p) = min_u max_d [ p . f(x, u, d) + l(x, u) ]`` (or the max/min variant, see
    ``control_mode``), with ``p`` given as a tuple of ``ndim`` arrays (one per state component);
``dissipation(coef)``
    per-point bounds ``alpha_i(x) >= |dH/dp_i|`` for all ``p``, the Lax-Friedrichs coefficients;
``optimal_control(coef, p, xp)`` / ``optimal_disturbance``
    the pointwise optimisers (Isaacs' condition holds for the separable affine case).

Any user class implementing these four methods (and ``state_dim``) can be solved;
:class:`ControlAffineDynamics` implements them in closed form for
``f = f0(x) + G(x) u + G_d(x) d`` with box sets and running cost ``q(x) + sum_j R_j u_j^2``.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from typing import Any, Callable, Optional, Sequence

import jax.numpy as jnp
import numpy as np


class Dynamics(abc.ABC):
    """Interface of a time-invariant differential game / optimal control problem for the solver."""

    state_dim: int

    @abc.abstractmethod
    def coefficients(self, x, xp=jnp, drift: bool = True) -> Any:
        """State-only data at points ``x`` (shape ``batch + (state_dim,)``); any pytree.

        ``drift=False`` may skip what only the Hamiltonian needs (the control extraction calls it
        so, possibly with NumPy arrays and ``xp=numpy``)."""

    @abc.abstractmethod
    def hamiltonian(self, coef, p) -> Any:
        """``H(x, p)`` for ``p`` a tuple of ``state_dim`` arrays broadcasting with the batch."""

    @abc.abstractmethod
    def dissipation(self, coef) -> tuple:
        """Tuple of ``state_dim`` arrays ``alpha_i(x) >= max_p |dH/dp_i(x, p)|``."""

    @abc.abstractmethod
    def optimal_control(self, coef, p, xp=jnp):
        """Pointwise optimal control, shape ``batch + (control_dim,)``."""

    def optimal_disturbance(self, coef, p, xp=jnp):
        """Pointwise worst-case disturbance (``None`` if the problem has none)."""
        return None

    def dissipation_range(self, coef, p_lo, p_hi) -> tuple:
        """Bounds ``alpha_i(x) >= |dH/dp_i(x, p)|`` for ``p`` in the box ``[p_lo, p_hi]`` only
        (the local-local Lax-Friedrichs coefficients). Default: the bound over all ``p``."""
        return self.dissipation(coef)


def _as_vector(v, name: str, m: Optional[int] = None) -> np.ndarray:
    arr = np.asarray(v, dtype=np.float64).reshape(-1)
    if m is not None and arr.shape != (m,):
        raise ValueError(f"{name}: expected {m} entries (one per input), got shape {np.shape(v)}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains NaN or inf; give finite bounds/weights")
    return arr


@dataclass(frozen=True, eq=False)
class ControlAffineDynamics(Dynamics):
    """``xdot = f0(x) + G(x) u + G_d(x) d``, ``u`` in the box ``[u_lb, u_ub]``, ``d`` in ``[d_lb, d_ub]``.

    Parameters
    ----------
    f0 : callable ``x -> (..., n)`` (state on the last axis; must accept the array type it is
        given: ``jax.numpy`` inside the solver, NumPy for :func:`optimal_control` on NumPy input).
    G : constant ``(n, m)`` array, or callable ``x -> (..., n, m)``.
    u_lb, u_ub : control box.
    d_G, d_lb, d_ub : optional disturbance input matrix (constant ``(n, k)`` or callable) and box.
    R : optional diagonal control weights ``R_j >= 0`` of the running cost ``sum_j R_j u_j^2``;
        ``R_j = 0`` gives the bang-bang minimiser for that input.
    running_cost : optional callable ``q(x) -> (...)``, the state part of ``l(x, u)``.
    control_mode : ``"min"`` (optimal control, reaching) or ``"max"`` (the control avoids).
    disturbance_mode : ``"max"`` or ``"min"``, the opposite player by default.

    The Hamiltonian is ``H(x, p) = p.f0 + opt_u [ (G'p).u + sum R_j u_j^2 ] + opt_d (G_d'p).d + q``.
    With ``R_j > 0`` the minimiser over the box is ``u_j = clip(-(G'p)_j / (2 R_j), lb_j, ub_j)``
    (convex, separable); with ``R_j = 0`` it is ``lb_j`` if ``(G'p)_j > 0`` else ``ub_j``.
    A running cost is only defined for ``control_mode="min"`` (the seed's eq. 2.2 and 2.8).

    Example: ``f0, G = reachmpc.model.control_affine(LAUV, xp=jnp);``
    ``ControlAffineDynamics(f0, G, LAUV.tau_lb, LAUV.tau_ub)``.
    """

    f0: Callable
    G: Any
    u_lb: Sequence[float]
    u_ub: Sequence[float]
    d_G: Any = None
    d_lb: Optional[Sequence[float]] = None
    d_ub: Optional[Sequence[float]] = None
    R: Optional[Sequence[float]] = None
    running_cost: Optional[Callable] = None
    control_mode: str = "min"
    disturbance_mode: Optional[str] = None
    state_dim: int = field(init=False)

    def __post_init__(self):
        if not callable(self.f0):
            raise ValueError("f0: must be a callable x -> f0(x) with the state on the last axis")
        G_const = None if callable(self.G) else np.asarray(self.G, dtype=np.float64)
        if G_const is not None:
            if G_const.ndim != 2:
                raise ValueError(f"G: expected a constant (n, m) matrix or a callable, got shape {G_const.shape}")
            if not np.all(np.isfinite(G_const)):
                raise ValueError("G: contains NaN or inf")
        m = _as_vector(self.u_lb, "u_lb").size
        if G_const is not None and G_const.shape[1] != m:
            raise ValueError(f"u_lb: G has {G_const.shape[1]} columns (inputs) but u_lb has {m} entries")
        lb = _as_vector(self.u_lb, "u_lb", m)
        ub = _as_vector(self.u_ub, "u_ub", m)
        if np.any(lb > ub):
            raise ValueError("u_lb/u_ub: need u_lb <= u_ub componentwise")
        R = np.zeros(m) if self.R is None else _as_vector(self.R, "R", m)
        if np.any(R < 0):
            raise ValueError("R: control weights must be >= 0 (R = 0 gives bang-bang control)")
        if self.control_mode not in ("min", "max"):
            raise ValueError(f"control_mode: must be 'min' or 'max', got {self.control_mode!r}")
        if self.control_mode == "max" and (np.any(R > 0) or self.running_cost is not None):
            raise ValueError("control_mode: a running cost (R, running_cost) needs control_mode='min'")
        dmode = self.disturbance_mode or ("max" if self.control_mode == "min" else "min")
        if dmode not in ("min", "max"):
            raise ValueError(f"disturbance_mode: must be 'min' or 'max', got {self.disturbance_mode!r}")
        object.__setattr__(self, "disturbance_mode", dmode)
        n = None if G_const is None else G_const.shape[0]
        dG_const = None
        if self.d_G is not None:
            if self.d_lb is None or self.d_ub is None:
                raise ValueError("d_lb/d_ub: a disturbance matrix d_G needs both bounds")
            dG_const = None if callable(self.d_G) else np.asarray(self.d_G, dtype=np.float64)
            k = _as_vector(self.d_lb, "d_lb").size
            if dG_const is not None:
                if dG_const.ndim != 2 or dG_const.shape[1] != k:
                    raise ValueError(f"d_G: expected shape (n, {k}) to match d_lb, got {dG_const.shape}")
                if n is not None and dG_const.shape[0] != n:
                    raise ValueError(f"d_G: has {dG_const.shape[0]} rows but G has {n}")
                n = dG_const.shape[0] if n is None else n
            dlb = _as_vector(self.d_lb, "d_lb", k)
            dub = _as_vector(self.d_ub, "d_ub", k)
            if np.any(dlb > dub):
                raise ValueError("d_lb/d_ub: need d_lb <= d_ub componentwise")
        else:
            dlb = dub = None
        if n is None:  # both matrices callable: infer the dimension from f0 at the origin
            for trial in range(1, 33):
                try:
                    out = np.asarray(self.f0(np.zeros(trial)))
                except Exception:
                    continue
                if out.shape == (trial,):
                    n = trial
                    break
            if n is None:
                raise ValueError("G: could not infer the state dimension; pass a constant G")
        object.__setattr__(self, "state_dim", int(n))
        object.__setattr__(self, "_G", G_const)
        object.__setattr__(self, "_dG", dG_const)
        object.__setattr__(self, "_lb", lb)
        object.__setattr__(self, "_ub", ub)
        object.__setattr__(self, "_R", R)
        object.__setattr__(self, "_dlb", dlb)
        object.__setattr__(self, "_dub", dub)

    @property
    def control_dim(self) -> int:
        return self._lb.size

    # ------------------------------------------------------------------ tabulation
    def coefficients(self, x, xp=jnp, drift: bool = True):
        """``(f0 components, G entries, G_d entries, q)``; constant matrices stay NumPy constants."""
        n = self.state_dim
        if drift:
            f0 = self.f0(x)
            f0 = tuple(f0[..., i] for i in range(n))
        else:
            f0 = None
        G = self._G if self._G is not None else self.G(x)
        dG = None if self.d_G is None else (self._dG if self._dG is not None else self.d_G(x))
        q = None if (self.running_cost is None or not drift) else self.running_cost(x)
        return {"f0": f0, "G": _entries(G, n), "dG": None if dG is None else _entries(dG, n), "q": q}

    # ------------------------------------------------------------------ pieces
    @staticmethod
    def _project(p, entries, cols):
        """``s_j = sum_i p_i M_ij`` skipping structurally zero constant entries."""
        out = []
        for j in range(cols):
            s = 0
            for i, pi in enumerate(p):
                mij = entries[i][j]
                if isinstance(mij, float):
                    if mij == 0.0:
                        continue
                    s = s + (pi if mij == 1.0 else -pi if mij == -1.0 else mij * pi)
                else:
                    s = s + mij * pi
            out.append(s)
        return out

    def _control_terms(self, s, xp):
        """Optimal inputs and the optimal value of ``sum_j s_j u_j + R_j u_j^2``."""
        us, total = [], 0
        for j, sj in enumerate(s):
            lb, ub, r = float(self._lb[j]), float(self._ub[j]), float(self._R[j])
            if isinstance(sj, (int, float)):  # input that does not enter: any u; take the cost minimiser
                u = min(max(0.0, lb), ub)
                us.append(u)
                total = total + r * u * u
                continue
            if r > 0:
                u = xp.clip(-sj / (2 * r), lb, ub)
                total = total + sj * u + r * u * u
            elif self.control_mode == "min":
                u = xp.where(sj > 0, lb, ub)
                total = total + xp.minimum(sj * lb, sj * ub)
            else:
                u = xp.where(sj > 0, ub, lb)
                total = total + xp.maximum(sj * lb, sj * ub)
            us.append(u)
        return us, total

    def _disturbance_terms(self, s, xp):
        ds, total = [], 0
        for j, sj in enumerate(s):
            lb, ub = float(self._dlb[j]), float(self._dub[j])
            if isinstance(sj, (int, float)):
                ds.append(min(max(0.0, lb), ub))
                continue
            if self.disturbance_mode == "max":
                ds.append(xp.where(sj > 0, ub, lb))
                total = total + xp.maximum(sj * lb, sj * ub)
            else:
                ds.append(xp.where(sj > 0, lb, ub))
                total = total + xp.minimum(sj * lb, sj * ub)
        return ds, total

    # ------------------------------------------------------------------ interface
    def hamiltonian(self, coef, p):
        h = 0
        for fi, pi in zip(coef["f0"], p):
            h = h + fi * pi
        _, hu = self._control_terms(self._project(p, coef["G"], self.control_dim), jnp)
        h = h + hu
        if coef["dG"] is not None:
            _, hd = self._disturbance_terms(self._project(p, coef["dG"], self._dlb.size), jnp)
            h = h + hd
        if coef["q"] is not None:
            h = h + coef["q"]
        return h

    def dissipation(self, coef, xp=jnp):
        """Tight per-point bound ``alpha_i(x) = max over the boxes of |f_i(x, u, d)|``.

        ``f_i`` is affine in ``(u, d)``, so its range over the box is
        ``[f0_i + sum_j min(G_ij lb_j, G_ij ub_j) + ..., f0_i + sum_j max(...) + ...]`` and the
        bound is the larger end magnitude (Osher & Fedkiw sec. 5.3.1 need only ``alpha_i >=
        |dH/dp_i|``, and ``dH/dp_i = f_i(x, u*, d*)`` with ``u*, d*`` in the boxes).
        """
        out = []
        blocks = [(coef["G"], self._lb, self._ub)]
        if coef["dG"] is not None:
            blocks.append((coef["dG"], self._dlb, self._dub))
        for i, fi in enumerate(coef["f0"]):
            lo, hi = fi, fi
            for entries, lb, ub in blocks:
                for j, gij in enumerate(entries[i]):
                    if isinstance(gij, float):
                        a, b = gij * lb[j], gij * ub[j]
                        lo, hi = lo + min(a, b), hi + max(a, b)
                    else:
                        a, b = gij * float(lb[j]), gij * float(ub[j])
                        lo, hi = lo + xp.minimum(a, b), hi + xp.maximum(a, b)
            out.append(xp.maximum(xp.abs(lo), xp.abs(hi)))
        return tuple(out)

    def dissipation_range(self, coef, p_lo, p_hi, xp=jnp):
        """``alpha_i(x) = max |f_i(x, u*(p), d*(p))|`` over ``p`` in the box ``[p_lo, p_hi]``
        (Osher & Shu 1991's local Lax-Friedrichs, with the neighbourhood in ``p`` between the two
        one-sided derivatives; ToolboxLS ``artificialDissipationLLLF``).

        By interval arithmetic: ``s_j = (G'p)_j`` lies in an interval; the optimiser ``u_j*(s_j)``
        (clipped linear for ``R_j > 0``, bang-bang for ``R_j = 0``) is monotone in ``s_j``, so its
        range is the image of the interval's ends (bang-bang: one end of the box unless ``s_j``
        can change sign); ``f_i`` is affine in ``(u, d)``, which gives the range of ``f_i`` as in
        :meth:`dissipation`. Never larger than :meth:`dissipation`, so the CFL step of the box
        bound stays valid.
        """
        def s_range(entries, cols):
            out = []
            for j in range(cols):
                lo, hi, const = 0, 0, True
                for i in range(self.state_dim):
                    m = entries[i][j]
                    if isinstance(m, float) and m == 0.0:
                        continue
                    a, b = m * p_lo[i], m * p_hi[i]
                    lo, hi, const = lo + xp.minimum(a, b), hi + xp.maximum(a, b), False
                out.append(None if const else (lo, hi))
            return out

        def input_range(rng, lb, ub, r, mode):
            if rng is None:
                u = min(max(0.0, lb), ub)
                return u, u
            s_lo, s_hi = rng
            if r > 0:  # u = clip(-s / 2R), decreasing in s
                return xp.clip(-s_hi / (2 * r), lb, ub), xp.clip(-s_lo / (2 * r), lb, ub)
            take_lo = lb if mode == "min" else ub  # optimiser where s > 0
            take_hi = ub if mode == "min" else lb  # where s <= 0
            a = xp.where(s_lo > 0, take_lo, xp.where(s_hi <= 0, take_hi, lb))
            b = xp.where(s_lo > 0, take_lo, xp.where(s_hi <= 0, take_hi, ub))
            return a, b

        blocks = [(coef["G"], [input_range(rg, float(self._lb[j]), float(self._ub[j]), float(self._R[j]),
                                           self.control_mode)
                               for j, rg in enumerate(s_range(coef["G"], self.control_dim))])]
        if coef["dG"] is not None:
            blocks.append((coef["dG"], [input_range(rg, float(self._dlb[j]), float(self._dub[j]), 0.0,
                                                    self.disturbance_mode)
                                        for j, rg in enumerate(s_range(coef["dG"], self._dlb.size))]))
        out = []
        for i, fi in enumerate(coef["f0"]):
            lo, hi = fi, fi
            for entries, ranges in blocks:
                for j, (ua, ub_) in enumerate(ranges):
                    g = entries[i][j]
                    if isinstance(g, float) and g == 0.0:
                        continue
                    a, b = g * ua, g * ub_
                    lo, hi = lo + xp.minimum(a, b), hi + xp.maximum(a, b)
            out.append(xp.maximum(xp.abs(lo), xp.abs(hi)))
        return tuple(out)

    def optimal_control(self, coef, p, xp=jnp):
        us, _ = self._control_terms(self._project(p, coef["G"], self.control_dim), xp)
        return _stack_inputs(us, p, xp)

    def optimal_disturbance(self, coef, p, xp=jnp):
        if coef["dG"] is None:
            return None
        ds, _ = self._disturbance_terms(self._project(p, coef["dG"], self._dlb.size), xp)
        return _stack_inputs(ds, p, xp)


def _entries(M, n):
    """Matrix (constant ``(n, m)`` or tabulated ``(..., n, m)``) as nested tuples of entries."""
    if isinstance(M, np.ndarray) and M.ndim == 2:
        return tuple(tuple(float(M[i, j]) for j in range(M.shape[1])) for i in range(n))
    return tuple(tuple(M[..., i, j] for j in range(M.shape[-1])) for i in range(n))


def _stack_inputs(vals, p, xp):
    shape = xp.broadcast_shapes(*[xp.shape(pi) for pi in p])
    dtype = xp.result_type(*p)
    return xp.stack([xp.broadcast_to(xp.asarray(v, dtype=dtype), shape) for v in vals], axis=-1)
