"""Every stage's configuration, for both chains, in one place.

Each stage's parameters live in its frozen ``r3_ops`` config (in :mod:`r3_ops.config`: the
values without the algorithms, so this module loads without torch or numba); :class:`Stages`
holds one of each, and the assets take their parameters (and, through :mod:`r3_assets.versions`,
their code versions) from it. ``build_definitions(settings, stages)`` is the one way to run the
pipeline with other parameters (a notebook, a test); :func:`stages_for` gives the defaults for a
:class:`~r3_assets.settings.Settings` (its ``training`` preset picks the training configs).
"""

from __future__ import annotations

from dataclasses import dataclass

from r3_assets.settings import Settings
from r3_ops.config.learning import (BootstrapConfig, DeclaredConfig, FeatureConfig, PublishedConfig,
                                   TrainingConfig)
from r3_ops.config.perception import DEFAULT_DETECTION, DetectionConfig
from r3_ops.config.perception import QualityConfig as DetectionQualityConfig
from r3_ops.config.sources import IngestConfig, ReleaseConfig
from r3_ops.config.tracking import NoiseConfig, TrackingConfig
from r3_ops.config.tracking import QualityConfig as TrackingQualityConfig

QUICK_TRAINING = TrainingConfig(epochs=3, late_epoch=2, ensemble_size=2,
                                isolation_forest_estimators=50)
"""A few epochs: for tests and quick looks (``R3_TRAINING=quick``)."""

QUICK_PUBLISHED = PublishedConfig(epochs=2)
"""The published variant for tests and quick looks (``R3_TRAINING=quick``)."""

QUICK_INTERVALS = BootstrapConfig(resamples=200)
"""Fewer bootstrap replicates for quick looks (``R3_TRAINING=quick``)."""


@dataclass(frozen=True)
class Stages:
    """The configs of every stage; a changed value changes that asset's code version (and,
    through data versions, makes its downstream stale), nothing upstream."""

    ingest: IngestConfig = IngestConfig()
    detection: DetectionConfig = DEFAULT_DETECTION
    detection_quality: DetectionQualityConfig = DetectionQualityConfig()
    tracking: TrackingConfig = TrackingConfig()
    tracking_quality: TrackingQualityConfig = TrackingQualityConfig()
    tracking_noise: NoiseConfig = NoiseConfig()
    release: ReleaseConfig = ReleaseConfig()
    features: FeatureConfig = FeatureConfig()
    training: TrainingConfig = TrainingConfig()
    published: PublishedConfig = PublishedConfig()
    """The authors' experiment code re-implemented (:mod:`r3_ops.learning.published`)."""
    intervals: BootstrapConfig = BootstrapConfig()
    """The metric tables' scenario-level bootstrap (``<source>/metric_intervals``)."""
    declared: DeclaredConfig = DeclaredConfig()
    """The one declared detector's validation/test split (``release/declared_detector``)."""


def stages_for(settings: Settings) -> Stages:
    """The default stages; ``settings.training == "quick"`` trains :data:`QUICK_TRAINING`
    (and the quick published variant and bootstrap)."""
    if settings.training == "quick":
        return Stages(training=QUICK_TRAINING, published=QUICK_PUBLISHED,
                      intervals=QUICK_INTERVALS)
    return Stages()
