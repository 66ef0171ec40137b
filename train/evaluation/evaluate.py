"""Evaluation: drive a checkpoint on held-out seeds, record the runs, and summarise them with 95% intervals.

Reading order: :class:`EvalConfig` (each field is a ``drivelog eval`` flag), :func:`held_out_run_seeds` (the
guard that keeps evaluation off the training seeds), :func:`evaluate` (record -> rows -> Parquet -> index),
:func:`summarize` (the paper's Table 2 and 4 quantities with confidence intervals).

Seeds: an evaluation drives one of two held-out splits (:data:`drivelog.train.base.seeds.SPLITS`): ``val`` for every
design and tuning choice (the default), ``test`` for the release's figures. Its run ``j`` uses run seed
``first + seed_base + j`` (``first``: the split's first run seed) and its episode ``k`` the SUMO seed
``run_seed * 1000 + k`` (the recorder's rule). Training rollouts use run seeds below both splits, so no
evaluated episode was ever trained on; a range that would leave its split is refused naming ``--seed-base``.
Every arm evaluated with the same split, ``seed_base`` and ``episodes`` drives exactly the same episodes.

Results: one row per evaluated episode in ``<home>/tables/evaluations/<eval_id>.parquet`` (the store's
``evaluations`` view, :data:`SCHEMA`), and the recorded runs ``<eval_id>-r<j>`` indexed like any other.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

import pyarrow as pa
import pyarrow.parquet as pq

from drivelog.errors import ConfigError, UsageError
from drivelog.ingest.recorder import EpisodeSummary, Recorder, RunConfig
from drivelog.ingest.sim import drivers
from drivelog.ingest.sim.session import SessionConfig
from drivelog.store.home import Home, NameLock
from drivelog.store.metrics import TTC_CLASSES
from drivelog.store.tables import write_table
from drivelog.train.base.seeds import SPLITS, is_training_run_seed
from drivelog.train.core.session_hints import policy_session
from drivelog.train.evaluation.stats import MEAN_CI, RATE_CI, Interval, mean_ci, wilson

TABLE = "evaluations"
BUILTIN_DRIVERS = drivers.BUILTIN_DRIVERS
"""Drivers ``eval --driver`` evaluates like a checkpoint (the expert's figure beside every policy's)."""
EPISODES_PER_RUN = 999
"""Most episodes one evaluation run records (the recorder's limit); more use consecutive run seeds."""
EpisodeCallback = Callable[[EpisodeSummary], None]

SCHEMA = pa.schema([
    ("eval_id", pa.string()), ("group", pa.string()),   # evaluation id; free label (compare name, setting)
    ("split", pa.string()),                              # held-out split: val (design) or test (release)
    ("run_id", pa.string()), ("checkpoint", pa.string()), ("checkpoint_hash", pa.string()),
    ("train_run", pa.string()), ("algo", pa.string()), ("train_seed", pa.int64()), ("iteration", pa.int64()),
    ("lr", pa.float64()), ("scenario", pa.string()), ("mode", pa.string()), ("max_steps", pa.int64()),
    ("run_seed", pa.int64()), ("episode", pa.int64()), ("seed", pa.int64()),  # seed: the SUMO episode seed
    ("outcome", pa.string()), ("success", pa.bool_()), ("steps", pa.int64()), ("collisions", pa.int64()),
    ("red_light_violations", pa.int64()), ("emergency_brakes", pa.int64()),
    ("min_ttc_s", pa.float64()), ("ttc_class", pa.string()),  # min TTC: 0 at a collision, inf never closing
    ("mean_abs_jerk_mps3", pa.float64()), ("p95_abs_jerk_mps3", pa.float64()),
    ("min_abs_jerk_mps3", pa.float64()), ("max_abs_jerk_mps3", pa.float64()),
    ("mean_speed_mps", pa.float64()), ("distance_m", pa.float64()), ("route_completion", pa.float64()),
    ("reward_sum", pa.float64()), ("created_at", pa.timestamp("us")),
])
"""Columns of the ``evaluations`` view (one row per evaluated episode)."""


@dataclass(frozen=True, kw_only=True)
class EvalConfig:
    """One evaluation of one checkpoint on held-out episodes."""

    checkpoint: Path | None = None
    """The checkpoint (.pt, or a bundled policy's name such as urban-ppo) to drive."""
    driver: str | None = None
    """Instead of a checkpoint, a built-in driver: idm (SUMO drives the ego with IDM), sumo (with Krauss, SUMO's
    default), random, or action:NAME (one action held all episode, e.g. action:follow); same seeds and rows."""
    scenario: str | None = None
    """Scenario to evaluate in (default: the one the checkpoint was trained in; urban for a driver)."""
    episodes: int = 100
    """Held-out episodes to drive."""
    split: Literal["val", "test"] = "val"
    """Held-out split: val (run seeds from 1,000,000: design and tune on these) or test (from 1,600,000: the
    release's figures, looked at once per release)."""
    seed_base: int = 0
    """Offset of the run seeds within the split (val: run seed 1,000,000 + seed base)."""
    sample: bool = False
    """Sample actions from the policy instead of taking the most probable one (greedy)."""
    session: SessionConfig = SessionConfig()
    """The episodes' length (``--max-steps``; 2,000 ticks = 100 s is the success deadline) and recorded radius
    (``--actor-radius``); what the actions and rewards mean (decision interval, action set, stall rule, reward)
    comes from the checkpoint (or the driver), and ``assist`` stays 0: evaluation is the real task."""
    eval_id: str | None = None
    """Evaluation id (default eval-<train run>-i<iteration>-<scenario>-b<seed base>-<mode>-n<episodes>)."""
    group: str = ""
    """Free label stored on every row (compare uses <name>/<setting>)."""
    overwrite: bool = False
    """Replace the rows and runs of an evaluation whose id already exists (default: refuse)."""

    def __post_init__(self) -> None:
        if (self.checkpoint is None) == (self.driver is None):
            raise UsageError(f"give one of --checkpoint CKPT or --driver {'|'.join(BUILTIN_DRIVERS)}|action:NAME",
                             flag="--checkpoint")
        if self.driver is not None:
            if not drivers.is_builtin(self.driver):
                raise UsageError(f"--driver must be one of {', '.join(BUILTIN_DRIVERS)} or action:NAME, got "
                                 f"{self.driver!r}", flag="--driver")
            drivers.make_driver(self.driver)  # an unknown action name: refused before anything runs
        if self.episodes < 1:
            raise ConfigError(f"episodes must be >= 1, got {self.episodes}", flag="--episodes")
        if self.session.assist:
            raise ConfigError("evaluation runs the real task: its session's assist must be 0", flag="--assist")
        held_out_run_seeds(self.seed_base, self.episodes, self.split)

    @property
    def mode(self) -> Literal["greedy", "sample"]:
        return "sample" if self.sample else "greedy"

    @property
    def run_seeds(self) -> tuple[int, ...]:
        """The held-out run seeds this evaluation records (one run per up to 999 episodes)."""
        return held_out_run_seeds(self.seed_base, self.episodes, self.split)


def held_out_run_seeds(seed_base: int, episodes: int, split: str = "val") -> tuple[int, ...]:
    """Run seeds of ``episodes`` held-out episodes of ``split`` from ``seed_base``; UsageError naming
    ``--seed-base`` for any range that leaves the split (into training, the other split, or past SUMO's largest
    seed)."""
    if split not in SPLITS:
        raise UsageError(f"--split must be one of {', '.join(SPLITS)}, got {split!r}", flag="--split")
    first, end = SPLITS[split]
    runs = -(-episodes // EPISODES_PER_RUN)
    seeds = tuple(first + seed_base + j for j in range(runs))
    if seed_base < 0 or any(is_training_run_seed(s) for s in seeds):
        raise UsageError(f"seed base {seed_base} puts evaluation run seed {seeds[0]} among the training seeds; "
                         "use a seed base >= 0", flag="--seed-base")
    if seeds[-1] >= end:
        raise UsageError(f"seed base {seed_base} with {episodes} episodes needs run seed {seeds[-1]:,}, past the "
                         f"{split} split's last ({end - 1:,}); use a seed base <= {end - first - runs}",
                         flag="--seed-base")
    return seeds


def episode_plan(config: EvalConfig) -> list[tuple[int, int]]:
    """(run seed, episodes in that run) for each run of the evaluation."""
    left, out = config.episodes, []
    for seed in config.run_seeds:
        out.append((seed, min(left, EPISODES_PER_RUN)))
        left -= out[-1][1]
    return out


@dataclass(frozen=True)
class EvalResult:
    """A finished evaluation: its id, the per-episode rows, the table file and the recorded runs."""

    eval_id: str
    rows: list[dict[str, Any]]
    table: Path
    run_paths: list[Path]
    wall_s: float

    @property
    def summary(self) -> EvalSummary:
        return summarize(self.rows)


def checkpoint_identity(path: Path) -> dict[str, Any]:
    """train_run, algo, scenario, train seed, iteration, lr and state hash of a checkpoint (NotFound/Format),
    and the session it acts in (``session``: decision ticks and action set, from its training config)."""
    from drivelog.train.core.policy import load_checkpoint

    payload = load_checkpoint(path)
    cfg = payload.get("config", {})
    return {"train_run": str(payload.get("train_run", path.parent.name)), "algo": str(payload.get("algo", "")),
            "scenario": str(payload.get("scenario", cfg.get("scenario", ""))),
            "train_seed": int(cfg.get("seed", -1)), "iteration": int(payload.get("iteration", 0)),
            "lr": float(cfg.get("ppo", {}).get("lr", math.nan)), "checkpoint_hash": str(payload["state_hash"]),
            "session": policy_session(cfg)}


def driver_identity(driver: str) -> dict[str, Any]:
    """A built-in driver's identity columns (no run, no weights); ``session``: ``action:<name>``'s action set."""
    return {"train_run": "", "algo": driver, "scenario": "urban", "train_seed": -1, "iteration": 0,
            "lr": math.nan, "checkpoint_hash": "", "session": dict(drivers.make_driver(driver).session_hints)}


def default_eval_id(ident: dict[str, Any], config: EvalConfig, scenario: str) -> str:
    """``eval-<driver[-sumolanes] or train run and iteration>-<scenario>[-test]-b<seed base>[-<mode>]-n<episodes>``
    (val, the default split, is not named; ``-sumolanes``: an acting driver with ``--lane-changes sumo``)."""
    split = "-test" if config.split == "test" else ""
    if config.driver is not None:
        lanes = "-sumolanes" if config.session.lane_changes == "sumo" and config.driver not in ("sumo", "idm") else ""
        driver = config.driver.replace(":", "-").replace("/", "-") + lanes
        return f"eval-{driver}-{scenario}{split}-b{config.seed_base}-n{config.episodes}"
    return (f"eval-{ident['train_run']}-i{ident['iteration']:04d}-{scenario}{split}-b{config.seed_base}-"
            f"{config.mode}-n{config.episodes}")


def evaluate(home: Home, config: EvalConfig, *, index: bool = False,
             on_episode: EpisodeCallback | None = None) -> EvalResult:
    """Drive ``config.checkpoint`` on the held-out episodes; record, tabulate and (with ``index``) index them.

    Deterministic: the same checkpoint, seeds and mode give the same rows (greedy needs no random draws;
    ``sample`` reseeds per episode from the seed base and the episode seed). An evaluation id that exists is
    refused unless ``config.overwrite`` (then its runs and rows are replaced), and one id is written by one
    process at a time.
    """
    from drivelog.ingest.sim.drivers import Driver, make_driver
    from drivelog.train.core.policy_driver import load_policy_driver, resolve_policy

    started = time.perf_counter()
    home.ensure_writable()
    driver: Driver
    if config.driver is not None:
        ident, spec = driver_identity(config.driver), config.driver
        driver = make_driver(config.driver)
    else:
        assert config.checkpoint is not None
        checkpoint = resolve_policy(config.checkpoint)
        ident, spec = checkpoint_identity(checkpoint), f"policy:{config.checkpoint}"
        driver = load_policy_driver(checkpoint, mode=config.mode, sample_seed=config.seed_base)
    scenario = config.scenario or ident["scenario"]
    eval_id = config.eval_id or default_eval_id(ident, config, scenario)
    # held while it runs: a second evaluation of this id is refused at once, and the check below is not raced
    with NameLock(home, f"eval-{eval_id}", busy=f"evaluation {eval_id!r}", flag="--eval-id"):
        if not config.overwrite:
            refuse_existing(home, eval_id)
        # the real task: no curriculum assistance (SessionConfig.assist is 0), the checkpoint's own action meaning
        session = replace(config.session, **ident["session"])
        base = {"eval_id": eval_id, "group": config.group, "split": config.split,
                "checkpoint": str(config.checkpoint or ""),
                "scenario": scenario, "mode": config.mode if config.driver is None else config.driver,
                "max_steps": session.max_steps,
                **{k: ident[k] for k in ("checkpoint_hash", "train_run", "algo", "train_seed", "iteration", "lr")}}
        rows: list[dict[str, Any]] = []
        paths: list[Path] = []
        for j, (run_seed, episodes) in enumerate(episode_plan(config)):
            run = RunConfig(scenario=scenario, driver=spec, seed=run_seed,
                            episodes=episodes, session=session, run_id=f"{eval_id}-r{j}",
                            overwrite=config.overwrite)
            summary = Recorder(home, run, driver, on_episode=on_episode).record()
            if summary.path is not None:
                paths.append(summary.path)
            rows += [episode_row(base, summary.run_id, run_seed, ep) for ep in summary.episodes]
        table = write_rows(home, eval_id, rows)
        if index:
            from drivelog.store.indexer import index_runs

            index_runs(home, paths)
        return EvalResult(eval_id, rows, table, paths, time.perf_counter() - started)


def episode_row(base: dict[str, Any], run_id: str, run_seed: int, ep: EpisodeSummary) -> dict[str, Any]:
    """One ``evaluations`` row: the evaluation's identity plus the episode's metrics (store definitions)."""
    m = ep.metrics
    return {**base, "run_id": run_id, "run_seed": run_seed, "episode": ep.episode, "seed": ep.seed,
            "outcome": m.outcome, "success": m.success, "steps": m.steps, "collisions": m.collisions,
            "red_light_violations": m.red_light_violations, "emergency_brakes": m.emergency_brakes,
            "min_ttc_s": m.min_ttc_s, "ttc_class": m.ttc_class, "mean_abs_jerk_mps3": m.mean_abs_jerk_mps3,
            "p95_abs_jerk_mps3": m.p95_abs_jerk_mps3, "min_abs_jerk_mps3": m.min_abs_jerk_mps3,
            "max_abs_jerk_mps3": m.max_abs_jerk_mps3, "mean_speed_mps": m.mean_speed_mps,
            "distance_m": m.distance_m, "route_completion": m.route_completion, "reward_sum": m.reward_sum,
            "created_at": datetime.now(UTC).replace(tzinfo=None)}


def refuse_existing(home: Home, eval_id: str) -> None:
    """Raise :class:`ConfigError` when evaluation ``eval_id`` has rows or runs in ``home`` (paths relative to it)."""
    found = [p for p in (table_path(home, eval_id), *sorted(home.runs.glob(f"{eval_id}-r*.mcap"))) if p.exists()]
    if found:
        shown = found[0].relative_to(home.root)
        raise ConfigError(f"evaluation {eval_id!r} exists ({shown}); choose another --eval-id or pass --overwrite "
                          "to replace it", flag="--eval-id")


def table_path(home: Home, eval_id: str) -> Path:
    return home.tables / TABLE / f"{eval_id}.parquet"


def write_rows(home: Home, eval_id: str, rows: Sequence[dict[str, Any]]) -> Path:
    """Write an evaluation's rows to its Parquet file atomically (temp name, then rename)."""
    path = table_path(home, eval_id)
    write_table(pa.Table.from_pylist([{k: r.get(k) for k in SCHEMA.names} for r in rows], schema=SCHEMA), path)
    return path


def split_evaluations(home: Home, checkpoint_hash: str, split: str = "test") -> list[str]:
    """The ids of ``home``'s evaluations of the weights ``checkpoint_hash`` (a driver's name for a built-in
    driver) on ``split``, oldest first: how often a release looked at the test split."""
    found: list[tuple[Any, str]] = []
    for path in sorted((home.tables / TABLE).glob("*.parquet")):
        if "split" not in pq.read_schema(path).names:  # written before the splits
            continue
        table = pq.read_table(path, columns=["split", "checkpoint_hash", "algo", "created_at", "eval_id"])
        if table.num_rows == 0:
            continue
        row = table.slice(0, 1).to_pylist()[0]
        who = row["checkpoint_hash"] or row["algo"]
        if row["split"] == split and who == checkpoint_hash:
            found.append((row["created_at"], str(row["eval_id"])))
    return [eval_id for _, eval_id in sorted(found)]


def read_rows(home: Home, eval_id: str) -> list[dict[str, Any]]:
    """An evaluation's rows (empty when it has not been written)."""
    path = table_path(home, eval_id)
    return pq.read_table(path).to_pylist() if path.is_file() else []


@dataclass(frozen=True)
class EvalSummary:
    """The paper's Table 2 and 4 quantities over evaluated episodes, each with a 95% interval.

    Rates use Wilson intervals over episodes; means use the seeded BCa bootstrap over episodes
    (:func:`~drivelog.train.evaluation.stats.mean_ci`), whose bounds stay within the values' range.
    ``ttc_classes`` maps each class to (count, share, mean min-TTC in s over the class's episodes with a finite
    minimum).
    """

    episodes: int
    success: Interval
    collision: Interval
    outcomes: dict[str, int]
    ttc_classes: dict[str, tuple[int, Interval, Interval]]
    min_ttc_s: Interval
    mean_abs_jerk_mps3: Interval
    jerk_range_mps3: tuple[float, float]
    emergency_brakes: Interval
    reward: Interval
    steps: Interval


def summarize(rows: Sequence[dict[str, Any]]) -> EvalSummary:
    """Summarise ``evaluations`` rows (any set: one evaluation, or an arm's evaluations pooled)."""
    n = len(rows)

    def col(name: str) -> list[float]:
        return [float(r[name]) for r in rows]

    outcomes: dict[str, int] = {}
    for r in rows:
        outcomes[r["outcome"]] = outcomes.get(r["outcome"], 0) + 1
    classes = {}
    for cls in TTC_CLASSES:
        members = [r for r in rows if r["ttc_class"] == cls]
        classes[cls] = (len(members), wilson(len(members), n), mean_ci([float(r["min_ttc_s"]) for r in members]))
    return EvalSummary(
        episodes=n, success=wilson(sum(bool(r["success"]) for r in rows), n),
        collision=wilson(sum(int(r["collisions"]) > 0 for r in rows), n), outcomes=outcomes,
        ttc_classes=classes, min_ttc_s=mean_ci(col("min_ttc_s")),
        mean_abs_jerk_mps3=mean_ci(col("mean_abs_jerk_mps3")),
        jerk_range_mps3=(min(col("min_abs_jerk_mps3"), default=math.nan),
                         max(col("max_abs_jerk_mps3"), default=math.nan)),
        emergency_brakes=mean_ci(col("emergency_brakes")), reward=mean_ci(col("reward_sum")),
        steps=mean_ci(col("steps")))


def _fmt(i: Interval, digits: int = 2) -> str:
    """``value [low, high]``; just the value for one sample, "-" for none."""
    if i.n == 0:
        return "-"
    return i.fmt(digits) if i.n > 1 else f"{i.value:.{digits}f}"


def summary_lines(summary: EvalSummary) -> list[str]:
    """Human lines of a summary (what ``drivelog eval`` prints); each interval says what it is."""
    s = summary
    mean = f"({MEAN_CI})"
    lines = [(f"episodes {s.episodes}: success {s.success.fmt(pct=True)} ({RATE_CI}), "
             f"collisions {s.collision.fmt(pct=True)} ({RATE_CI})"),
             "outcomes " + ", ".join(f"{k} {v}" for k, v in sorted(s.outcomes.items())),
             f"TTC classes (count, share [{RATE_CI}], min-TTC s [{MEAN_CI}]):"]
    for cls, (count, share, ttc) in s.ttc_classes.items():
        lines.append(f"   {cls:<10} {count:>4}  {share.fmt(pct=True):<22} {_fmt(ttc)}")
    lines += [f"mean min-TTC (finite) {_fmt(s.min_ttc_s)} s {mean}",
              (f"mean |jerk| {_fmt(s.mean_abs_jerk_mps3)} m/s³ {mean}, range [{s.jerk_range_mps3[0]:.2f}, "
              f"{s.jerk_range_mps3[1]:.2f}] m/s³"),
              f"emergency brakes per episode {_fmt(s.emergency_brakes)} {mean}",
              f"reward per episode {_fmt(s.reward, 1)} {mean}, steps {_fmt(s.steps, 0)} {mean}"]
    return lines


DEMO_EPISODES = 3
DEMO_MAX_STEPS = 300


def demo_eval(home: Home, checkpoint: Path, scenario: str, *, index: bool = False) -> list[str]:
    """For ``drivelog demo``: a small held-out evaluation (3 episodes of up to 300 ticks) of ``checkpoint``,
    its summary written to ``<home>/reports/demo/eval.md``; returns lines for the user (takes ~5-15 s)."""
    config = EvalConfig(checkpoint=checkpoint, scenario=scenario, episodes=DEMO_EPISODES,
                        session=SessionConfig(max_steps=DEMO_MAX_STEPS), group="demo", overwrite=True)
    result = evaluate(home, config, index=index)
    body = summary_lines(result.summary)
    report = home.reports / "demo" / "eval.md"
    report.parent.mkdir(parents=True, exist_ok=True)
    report.write_text(f"# Demo evaluation: {result.eval_id}\n\n{DEMO_EPISODES} held-out episodes of up to "
                      f"{DEMO_MAX_STEPS} ticks, greedy policy {checkpoint}\n\n```\n" + "\n".join(body) + "\n```\n")
    return [(f"evaluated {checkpoint.name} on {DEMO_EPISODES} held-out {scenario} episodes (up to "
            f"{DEMO_MAX_STEPS} ticks, greedy):"), *[f"   {line}" for line in body],
            f"   report {report}",
            f"   rows:  drivelog sql \"SELECT * FROM evaluations WHERE eval_id = '{result.eval_id}'\"",
            f"   full evaluation:  drivelog eval --checkpoint {checkpoint} --episodes 100"]
