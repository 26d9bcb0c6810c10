"""The one way to build trackers: actor, database, variant, data folder -> factory.

``fusepose eval``, ``bench/diagnose.py`` and the tracker service all build
their :class:`~common.tracker.pipeline.Tracker` here, so each loads the
tracker body mesh from its own data folder, fits it to the actor and
retargets the database to the actor once, however many cameras (intrinsics)
it then builds trackers for.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from common.body import BodyError, BodyModel, FittedBody
from common.camera import Intrinsics
from common.config import DEFAULT_CLIP, DataError, resolve_bvh
from common.skeleton import Skeleton
from common.tracker.calibrating import Calibrating
from common.tracker.calibration import (TEMPLATE_RATIOS, CalibrationParams, CalibrationResult,
                                        actor_from_ratios)
from common.tracker.database import ActorDatabase, DatabaseError, PoseDatabase
from common.tracker.lookup import LookupStage
from common.tracker.pipeline import Tracker, TrackerSettings
from common.tracker.rendered_index import RenderedIndex
from common.tracker.variants import Variant, variant as variant_named


class TrackerBuildError(RuntimeError):
    """The actor, body model or database cannot make a tracker."""


@dataclass(frozen=True, eq=False)
class TrackerFactory:
    """Trackers of one actor, database and variant, for any camera."""
    actor: Skeleton
    fitted: FittedBody
    adb: ActorDatabase
    variant: Variant
    settings: TrackerSettings
    optical_index: RenderedIndex | None

    def __call__(self, intr: Intrinsics, lookup_stage: LookupStage | None = None) -> Tracker:
        return Tracker(self.fitted, intr, self.adb, self.variant, self.settings,
                       self.optical_index, lookup_stage)


def tracker_factory(actor: Skeleton, db: PoseDatabase, variant: str | Variant, data: Path,
                    settings: TrackerSettings = TrackerSettings(), girth: float = 1.0,
                    body: BodyModel | None = None) -> TrackerFactory:
    """The body mesh of ``data`` (or ``body``), fitted to ``actor`` with ``girth``; ``db``
    retargeted to it; for the ``hdbr`` kind of variant its rendered optical index
    (minutes the first time for an actor, then cached: at start-up, never inside a
    frame)."""
    var = variant if isinstance(variant, Variant) else variant_named(variant)
    try:
        body = body or BodyModel.load("tracker", data=data)
        fitted = body.fit(actor, girth=girth)
        adb = db.for_actor(actor, body)
    except (BodyError, DatabaseError, DataError) as exc:
        raise TrackerBuildError(str(exc)) from None
    index = RenderedIndex.cached(adb, fitted) if var.optical_index == "rendered" else None
    return TrackerFactory(actor, fitted, adb, var, settings, index)


def default_clip_actor(data: Path) -> Skeleton:
    """The skeleton of the embedded default clip (``config.DEFAULT_CLIP``)."""
    from common.motion import MotionError, load_motion
    try:
        return load_motion(resolve_bvh(DEFAULT_CLIP, data)).skeleton
    except (FileNotFoundError, MotionError, OSError) as exc:
        raise TrackerBuildError(f"template actor {DEFAULT_CLIP}: {exc}") from None


def template_actor(data: Path) -> Skeleton:
    """The actor a tracker starts on when it is given none, which the actor calibration
    then adapts: the default clip's skeleton with the mocap subjects' mean proportions
    (``calibration.TEMPLATE_RATIOS``)."""
    return actor_from_ratios(default_clip_actor(data), np.array(TEMPLATE_RATIOS))


def calibrating_factory(db: PoseDatabase, variant: str | Variant, data: Path,
                        settings: TrackerSettings = TrackerSettings(),
                        params: CalibrationParams = CalibrationParams(),
                        background: bool = False) -> Calibrating:
    """The actor calibration's cycle for trackers of ``variant``: the template's
    trackers first, then those of the estimate (``Calibrating.factory``)."""
    template = template_actor(data)
    first = tracker_factory(template, db, variant, data,
                            replace(settings, mounts_known=False))
    body = first.fitted.model

    def rebuild(result: CalibrationResult) -> TrackerFactory:
        return tracker_factory(result.actor, db, variant, data, settings, result.girth, body)

    return Calibrating(body, template, first, rebuild, params, background)
