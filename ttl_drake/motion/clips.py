"""Human motion clips on the 14-joint skeleton (``ttl_drake.skeleton``), plain numpy.

The clips are ``models/motions/<name>.npz``, made by ``scripts/import_motions.py`` from the
DeepMimic clips shipped with pybullet (see ``models/motions/SOURCE.md``). Their frame: metres,
Z up, ground at z = 0; in frame 0 the subject faces +x and its pelvis (mid-hip) is at x = y = 0.

``rest_positions`` is the same skeleton with all joint rotations identity: for the DeepMimic clips
upright, facing +x, pelvis at x = y = 0 and the soles (bottoms of the feet, ``sole_below_ankle``
below the ankles) at z = 0, so ``stature`` (crown height above the sole) equals
``rest_positions[head, 2]``. Clips converted from motion capture (``scripts/import_mocap.py``)
keep their source's rest pose (CMU's spreads the legs by 20 deg), so their ``stature`` is the
crown height standing straight, from the bone lengths (``bodies.upright_stature``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ttl_drake import skeleton
from ttl_drake.resources import models_dir

# Repository root = the parent of the ttl_drake/ package directory.
MOTIONS_DIR = models_dir() / "motions"

MIN_HEIGHT = 0.5  # m, exclusive bounds of a physically sane stature for retarget_height
MAX_HEIGHT = 3.0


def _frozen_array(a, shape: tuple[int | None, ...], what: str) -> np.ndarray:
    """A read-only float64 copy of ``a``, checked against ``shape`` (None = any size)."""
    a = np.array(a, dtype=np.float64)
    if a.ndim != len(shape) or any(n is not None and n != m for n, m in zip(shape, a.shape, strict=True)):
        raise ValueError(f"{what}: shape {a.shape}, expected {tuple('F' if n is None else n for n in shape)}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{what}: non-finite values")
    a.flags.writeable = False
    return a


@dataclass(frozen=True, eq=False)
class MotionClip:
    """A motion clip: joint positions sampled at a uniform rate.

    Attributes:
        name: The clip's name (e.g. "walk").
        positions: (F, 14, 3) joint positions in metres, indexed by ``skeleton.JOINT_NAMES``;
            frame i is at time i / fps.
        fps: Frames per second.
        rest_positions: (14, 3) the skeleton in its rest pose, soles at z = 0.
        stature: Crown height above the soles standing straight (m).
        loop: Whether the source clip is meant to loop ("Loop": "wrap").
    Arrays are copied to read-only float64.
    """

    name: str
    positions: np.ndarray
    fps: float
    rest_positions: np.ndarray
    stature: float
    loop: bool

    def __post_init__(self):
        n = skeleton.NUM_JOINTS
        positions = _frozen_array(self.positions, (None, n, 3), f"clip {self.name!r} positions")
        if positions.shape[0] < 2:
            raise ValueError(f"clip {self.name!r}: needs at least 2 frames, got {positions.shape[0]}")
        rest = _frozen_array(self.rest_positions, (n, 3), f"clip {self.name!r} rest_positions")
        fps = float(self.fps)
        stature = float(self.stature)
        if not (np.isfinite(fps) and fps > 0):
            raise ValueError(f"clip {self.name!r}: bad fps {self.fps}")
        if not (np.isfinite(stature) and stature > 0):
            raise ValueError(f"clip {self.name!r}: bad stature {self.stature}")
        object.__setattr__(self, "positions", positions)
        object.__setattr__(self, "rest_positions", rest)
        object.__setattr__(self, "fps", fps)
        object.__setattr__(self, "stature", stature)
        object.__setattr__(self, "loop", bool(self.loop))

    @property
    def num_frames(self) -> int:
        return self.positions.shape[0]

    @property
    def duration(self) -> float:
        """Time from the first to the last frame, (F - 1) / fps: the period when looping."""
        return (self.num_frames - 1) / self.fps

    @property
    def times(self) -> np.ndarray:
        """(F,) time of each frame."""
        return np.arange(self.num_frames) / self.fps


def available_clips() -> list[str]:
    """Names of the clips in ``models/motions/``, sorted."""
    return sorted(p.stem for p in MOTIONS_DIR.glob("*.npz"))


def load_clip(name: str) -> MotionClip:
    """Loads ``models/motions/<name>.npz``.

    Raises:
        FileNotFoundError: if there is no such clip (the message lists the available ones).
        ValueError: if the file's arrays have the wrong shapes or joint names.
    """
    path = MOTIONS_DIR / f"{name}.npz"
    if not path.is_file():
        available = ", ".join(available_clips()) or "none"
        raise FileNotFoundError(f"no motion clip {name!r} (looked for {path}); available clips: {available}")
    return load_clip_file(path)


def load_clip_file(path: Path) -> MotionClip:
    """Loads a clip npz from anywhere (e.g. the corpus of ``scripts/import_mocap.py``); its name is
    the file's stem. Raises ValueError if the arrays have the wrong shapes or joint names."""
    path = Path(path)
    with np.load(path, allow_pickle=False) as data:
        names = tuple(str(s) for s in data["joint_names"])
        if names != skeleton.JOINT_NAMES:
            raise ValueError(f"{path}: joint_names {names} != skeleton.JOINT_NAMES {skeleton.JOINT_NAMES}")
        return MotionClip(
            name=path.stem,
            positions=data["positions"],
            fps=float(data["fps"]),
            rest_positions=data["rest_positions"],
            stature=float(data["stature"]),
            loop=str(data["loop"]) == "wrap",
        )


def clip_info(path: Path) -> dict[str, str]:
    """Source, subject and licence stored in a clip npz (empty strings where absent)."""
    with np.load(path, allow_pickle=False) as data:
        return {k: str(data[k]) if k in data else "" for k in ("source", "subject", "licence")}


def retarget_height(clip: MotionClip, height: float) -> MotionClip:
    """The clip scaled uniformly about the ground origin (0, 0, 0) so its stature is ``height``.

    Positions, rest positions and stature are all scaled by height / stature (so bone lengths
    and travelled distances scale too, and speeds scale with it since the timing is unchanged).

    Raises:
        ValueError: if height is not within (0.5, 3.0) m.
    """
    height = float(height)
    if not (MIN_HEIGHT < height < MAX_HEIGHT):
        raise ValueError(f"height {height} m is outside the sane range ({MIN_HEIGHT}, {MAX_HEIGHT}) m")
    k = height / clip.stature
    return MotionClip(
        name=clip.name,
        positions=clip.positions * k,
        fps=clip.fps,
        rest_positions=clip.rest_positions * k,
        stature=height,
        loop=clip.loop,
    )


def cycle_offset(clip: MotionClip) -> np.ndarray:
    """(3,) per-cycle displacement used when looping: the pelvis's horizontal (x, y) travel from
    the first to the last frame, z = 0."""
    pelvis = skeleton.mid_hip(clip.positions)
    offset = pelvis[-1] - pelvis[0]
    offset[2] = 0.0
    return offset


def sample(clip: MotionClip, t: float, loop: bool = True) -> np.ndarray:
    """Joint positions (14, 3) at time t, linearly interpolated between frames.

    With ``loop`` the clip repeats with period ``clip.duration`` (whatever ``clip.loop`` says;
    the last frame and the first of the next cycle coincide in time). Each cycle is shifted by
    ``cycle_offset(clip)`` (the pelvis's horizontal travel over the clip), so a travelling clip
    (walk, run) keeps moving on instead of jumping back: cycle k (t in [k T, (k+1) T)) is the clip
    translated by k * offset. Only translation is accumulated, not heading (as DeepMimic itself
    does): a clip whose heading drifts over a cycle gets a small heading jump at each wrap, and
    the travel stays on a straight line. The pose jump at the wrap is whatever mismatch the clip
    has between its last and first frames: none for the clips whose loop the importer closed
    (walk, run, spin, dance_b, roll, backflip; see scripts/import_motions.py), up to ~0.35 m for
    the others (cartwheel, spinkick, ...). Negative t works too (cycle -1, ...).

    Without ``loop``, t is clamped to [0, duration].

    Linear interpolation of positions shortens bones a little between frames (chords of the
    joints' arcs); the clips are stored at >= 60 Hz to keep that small (about 1 % for walk and
    run, a few % at worst in the fastest clips, e.g. backflip).
    """
    t = float(t)
    period = clip.duration
    shift = np.zeros(3)
    if loop:
        cycles = np.floor(t / period)
        t = t - cycles * period
        shift = cycles * cycle_offset(clip)
    s = float(np.clip(t, 0.0, period)) * clip.fps
    i = min(int(np.floor(s)), clip.num_frames - 2)
    a = s - i
    return (1.0 - a) * clip.positions[i] + a * clip.positions[i + 1] + shift


def in_place(clip: MotionClip) -> MotionClip:
    """The clip with the pelvis's horizontal translation removed: in every frame the pelvis
    (mid-hip) is at x = y = 0; vertical motion (bobbing) and all rotations are kept, so a path can
    be applied on top. The name is unchanged."""
    pelvis = skeleton.mid_hip(clip.positions)
    positions = clip.positions.copy()
    positions[:, :, :2] -= pelvis[:, None, :2]
    return MotionClip(
        name=clip.name,
        positions=positions,
        fps=clip.fps,
        rest_positions=clip.rest_positions,
        stature=clip.stature,
        loop=clip.loop,
    )


def root_speed(clip: MotionClip) -> float:
    """Average horizontal speed of the pelvis (m/s): its net horizontal displacement from the
    first to the last frame divided by the duration (the speed at which a path should move an
    ``in_place`` version of the clip so the feet do not slide)."""
    return float(np.linalg.norm(cycle_offset(clip)[:2]) / clip.duration)
