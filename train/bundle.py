"""Shipping a trained policy inside the package: a slim checkpoint plus its provenance.

``python -m drivelog.train.bundle CKPT NAME --eval-table EVAL.parquet --command "..."`` writes
``train/policies/NAME.pt`` (the weights, the training config, train run, iteration and algorithm; no optimizer
state, no history) and ``NAME.json`` (where it came from: the command, the commit, the budget, the held-out
evaluation). ``policy:NAME`` then drives it (``policy_driver.BUNDLED_POLICIES`` lists the names).

``--release r2 --release-summary docs/results/<release>/summary.json --arm ARM`` adds the release's entry to
``releases``: the arm's ``val`` and ``test`` figures beside SUMO's on the same episodes, the split it was chosen on
and how often ``test`` was looked at for it.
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
            "eval_id": eval_rows[0]["eval_id"], "split": eval_rows[0].get("split") or "val",
            "outcomes": _outcomes(eval_rows)},
    }


def _outcomes(rows: list[dict[str, Any]]) -> dict[str, int]:
    out: dict[str, int] = {}
    for r in rows:
        out[r["outcome"]] = out.get(r["outcome"], 0) + 1
    return dict(sorted(out.items()))


SPLIT_SIZES = {"val": 200, "test": 1000}
"""The episodes of a release's evaluations per split (docs/results.md)."""


def release_entry(summary: dict[str, Any], arm: str, release: str, *, date: str, note: str = "",
                  commands: list[str] | None = None, test_evaluations: int = 1) -> dict[str, Any]:
    """The ``releases`` entry of ``arm`` from a release's ``summary.json`` (``docs/results/release.py``):
    per split, its success, Wilson interval and outcomes beside SUMO's on the same episodes."""
    evaluations = summary["evaluations"]
    entry: dict[str, Any] = {"release": release, "date": date, "chosen_on": "val", "note": note,
                             "commands": list(commands or []), "test_evaluations": test_evaluations}
    for split, n in SPLIT_SIZES.items():
        mine, sumo = evaluations.get(f"{split}/{arm}/n{n}"), evaluations.get(f"{split}/sumo/n{n}")
        if mine is None or sumo is None:
            raise ValueError(f"the release summary has no {split} evaluation of {n} episodes for {arm!r} and sumo")
        entry[split] = {**_figures(mine), "eval_id": f"{arm}-{split}-n{n}", "sumo": _figures(sumo)}
    return entry


def _figures(e: dict[str, Any]) -> dict[str, Any]:
    return {"episodes": e["episodes"], "success": e["success"], "wilson95": [e["low"], e["high"]],
            "outcomes": e["outcomes"]}


def bundle(checkpoint: Path, name: str, eval_table: Path | None, command: str, *, commit: str = "",
           machine: str = "", release: dict[str, Any] | None = None) -> Path:
    payload = load_checkpoint(checkpoint)
    model = model_from_state(payload["model"], hidden_of(payload["model"]))
    rows = pq.read_table(eval_table).to_pylist() if eval_table else []
    info = provenance(payload, rows, command, commit=commit, machine=machine)
    if release is not None:
        info["releases"] = [release]
    POLICIES.mkdir(exist_ok=True)
    out = POLICIES / f"{name}.pt"
    save_checkpoint(out, model, payload["config"], extra={
        k: payload[k] for k in ("train_run", "algo", "scenario", "iteration") if k in payload})
    (POLICIES / f"{name}.json").write_text(json.dumps(info, indent=2, sort_keys=True) + "\n")
    return out


def build_parser() -> argparse.ArgumentParser:
    """``python -m drivelog.train.bundle``'s flags."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("name")
    parser.add_argument("--eval-table", type=Path, default=None, help="the held-out evaluation's Parquet rows")
    parser.add_argument("--command", default="", help="the command that trained it")
    parser.add_argument("--commit", default="", help="the commit it trained on (default: HEAD)")
    parser.add_argument("--machine", default="", help="where it trained (free text)")
    parser.add_argument("--release", default="", help="the release it ships in (with --release-summary, --arm)")
    parser.add_argument("--release-summary", type=Path, default=None, help="the release's summary.json")
    parser.add_argument("--arm", default="", help="the checkpoint's arm in the release summary (its train run)")
    parser.add_argument("--release-date", default="", help="the release's date (YYYY-MM-DD)")
    parser.add_argument("--note", default="", help="why this checkpoint ships (how it was chosen on val)")
    parser.add_argument("--release-command", action="append", default=[], help="an evaluation's command (repeat)")
    return parser


def main() -> None:
    parser = build_parser()
    args = parser.parse_args()
    release = None
    if args.release:
        if args.release_summary is None or not args.arm or not args.release_date:
            parser.error("--release needs --release-summary, --arm and --release-date")
        release = release_entry(json.loads(args.release_summary.read_text()), args.arm, args.release,
                                date=args.release_date, note=args.note, commands=args.release_command)
    print(bundle(args.checkpoint, args.name, args.eval_table, args.command, commit=args.commit,
                 machine=args.machine, release=release))


if __name__ == "__main__":
    main()
