"""drivelog.train.offline: datasets built from the store, their export, and learning from them.

::

    from drivelog.train.offline import BuildConfig, build_dataset, read_dataset

    build_dataset(home, BuildConfig(name="idm-urban", where="driver = 'idm' AND success"))
    ds = read_dataset(home, "idm-urban")          # manifest + transitions (numpy via ds.array("obs"))

Modules: :mod:`.layout` (paths, the Parquet columns, reading a dataset back), :mod:`.inference` (the action
rule for drivers that choose none), :mod:`.builder` (``dataset build``), :mod:`.export` (``--format parquet``
and the Minari adapter, the only module importing ``minari``), :mod:`.bc` (behaviour cloning into a
PPO-format checkpoint), :mod:`.cql` (discrete conservative Q-learning into the same format), :mod:`.learner`
(what both share: the validation hold-out, a checkpoint and a row per epoch), :mod:`.lineage` (dataset ->
checkpoint -> run records, the value-head warm-up).
docs/datasets.md describes the format.
"""

from __future__ import annotations

from drivelog.lazy import exports

_LAZY = {"BuildConfig": "builder", "BuildResult": "builder", "build_dataset": "builder",
         "FORMAT_VERSION": "layout", "Dataset": "layout", "dataset_dir": "layout", "read_dataset": "layout",
         "BCConfig": "config", "train_bc": "bc", "CQLConfig": "config", "train_cql": "cql"}
# Imported lazily: the trainer imports .lineage, and should not pull in the store's DuckDB for it.

__getattr__, __all__ = exports(__name__, _LAZY)
