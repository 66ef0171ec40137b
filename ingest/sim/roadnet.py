"""A SUMO road network read from its ``.net.xml``: edges, lanes with shapes, junctions and traffic lights.

Pure XML parsing (no libsumo), so the viewer and the scenario builder can use it without a simulation.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from drivelog.errors import FormatError


@dataclass(frozen=True, slots=True)
class Lane:
    id: str
    index: int
    speed_mps: float
    length_m: float
    shape: np.ndarray  # (n, 2) metres
    allows_cars: bool


@dataclass(frozen=True, slots=True)
class Edge:
    id: str
    from_node: str
    to_node: str
    lanes: tuple[Lane, ...]

    @property
    def length_m(self) -> float:
        return self.lanes[0].length_m

    @property
    def midpoint(self) -> np.ndarray:
        shape = self.lanes[0].shape
        return shape[len(shape) // 2] if len(shape) > 2 else shape.mean(axis=0)


def _shape(text: str | None) -> np.ndarray:
    if not text:
        return np.zeros((0, 2))
    return np.array([[float(v) for v in p.split(",")[:2]] for p in text.split()], dtype=float)


def _allows_cars(lane: ET.Element) -> bool:
    allow, disallow = lane.get("allow"), lane.get("disallow", "")
    if allow is not None:
        return "passenger" in allow.split() or allow == "all"
    return "passenger" not in disallow.split()


class RoadNet:
    """Parsed network: ``edges`` (drivable, non-internal), ``junctions`` positions, ``tls`` ids."""

    def __init__(self, edges: dict[str, Edge], junctions: dict[str, tuple[float, float]], tls: list[str],
                 internal_lanes: list[Lane]) -> None:
        self.edges = edges
        self.junctions = junctions
        self.tls = tls
        self.internal_lanes = internal_lanes

    @classmethod
    def cached(cls, path: Path, content_sha256: str) -> RoadNet:
        """:meth:`load`, once per process for a file (path, content hash, mtime): a trainer opens a session per
        iteration, and parsing the urban network costs ~0.1 s each time. Nothing mutates a RoadNet."""
        try:
            key = (str(path.resolve()), content_sha256, path.stat().st_mtime_ns)
        except OSError:
            return cls.load(path)  # FormatError naming the file
        found = _LOADED.get(key)
        if found is None:
            if len(_LOADED) >= 8:
                _LOADED.clear()
            found = _LOADED[key] = cls.load(path)
        return found

    @classmethod
    def load(cls, path: Path) -> RoadNet:
        try:
            root = ET.parse(path).getroot()
        except (ET.ParseError, OSError) as exc:
            raise FormatError(f"cannot read SUMO network {path}: {exc}") from exc
        edges: dict[str, Edge] = {}
        internal: list[Lane] = []
        for e in root.iter("edge"):
            lanes = tuple(
                Lane(ln.get("id", ""), int(ln.get("index", 0)), float(ln.get("speed", 0)),
                     float(ln.get("length", 0)), _shape(ln.get("shape")), _allows_cars(ln))
                for ln in e.iter("lane"))
            if e.get("function") == "internal":
                internal.extend(lanes)
            elif e.get("function") is None and any(ln.allows_cars for ln in lanes):
                edges[e.get("id", "")] = Edge(e.get("id", ""), e.get("from", ""), e.get("to", ""), lanes)
        junctions = {j.get("id", ""): (float(j.get("x", 0)), float(j.get("y", 0)))
                     for j in root.iter("junction") if j.get("type") != "internal"}
        tls = sorted({t.get("id", "") for t in root.iter("tlLogic")})
        return cls(edges, junctions, tls, internal)

    @cached_property
    def bounds(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) in metres over all lanes."""
        pts = np.concatenate([ln.shape for e in self.edges.values() for ln in e.lanes if len(ln.shape)])
        return float(pts[:, 0].min()), float(pts[:, 1].min()), float(pts[:, 0].max()), float(pts[:, 1].max())

    def lane_shapes(self, include_internal: bool = True) -> list[np.ndarray]:
        """Every lane's centre line as an (n, 2) array, for drawing the map."""
        shapes = [ln.shape for e in self.edges.values() for ln in e.lanes]
        if include_internal:
            shapes += [ln.shape for ln in self.internal_lanes]
        return [s for s in shapes if len(s) >= 2]

    def tls_position(self, tls_id: str) -> tuple[float, float]:
        """A traffic light's position: its junction's (netgenerate names them alike) or the network centre."""
        if tls_id in self.junctions:
            return self.junctions[tls_id]
        xmin, ymin, xmax, ymax = self.bounds
        return (xmin + xmax) / 2, (ymin + ymax) / 2


_LOADED: dict[tuple[str, str, int], RoadNet] = {}
"""RoadNet.cached's networks by (path, content hash, mtime)."""
