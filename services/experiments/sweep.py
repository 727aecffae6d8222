"""``nsres sweep``: one preset over seeds and values of k, resumable (thesis §5.3.1–5.3.2).

    nsres sweep --preset frostbite-lid --seeds 0-4 [--k 10,20,30] [--novelty knn,lid]
                [--workers N] [--out-dir runs] [--name NAME] [--generations N]
                [--set section.field=value ...] [--tensorboard] [--parallel K]
                [--connect tcp/ROUTER:7447 [--mode client] [--zenoh-config FILE]]

Each (kind, k, seed) is one ``nsres run``-style launch (``services.launcher.launch``) with
run id ``<name>-k<k>-s<seed>``, or ``<name>-<kind>-k<k>-s<seed>`` with ``--novelty`` (name:
the preset's by default), so running the same sweep again skips the runs whose metrics
cover every generation, resumes the interrupted ones from their last checkpoint, and starts
the rest. A run folder whose config differs from the one asked for is refused rather than
mixed in; a larger ``run.generations`` is no other experiment, and resumes the run to it.
The summary, one row per run, goes to ``<out-dir>/<name>-sweep.csv``; ``nsres report
<out-dir>`` and ``nsres plot <out-dir>`` compare.

On one machine each run has its own router on loopback and one worker per core. With
``--connect`` the runs' archive and master (from this machine) join a lab's router
instead, and the workers are other machines' ``nsres worker --follow``: no local worker
unless ``--workers N`` asks for some.

``--parallel K`` keeps up to K runs going at once, in the sweep's order, each a launch of
its own in a thread of its own: its own master and its own archive (one archive per run,
``<out-dir>/<run-id>/archive/``, as with one run at a time), the master logging to
``<run-id>/logs/master.log``. On a lab's router one pool of following workers serves them
all, each run with pending tasks an equal share of every worker
(``common.protocols.sharing``); on one machine each run has its own router and cores / K
workers. Skipping, resuming and refusing are those of one run at a time: the runs are
decided one by one, and a sweep interrupted (Ctrl-C, SIGTERM: every run going is stopped
as it would be alone) resumes the runs it had going when run again.
"""

from __future__ import annotations

import argparse
import csv
import io
import logging
import os
import sys
import threading
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.analysis.runs import load_run
from common.analysis.sweeps import (
    RunStatus,
    parse_int_list,
    parse_kinds,
    run_status,
    sweep_configs,
)
from common.bus import ZenohArgsError, check_endpoint
from common.config import Config, ConfigError, config_difference, load_config, parse_overrides
from common.storage.runfiles import RESUMABLE, RunFiles, say_other_code, write_durably
from common.storage.runfolder import RunFlags, check_generations
from services.args import check_env, id_part, whole_number
from services.launcher import ExternalBus, sigterm_interrupts

log = logging.getLogger("nsres.sweep")

SWEEP_FLAGS = RunFlags("nsres sweep", "--name", "--out-dir", "--generations ")
"""The sweep's words for what the run folder's checks ask for (``common.storage.runfolder``)."""

SUMMARY_FIELDS = [
    "run_id",
    "env",
    "novelty",
    "k",
    "seed",
    "status",
    "exit_code",
    "generations",
    "max_eval_return",
    "mean_eval_return",
    "final_eval_return",
    "best_eval_return",
    "max_return",
    "knn_mean",
    "lid_mean",
    "wall_s",
]


def configure(parser: argparse.ArgumentParser) -> None:
    """Arguments of nsres sweep."""
    parser.add_argument("--preset", default="quickstart", help="preset name or TOML file")
    parser.add_argument("--seeds", default="0,1,2,3,4", help="e.g. 0,1,2 or 0-4 (default: 0-4)")
    parser.add_argument(
        "--k", help="values of novelty.k, e.g. 10,20,30 (default: the preset's own k)"
    )
    parser.add_argument(
        "--novelty",
        metavar="KINDS",
        help="novelty kinds to sweep too, e.g. knn,lid; run ids <name>-<kind>-k<k>-s<seed>"
        " (default: the preset's kind only, run ids <name>-k<k>-s<seed>)",
    )
    parser.add_argument(
        "--workers",
        help="local workers per run (default: one per core; 0 with --connect, where"
        " other machines' `nsres worker --follow` play the episodes)",
    )
    parser.add_argument("--out-dir", default="runs", help="folder of the runs (default: runs)")
    parser.add_argument("--name", help="run id prefix (default: the preset's name)")
    parser.add_argument("--generations", type=int, help="shortcut for --set run.generations=N")
    parser.add_argument(
        "--tensorboard", action="store_true", help="TensorBoard scalars in every run folder"
    )
    parser.add_argument(
        "--parallel",
        default="1",
        metavar="K",
        help="runs going at once (default: 1, one after the other); each has its own master"
        " and archive, and with --connect one pool of following workers serves them all"
        " (keep K at or below the workers' --max-runs, 4 by default: a run started while"
        " every worker is full waits for one to end)",
    )
    parser.add_argument(
        "--archive-zenoh-config",
        metavar="FILE",
        help="with --connect: the archive's zenoh config (default: --zenoh-config, which the"
        " master takes); on a secured bus each has its own login",
    )
    parser.epilog = (
        "With --connect the runs' archive and master join that router as clients (--mode),"
        " one run after the other or --parallel K at once; run `nsres worker --follow --mode"
        " client --connect ...` on the worker machines. See docs/deploy.md, 'A sweep across"
        " lab machines'."
    )
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="SECTION.FIELD=VALUE",
        help="override one config field in every run",
    )


SWEPT = {"run.seed": "--seeds", "run.run_id": "--name", "run.out_dir": "--out-dir",
         "novelty.k": "--k", "novelty.kind": "--novelty"}  # fmt: skip
"""Fields the sweep sets for each run, and the option that sets them (not --set)."""


def base_config(args: argparse.Namespace) -> Config:
    """The preset with --set, --generations and --out-dir applied; a --set of a field the
    sweep sets itself is refused (it would be overridden without a word)."""
    overrides: dict[str, object] = dict(parse_overrides(args.overrides))
    for key, option in SWEPT.items():
        given = {"novelty.k": args.k, "novelty.kind": args.novelty}.get(key, True)
        if key in overrides and given:
            raise ConfigError(f"--set {key}: the sweep sets it for each run; use {option}")
    if args.generations is not None:
        overrides["run.generations"] = args.generations
    overrides["run.out_dir"] = args.out_dir
    say_other_code(args.preset)
    return load_config(args.preset, overrides)


def summary_row(config: Config, status: str, code: int | None) -> dict[str, object]:
    """One sweep summary row from the run folder's metrics (blank where there are none)."""
    row: dict[str, object] = {
        "run_id": config.run.run_id,
        "env": config.env.id,
        "novelty": config.novelty.kind.value,
        "k": config.novelty.k,
        "seed": config.run.seed,
        "status": status,
        "exit_code": "" if code is None else code,
    }
    path = Path(config.run.out_dir) / config.run.run_id
    run = load_run(path) if (path / "config.toml").exists() else None
    if run is None or not run.generations:
        return row | {"generations": 0}
    m = run.metrics
    return row | {
        "generations": run.generations,
        "max_eval_return": float(np.nanmax(m["eval_return"])),
        "mean_eval_return": float(np.nanmean(m["eval_return"])),
        "final_eval_return": float(m["eval_return"][-1]),
        "best_eval_return": float(m["best_eval_return"][-1]),
        "max_return": float(np.nanmax(m["return_max"])),
        "knn_mean": float(np.nanmean(m["knn_mean"])),
        "lid_mean": float(np.nanmean(m["lid_mean"])),
        "wall_s": float(np.nansum(m["wall_s"])),
    }


def write_summary(path: Path, rows: list[dict[str, object]]) -> None:
    """The sweep summary CSV (rewritten whole after every run, durably: a crash leaves the
    old one or the new one)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    text = io.StringIO(newline="")
    writer = csv.DictWriter(text, fieldnames=SUMMARY_FIELDS)
    writer.writeheader()
    writer.writerows(rows)
    write_durably(path, text.getvalue())


def external_bus(args: argparse.Namespace) -> ExternalBus | None:
    """The lab's router the runs join (--connect and the zenoh options), or None."""
    if getattr(args, "listen", None):
        raise ZenohArgsError(
            "--listen: a sweep listens nowhere; start `nsres router --listen ...` and pass"
            " its address as --connect"
        )
    if not getattr(args, "connect", None):
        return None
    connect = tuple(check_endpoint(e, "--connect") for e in args.connect)
    mode = args.mode or "client"
    if mode == "router":
        raise ZenohArgsError("--mode router: the sweep's services are clients (or peers)")
    options = [w for cfg in args.cfg for w in ("--cfg", cfg)]
    if args.zenoh_config:
        options += ["--zenoh-config", args.zenoh_config]
    if args.router_timeout:
        options += ["--router-timeout", str(args.router_timeout)]
    archive = ("--zenoh-config", args.archive_zenoh_config) if args.archive_zenoh_config else ()
    return ExternalBus(connect, mode, tuple(options), archive)


def parallel_runs(args: argparse.Namespace) -> int:
    """--parallel: how many runs go at once (an integer >= 1, else one ConfigError line)."""
    return whole_number(args.parallel, "--parallel", 1)


def local_workers(args: argparse.Namespace, bus: ExternalBus | None, parallel: int = 1) -> int:
    """--workers, or its default: one per core (shared by the runs going at once), none when
    the runs join a lab's router."""
    if args.workers is None:
        return 0 if bus is not None else max(1, (os.cpu_count() or 1) // parallel)
    return whole_number(args.workers, "--workers", 0 if bus is not None else 1)


def run_one(
    config: Config,
    workers: int,
    log_format: str,
    log_level: str,
    tensorboard: bool = False,
    bus: ExternalBus | None = None,
    cancel: threading.Event | None = None,
) -> tuple[str, int]:
    """Skip, resume or start one run; returns (what happened, exit code). With ``cancel``
    it is one of several runs going at once (see ``services.launcher.launch``)."""
    from services.launcher import launch

    status = check_folder(config)
    if status == RunStatus.DONE:
        log.info("sweep: %s is complete; skipped", config.run.run_id)
        return "done", 0
    resume = status == RunStatus.PARTIAL
    log.info("sweep: %s %s", "resuming" if resume else "starting", config.run.run_id)
    hint = "" if bus is None else "the same nsres sweep again (it resumes this run)"
    code = launch(
        config,
        workers,
        resume=resume,
        log_format=log_format,
        log_level=log_level,
        tensorboard=tensorboard,
        bus=bus,
        resume_hint=hint,
        progress=cancel is None,
        cancel=cancel,
    )
    return ("resumed" if resume else "ran") if code == 0 else "failed", code


def check_folder(config: Config) -> RunStatus:
    """Where the run stands (``run_status``), refusing a run folder that holds another
    experiment than the one asked for, a damaged metrics.csv, or rows it can neither skip,
    resume nor redo (before any run of the sweep starts, not when its turn comes)."""
    files = RunFiles(Path(config.run.out_dir) / config.run.run_id)
    files.read_metrics()  # RunFolderError (a ConfigError) naming a damaged line
    if files.config_path.exists():
        # Where the folder lives is not the experiment (swpA/, ./swpA, a moved folder), nor
        # its budget: a longer one resumes it, as `nsres run --resume --generations N` does.
        difference = config_difference(files.load_config(), config, RESUMABLE)
        if difference is not None:
            raise ConfigError(
                f"{files.root} holds another experiment ({difference}); use another --out-dir"
                " or --name"
            )
    check_generations(files, config.run.generations, flags=SWEEP_FLAGS)  # as run --resume
    return run_status(files.root, config.run.generations)


def run(args: argparse.Namespace) -> int:
    """Run every (k, seed) of the sweep, writing the summary as it goes."""
    if args.tensorboard:
        from services.master.tensorboard import require_tensorboard

        require_tensorboard()
    return _sweep(args)


def sweep_ks(args: argparse.Namespace, base: Config) -> list[int]:
    """The values of novelty.k to sweep: --k's list, or the preset's own k."""
    return parse_int_list(args.k, "--k") if args.k else [base.novelty.k]


Outcome = tuple[str, int]
"""What happened to one run of the sweep (ran, resumed, done, failed) and its exit code."""


@dataclass(frozen=True)
class SweepPlan:
    """The runs of a sweep and how they go."""

    name: str
    configs: list[Config]
    bus: ExternalBus | None
    """The lab's router, or None: each run on a router of its own."""
    workers: int
    """Local workers per run."""
    parallel: int
    """Runs going at once."""

    @property
    def summary(self) -> Path:
        """The summary CSV, one row per run."""
        return Path(self.configs[0].run.out_dir) / f"{self.name}-sweep.csv"


def checked(base: Config, key: str, values: list[int], option: str) -> list[int]:
    """values of the field key, each checked on base: one the config refuses is a
    ConfigError naming the option that gave it (``--k 0: novelty.k must be ...``)."""
    for value in values:
        try:
            base.replace(**{key: value})
        except ConfigError as err:
            raise ConfigError(f"{option} {value}: {err}") from None
    return values


def plan_sweep(args: argparse.Namespace) -> SweepPlan:
    """The sweep's runs from its options; every bad option is one ConfigError line, and a
    run folder holding another experiment is refused before any run starts."""
    base = check_env(base_config(args))
    try:
        seeds = checked(base, "run.seed", parse_int_list(args.seeds, "--seeds"), "--seeds")
        ks = checked(base, "novelty.k", sweep_ks(args, base), "--k")
        kinds = parse_kinds(args.novelty, "--novelty") if args.novelty else []
    except ValueError as err:
        raise ConfigError(str(err)) from None
    bus = external_bus(args)
    parallel = parallel_runs(args)
    # A preset's file name may hold what a run id cannot ('my preset é.toml'); the longest
    # suffix a run id gets is '-hybrid-k1000-s2147483647' (25 characters).
    name = args.name or id_part(base.preset or "sweep", 64 - 25, "sweep")
    configs = sweep_configs(base, name, seeds, ks, kinds)
    for config in configs:
        check_folder(config)
    return SweepPlan(name, configs, bus, local_workers(args, bus, parallel), parallel)


def _sweep(args: argparse.Namespace) -> int:
    """The sweep itself."""
    plan = plan_sweep(args)
    if plan.bus is not None:
        log.info("sweep %s: %d runs on the router at %s, %d local workers each%s",
                 plan.name, len(plan.configs), ", ".join(plan.bus.connect), plan.workers,
                 f", up to {plan.parallel} at once" if plan.parallel > 1 else "")  # fmt: skip

    def one(index: int, cancel: threading.Event | None) -> Outcome:
        config, count = plan.configs[index], len(plan.configs)
        log.info("sweep %s: run %d of %d: %s", plan.name, index + 1, count, config.run.run_id)
        return run_one(config, plan.workers, args.log_format, args.log_level, args.tensorboard,
                       plan.bus, cancel)  # fmt: skip

    def done(outcomes: dict[int, Outcome]) -> None:
        rows = [summary_row(plan.configs[i], *outcomes[i]) for i in sorted(outcomes)]
        write_summary(plan.summary, rows)

    if plan.parallel == 1:
        outcomes, interrupted = one_by_one(len(plan.configs), one, done)
    else:
        outcomes, interrupted = in_parallel(len(plan.configs), one, done, plan.parallel)
    if interrupted:
        print(f"nsres sweep: interrupted; run it again to resume ({plan.summary})",
              file=sys.stderr)  # fmt: skip
        return 130
    return _report(plan, outcomes)


def _report(plan: SweepPlan, outcomes: dict[int, Outcome]) -> int:
    """One line per run and the summary's path; the sweep's exit code (1 if a run failed)."""
    for index in sorted(outcomes):
        row = summary_row(plan.configs[index], *outcomes[index])
        print(
            f"{row['run_id']}: {row['status']}, {row['generations']} generations,"
            f" max eval return {row.get('max_eval_return', '–')}"
        )
    print(f"summary: {plan.summary}")
    return 1 if any(code != 0 for _, code in outcomes.values()) else 0


Runner = Callable[[int, threading.Event | None], Outcome]
"""Skip, resume or start the sweep's run of an index (a cancel event if others go too)."""


def one_by_one(
    count: int, one: Runner, done: Callable[[dict[int, Outcome]], None]
) -> tuple[dict[int, Outcome], bool]:
    """Run the sweep's runs in order, one at a time, until one is interrupted (130); the
    outcomes and whether the sweep was interrupted."""
    outcomes: dict[int, Outcome] = {}
    for index in range(count):
        outcomes[index] = one(index, None)
        done(outcomes)
        if outcomes[index][1] == 130:  # Ctrl-C: stop the sweep; running it again resumes here
            return outcomes, True
    return outcomes, False


def in_parallel(
    count: int, one: Runner, done: Callable[[dict[int, Outcome]], None], parallel: int
) -> tuple[dict[int, Outcome], bool]:
    """Run the sweep's runs up to ``parallel`` at once, started in order; Ctrl-C or SIGTERM
    (or a run interrupted) stops every run going and starts no more. The outcomes of the
    runs started, and whether the sweep was interrupted."""
    from services.processes import lifeline

    lifeline()  # made once, before threads start children side by side
    cancel, outcomes = threading.Event(), dict[int, Outcome]()

    def start(index: int) -> Outcome | None:
        if cancel.is_set():
            return None  # the sweep stops: no new run
        outcome = one(index, cancel)
        if outcome[1] == 130:
            cancel.set()  # here, so that this thread starts no next run meanwhile
        return outcome

    with ThreadPoolExecutor(parallel, thread_name_prefix="sweep-run") as pool:
        going = {pool.submit(start, i): i for i in range(count)}
        try:
            with sigterm_interrupts():
                _collect(going, outcomes, done)
        except KeyboardInterrupt:
            _stop_all(going, cancel, outcomes)
            done(outcomes)
            return outcomes, True
        except BaseException:
            _stop_all(going, cancel, outcomes)
            raise
    return outcomes, False


def _collect(
    going: dict[Future[Outcome | None], int],
    outcomes: dict[int, Outcome],
    done: Callable[[dict[int, Outcome]], None],
) -> None:
    """Take each run's outcome as it ends (KeyboardInterrupt once one was interrupted)."""
    while going:
        finished, _ = wait(going, return_when=FIRST_COMPLETED)
        for future in finished:
            index, outcome = going.pop(future), future.result()
            if outcome is not None:
                outcomes[index] = outcome
        done(outcomes)
        if any(code == 130 for _, code in outcomes.values()):
            raise KeyboardInterrupt


def _stop_all(
    going: dict[Future[Outcome | None], int],
    cancel: threading.Event,
    outcomes: dict[int, Outcome],
) -> None:
    """Stop every run going, as Ctrl-C would, and start no other; the outcomes of the
    stopped ones join ``outcomes``."""
    cancel.set()
    for future, index in going.items():
        if future.cancel():
            continue
        try:
            outcome = future.result()
        except Exception as err:  # it failed as it stopped: the summary says so
            log.error("sweep: %s", err)
            outcome = ("failed", 1)
        if outcome is not None:
            outcomes[index] = outcome
