"""``dataset export``: a built dataset as a plain Parquet table, or as a Minari dataset.

This is the only module that imports ``minari`` (0.5.x). Mapping (docs/datasets.md): one drivelog episode is
one Minari episode (id = its position in the dataset, ``seed`` = its SUMO seed, ``options`` = run id and
episode); ``observations`` are the n decision observations plus the last ``next_obs`` (n + 1 rows, Minari's
convention), ``actions``, ``rewards``, ``terminations``, ``truncations`` the n transitions; ``infos`` carry
``step`` (the tick of each observation) and ``decided`` (False where the action was inferred; the final
observation's is False). The spaces are the policy's: ``Box(obs_bounds)`` float32 [51] and
``Discrete(N_ACTIONS)``. Storage is Minari's ``arrow`` format (pyarrow, already a dependency; ``hdf5`` would
need h5py).
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from drivelog.errors import FormatError, UsageError
from drivelog.ingest.sim.shaping import OBS_FIELDS
from drivelog.store.home import Home
from drivelog.store.output import out_file, refuse_store
from drivelog.store.tables import write_table

from .layout import Dataset, manifest_session, minari_id, minari_root, read_dataset

EXPORT_FORMATS = ("minari", "parquet")


def export_parquet(dataset: Dataset, out: Path | None = None, *, overwrite: bool = False,
                   home: Home | None = None) -> Path:
    """The transitions with ``obs`` and ``next_obs`` as one FLOAT column per field (``obs_<field>``,
    ``next_obs_<field>``, in ``OBS_FIELDS`` order): a flat table any engine reads. Default
    ``datasets/<name>/<name>.parquet``; ``out`` follows ``drivelog.store.output`` (never into ``home``'s own
    files, an existing file only with ``overwrite``)."""
    target = out_file(out or dataset.path / f"{dataset.name}.parquet", home=home if out else None,
                      overwrite=overwrite)
    table = dataset.table
    columns: dict[str, Any] = {}
    for name in table.column_names:
        if name in ("obs", "next_obs"):
            values = dataset.array(name)
            for j, field in enumerate(OBS_FIELDS):
                columns[f"{name}_{field}"] = pa.array(values[:, j])
        else:
            columns[name] = table.column(name)
    with target.writing() as tmp:
        write_table(pa.table(columns), tmp)
    return target.given


def export_minari(home: Home, dataset: Dataset, root: Path | None = None, *, overwrite: bool = False) -> Path:
    """Write ``dataset`` as Minari dataset ``drivelog/<name>-v0`` under ``root`` (default ``<home>/minari``;
    set ``MINARI_DATASETS_PATH`` to it and ``minari.load_dataset("drivelog/<name>-v0")`` opens it)."""
    from minari.dataset.minari_storage import MinariStorage

    dataset_id = minari_id(dataset.name)
    if root is not None:
        refuse_store(root, home)
    folder = (root or minari_root(home)) / dataset_id
    if folder.exists():
        _refuse_existing(folder, overwrite)
        shutil.rmtree(folder)
    observation_space, action_space = _spaces(dataset.manifest)
    try:
        storage = MinariStorage.new(_mkdirs(folder / "data"), observation_space=observation_space,
                                    action_space=action_space, env_spec=_env_spec(dataset.manifest),
                                    data_format="arrow")
        storage.update_metadata(_metadata(dataset, dataset_id))
        storage.update_episodes(_buffers(dataset))
    except (ValueError, OSError, pa.ArrowException) as exc:
        raise FormatError(f"minari refused dataset {dataset.name!r}: {exc}") from exc
    return folder


def export(home: Home, name: str, fmt: str, out: Path | None = None, *, overwrite: bool = False) -> Path:
    """``drivelog dataset export NAME --format FMT [--out PATH]``; returns what was written."""
    if fmt not in EXPORT_FORMATS:
        raise UsageError(f"unknown format {fmt!r}; choose one of: {', '.join(EXPORT_FORMATS)}", flag="--format")
    dataset = read_dataset(home, name)
    if fmt == "parquet":
        return export_parquet(dataset, out, overwrite=overwrite, home=home)
    return export_minari(home, dataset, out, overwrite=overwrite)


def _refuse_existing(path: Path, overwrite: bool) -> None:
    if path.exists() and not overwrite:
        raise UsageError(f"{path} exists; give --overwrite to replace it", flag="--overwrite")


def _mkdirs(path: Path) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    return path


def _spaces(manifest: dict[str, Any]) -> tuple[Any, Any]:
    from gymnasium import spaces

    obs, act = manifest["observation_space"], manifest["action_space"]
    low, high = np.asarray(obs["low"], np.float32), np.asarray(obs["high"], np.float32)
    return spaces.Box(low, high, shape=tuple(obs["shape"]), dtype=np.float32), spaces.Discrete(int(act["n"]))


def _env_spec(manifest: dict[str, Any]) -> Any:
    """The gymnasium spec of the dataset's task when it has one scenario (``recover_environment`` makes it):
    the scenario's id with every session setting the dataset's decisions mean (its ``manifest_session``:
    decision interval, action set, guard, lane changes and reward weights), so the recovered env is the
    recorded task and not the id's defaults."""
    import dataclasses

    from drivelog.ingest.sim.shaping import preset_name
    from drivelog.train.registration import ENV_IDS, TASKS, register

    session = manifest_session(manifest)
    settings = {"action_set": session.action_set, "lane_changes": session.lane_changes,
                "reward": preset_name(session.reward)}
    scenarios = manifest.get("scenarios", [])
    ids = [env_id for env_id, scenario in ENV_IDS.items() if [scenario] == scenarios]
    if not ids:
        return None
    # the id whose own task is the dataset's (Urban-v1 for release r3's), else the scenario's first
    named = [i for i in ids if TASKS.get(i) and TASKS[i].items() <= settings.items()]
    import gymnasium as gym

    register()
    spec = gym.spec((named or ids)[0])
    task = {"decision_ticks": session.decision_ticks, "action_set": session.action_set, "guard": session.guard,
            "lane_changes": session.lane_changes, "reward": dataclasses.asdict(session.reward)}
    return dataclasses.replace(spec, kwargs={**spec.kwargs, **task})


def _metadata(dataset: Dataset, dataset_id: str) -> dict[str, Any]:
    import minari

    m, session = dataset.manifest, dataset.session
    return {"dataset_id": dataset_id, "minari_version": minari.__version__,
            "algorithm_name": f"drivelog dataset {m['name']} (drivers: "
                              f"{', '.join(sorted({r['driver'] for r in m['runs']}))})",
            "author": {"drivelog"}, "code_permalink": "drivelog (train/offline/export.py)",
            "description": (f"drivelog dataset {m['name']!r}: episodes where {m['query']}; decisions every "
                            f"{session.decision_ticks} ticks, {session.action_set} actions; inferred actions by rule "
                            f"{m['action_inference']['rule']} v{m['action_inference']['version']}. "
                            f"drivelog format {m['format_version']}, telemetry "
                            f"{m['data_contract']['telemetry_format_version']}."),
            "requirements": []}


def _buffers(dataset: Dataset) -> list[Any]:
    from minari.data_collector import EpisodeBuffer

    obs, next_obs = dataset.array("obs"), dataset.array("next_obs")
    cols = {name: dataset.array(name) for name in ("action", "reward", "terminated", "truncated", "step",
                                                   "ticks", "decided", "seed")}
    out = []
    for k, (run_id, episode, rows) in enumerate(dataset.episodes()):
        observations = np.concatenate([obs[rows], next_obs[rows][-1:]]).astype(np.float32)
        steps = np.append(cols["step"][rows], cols["step"][rows][-1] + cols["ticks"][rows][-1]).astype(np.int64)
        out.append(EpisodeBuffer(id=k, seed=int(cols["seed"][rows][0]),
                                 options={"run_id": run_id, "episode": episode},
                                 observations=observations, actions=cols["action"][rows].astype(np.int64),
                                 rewards=cols["reward"][rows].astype(np.float32),
                                 terminations=cols["terminated"][rows].astype(bool),
                                 truncations=cols["truncated"][rows].astype(bool),
                                 # lists, not arrays: minari 0.5.4's arrow storage cannot read back the
                                 # shape it writes for 1-D info arrays
                                 infos={"step": steps.tolist(),
                                        "decided": np.append(cols["decided"][rows], False).tolist()}))
    return out
