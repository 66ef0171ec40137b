"""The session a checkpoint acts in, read from the training config it carries (no torch here).

A checkpoint's actions and rewards mean what they meant in training: its decision interval, action set, stall
rule and reward weights. :func:`policy_session` reads them back, for the policy driver's ``session_hints``
(:mod:`drivelog.train.core.policy_driver`) and for evaluation's identity columns
(:mod:`drivelog.train.evaluation.evaluate`).
"""

from __future__ import annotations

from typing import Any

from drivelog.ingest.sim.shaping import reward_of


def policy_session(train_config: dict[str, Any]) -> dict[str, Any]:
    """The episode settings a checkpoint was trained in: its decision interval and action set (what its
    actions mean), its stall rule and its reward weights (what its recorded rewards mean). Checkpoints from
    before decision intervals (no such keys) decided every tick with the ``accel`` set and ``legacy`` rewards."""
    old = "decision_ticks" not in train_config
    reward = train_config.get("reward", "legacy" if old else "progress")
    session: dict[str, Any] = {"decision_ticks": int(train_config.get("decision_ticks", 1)),
                               "action_set": str(train_config.get("action_set", "accel")),
                               "reward": reward_of(reward)}
    if "idle_ticks" in train_config:
        session["idle_ticks"] = int(train_config["idle_ticks"])
    return session
