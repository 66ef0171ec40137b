"""``drivelog train``: PPO or LFPPO on rollouts from the simulator, from Kafka actors or from a replay."""

from __future__ import annotations

import argparse
import inspect
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

from drivelog.commands._flags import add_fields, add_session_fields, build, build_session
from drivelog.commands._home import add_home, resolve_home
from drivelog.commands._kafka_args import add_kafka_args, kafka_config
from drivelog.commands._ranges import FIELD_RANGES, or_word
from drivelog.train.base.run_config import TRAIN_SESSION, TRAIN_SESSION_FIELDS, TrainConfig, check_source_spec
from drivelog.train.core.config import ALGOS, PPO_PRESETS, LevyConfig, PPOConfig, levy_flag, ppo_flag
from drivelog.train.offline.config import BCConfig, CQLConfig

if TYPE_CHECKING:
    from drivelog.train.trainer import Trainer, TrainResult  # torch: imported in run, after the flags


OFFLINE_ALGOS = ("bc", "cql")
"""The algos that learn from a dataset (--dataset) rather than from rollouts."""
_CQL_SHARED = ("dataset", "epochs", "val_fraction", "seed", "threads", "run_name", "ppo")
"""CQLConfig's fields set from other flags (--dataset, --epochs, --val-fraction: bc's; --seed ...; PPO's)."""

_TRAIN_OVERRIDES: dict[str, dict[str, Any]] = {
    "algo": {"choices": [*ALGOS, *OFFLINE_ALGOS]},
    "source": {"metavar": "sim|kafka|replay:RUN"},
    "scenario": {"metavar": "NAME"},
    "run_name": {"metavar": "NAME"},
    "replay_rate": {"type": or_word("max", FIELD_RANGES["TrainConfig"]["replay_rate"]), "metavar": "RATE|max"},
    "idle_timeout_s": {"flags": ("--idle-timeout",), "metavar": "S"},
}


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("train", help="train PPO or LFPPO; every rollout is recorded as a run",
                       description=inspect.cleandoc(run.__doc__ or ""), formatter_class=argparse.RawDescriptionHelpFormatter)
    add_fields(p.add_argument_group("training"), TrainConfig, skip=("ppo", "levy", "session"),
               overrides=_TRAIN_OVERRIDES)
    add_session_fields(p.add_argument_group("rollout episodes"), TRAIN_SESSION, TRAIN_SESSION_FIELDS)
    offline = p.add_argument_group("offline: behaviour cloning (--algo bc), conservative Q-learning (--algo cql) "
                                   "and fine-tuning (--init)")
    add_fields(offline, BCConfig, prefix="bc.", skip=("seed", "threads", "run_name", "ppo"),
               overrides={"dataset": {"metavar": "NAME"}})
    add_fields(offline, CQLConfig, prefix="cql.", skip=_CQL_SHARED, flag_of=lambda name: "--cql-" + name.replace("_", "-"))
    offline.add_argument("--init", default=None, metavar="CKPT",
                         help="start ppo/lfppo from this checkpoint's weights (a BC or CQL checkpoint, any .pt, or "
                              "urban-ppo); a value head it never trained is fitted in the first iteration")
    p.add_argument("--resume", nargs="?", const="latest", default=None, metavar="RUN|CHECKPOINT",
                   help="continue a training run: its name, one of its .pt checkpoints, or nothing for the "
                        "latest run of this scenario, algo and seed (its config comes from the checkpoint)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the training run --run-name names when it exists: its checkpoints, rows, rollout "
                        "runs and consumed stream are removed first (default: refuse)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_kafka_args(p.add_argument_group("--source kafka"),  # type: ignore[arg-type]
                   bootstrap_help="the cluster the actors publish to (needed by --source kafka)")
    add_home(p)
    ppo = p.add_argument_group("PPO (--preset table1: the paper's Table 1)")
    ppo.add_argument("--preset", choices=list(PPO_PRESETS), default="default",
                     help="named PPO settings under any flag given: default, or table1 (lr 3e-5, clip 0.15, "
                          "4 minibatches per epoch)")
    add_fields(ppo, PPOConfig, prefix="ppo.", flag_of=ppo_flag)
    add_fields(p.add_argument_group("LFPPO Lévy-flight jumps (lfppo, ppo_gauss)"), LevyConfig, prefix="levy.",
               flag_of=levy_flag)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Train a policy; checkpoints go to <home>/checkpoints/<run>/, metrics to the train_iterations table.

    examples:
      drivelog train --algo ppo --seed 2 --action-set gentle --lane-changes sumo --reward smooth \\
        --ticks 1000000 --curve-episodes 50 --curve-every 0.2    # release r3's recipe (urban-ppo: seed 2)
      drivelog train --algo lfppo --scenario urban --source sim --iterations 50 --seed 1
      drivelog train --algo ppo --iterations 5 --episodes-per-iteration 4 --max-steps 300 --lr 3e-4 --envs 2
      drivelog train --algo ppo --iterations 10 --seed 1 --resume          # continue the latest run
      drivelog train --run-name r1 --iterations 5 --overwrite   # replace run r1 (an existing name is refused)
      drivelog record --driver policy:drivelog-data/checkpoints/<run>/iter-0050.pt   # drive a checkpoint
      drivelog actor --kafka 127.0.0.1:19092 --max-steps 300 &               # actors (one SUMO each), then
      drivelog train --source kafka --kafka 127.0.0.1:19092 --run-name k1 --iterations 10 --lr 3e-4
      drivelog train --source replay:k1 --run-name k1-again --iterations 10 --lr 3e-4   # same weights
      drivelog train --source replay:drivelog-data/runs/<run>.mcap --replay-rate 1 --iterations 1  # 20 Hz
      drivelog train --algo bc --dataset idm-urban --epochs 50 --seed 1 --run-name bc1   # behaviour cloning
      drivelog train --algo cql --dataset idm-urban --epochs 50 --seed 1 --run-name cql1 --cql-alpha 1  # CQL
      drivelog train --algo ppo --init drivelog-data/checkpoints/bc1/iter-0050.pt --iterations 20  # then PPO

    --source kafka learns from `drivelog actor` processes (weights go out on <prefix>policy, ticks come
    back on <prefix>ego) and records what it consumed to <home>/consumed/<run>.mcap; --source replay:<run>
    feeds such a file (or any recorded run) to the learner, and with the same seed and flags a replay of a
    consumed stream ends with bit-identical weights.
    """
    from drivelog.errors import UsageError
    from drivelog.store.home import Home, check_name
    from drivelog.train.base.checkpoints import resolve_resume

    if args.run_name is not None:  # it names checkpoints/<run>/ and the recorded run ids
        check_name(args.run_name, flag="--run-name", what="run name")
    if args.overwrite and args.resume is not None:
        raise UsageError("--overwrite replaces a run, --resume continues one: give one of them", flag="--overwrite")
    if args.algo in OFFLINE_ALGOS:
        return _run_offline(args)
    _check_ppo_flags(args)
    config = build(TrainConfig, args, skip=("ppo", "levy"), ppo=ppo_config(args),
                   levy=build(LevyConfig, args, prefix="levy."),
                   session=build_session(args, TRAIN_SESSION, TRAIN_SESSION_FIELDS))
    check_source_spec(config.source)
    kafka = _check_source(config.source, args)
    home = Home(resolve_home(args.home)).ensure_writable()
    resume = resolve_resume(home, args.resume, config) if args.resume else None
    if resume is not None:
        _refuse_offline_resume(resume)
    if config.source.startswith("replay:") and resume is None:
        from drivelog.replay.replayer import open_replay
        from drivelog.train.sources.replay import resolve_replay

        with open_replay(resolve_replay(home, config.source), channels=["ego"]):
            pass  # a finished drivelog recording (FormatError/TruncatedError otherwise), before anything is written
    from drivelog.train.trainer import Trainer  # torch loads here, after the flags were checked

    trainer = Trainer(home, config, resume=resume, index=True, kafka=kafka,
                      init=Path(args.init) if args.init is not None else None, overwrite=args.overwrite)
    _announce(trainer, resume)
    with _progress(trainer, args.quiet) as bar:
        result = trainer.run(bar)
    _summarize(trainer, result)
    return 0


def _check_ppo_flags(args: argparse.Namespace) -> None:
    """ppo/lfppo: no --dataset (that is --algo bc's and cql's), and one of --init and --resume."""
    from drivelog.errors import UsageError

    if getattr(args, "bc.dataset") is not None:
        raise UsageError("--dataset is for --algo bc or cql; to fine-tune their checkpoint give --init CKPT",
                         flag="--dataset")
    if args.init is not None and args.resume is not None:
        raise UsageError("--init starts a new run, --resume continues one: give one of them", flag="--init")


def _announce(trainer: Trainer, resume: Path | None) -> None:
    """On stderr: the run resumed, or the checkpoint a new run starts from."""
    if resume is not None:
        print(f"resuming {trainer.train_run} from {resume} at iteration {trainer.iteration}, "
              f"{trainer.ticks:,} ticks, of a budget of {trainer.config.budget.describe()}", file=sys.stderr)
    if trainer.lineage is not None and resume is None:
        print(f"starting from {trainer.lineage['init_checkpoint']} (run {trainer.lineage['init_train_run']}"
              + (f", dataset {trainer.lineage['dataset']}" if trainer.lineage.get("dataset") else "")
              + ("; its value head is fitted first" if trainer.value_head == "none" else "") + ")", file=sys.stderr)


def _summarize(trainer: Trainer, result: TrainResult) -> None:
    """The finished run: its iterations, the last one's figures, the stream it consumed, checkpoint, weights."""
    cfg, last = trainer.config, result.rows[-1] if result.rows else None
    print(f"train run {result.train_run}: {result.iterations} iterations ({cfg.algo}, {cfg.scenario}, "
          f"seed {cfg.seed}, source {cfg.source})")
    if last is not None:
        print(f"last iteration: return {last['return_mean']:.2f}, success {last['success_rate']:.0%}, "
              f"collisions {last['collision_rate']:.0%}, entropy {last['entropy']:.3f}, "
              f"{last['steps_per_s']:.0f} env steps/s")
    _print_stream(trainer.source)
    _print_curve(result.rows)
    print(f"checkpoint {result.checkpoint}")
    print(f"weights {result.state_hash}")


def _print_curve(rows: list[dict[str, Any]]) -> None:
    """The learning curve's points (--curve-episodes) and the time to the target, when the run has a curve."""
    from drivelog.train.evaluation.curve import TARGET_GAP, curve_points, time_to

    points = curve_points(rows)
    if not points:
        return
    print("val curve (greedy success on the fixed val episodes; SUMO's beside it): " + ", ".join(
        f"{p.ticks:,} ticks {p.minutes:.1f} min {p.success:.0%}" for p in points)
        + f"; SUMO {points[-1].expert:.0%}")
    hit = time_to(points)
    print(f"time to target (within {100 * TARGET_GAP:.0f} points of SUMO's success): "
          + (f"{hit.minutes:.1f} min, {hit.ticks:,} ticks (iteration {hit.iteration})" if hit else "not reached"))


def _run_offline(args: argparse.Namespace) -> int:
    """``--algo bc`` / ``--algo cql``: behaviour cloning or conservative Q-learning on ``--dataset``
    (drivelog.train.offline.bc, .cql)."""
    from drivelog.errors import UsageError
    from drivelog.store.home import Home

    if getattr(args, "bc.dataset") is None:
        raise UsageError(f"--algo {args.algo} learns from a dataset: give --dataset NAME (drivelog dataset build)",
                         flag="--dataset")
    if args.init is not None or args.resume is not None:
        raise UsageError(f"--algo {args.algo} starts from PPO's initial weights; --init and --resume are for "
                         "ppo/lfppo", flag="--init" if args.init is not None else "--resume")
    if args.algo == "cql":
        return _run_cql(args)
    config = build(BCConfig, args, prefix="bc.", skip=("seed", "threads", "run_name", "ppo"), seed=args.seed,
                   threads=args.threads, run_name=args.run_name, ppo=ppo_config(args))
    home = Home(resolve_home(args.home))
    from drivelog.train.offline.bc import train_bc  # torch loads here, after the flags were checked

    def line(row: dict[str, Any]) -> None:
        if not args.quiet:
            print(f"epoch {row['iteration']}/{config.epochs}: loss {row['policy_loss']:.4f}, accuracy "
                  f"{row['train_accuracy']:.3f} (validation {row['val_accuracy']:.3f}), value loss "
                  f"{row['value_loss']:.3f}", file=sys.stderr)

    result = train_bc(home, config, on_epoch=line, overwrite=args.overwrite)
    last = result.rows[-1]
    print(f"train run {result.train_run}: behaviour cloning on dataset {config.dataset}, {result.epochs} epochs, "
          f"seed {config.seed}")
    print(f"last epoch: accuracy {last['train_accuracy']:.3f}, validation {last['val_accuracy']:.3f}")
    print(f"checkpoint {result.checkpoint}")
    print(f"weights {result.state_hash}")
    return 0


def _run_cql(args: argparse.Namespace) -> int:
    """``--algo cql`` (drivelog.train.offline.cql); the dataset, epochs and hold-out flags are bc's."""
    from drivelog.store.home import Home

    config = build(CQLConfig, args, prefix="cql.", skip=_CQL_SHARED, dataset=getattr(args, "bc.dataset"),
                   epochs=getattr(args, "bc.epochs"), val_fraction=getattr(args, "bc.val_fraction"),
                   seed=args.seed, threads=args.threads, run_name=args.run_name, ppo=ppo_config(args))
    home = Home(resolve_home(args.home))
    from drivelog.train.offline.cql import train_cql  # torch loads here, after the flags were checked

    def line(row: dict[str, Any]) -> None:
        if not args.quiet:
            print(f"epoch {row['iteration']}/{config.epochs}: TD loss {row['td_loss']:.4f}, CQL term "
                  f"{row['cql_loss']:.4f}, mean Q(s, a_data) {row['q_data_mean']:.3f}, greedy = data "
                  f"{row['train_accuracy']:.3f} (validation {row['val_accuracy']:.3f})", file=sys.stderr)

    result = train_cql(home, config, on_epoch=line, overwrite=args.overwrite)
    last = result.rows[-1]
    print(f"train run {result.train_run}: conservative Q-learning on dataset {config.dataset}, {result.epochs} "
          f"epochs, alpha {config.alpha}, seed {config.seed}")
    print(f"last epoch: TD loss {last['td_loss']:.4f}, CQL term {last['cql_loss']:.4f}, mean Q(s, a_data) "
          f"{last['q_data_mean']:.3f}, greedy = data {last['train_accuracy']:.3f} (validation "
          f"{last['val_accuracy']:.3f})")
    print(f"checkpoint {result.checkpoint}")
    print(f"weights {result.state_hash}")
    return 0


def _refuse_offline_resume(checkpoint: Path) -> None:
    from drivelog.errors import UsageError
    from drivelog.train.core.policy import load_checkpoint

    algo = load_checkpoint(checkpoint).get("algo")
    if algo in OFFLINE_ALGOS:
        raise UsageError(f"{checkpoint} is an offline ({algo}) run: train it again with --algo {algo}, or "
                         "fine-tune it with --init", flag="--resume")


def ppo_config(args: argparse.Namespace) -> PPOConfig:
    """PPOConfig from the flags, with ``--preset``'s values wherever a flag was left at its default."""
    import dataclasses

    from drivelog.train.core.config import ppo_preset

    values = {f.name: getattr(args, "ppo." + f.name) for f in dataclasses.fields(PPOConfig)}
    for name, value in ppo_preset(getattr(args, "preset", "default")).items():
        if values[name] == getattr(PPOConfig, name):
            values[name] = value
    return PPOConfig(**values)  # type: ignore[arg-type]


def _check_source(spec: str, args: argparse.Namespace) -> Any:
    """The KafkaConfig ``--source kafka`` needs (checked reachable now), else None. ``--kafka`` is never taken
    from ``$DRIVELOG_KAFKA`` here: a learner waits for actors, so it must be asked for explicitly."""
    if spec != "kafka":
        return None
    from drivelog.errors import UsageError

    kafka = kafka_config(args, use_env=False)
    if kafka is None:
        raise UsageError("--source kafka needs the cluster the actors publish to: give --kafka HOST:PORT",
                         flag="--kafka")
    from drivelog.ingest.kafka.client import check_reachable

    check_reachable(kafka)
    return kafka


def _print_stream(source: Any) -> None:
    """What a kafka or replay source used and dropped (one line), and the consumed stream's file."""
    stats = getattr(source, "stats", None)
    if stats is None:
        return
    skipped = sum(getattr(source, "skipped", {}).values())
    print(f"episodes used {stats.used} (by policy lag {dict(sorted(stats.lags.items()))}), dropped stale "
          f"{stats.stale}, partial {stats.partial}, invalid {stats.invalid}; duplicate ticks {stats.duplicates}"
          + (f"; messages skipped {skipped}" if skipped else ""))
    consumed = getattr(source, "consumed_file", None)
    if consumed:
        print(f"consumed stream {consumed}")


class _Progress:
    """tqdm over the budget (ticks or iterations) with reward, success and steps/s in the postfix (no bar when
    quiet)."""

    def __init__(self, bar: Any, by_ticks: bool = False) -> None:
        self._bar = bar
        self._by_ticks = by_ticks

    def __call__(self, row: dict[str, Any]) -> None:
        if self._bar is None:
            return
        self._bar.set_postfix_str(f"return {row['return_mean']:.1f} reward {row['reward_mean']:.3f} "
                                  f"success {row['success_rate']:.0%} {row['steps_per_s']:.0f} steps/s",
                                  refresh=False)
        self._bar.update(int(row["ticks"]) if self._by_ticks else 1)


@contextmanager
def _progress(trainer: Trainer, quiet: bool) -> Iterator[_Progress]:
    """A tqdm bar on stderr over the trainer's budget, ticks or iterations, from where it stands (disabled when
    quiet or not a terminal)."""
    if quiet:
        yield _Progress(None)
        return
    from tqdm import tqdm

    cfg, budget = trainer.config, trainer.config.budget
    by_ticks = budget.ticks is not None
    total, initial = (budget.ticks, trainer.ticks) if by_ticks else (budget.iterations, trainer.iteration)
    desc = f"train {cfg.scenario}/{cfg.algo}"

    with tqdm(total=total, initial=initial, desc=desc, unit="tick" if by_ticks else "it", file=sys.stderr,
              dynamic_ncols=True, disable=None, unit_scale=by_ticks) as bar:
        yield _Progress(bar, by_ticks)
