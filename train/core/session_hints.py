"""The session a checkpoint acts in, read from the training config it carries (no torch here).

A checkpoint's actions and rewards mean what they meant in training: its decision interval, action set, stall
rule and reward weights. :func:`policy_session` reads them back, for the policy driver's ``session_hints``
(:mod:`drivelog.train.core.policy_driver`) and for evaluation's identity columns
(:mod:`drivelog.train.evaluation.evaluate`).
"""

from __future__ import annotations

from typing import Any

from drivelog.ingest.sim.session_types import SessionConfig


def policy_session(train_config: dict[str, Any]) -> dict[str, Any]:
    """The episode settings a checkpoint was trained in (``session_types.POLICY_FIELDS``): its decision
    interval and action set (what its actions mean), its stall rule and its reward weights (what its recorded
    rewards mean), read from its flat config by ``SessionConfig.from_flat`` (older checkpoints' missing keys
    mean what ``session_types.FORMAT_DEFAULTS`` says)."""
    return SessionConfig.from_flat(train_config).policy_fields()
