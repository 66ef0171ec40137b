"""Road networks built from the project's own inputs with SUMO's ``netgenerate``/``netconvert``, cached by key.

``urban``: a dense signalised grid (netgenerate). ``suburban``: arterials with spaced intersections and a
roundabout, written as plain node/edge XML here and compiled by netconvert. Build options and the SUMO
version form the cache key, so a given key always names the same network.
"""

from __future__ import annotations

import hashlib
import re
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

from drivelog.errors import SimulationError
from drivelog.ingest.sim.sumo import sumo_tool, sumo_version

_HEADER_COMMENT = re.compile(rb"<!--.*?-->", re.DOTALL)
_GENERATED_ON = re.compile(rb"<!-- generated on \S+ by")


@dataclass(frozen=True, slots=True)
class NetworkFiles:
    """A built network: its path, a content hash that ignores SUMO's dated header, and how it was built."""

    path: Path
    sha256: str
    build_command: tuple[str, ...]


def content_sha256(path: Path) -> str:
    """SHA-256 of a SUMO XML file without its leading comment (which holds the build date)."""
    data = path.read_bytes()
    return hashlib.sha256(_HEADER_COMMENT.sub(b"", data, count=1)).hexdigest()


def _run(cmd: list[str], cwd: Path) -> None:
    try:
        proc = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=120)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise SimulationError(f"{Path(cmd[0]).name} failed: {exc}") from exc
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
        raise SimulationError(f"{Path(cmd[0]).name} failed: {tail[0]}")


def grid_args(*, blocks: int, block_m: float, lanes: int, speed_mps: float) -> list[str]:
    return ["--grid", "--grid.number", str(blocks), "--grid.length", str(block_m),
            "--grid.attach-length", str(block_m / 2), "--default.lanenumber", str(lanes),
            "--default.speed", str(speed_mps), "-j", "traffic_light", "--tls.default-type", "static", "--tls.cycle.time", "40",
            "--no-turnarounds", "true", "--seed", "1"]


def suburban_plain_xml(*, spacing_m: float, speed_mps: float) -> tuple[str, str]:
    """Nodes and edges of a 3x3 arterial grid whose centre junction is a roundabout (radius 30 m)."""
    nodes: dict[str, tuple[float, float, str]] = {}
    for i in range(3):
        for j in range(3):
            if (i, j) != (1, 1):
                kind = "traffic_light" if (i + j) % 2 == 1 else "priority"
                nodes[f"n{i}{j}"] = (i * spacing_m, j * spacing_m, kind)
    c, r = spacing_m, 30.0
    ring = {"rE": (c + r, c), "rN": (c, c + r), "rW": (c - r, c), "rS": (c, c - r)}
    for name, (x, y) in ring.items():
        nodes[name] = (x, y, "priority")
    edges: list[tuple[str, str, str, int, float]] = []

    def road(a: str, b: str, lanes: int = 2, speed: float = speed_mps) -> None:
        edges.append((f"{a}_{b}", a, b, lanes, speed))
        edges.append((f"{b}_{a}", b, a, lanes, speed))

    for i in range(3):
        for j in range(3):
            if (i, j) == (1, 1):
                continue
            if i < 2 and (i + 1, j) != (1, 1):
                road(f"n{i}{j}", f"n{i + 1}{j}")
            if j < 2 and (i, j + 1) != (1, 1):
                road(f"n{i}{j}", f"n{i}{j + 1}")
    road("n01", "rW")
    road("n21", "rE")
    road("n10", "rS")
    road("n12", "rN")
    for a, b in (("rE", "rN"), ("rN", "rW"), ("rW", "rS"), ("rS", "rE")):  # counter-clockwise, one way
        edges.append((f"{a}_{b}", a, b, 1, 8.33))
    node_xml = "\n".join(f'  <node id="{n}" x="{x:.2f}" y="{y:.2f}" type="{k}"/>' for n, (x, y, k) in nodes.items())
    edge_xml = "\n".join(f'  <edge id="{e}" from="{a}" to="{b}" numLanes="{ln}" speed="{s:.2f}" priority="{2 if ln == 1 else 1}"/>'
                         for e, a, b, ln, s in edges)
    return f"<nodes>\n{node_xml}\n</nodes>\n", f"<edges>\n{edge_xml}\n</edges>\n"


def build_network(name: str, builder: str, params: dict[str, float], cache_dir: Path) -> NetworkFiles:
    """Build (or reuse from ``cache_dir``) the network ``name`` with ``builder`` ('grid' or 'suburban')."""
    cache_dir.mkdir(parents=True, exist_ok=True)
    nod = edg = ""
    if builder == "grid":
        cmd = [sumo_tool("netgenerate"), *grid_args(blocks=int(params["blocks"]), block_m=params["block_m"],
                                                   lanes=int(params["lanes"]), speed_mps=params["speed_mps"])]
    elif builder == "suburban":
        nod, edg = suburban_plain_xml(spacing_m=params["spacing_m"], speed_mps=params["speed_mps"])
        cmd = [sumo_tool("netconvert"), "--node-files", "NODES", "--edge-files", "EDGES", "--roundabouts.guess",
               "true", "--no-turnarounds", "true", "--tls.default-type", "static", "--tls.cycle.time", "40"]
    else:
        raise SimulationError(f"unknown network builder {builder!r}")
    key_src = f"{name}|{builder}|{sorted(params.items())}|{cmd[1:]}|sumo {sumo_version()}"
    key = hashlib.sha256(key_src.encode()).hexdigest()[:12]
    out = cache_dir / f"{name}-{key}.net.xml"
    if builder == "suburban":
        (cache_dir / f"{name}-{key}.nod.xml").write_text(nod)
        (cache_dir / f"{name}-{key}.edg.xml").write_text(edg)
        cmd[2], cmd[4] = f"{name}-{key}.nod.xml", f"{name}-{key}.edg.xml"
    if not out.exists():
        # built under its final name in a private folder, then moved (atomic: a half-built network is never
        # used), with the generator's time stamp taken out of its header: the same parameters give the same
        # bytes on every machine and in every data home, so a network's sha256 names it
        with tempfile.TemporaryDirectory(dir=cache_dir, prefix=".build-") as build:
            if builder == "suburban":
                for suffix in (".nod.xml", ".edg.xml"):
                    shutil.copyfile(cache_dir / f"{name}-{key}{suffix}", Path(build) / f"{name}-{key}{suffix}")
            _run([*cmd, "--output-file", out.name], cwd=Path(build))
            built = Path(build) / out.name
            built.write_bytes(_GENERATED_ON.sub(b"<!-- generated by", built.read_bytes(), count=1))
            built.replace(out)
    return NetworkFiles(out, content_sha256(out), (Path(cmd[0]).name, *cmd[1:], "--output-file", out.name))
