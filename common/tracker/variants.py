"""Tracker variants as records of their stage choices (docs/tracker_stages.md).

A variant says which lookups run, which optical index the optical lookup
searches, which energy terms the local optimisation uses and which
parameters it moves; :class:`~common.tracker.pipeline.Tracker` reads these
fields in the paper's stage order and never tests a variant's name.  A new
variant is a new record here (plus, when it brings a new stage, that stage's
own module).
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Variant:
    name: str
    summary: str
    imu: bool = True                    # reads the IMUs at all (False: depth only)
    inertial_lookup: bool = True        # the inertial lookup (X_S^DB) once t0 aligned the IMUs
    optical_lookup: bool = True         # the optical lookup every frame; False: only while
                                        #   there is no inertial hit
    inertial_before_t0: bool = False    # the inertial lookup before t0 too, on a full set of
                                        #   readings: its feature (each sensor relative to the
                                        #   root sensor) needs no camera alignment
    optical_index: str = "tips"         # "tips": the database's body tips; "rendered": what a
                                        #   camera sees of each pose (common.tracker.rendered_index)
    orientation_term: bool = False      # the IMUs' orientations join Eq. 3 (hdbi)
    fixed_correspondences: bool = False  # Baak et al.: fixed C_X and every parameter active,
                                        #   always (the IMU variants do so only before t0)
    depth_after_t0: bool = True         # False: after t0 the pose comes from the IMUs alone
    generative: str = "sparse"          # stage 6: "sparse", the paper's Eq. 3-5 (common.tracker.
                                        #   optimize); "dense", every pixel (common.tracker.dense)

    def __post_init__(self):
        if self.optical_index not in ("tips", "rendered"):
            raise ValueError(f"optical_index must be 'tips' or 'rendered', "
                             f"got {self.optical_index!r}")
        if self.generative not in ("sparse", "dense"):
            raise ValueError(f"generative must be 'sparse' or 'dense', got {self.generative!r}")
        if not self.imu and (self.inertial_lookup or self.orientation_term
                             or not self.depth_after_t0):
            raise ValueError(f"variant {self.name}: without IMUs there is no inertial lookup, "
                             "orientation term or IMU-only tracking")
        if self.inertial_before_t0 and not (self.inertial_lookup and self.generative == "dense"):
            raise ValueError(f"variant {self.name}: the inertial hit before t0 is a start of the "
                             "dense stage's fusion, with the inertial lookup")


_ALL = (
    Variant("hdb", "the full method (paper's hDB): both lookups chosen by Eq. 8"),
    Variant("hdbi", "hdb with the IMUs' orientations in the local optimisation's energy",
            orientation_term=True),
    Variant("dense", "the dense generative stage: the model against every visible pixel, "
                     "the silhouette and the IMU axes, started from the inertial hit and "
                     "the last pose", orientation_term=True, optical_lookup=False,
            inertial_before_t0=True, generative="dense"),
    Variant("hdbr", "hdb whose optical lookup searches the poses' rendered extrema",
            optical_index="rendered"),
    Variant("odb", "optical lookup only (oDB)", inertial_lookup=False),
    Variant("idb", "inertial lookup only (iDB)", optical_lookup=False),
    Variant("depth", "Baak et al.-style depth-only tracker", imu=False, inertial_lookup=False,
            fixed_correspondences=True),
    Variant("imu", "inertial lookup and IMU orientations only after t0 (score it "
                   "root-relative)", optical_lookup=False, depth_after_t0=False),
)
VARIANTS: dict[str, Variant] = {v.name: v for v in _ALL}
NAMES: tuple[str, ...] = tuple(VARIANTS)
# The default of eval, tracker and demo: the most accurate variant that holds the budgets
# of DESIGN §9.  dense: about half hdbi's error on every set of recordings, at a frame cost
# within 2-9 % of hdbi's (measured in turns); hdb is the paper's method (docs/benchmark.md,
# "The default variant").
DEFAULT_VARIANT = "dense"


def variant(name: str) -> Variant:
    try:
        return VARIANTS[name]
    except KeyError:
        raise ValueError(f"unknown variant {name!r}, expected one of {NAMES}") from None
