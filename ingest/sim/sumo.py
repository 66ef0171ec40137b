"""The libsumo adapter: the only module that imports libsumo. One simulation per process (libsumo's rule).

Speaks SUMO's units at the edge (seconds, metres, m/s, degrees) and returns plain Python/numpy values.
"""

from __future__ import annotations

import shutil
import threading
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from types import TracebackType
from typing import Any

from drivelog.errors import SimulationBusyError, SimulationError
from drivelog.ingest.sim.capture import (
    CaptureSpec,
    Collision,
    CompiledCapture,
    TickState,
    capture_python,
    compiled_module,
)
from drivelog.ingest.sim.tickrules import (
    CompiledTicks,
    PythonRules,
    PythonTicks,
    RuleConfig,
    change_lane,
    compiled_rules,
)
from drivelog.ingest.sim.turnfoe import CompiledTurnFoes, TurnFoes

__all__ = ["CaptureSpec", "Collision", "SumoSim", "TickState", "sumo_binary", "sumo_tool", "sumo_version"]

_ACTIVE: SumoSim | None = None
_SLOT = threading.Lock()
_YIELD: tuple[SumoSim, Callable[[], None]] | None = None
"""A simulation held open only ahead of its use (:meth:`SumoSim.hold_yielding`) and the call that closes it."""


def _yield_slot() -> None:
    """Close the simulation in the process's one slot if it is only held ahead (its release call)."""
    global _YIELD
    with _SLOT:
        if _YIELD is None or _ACTIVE is not _YIELD[0]:
            return
        (_, release), _YIELD = _YIELD, None
    release()


def sumo_binary() -> str:
    """Path of the ``sumo`` binary shipped by the ``eclipse-sumo`` wheel (for command lines and provenance)."""
    import sumo

    candidate = Path(sumo.SUMO_HOME) / "bin" / "sumo"
    return str(candidate) if candidate.exists() else (shutil.which("sumo") or "sumo")


def sumo_tool(name: str) -> str:
    """Path of a SUMO command-line tool (``netgenerate``, ``netconvert``) from the ``eclipse-sumo`` wheel."""
    import sumo

    candidate = Path(sumo.SUMO_HOME) / "bin" / name
    found = str(candidate) if candidate.exists() else shutil.which(name)
    if not found:
        raise SimulationError(f"SUMO tool {name!r} not found; install eclipse-sumo (pip install eclipse-sumo)")
    return found


def sumo_version() -> str:
    from importlib import metadata

    return metadata.version("libsumo")


class SumoSim:
    """A libsumo simulation. Context manager; only one may be open per process."""

    def __init__(self) -> None:
        import libsumo

        self._t = libsumo
        self._open = False
        self._step_nogil = _nogil_step(libsumo)
        self._load_nogil = _nogil_load() if self._step_nogil is not None else None
        self._rules: tuple[RuleConfig, Any] | None = None  # the compiled rules of the last config ticks() got
        self._compiled_turns: CompiledTurnFoes | None = None

    def __enter__(self) -> SumoSim:
        global _ACTIVE
        _yield_slot()
        with _SLOT:
            if _ACTIVE is not None:
                raise SimulationBusyError("libsumo runs one simulation per process and another is open in this "
                                          "one: close it first, or run each simulation in its own process")
            _ACTIVE = self
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def hold_yielding(self, release: Callable[[], None] | None) -> None:
        """Mark this simulation as held open only ahead of its use: another entered while it holds the slot
        first calls ``release``, which must close this one, instead of failing. None: in use again."""
        global _YIELD
        with _SLOT:
            if release is not None:
                _YIELD = (self, release)
            elif _YIELD is not None and _YIELD[0] is self:
                _YIELD = None

    def close(self) -> None:
        global _ACTIVE, _YIELD
        if self._open:
            try:
                self._t.close()
            except Exception:  # noqa: BLE001 - closing a broken simulation must not mask the original error
                pass
            self._open = False
        with _SLOT:
            if _ACTIVE is self:
                _ACTIVE = None
            if _YIELD is not None and _YIELD[0] is self:
                _YIELD = None

    def load(self, args: Sequence[str]) -> None:
        """(Re)start the simulation with SUMO options ``args`` (no binary name). With the ``_sumostep`` extension
        the GIL is released meanwhile (libsumo's ``start`` and ``load`` both come down to
        ``libsumo::Simulation::load``), so another thread runs while SUMO parses the network and routes."""
        if self._load_nogil is not None:
            try:
                self._load_nogil(list(args))
            except RuntimeError as exc:
                raise SimulationError(f"SUMO start failed: {exc}") from exc
            self._open = True
            return
        with _translated("start"):
            if self._open:
                self._t.load(list(args))
            else:
                self._t.start([sumo_binary(), *args])
                self._open = True

    @property
    def t(self) -> Any:
        """The raw libsumo module, for :mod:`drivelog.ingest` modules that need a call not wrapped here."""
        return self._t

    def step(self) -> None:
        """One tick. Releases the GIL while SUMO computes when the ``_sumostep`` extension is built, so another
        thread (the recorder's writer) runs meanwhile; libsumo must not be called from that thread."""
        self._simulation_step(0.0)

    def step_to(self, time_s: float) -> None:
        """Step until the simulation time reaches ``time_s`` (libsumo's ``simulationStep(time_s)``: SUMO's own loop
        of ticks, one call, the GIL released like :meth:`step`); nothing when it is there already."""
        if time_s > self.time_s():
            self._simulation_step(time_s)

    def _simulation_step(self, time_s: float) -> None:
        """libsumo's ``simulationStep(time_s)`` (0: one tick), through ``_sumostep`` when it is built."""
        if self._step_nogil is not None:
            try:
                self._step_nogil(time_s)
            except RuntimeError as exc:
                raise SimulationError(f"SUMO simulationStep failed: {exc}") from exc
            return
        with _translated("simulationStep"):
            self._t.simulationStep(time_s)

    @property
    def releases_gil(self) -> bool:
        """Whether :meth:`step` lets other Python threads run while SUMO computes."""
        return self._step_nogil is not None

    def time_s(self) -> float:
        return float(self._t.simulation.getTime())

    def vehicle_ids(self) -> list[str]:
        return list(self._t.vehicle.getIDList())

    def capture(self, spec: CaptureSpec) -> Callable[[], TickState]:
        """A function that returns the current tick's :class:`TickState` for ``spec`` (one episode's): the
        compiled capture (one C++ call, the GIL released) when :attr:`captures_compiled`, else libsumo's
        Python getters; both give the same values bit for bit (tests/test_capture.py)."""
        module = _capture_module(self._t)
        t = self._t
        read: Callable[[], TickState] = CompiledCapture(module, spec) if module is not None \
            else lambda: capture_python(t, spec)

        def run() -> TickState:
            with _translated("state capture", compiled=module is not None):
                return read()
        return run

    def ticks(self, spec: CaptureSpec, rules: RuleConfig, bounds: tuple[float, float, float, float],
              route_m: float) -> CompiledTicks | PythonTicks:
        """An episode's ticks (``first``/``advance``: the ruled tick, :mod:`.tickrules`) for ``spec`` under
        ``rules``: one compiled call per tick (step, capture, rules and observation, the GIL released) when
        :attr:`captures_compiled`, else :meth:`step`, libsumo's Python getters and the Python rules; the same
        values either way (tests/test_tickrules.py, tests/test_capture.py). ``bounds`` (the network's) and
        ``route_m`` (the length progress is measured over) are the compiled observation's."""
        module = _capture_module(self._t)
        if module is None:
            t = self._t
            return PythonTicks(self.step, self.capture(spec), PythonRules(
                rules, spec.tls_ids, lambda tls: t.trafficlight.getRedYellowGreenState(tls), route_m),
                lambda accel: t.vehicle.setAcceleration(spec.ego_id, accel, rules.tick_s),
                lambda delta: change_lane(t.vehicle, spec.ego_id, rules.lane_counts, delta))
        if self._rules is None or self._rules[0] is not rules:
            self._rules = (rules, compiled_rules(module, rules))
        observing = (self._turns(module).handle, *bounds, route_m)
        return CompiledTicks(module, CompiledCapture(module, spec).handle, self._rules[1], observing)

    @property
    def captures_compiled(self) -> bool:
        """Whether :meth:`capture` runs the compiled ``_capture`` extension."""
        return _capture_module(self._t) is not None

    def turn_foes(self) -> Callable[[str, str], tuple[float, float, float]]:
        """A function (ego id, lane id) -> the minor turn's features (:meth:`TurnFoes.observe`) for the loaded
        network, caches kept across its episodes: compiled when :attr:`captures_compiled`, else libsumo's
        Python getters; the same values either way (tests/test_turnfoe.py)."""
        module = _capture_module(self._t)
        turns = self._turns(module) if module is not None else TurnFoes(self._t)

        def run(ego_id: str, lane_id: str) -> tuple[float, float, float]:
            with _translated("turn foes", compiled=module is not None):
                return turns.observe(ego_id, lane_id)
        return run

    def _turns(self, module: Any) -> CompiledTurnFoes:
        """The loaded network's compiled minor-turn caches, one per simulation (turn_foes and ticks share them)."""
        if self._compiled_turns is None:
            self._compiled_turns = CompiledTurnFoes(module)
        return self._compiled_turns

    def tls_ids(self) -> list[str]:
        return list(self._t.trafficlight.getIDList())


def _nogil_step(libsumo: Any) -> Callable[[float], None] | None:
    """``_sumostep.step`` bound to the loaded libsumo, or None when the extension is missing or does not fit.

    It calls ``libsumo::Simulation::step`` as libsumo's ``simulationStep`` does, without the Python-side step
    listeners and tracing that drivelog never installs."""
    try:
        from drivelog.ingest import _sumostep
    except ImportError:
        return None
    try:
        found = _sumostep.bind(libsumo._libsumo.__file__)
    except (AttributeError, OSError):
        return None
    return _sumostep.step if found else None


def _nogil_load() -> Callable[[list[str]], None] | None:
    """``_sumostep.load`` (after :func:`_nogil_step` bound the extension), or None when it lacks the symbol."""
    from drivelog.ingest import _sumostep

    can_load = getattr(_sumostep, "can_load", None)  # an extension built before load() was added has neither
    return _sumostep.load if can_load is not None and can_load() else None


def _capture_module(libsumo: Any) -> Any | None:
    """The bound ``_capture`` extension, or None for libsumo's Python getters (tests replace this function to
    run the fallback)."""
    return compiled_module(libsumo)


@contextmanager
def _translated(what: str, *, compiled: bool = False) -> Iterator[None]:
    """A libsumo failure inside the block as :class:`SimulationError`: libsumo's exceptions through its Python
    wrapper, or (``compiled``) the RuntimeError a compiled extension raises for a C++ exception of a getter."""
    import libsumo

    try:
        yield
    except RuntimeError as exc:
        if not compiled:
            raise
        raise SimulationError(f"SUMO {what} failed: {exc}") from exc
    except libsumo.TraCIException as exc:
        raise SimulationError(f"SUMO {what} failed: {exc}") from exc
    except libsumo.FatalTraCIError as exc:  # type: ignore[attr-defined]
        raise SimulationError(f"SUMO {what} failed: {exc}") from exc
