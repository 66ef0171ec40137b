"""Where a dataset lives in the data home, its file format, and how to read one back.

Layout (format :data:`FORMAT_VERSION`, docs/datasets.md)::

    <home>/datasets/<name>/manifest.json          the query, the runs and their sha256, spaces, counts, rule
    <home>/datasets/<name>/transitions.parquet    one row per decision, in (run_id, episode, step) order
    <home>/datasets/<name>/<name>.parquet         ``dataset export --format parquet``: obs as flat columns
    <home>/minari/drivelog/<name>-v0/             ``dataset export --format minari`` (MINARI_DATASETS_PATH)

Both files are written under a temporary name and renamed into place; the same query over the same runs
gives byte-identical files (no clock, host or path of the dataset itself is written).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from drivelog.errors import FormatError, NotFoundError
from drivelog.ingest.sim.session_types import SessionConfig
from drivelog.ingest.sim.shaping import OBS_DIM
from drivelog.store.home import Home, check_name

FORMAT = "drivelog.dataset"
FORMAT_VERSION = "1.0"
"""Dataset format version; the minor grows with added columns or manifest keys, the major otherwise."""
MANIFEST = "manifest.json"
TRANSITIONS = "transitions.parquet"
DATASETS_DIR = "datasets"
MINARI_DIR = "minari"
MINARI_NAMESPACE = "drivelog"

_OBS = pa.list_(pa.float32(), OBS_DIM)
SCHEMA = pa.schema([
    ("run_id", pa.string()),
    ("episode", pa.int32()),
    ("seed", pa.int64()),               # the episode's SUMO seed
    ("step", pa.int32()),               # the decision's tick within the episode
    ("ticks", pa.int32()),              # ticks the action was held (to the next decision or the episode's end)
    ("obs", _OBS),                      # ego.obs at the decision tick, float32 as recorded
    ("action", pa.int64()),             # index into the manifest's action set
    ("reward", pa.float32()),           # sum of the held ticks' rewards (the learner's float32)
    ("terminated", pa.bool_()),
    ("truncated", pa.bool_()),
    ("next_obs", _OBS),                 # ego.obs where the decision ended
    ("decided", pa.bool_()),            # the driver chose the action (False: inferred, see the manifest)
    ("logprob", pa.float32()),          # the driver's behaviour log-prob (NaN when inferred)
    ("infer_error_mps2", pa.float32()),  # |residual| of the inference rule (NaN when decided)
])
"""Columns of ``transitions.parquet``."""


def dataset_dir(home: Home, name: str) -> Path:
    """``<home>/datasets/<name>/`` (``name`` checked: it becomes a folder)."""
    return home.root / DATASETS_DIR / check_name(name, flag="NAME", what="dataset name")


def minari_root(home: Home) -> Path:
    """The folder to point ``MINARI_DATASETS_PATH`` at: ``<home>/minari``."""
    return home.root / MINARI_DIR


def minari_id(name: str) -> str:
    """The Minari dataset id of a dataset: ``drivelog/<name>-v0`` (Minari ids allow no '.')."""
    return f"{MINARI_NAMESPACE}/{name.replace('.', '_')}-v0"


MANIFEST_SESSION_KEYS = ("decision_ticks", "action_set", "guard", "lane_changes", "reward")
"""The manifest's session keys (top level, as in every manifest of format 1): its decision interval, action set,
guard (written since session format 3; a manifest without it means none), lane changes (since format 4; without
it: route) and the reward weights of its runs (a
dict of weights, not a preset name)."""


def manifest_session(manifest: dict[str, Any]) -> SessionConfig:
    """The dataset's decision interval, action set and reward weights as a session (read by
    ``SessionConfig.from_dict``; the other fields are defaults, not the dataset's)."""
    return SessionConfig.from_dict({k: manifest[k] for k in MANIFEST_SESSION_KEYS if k in manifest})


@dataclass(frozen=True)
class Dataset:
    """A built dataset read back: its manifest and its transitions as numpy arrays (rows in file order)."""

    name: str
    path: Path
    manifest: dict[str, Any]
    table: pa.Table

    @property
    def session(self) -> SessionConfig:
        """The settings the dataset's transitions mean: :func:`manifest_session`."""
        return manifest_session(self.manifest)

    def array(self, column: str) -> np.ndarray:
        """One column as numpy; ``obs`` and ``next_obs`` as [n, OBS_DIM] float32."""
        col = self.table.column(column).combine_chunks()
        if column in ("obs", "next_obs"):
            return np.array(col.flatten().to_numpy(zero_copy_only=False), np.float32).reshape(-1, OBS_DIM)
        return np.array(col.to_numpy(zero_copy_only=False))

    def episodes(self) -> list[tuple[str, int, slice]]:
        """(run_id, episode, row slice) of each episode, in file order."""
        runs, eps = self.table.column("run_id").to_pylist(), self.array("episode")
        out: list[tuple[str, int, slice]] = []
        start = 0
        for i in range(1, len(eps) + 1):
            if i == len(eps) or runs[i] != runs[start] or eps[i] != eps[start]:
                out.append((runs[start], int(eps[start]), slice(start, i)))
                start = i
        return out


def read_dataset(home: Home, name: str, *, flag: str = "NAME") -> Dataset:
    """The dataset ``name`` of ``home``; NotFoundError naming ``flag`` when it was not built, FormatError when
    its files are not this format."""
    folder = dataset_dir(home, name)
    manifest_path = folder / MANIFEST
    if not manifest_path.is_file():
        raise NotFoundError(f"no dataset {name!r} in {home.root / DATASETS_DIR} (build it with: drivelog "
                            f"dataset build {name} --where ...)", flag=flag)
    try:
        manifest = json.loads(manifest_path.read_text())
        table = pq.read_table(folder / TRANSITIONS)
    except (OSError, ValueError, pa.ArrowException) as exc:
        raise FormatError(f"dataset {name!r} cannot be read: {exc}") from exc
    if manifest.get("format") != FORMAT or str(manifest.get("format_version", "")).split(".")[0] != \
            FORMAT_VERSION.split(".")[0]:
        raise FormatError(f"dataset {name!r} is format {manifest.get('format')!r} "
                          f"{manifest.get('format_version')!r}; this drivelog reads {FORMAT} {FORMAT_VERSION}")
    if not table.schema.equals(SCHEMA):
        raise FormatError(f"dataset {name!r}: {TRANSITIONS} does not have the {FORMAT} {FORMAT_VERSION} columns")
    return Dataset(name, folder, manifest, table)
