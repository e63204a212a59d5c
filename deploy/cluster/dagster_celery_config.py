"""Celery settings for ``celery -A dagster_celery.app worker`` (imported by dagster-celery's app
when this folder is on ``PYTHONPATH``): the broker from ``R3_BROKER``, as the executor uses."""

import os

from r3_assets.deployment import celery_config
from r3_assets.settings import DEFAULT_BROKER

globals().update(celery_config(os.environ.get("R3_BROKER", DEFAULT_BROKER)))
