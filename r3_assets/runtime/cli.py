"""The ``r3`` command: ``r3 simulate``, ``r3 materialize``, ``r3 metrics``, ``r3 evaluate-lidar``,
``r3 warm-up`` (and the others its ``--help`` lists).

Runs against the persistent Dagster instance in ``$DAGSTER_HOME`` (default ``./.dagster``), so
every run shows up in the UI afterwards: in-process (``R3_DEPLOYMENT=local``, the default) or as
runs whose steps execute on the Celery workers (``R3_DEPLOYMENT=cluster``).
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import time
from pathlib import Path


def _simulate(args: argparse.Namespace) -> int:
    from r3_ops.sim.simulate import simulate

    started = time.perf_counter()
    paths = simulate(args.preset, args.seed, Path(args.out), progress=print)
    size = sum(p.stat().st_size for p in paths)
    print(f"wrote {len(paths)} logs ({size / 1e6:.1f} MB) to {Path(args.out).resolve()} "
          f"in {time.perf_counter() - started:.1f} s")
    return 0


def _instance():
    from dagster import DagsterInstance

    home = Path(os.environ.setdefault("DAGSTER_HOME", str(Path(".dagster").resolve())))
    home.mkdir(parents=True, exist_ok=True)
    if not (home / "dagster.yaml").exists():  # the local instance of deploy/dagster.yaml
        from r3_assets.deployment import instance_yaml

        shutil.copyfile(instance_yaml("local"), home / "dagster.yaml")
    return DagsterInstance.get()


def _materialize(args: argparse.Namespace) -> int:
    if args.allow_shrink:  # before the definitions load the settings
        os.environ["R3_ALLOW_SHRINK"] = "1"
    from r3_assets.settings import load_settings

    try:
        settings = load_settings()
    except ValueError as error:  # a bad environment variable, named by the message
        print(error, file=sys.stderr)
        return 2
    instance = _instance()
    try:
        return _materialize_plan(args, settings, instance)
    except KeyboardInterrupt:
        from r3_assets.runtime.runs import cancel_runs_of

        canceled = cancel_runs_of(instance, os.getpid())
        print(f"interrupted: {len(canceled)} run(s) marked canceled, their pool slots freed",
              file=sys.stderr, flush=True)
        sys.stdout.flush()
        os._exit(130)  # a step may still compute in a worker thread: do not wait for it


def _sweep_leftovers(settings) -> None:
    """Delete what killed writers left and superseded copies past their grace period: the
    data root's versions and the simulated raw folder's staging (a user's R3_RAW is only read)."""
    from storage.layout import DataRoot
    from storage.log_folder import sweep_staging
    from storage.parquet import sweep_root

    root = DataRoot(settings.data_root)
    sweep_root(root)
    if settings.simulate and root.is_local:
        sweep_staging(Path(root.raw_dir()).parent / ".staging")


def _materialize_plan(args: argparse.Namespace, settings, instance) -> int:
    from r3_assets.definitions import defs
    from r3_assets.planning import (ObservationFailed, largest_first, observe_sources,
                                    partition_weights, plan_runs, resolve_selection, stale_plan)
    from r3_assets.runtime.materialize import materialize
    from r3_assets.runtime.runs import reap_orphaned_runs

    for run_id in reap_orphaned_runs(instance):
        print(f"run {run_id}: its process is gone; marked failed, its pool slots freed")
    _sweep_leftovers(settings)
    # observed before every plan, so that what runs records the inputs' current data versions
    # (changed logs or release count as stale inputs; unobserved, a plain run's outputs would
    # all be stale to the next --stale)
    try:
        observe_sources(defs, instance)
    except ObservationFailed as failed:  # a bad input, named by its root cause
        from r3_assets.runtime.runs import root_cause

        for error in failed.errors or [None]:
            print(f"observing the inputs failed: {root_cause(error)}", flush=True)
        return 1
    if args.stale:
        plan = stale_plan(defs, instance, args.select, args.partition)
        if not plan:
            print("nothing is stale or missing")
            return 0
    else:
        plan = plan_runs(defs, resolve_selection(defs, args.select), args.partition)
    plan = largest_first(plan, partition_weights(settings))
    if settings.deployment == "cluster":
        from r3_assets.runtime.backfill import ClusterUnavailable, run_backfill

        try:
            outcomes = run_backfill(settings, instance, plan=plan, parallel=args.parallel,
                                    echo=print)
        except ClusterUnavailable as error:
            print(error, file=sys.stderr)
            return 1
        return 0 if len(outcomes) == len(plan) and all(o.success for o in outcomes) else 1
    ok = materialize(defs, instance, plan=plan, echo=print,
                     parallel=args.parallel or os.cpu_count() or 1)
    return 0 if ok else 1


def _metrics(args: argparse.Namespace) -> int:
    from r3_assets.settings import load_settings
    from storage.layout import DataRoot

    root = DataRoot(load_settings().data_root)
    name = "published_metric_table.parquet" if args.protocol == "published" else "metric_table.parquet"
    path = root.uri_of(root.result_path(args.source, name))
    if not Path(path).exists() and root.is_local:
        print(f"{path} does not exist: run `r3 materialize --select '{args.source}/*'` first",
              file=sys.stderr)
        return 1
    import polars as pl  # after the check: a missing table is reported without loading polars

    from r3_ops.learning.metrics import format_table

    table = pl.read_parquet(path)
    protocols = [args.protocol] if args.protocol else sorted(table["protocol"].unique())
    for protocol in protocols:
        chosen = table.filter(pl.col("protocol") == protocol).drop("protocol")
        print(f"\n{args.source} - protocol {protocol} (AUROC / AUPR, abnormal positive; "
              f"* best per column)\n")
        print(format_table(chosen, style="terminal"))
    print(f"\n(from {path})")
    return 0


def _evaluate_lidar(args: argparse.Namespace) -> int:
    from r3_ops.perception import lidar_eval
    from r3_ops.perception.rigs import load_rig

    try:
        results = lidar_eval.evaluate(args.dir, args.out, load_rig(args.rig) if args.rig else None)
    except ValueError as error:
        print(error, file=sys.stderr)
        return 1
    print(lidar_eval.format_summary(lidar_eval.summary(results),
                                    lidar_eval.false_positive_table(results)))
    if args.out:
        print(f"\n(bird's-eye views and summary.csv in {Path(args.out).resolve()})")
    return 0


def _train_vehicle_classifier(args: argparse.Namespace) -> int:
    from r3_ops.perception import vehicle_classifier
    from r3_ops.sim import vehicle_training

    out = Path(args.out) if args.out else vehicle_classifier.SHIPPED
    started = time.perf_counter()
    ensemble = vehicle_training.train(progress=lambda line: print(line, flush=True))
    tmp = out.with_name(f".{out.name}.{os.getpid()}.partial")
    tmp.write_text(ensemble.to_json())
    os.replace(tmp, out)
    t = ensemble.training
    print(f"{out}: {ensemble.roots.size} trees from {t['samples']:,} candidates ({t['vehicles']:,} "
          f"vehicles) of {t['frames']:,} simulated frames, {time.perf_counter() - started:.0f} s")
    return 0


def _add_train_vehicle_classifier(commands) -> None:
    train = commands.add_parser(
        "train-vehicle-classifier", help="retrain the detector's vehicle classifier on simulated streets",
        description="Cast the small preset's streets (seed r3_ops.sim.vehicle_training."
                    "TRAINING_SEED) from the project's rig and from roof-mounted sensors of the rig "
                    "catalogue, collect every candidate the detector fits, and fit the gradient-"
                    "boosted trees the detector uses (written as JSON; default: the shipped file "
                    "r3_ops/perception/vehicle_classifier.json). Takes a few minutes.")
    train.add_argument("--out", metavar="FILE", default=None,
                       help="write the trees here instead of the shipped file")
    train.set_defaults(run=_train_vehicle_classifier)


def _warm_up(args: argparse.Namespace) -> int:
    from r3_assets.runtime.warm_up import warm_up

    seconds = warm_up(echo=lambda line: print(line, flush=True))
    print(f"warm-up: numba kernels compiled into their caches in {seconds:.0f} s")
    return 0


def _add_warm_up(commands) -> None:
    warm = commands.add_parser(
        "warm-up", help="compile the numba kernels into their on-disk caches (make install)",
        description="Run the tiny preset's logs chain for one partition in a temporary folder "
                    "(nothing of yours is read or written) and one epoch of each network kind, so "
                    "that every numba kernel is compiled into numba's cache beside the sources; "
                    "later processes load them instead of compiling. About a minute, once per "
                    "checkout (again after a kernel's source changes).")
    warm.set_defaults(run=_warm_up)


def _at_least_one(text: str) -> int:
    if not text.isdigit() or int(text) < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: expected an integer >= 1")
    return int(text)


def main(argv: list[str] | None = None) -> int:
    from r3_assets.runtime.signals import restore_interrupts

    restore_interrupts()  # started as a background job: Dagster's log tails must stay killable
    arguments = sys.argv[1:] if argv is None else list(argv)
    if arguments[:1] == ["reproduce"]:
        from r3_assets.runtime import reproduce

        return reproduce.main(arguments[1:])
    if arguments[:1] == ["drive-out"]:
        from r3_assets.runtime import drive_out

        return drive_out.main(arguments[1:])
    parser = argparse.ArgumentParser(prog="r3", description="r3-pipeline: driving demonstrations "
                                     "of mixed quality, from raw logs to anomaly metric tables.")
    commands = parser.add_subparsers(dest="command", required=True)
    commands.add_parser("reproduce", add_help=False,
                        help="the published variant for several seeds against the paper's "
                             "Table III, into docs/results/published (r3 reproduce --help)")
    commands.add_parser("drive-out", add_help=False,
                        help="leave-one-expert-drive-out evaluation of the project's models on "
                             "the release, into docs/results/drive_out (r3 drive-out --help)")
    for add in (_add_simulate, _add_materialize, _add_metrics, _add_evaluate_lidar,
                _add_train_vehicle_classifier, _add_warm_up):
        add(commands)
    args = parser.parse_args(argv)
    return args.run(args)


def _add_simulate(commands) -> None:
    simulate = commands.add_parser("simulate", help="write simulated raw MCAP logs",
                                   description="Simulate a preset's scenarios into DIR: one MCAP "
                                   "log plus summary.json per scenario, in "
                                   "DIR/<location>/<road_type>/<hazards>/.")
    simulate.add_argument("--preset", choices=["tiny", "small", "paper"], default="small",
                          help="scale: tiny (seconds, every category), small (about 1/20 of the "
                               "release's frames; the demo), paper (the release's 13 + 369 "
                               "scenarios, 62,755 frames at 10 Hz). Default: small")
    simulate.add_argument("--seed", type=int, default=0,
                          help="random seed (integer); same preset and seed give identical "
                               "bytes. Default: 0")
    simulate.add_argument("--out", required=True, metavar="DIR",
                          help="output folder (created if missing)")
    simulate.set_defaults(run=_simulate)


def _add_materialize(commands) -> None:
    materialize = commands.add_parser(
        "materialize", help="materialize assets (one run per partition)",
        description="Materialize a selection of assets for every partition (or the named ones) "
                    "against the Dagster instance in $DAGSTER_HOME (default ./.dagster), one run "
                    "per partition (the largest first: the preset's frames, or the bytes of a "
                    "user's logs), then one run of the unpartitioned assets. Data root: $R3_DATA "
                    "(default ./data). R3_DEPLOYMENT=local (default) runs them in this process "
                    "one after another; R3_DEPLOYMENT=cluster sends their steps to the Celery "
                    "workers (see make cluster-up).")
    materialize.add_argument("--select", default="*", metavar="SELECTION",
                             help="assets, in Dagster's selection syntax: keys like "
                                  "logs/tracks, prefixes like 'release/*', '+logs/tracks' (with "
                                  "direct parents), 'logs/tracks+' (children), '*logs/tracks' "
                                  "(all upstream), comma-separated terms. Default: everything")
    materialize.add_argument("--partition", action="append", metavar="KEY",
                             help="a partition key location/road_type/hazards (repeatable); "
                                  "default: every partition")
    materialize.add_argument("--stale", action="store_true",
                             help="only the asset partitions Dagster reports stale or missing, "
                                  "in dependency order")
    materialize.add_argument("--parallel", type=_at_least_one, default=None, metavar="N",
                             help="partition runs in flight at once (an integer >= 1): locally "
                                  "each in a process of its own, default one per core; in "
                                  "cluster mode their steps spread over the workers, default "
                                  "two per worker that answers a ping")
    materialize.add_argument("--allow-shrink", action="store_true",
                             help="let a partition be replaced by an empty one or one with "
                                  "under half its rows (refused otherwise; R3_ALLOW_SHRINK=1)")
    materialize.set_defaults(run=_materialize)


def _add_metrics(commands) -> None:
    metrics = commands.add_parser("metrics", help="print the metric table",
                                  description="Print the AUROC / AUPR table of every anomaly "
                                  "score against every abnormal category.")
    metrics.add_argument("--source", choices=["release", "logs"], default="release",
                         help="which chain's table: the R3 release or the MCAP logs. "
                              "Default: release")
    metrics.add_argument("--protocol", choices=["blocked", "paper", "published"], default=None,
                         help="evaluation protocol (REFERENCE §8): blocked (30 s blocks of "
                              "expert scenarios held out) or paper (random 80/20 frames); "
                              "published: the authors' code re-implemented, on their split "
                              "(release only). Default: blocked and paper")
    metrics.set_defaults(run=_metrics)


def _add_evaluate_lidar(commands) -> None:
    evaluate = commands.add_parser(
        "evaluate-lidar", help="score the detector on recorded LiDAR with labelled boxes",
        description="Run the production detector on every labelled sweep of DIR (a source "
                    "folder, points/ + labels/ or KITTI's velodyne/ + label_2/ + calib/, or a "
                    "folder of such sources) with each source's rig (r3_ops/perception/rigs/*.toml) and "
                    "print recall and precision of vehicles with >= 20 points per source and "
                    "range bin (BEV IoU >= 0.5 and centre <= 2 m), heading and size errors, "
                    "false positives by the label they sit on and seconds per sweep.")
    evaluate.add_argument("dir", metavar="DIR", help="a source folder or a folder of sources")
    evaluate.add_argument("--out", metavar="DIR", default=None,
                          help="write a bird's-eye-view PNG per sweep and summary.csv here")
    evaluate.add_argument("--rig", metavar="FILE", default=None,
                          help="a rig TOML file for every source (default: the shipped rig "
                               "matching each source's folder name)")
    evaluate.set_defaults(run=_evaluate_lidar)


if __name__ == "__main__":
    sys.exit(main())
