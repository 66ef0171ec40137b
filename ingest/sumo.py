"""The libsumo adapter: the only module that imports libsumo. One simulation per process (libsumo's rule).

Speaks SUMO's units at the edge (seconds, metres, m/s, degrees) and returns plain Python/numpy values.
"""

from __future__ import annotations

import shutil
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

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
class VehicleStates:
    """All vehicles at one tick. ``block`` rows: x, y, z (m), speed (m/s), accel (m/s²), angle (deg)."""

    ids: list[str]
    block: np.ndarray  # shape (6, n), float64

    @property
    def xyz_m(self) -> np.ndarray:
        return self.block[:3].T

    @property
    def speed_mps(self) -> np.ndarray:
        return self.block[3]

    @property
    def accel_mps2(self) -> np.ndarray:
        return self.block[4]

    @property
    def angle_deg(self) -> np.ndarray:
        return self.block[5]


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
        with _translated("simulationStep"):
            self._t.simulationStep()

    def time_s(self) -> float:
        return float(self._t.simulation.getTime())

    def vehicle_ids(self) -> list[str]:
        return list(self._t.vehicle.getIDList())

    def vehicle_states(self, ids: list[str]) -> VehicleStates:
        """Position, speed, acceleration and angle of ``ids``: four getters per vehicle."""
        v = self._t.vehicle
        pos = [v.getPosition3D(i) for i in ids]
        speed = [v.getSpeed(i) for i in ids]
        accel = [v.getAcceleration(i) for i in ids]
        angle = [v.getAngle(i) for i in ids]
        block = np.empty((6, len(ids)))
        if ids:  # zip(*) then row assignment: twice as fast as np.array() on a list of tuples
            block[0], block[1], block[2] = zip(*pos)
        block[3], block[4], block[5] = speed, accel, angle
        return VehicleStates(ids, block)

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


@contextmanager
def _translated(what: str) -> Iterator[None]:
    import libsumo

    try:
        yield
    except libsumo.TraCIException as exc:
        raise SimulationError(f"SUMO {what} failed: {exc}") from exc
    except libsumo.FatalTraCIError as exc:  # type: ignore[attr-defined]
        raise SimulationError(f"SUMO {what} failed: {exc}") from exc
