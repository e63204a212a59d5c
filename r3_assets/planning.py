"""Planning runs: selection parsing, one run per partition, the stale-or-missing plan.

Dagster has no "materialize only what is stale" command; :func:`stale_plan` asks Dagster's own
stale-status resolver, per asset and partition, for the stale or missing ones and adds their
downstream within the selection (Dagster marks those stale one hop at a time, as soon as their
upstream reruns). ``r3 materialize --stale`` observes the inputs (:func:`observe_sources`)
and runs this plan; the nightly automation (``r3_assets.automation``) uses Dagster's own
automation conditions.
"""

from __future__ import annotations

import fnmatch
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import dagster as dg

from r3_assets.settings import Settings
from r3_ops.core.categories import PARTITION_KEYS


@dataclass(frozen=True)
class Step:
    """One run: some assets, for one partition (or unpartitioned)."""

    partition_key: str | None
    asset_keys: tuple[dg.AssetKey, ...]


def _asset_defs(defs: dg.Definitions) -> list[dg.AssetsDefinition]:
    return [a for a in defs.assets if isinstance(a, dg.AssetsDefinition)]


def _expand_multi_assets(defs: dg.Definitions, keys: set[dg.AssetKey]) -> set[dg.AssetKey]:
    """A multi-asset that cannot be subset runs whole: add the sibling outputs."""
    expanded = set(keys)
    for assets_def in _asset_defs(defs):
        if not assets_def.can_subset and expanded & set(assets_def.keys):
            expanded |= set(assets_def.keys)
    return expanded


def resolve_selection(defs: dg.Definitions, text: str | None) -> set[dg.AssetKey]:
    """Asset keys for a selection: comma-separated terms, each a key or glob (``logs/tracks``,
    ``release/*``) with optional ``+``/``*`` before (parents / all upstream) and after (children /
    all downstream); terms with ``:`` go to Dagster's own selection parser (``key:...``,
    ``group:...``)."""
    graph = defs.resolve_asset_graph()
    every = {k for k in graph.get_all_asset_keys() if graph.get(k).is_materializable}
    if text is None or text.strip() in ("", "*"):
        return every
    selected: set[dg.AssetKey] = set()
    for term in (t.strip() for t in text.split(",")):
        if not term:
            continue
        if ":" in term:
            selected |= set(dg.AssetSelection.from_string(term).resolve(graph))
            continue
        up: int | None = 0
        down: int | None = 0
        if term.startswith("*"):
            up, term = None, term[1:]
        while term.startswith("+"):
            up, term = (up or 0) + 1, term[1:]
        if term.endswith("*") and not term.endswith("/*") and term != "*":
            down, term = None, term[:-1]
        while term.endswith("+"):
            down, term = (down or 0) + 1, term[:-1]
        matched = [k for k in every if fnmatch.fnmatchcase(k.to_user_string(), term)]
        if not matched:
            names = ", ".join(sorted(k.to_user_string() for k in every))
            raise ValueError(f"selection term {term!r} matches no asset; assets are: {names}")
        base = dg.AssetSelection.assets(*matched)
        selection = base
        if up != 0:
            selection = selection | base.upstream(depth=up)
        if down != 0:
            selection = selection | base.downstream(depth=down)
        selected |= set(selection.resolve(graph))
    return _expand_multi_assets(defs, selected & every)


def _topological(defs: dg.Definitions, keys: set[dg.AssetKey]) -> list[dg.AssetKey]:
    graph = defs.resolve_asset_graph()
    return [k for level in graph.toposorted_asset_keys_by_level for k in sorted(level)
            if k in keys]


def plan_runs(defs: dg.Definitions, keys: set[dg.AssetKey],
              partitions: Sequence[str] | None = None,
              per_partition: dict[dg.AssetKey, set[str]] | None = None) -> list[Step]:
    """Runs in dependency order: partitioned assets one run per partition key (all keys, the
    named ones, or those in ``per_partition``), then unpartitioned ones in one run."""
    graph = defs.resolve_asset_graph()
    ordered = _topological(defs, keys)
    partitioned = [k for k in ordered if graph.get(k).partitions_def is not None]
    unpartitioned = [k for k in ordered if graph.get(k).partitions_def is None]
    steps: list[Step] = []
    if partitioned:
        all_keys = graph.get(partitioned[0]).partitions_def.get_partition_keys()
        for name in partitions or all_keys:
            if name not in all_keys:
                raise ValueError(f"partition {name!r} is not a partition key; keys are: "
                                 f"{', '.join(all_keys)}")
        for name in (partitions or all_keys):
            chosen = [k for k in partitioned
                      if per_partition is None or name in per_partition.get(k, set())]
            if chosen:
                steps.append(Step(name, tuple(_expand_multi_assets(defs, set(chosen)))))
    if unpartitioned:
        steps.append(Step(None, tuple(unpartitioned)))
    return [Step(s.partition_key, tuple(_topological(defs, set(s.asset_keys)))) for s in steps]


def largest_first(plan: list[Step], weights: Mapping[str, float]) -> list[Step]:
    """``plan`` with its partition runs ordered by decreasing ``weights`` (a partition's expected
    cost; ties and unknown keys keep their order), every other run where it was.

    Partition runs go side by side, one process per core, in plan order. In key order the
    ``paper`` preset's runs on two cores, at a cost proportional to frames, end 7.7 % after an
    even split of the frames; longest first, 0.4 % after it. Graham's LPT rule ends within 4/3 of the best schedule in general."""
    slots = [i for i, step in enumerate(plan) if step.partition_key is not None]
    ordered = sorted((plan[i] for i in slots), key=lambda step: -weights.get(step.partition_key, 0.0))
    out = list(plan)
    for i, step in zip(slots, ordered):
        out[i] = step
    return out


def partition_weights(settings: Settings) -> dict[str, float]:
    """Each partition's expected cost for :func:`largest_first`: its frames in the simulator's
    preset, or the bytes of its logs in a user's folder (``R3_RAW/<location>/<road_type>/<hazards>``:
    every stage's cost grows with the frames)."""
    if settings.simulate:
        from r3_ops.sim.presets import preset_scenarios   # scenario lengths only: no simulator

        weights: dict[str, float] = {}
        for spec in preset_scenarios(settings.preset):
            weights[spec.partition_key] = weights.get(spec.partition_key, 0.0) + spec.n_frames
        return weights
    folder = Path(settings.raw_folder)
    return {key: float(sum(path.stat().st_size for path in (folder / key).glob("*.mcap")))
            for key in PARTITION_KEYS if (folder / key).is_dir()}


OBSERVATION_TAGS = {"r3/cli": "observe"}
"""Tags of the observation runs of :func:`observe_sources` (told apart from materializations in
the UI and the run storage)."""


class ObservationFailed(RuntimeError):
    """Observing an input failed (a mistyped ``R3_RAW``, a missing release); ``errors``: the
    failed observations' errors, as Dagster recorded them."""

    def __init__(self, errors: list) -> None:
        super().__init__(f"{len(errors)} input observation(s) failed")
        self.errors = errors


def observe_sources(defs: dg.Definitions, instance: dg.DagsterInstance) -> list[dg.AssetKey]:
    """Observe every observable source asset (the raw log folder with ``R3_RAW``, the release),
    so that staleness sees changed inputs; returns their keys. Raises
    :class:`ObservationFailed` when one fails."""
    from dagster._core.definitions.observe import observe

    sources = [a for a in defs.assets if isinstance(a, dg.SourceAsset) and a.is_observable]
    if sources:
        quiet = {"loggers": {"console": {"config": {"log_level": "CRITICAL"}}}}
        # a failure is reported once, by its root cause, by the caller
        result = observe(sources, instance=instance, resources=defs.resources,
                         raise_on_error=False, run_config=quiet, tags=OBSERVATION_TAGS)
        if not result.success:
            raise ObservationFailed([e.step_failure_data.error for e in result.all_events
                                     if e.is_step_failure])
    return [a.key for a in sources]


def stale_plan(defs: dg.Definitions, instance: dg.DagsterInstance,
               selection: str | None = None,
               partitions: Sequence[str] | None = None) -> list[Step]:
    """Exactly the asset partitions Dagster reports as stale or missing, as runs (observe the
    inputs first with :func:`observe_sources`, or changed inputs go unseen); with
    ``partitions``, only those partition keys (and the fan-in assets they make stale)."""
    from dagster._core.asset_graph_view.asset_graph_view import AssetGraphView, TemporalContext
    from dagster._core.definitions.data_version import CachingStaleStatusResolver, StaleStatus
    from dagster._time import get_current_datetime

    graph = defs.resolve_asset_graph()
    keys = resolve_selection(defs, selection)
    view = AssetGraphView(temporal_context=TemporalContext(effective_dt=get_current_datetime(),
                                                           last_event_id=None),
                          instance=instance, asset_graph=graph)
    resolver = CachingStaleStatusResolver(instance=instance, asset_graph=graph,
                                          loading_context=view)
    wanted = (StaleStatus.STALE, StaleStatus.MISSING)
    per_partition: dict[dg.AssetKey, set[str]] = {}
    unpartitioned: set[dg.AssetKey] = set()
    for key in keys:
        partitions_def = graph.get(key).partitions_def
        if partitions_def is None:
            if resolver.get_status(key) in wanted:
                unpartitioned.add(key)
            continue
        all_keys = partitions_def.get_partition_keys()
        unknown = [p for p in partitions or () if p not in all_keys]
        if unknown:
            raise ValueError(f"partition {unknown[0]!r} is not a partition key; keys are: "
                             f"{', '.join(all_keys)}")
        stale = {p for p in (partitions or all_keys) if resolver.get_status(key, p) in wanted}
        if stale:
            per_partition[key] = stale
    # Dagster reports staleness one hop at a time (a partition goes stale once its upstream has
    # a new data version); the downstream of a stale partition within the selection goes stale
    # as soon as that reruns, so it joins the same plan (same partition, or the fan-in assets).
    changed = True
    while changed:
        changed = False
        for key in list(per_partition) + list(unpartitioned):
            for child in graph.get(key).child_keys:
                if child not in keys:
                    continue
                if graph.get(child).partitions_def is None:
                    if child not in unpartitioned:
                        unpartitioned.add(child)
                        changed = True
                elif key in per_partition:
                    before = len(per_partition.get(child, ()))
                    per_partition.setdefault(child, set()).update(per_partition[key])
                    changed |= len(per_partition[child]) != before
    return plan_runs(defs, set(per_partition) | unpartitioned, per_partition=per_partition)


def failed_dependencies(defs: dg.Definitions, step: Step, failed: Sequence[Step]) -> list[Step]:
    """The failed runs among ``failed`` that ``step`` reads from: an asset of theirs is upstream
    of one of ``step``'s, for the same partition or across the fan-in (either unpartitioned)."""
    graph = defs.resolve_asset_graph()
    upstream = set(dg.AssetSelection.assets(*step.asset_keys).upstream().resolve(graph)) \
        - set(step.asset_keys)
    return [f for f in failed if upstream & set(f.asset_keys)
            and (None in (f.partition_key, step.partition_key)
                 or f.partition_key == step.partition_key)]
