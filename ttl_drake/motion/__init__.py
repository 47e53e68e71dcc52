"""Human motion clips (DeepMimic, converted to the 14-joint skeleton) for the filmed subject."""

from ttl_drake.motion.clips import (
    MOTIONS_DIR,
    MotionClip,
    available_clips,
    cycle_offset,
    in_place,
    load_clip,
    retarget_height,
    root_speed,
    sample,
)

__all__ = [
    "MOTIONS_DIR",
    "MotionClip",
    "available_clips",
    "cycle_offset",
    "in_place",
    "load_clip",
    "retarget_height",
    "root_speed",
    "sample",
]
