"""The columns of the store's external views: tables that training and evaluation write into the home
(``tables/train_iterations``, ``tables/evaluations``, ``tables/dataset_checks``), which the store reads as SQL
views with these columns also while no file exists yet."""

from __future__ import annotations

import pyarrow as pa

_F64, _I64, _STR, _BOOL = pa.float64(), pa.int64(), pa.string(), pa.bool_()
_TS = pa.timestamp("us")

EXTERNAL_SCHEMAS: dict[str, pa.Schema] = {
    "train_iterations": pa.schema([
        ("train_run", _STR), ("algo", _STR), ("scenario", _STR), ("source", _STR), ("seed", _I64),
        ("iteration", _I64), ("env_steps", _I64), ("total_env_steps", _I64), ("ticks", _I64),
        ("total_ticks", _I64), ("route_completion", _F64), ("assist", _F64), ("episodes", _I64),
        ("reward_mean", _F64), ("return_mean", _F64), ("success_rate", _F64), ("collision_rate", _F64),
        ("entropy", _F64), ("policy_loss", _F64), ("value_loss", _F64), ("approx_kl", _F64),
        ("clip_fraction", _F64), ("grad_norm", _F64), ("levy_beta", _F64), ("levy_lambda", _F64),
        ("steps_per_s", _F64), ("rollout_s", _F64), ("update_s", _F64), ("wall_s", _F64),
        ("rollout_run_ids", pa.list_(_STR)), ("checkpoint", _STR), ("policy_version", _I64),
        ("policy_hash", _STR), ("state_hash", _STR), ("val_success", _F64), ("val_expert_success", _F64),
        ("val_eval_id", _STR), ("val_s", _F64), ("dataset", _STR), ("dataset_sha256", _STR),
        ("dataset_query", _STR), ("init_checkpoint", _STR), ("init_hash", _STR), ("init_train_run", _STR),
        ("value_head", _STR), ("train_accuracy", _F64), ("val_accuracy", _F64), ("td_loss", _F64),
        ("cql_loss", _F64), ("q_data_mean", _F64)]),
    "evaluations": pa.schema([
        ("eval_id", _STR), ("group", _STR), ("split", _STR), ("run_id", _STR), ("checkpoint", _STR),
        ("checkpoint_hash", _STR),
        ("train_run", _STR), ("algo", _STR), ("train_seed", _I64), ("iteration", _I64), ("lr", _F64),
        ("scenario", _STR), ("mode", _STR), ("max_steps", _I64), ("run_seed", _I64), ("episode", _I64),
        ("seed", _I64), ("outcome", _STR), ("success", _BOOL), ("steps", _I64), ("collisions", _I64),
        ("red_light_violations", _I64), ("emergency_brakes", _I64), ("min_ttc_s", _F64), ("ttc_class", _STR),
        ("mean_abs_jerk_mps3", _F64), ("p95_abs_jerk_mps3", _F64), ("min_abs_jerk_mps3", _F64),
        ("max_abs_jerk_mps3", _F64), ("mean_speed_mps", _F64), ("distance_m", _F64), ("route_completion", _F64),
        ("reward_sum", _F64), ("created_at", _TS)]),
    "dataset_checks": pa.schema([
        ("dataset", _STR), ("dataset_sha256", _STR), ("run_id", _STR), ("episode", _I64), ("seed", _I64),
        ("actions", _STR), ("decisions", _I64), ("missing_actions", _I64), ("recorded_outcome", _STR),
        ("resim_outcome", _STR), ("recorded_steps", _I64), ("resim_steps", _I64), ("max_distance_m", _F64),
        ("threshold_m", _F64), ("reproduced", _BOOL), ("diverged_step", _I64), ("diverged_distance_m", _F64),
        ("departed_step", _I64), ("departed_action", _STR), ("departed_speed_mps", _F64),
        ("departed_tls_distance_m", _F64), ("departed_tls_state", _STR), ("departed_error_mps2", _F64)]),
}
"""Columns of the external views, also while no file exists yet: what their writers write (``train_iterations``:
``drivelog.train.base.iterations.SCHEMA`` with the lineage columns of ``drivelog.train.offline.lineage.SCHEMA``;
``evaluations``: ``drivelog.train.evaluation.evaluate.SCHEMA``; ``dataset_checks``:
``drivelog.train.offline.checker.SCHEMA``). The store cannot import those (layering);
tests/test_store.py fails when a writer's columns differ from these."""
