"""The named records a tick's capture and rules return, on both paths: the one definition of their fields.

``drivelog.ingest._capture`` (ingest/_capture_results.h) builds instances of these very classes: at import it
reads each class's ``_fields`` and finds there, by name, every field it fills (a name missing on either side
fails the import), so the order and the names live here only. The Python twins
(:func:`~drivelog.ingest.sim.capture.capture_python`, :class:`~drivelog.ingest.sim.tickrules.PythonRules`)
build the same classes, so both paths give the same types, read by name (``ruled.record.reward``).

Nothing here imports numpy, libsumo or another drivelog module: the extension imports this module while it
is itself being imported.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple


@dataclass(frozen=True, slots=True)
class Collision:
    """One of the tick's collisions that involve the ego (SUMO's ``getCollisions``)."""

    collider: str
    victim: str
    kind: str
    """SUMO's collision type (``collision``, ``frontal``, ``junction``...)."""


Foe = tuple[float, float, bool, float, float]
"""``shaping.Foe``: the ego's distance to the conflict (m), the foe's time to it (s), whether the ego must yield,
the ego's distance to the conflict's far end (m), the foe's time to leave it (s)."""
Ego = tuple[float, float, float, float, float, float]
"""x, y, z (m), speed (m/s), acceleration (m/s²), angle (deg), as SUMO returns them (float64)."""


class CapturedTick(NamedTuple):
    """``_capture.tick()``: :class:`~drivelog.ingest.sim.capture.TickState`'s fields, with the actor count in
    place of the columns (``_capture.columns`` copies those out); each field as ``TickState`` documents it."""

    actor_ids: list[str]
    actor_count: int
    near: list[float] | None
    ego: Ego | None
    leader: tuple[str, float, float] | None
    next_tls: tuple[str, int, float, str] | None
    signal: tuple[float, int, float] | None
    foe: Foe | None
    lane: tuple[str, str, int] | None
    driving_distance_m: float | None
    distance_m: float | None
    allowed_speed_mps: float | None
    tls_states: list[str]
    hits: list[Collision]
    arrived: bool
    teleporting: bool


class Series(NamedTuple):
    """The per-tick values an episode's metrics are computed from (``EpisodeState.series``)."""

    accel: float
    ttc: float
    """TTC after the tick's collision (0 if it collided), s."""
    speed: float
    distance: float
    progress: float
    reward: float
    collision: bool
    red_light: bool


class Record(NamedTuple):
    """What the ego record and the episode's metrics take from a ruled tick beyond its state. Without an ego (it
    left the network) its last tick's values, as the session repeats its last record."""

    jerk_mps3: float
    route_progress: float
    ttc_s: float
    """Before a collision sets it to 0 (:attr:`Series.ttc` is after)."""
    emergency_brake: bool
    """The emergency-brake edge (``metrics.emergency_brake_edge``)."""
    reward: float
    """The sum of :attr:`terms`, in order from 0.0 (0.0 when there are none)."""
    terms: tuple[float, ...] | None
    """``RewardConfig.term_values`` (``shaping.REWARD_TERMS`` order); None on an episode's first tick unless it
    ends it."""
    series: Series


class RuledTick(NamedTuple):
    """A tick after the rules (``_capture.advance``/``collect``, ``tickrules.PythonTicks``), as ``RawTick``
    holds it."""

    actor_ids: list[str]
    actor_count: int
    near: list[float] | None
    ego: Ego | None
    leader: tuple[str, float, float]
    """Id, gap (m), speed (m/s); ("", inf, 0.0) for none."""
    next_tls: tuple[str, float]
    """State, distance (m); ("", inf) for none."""
    lane: tuple[str, int, int]
    """Id, index, the edge's lane count; ("", 0, 1) without an ego."""
    remaining_m: float
    distance_m: float
    speed_limit_mps: float
    tls_states: list[str]
    hits: list[Collision]
    red_light: bool
    outcome: int
    """A code into ``tickrules.OUTCOMES`` (0: the episode goes on)."""
    idle_free: bool
    signal_change_s: float
    foe: Foe | None
    """None for none."""
    drive: tuple[float, float, tuple[float, float], float]
    """(speed, speed limit, (leader gap, leader speed), next light's distance): the last known values the next
    tick's action is computed from."""
    obs: list[float] | None
    """The tick's observation (``shaping.observe``) when the compiled path built it (asked to observe, or the
    episode's last tick), else None (the session builds it)."""
    turn: tuple[float, float, float] | None
    """The minor turn's features with :attr:`obs`, else None."""
    record: Record | None
    """None if the ego left before its first tick."""
