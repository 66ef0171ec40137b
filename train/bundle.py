"""Shipping a trained policy inside the package: a slim checkpoint plus its provenance.

``python -m drivelog.train.bundle CKPT NAME --eval-table EVAL.parquet --command "..."`` writes
``train/policies/NAME.pt`` (the weights, the training config, train run, iteration and algorithm; no optimizer
state, no history) and ``NAME.json`` (where it came from: the command, the commit, the budget, the held-out
evaluation). ``policy:NAME`` then drives it (``policy_driver.BUNDLED_POLICIES`` lists the names).
"""

from __future__ import annotations

import argparse
import json
import subprocess
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq

from drivelog.train.core.policy import load_checkpoint, save_checkpoint
from drivelog.train.core.policy_driver import hidden_of, model_from_state
from drivelog.train.evaluation.stats import wilson

POLICIES = Path(__file__).parent / "policies"


def provenance(payload: dict[str, Any], eval_rows: list[dict[str, Any]], command: str, *, commit: str = "",
               machine: str = "") -> dict[str, Any]:
    """What the shipped policy is: ``commit`` is the code it trained on (default: this tree's HEAD)."""
    rows = payload.get("history", [])
    wins = sum(bool(r["success"]) for r in eval_rows)
    interval = wilson(wins, len(eval_rows)) if eval_rows else None
    commit = commit or subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                      cwd=Path(__file__).parent).stdout.strip()
    return {
        "command": command, "commit": commit, **({"machine": machine} if machine else {}), "train_run": payload.get("train_run"),
        "algo": payload.get("algo"), "scenario": payload.get("scenario"), "iteration": payload.get("iteration"),
        "state_hash": payload.get("state_hash"), "config": payload.get("config"),
        "budget": {"iterations": len(rows), "wall_s": round(sum(r["wall_s"] for r in rows), 1),
                   "ticks": rows[-1].get("total_ticks") if rows else None,
                   "decisions": rows[-1].get("total_env_steps") if rows else None},
        "held_out": None if interval is None else {
            "episodes": len(eval_rows), "success": interval.value, "wilson95": [interval.low, interval.high],
            "eval_id": eval_rows[0]["eval_id"], "outcomes": _outcomes(eval_rows)},
    }


def _outcomes(rows: list[dict[str, Any]]) -> dict[str, int]:
    out: dict[str, int] = {}
    for r in rows:
        out[r["outcome"]] = out.get(r["outcome"], 0) + 1
    return dict(sorted(out.items()))


def bundle(checkpoint: Path, name: str, eval_table: Path | None, command: str, *, commit: str = "",
           machine: str = "") -> Path:
    payload = load_checkpoint(checkpoint)
    model = model_from_state(payload["model"], hidden_of(payload["model"]))
    rows = pq.read_table(eval_table).to_pylist() if eval_table else []
    info = provenance(payload, rows, command, commit=commit, machine=machine)
    POLICIES.mkdir(exist_ok=True)
    out = POLICIES / f"{name}.pt"
    save_checkpoint(out, model, payload["config"], extra={
        k: payload[k] for k in ("train_run", "algo", "scenario", "iteration") if k in payload})
    (POLICIES / f"{name}.json").write_text(json.dumps(info, indent=2, sort_keys=True) + "\n")
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("name")
    parser.add_argument("--eval-table", type=Path, default=None, help="the held-out evaluation's Parquet rows")
    parser.add_argument("--command", default="", help="the command that trained it")
    parser.add_argument("--commit", default="", help="the commit it trained on (default: HEAD)")
    parser.add_argument("--machine", default="", help="where it trained (free text)")
    args = parser.parse_args()
    print(bundle(args.checkpoint, args.name, args.eval_table, args.command, commit=args.commit,
                 machine=args.machine))


if __name__ == "__main__":
    main()
