"""The libsumo adapter: the only module that imports libsumo. One simulation per process (libsumo's rule).

Speaks SUMO's units at the edge (seconds, metres, m/s, degrees) and returns plain Python/numpy values.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

from drivelog.errors import SimulationError

_ACTIVE: SumoSim | None = None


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


@dataclass(frozen=True, slots=True)
class Collision:
    collider: str
    victim: str
    kind: str


class SumoSim:
    """A libsumo simulation. Context manager; only one may be open per process."""

    def __init__(self) -> None:
        import libsumo

        self._t = libsumo
        self._open = False
        self._step_nogil = _nogil_step(libsumo)

    def __enter__(self) -> SumoSim:
        global _ACTIVE
        if _ACTIVE is not None:
            raise SimulationError("libsumo allows one simulation per process; close the other session first")
        _ACTIVE = self
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def close(self) -> None:
        global _ACTIVE
        if self._open:
            try:
                self._t.close()
            except Exception:  # noqa: BLE001 - closing a broken simulation must not mask the original error
                pass
            self._open = False
        if _ACTIVE is self:
            _ACTIVE = None

    def load(self, args: Sequence[str]) -> None:
        """(Re)start the simulation with SUMO options ``args`` (no binary name)."""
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
        if self._step_nogil is not None:
            try:
                self._step_nogil(0.0)
            except RuntimeError as exc:
                raise SimulationError(f"SUMO simulationStep failed: {exc}") from exc
            return
        with _translated("simulationStep"):
            self._t.simulationStep()

    @property
    def releases_gil(self) -> bool:
        """Whether :meth:`step` lets other Python threads run while SUMO computes."""
        return self._step_nogil is not None

    def time_s(self) -> float:
        return float(self._t.simulation.getTime())

    def vehicle_ids(self) -> list[str]:
        return list(self._t.vehicle.getIDList())

    def vehicle_columns(self, ids: list[str]) -> tuple[list[tuple[float, float, float]], list[float], list[float],
                                                        list[float]]:
        """Position (x, y, z m), speed (m/s), acceleration (m/s²) and angle (deg) of ``ids``: four getters per
        vehicle, as libsumo returns them (the session turns them into arrays, possibly on another thread)."""
        v = self._t.vehicle
        return ([v.getPosition3D(i) for i in ids], [v.getSpeed(i) for i in ids],
                [v.getAcceleration(i) for i in ids], [v.getAngle(i) for i in ids])

    def collisions(self) -> list[Collision]:
        return [Collision(c.collider, c.victim, c.type) for c in self._t.simulation.getCollisions()]

    def arrived_ids(self) -> list[str]:
        return list(self._t.simulation.getArrivedIDList())

    def teleporting_ids(self) -> list[str]:
        return list(self._t.simulation.getStartingTeleportIDList())

    def tls_ids(self) -> list[str]:
        return list(self._t.trafficlight.getIDList())

    def tls_states(self, ids: list[str]) -> list[str]:
        get = self._t.trafficlight.getRedYellowGreenState
        return [get(i) for i in ids]


def _nogil_step(libsumo: Any) -> Callable[[float], None] | None:
    """``_sumostep.step`` bound to the loaded libsumo, or None when the extension is missing or does not fit.

    It calls ``libsumo::Simulation::step`` as libsumo's ``simulationStep`` does, without the Python-side step
    listeners and tracing that drivelog never installs."""
    try:
        from drivelog.ingest import _sumostep  # type: ignore[attr-defined]
    except ImportError:
        return None
    try:
        found = _sumostep.bind(libsumo._libsumo.__file__)
    except (AttributeError, OSError):
        return None
    return _sumostep.step if found else None


@contextmanager
def _translated(what: str) -> Iterator[None]:
    import libsumo

    try:
        yield
    except libsumo.TraCIException as exc:
        raise SimulationError(f"SUMO {what} failed: {exc}") from exc
    except libsumo.FatalTraCIError as exc:  # type: ignore[attr-defined]
        raise SimulationError(f"SUMO {what} failed: {exc}") from exc
