"""Monocular 3D pose from a window of 2D skeletons (paper Sec. III-A).

The paper lifts the 14 OpenPose joints to 3D with the sequence-to-sequence network of Hossain &
Little (ECCV 2018, "Exploiting temporal information for 3D human pose estimation"). Both the
input (each frame's 2D pose) and the output (the 3D pose in camera coordinates; the pipeline uses
the window's last frame) are normalized to zero mean and unit standard deviation over all
coordinates of the frame
(``skeleton.normalize_pose``), so the 3D pose has no scale and no depth: Sec. III-B recovers
those from the subject's height.

Three layers, as elsewhere in ttl_drake:

* the torch networks: ``WindowMlpLifter`` (the shipped one: a residual MLP over the whole
  window that also sees which way is up in the camera frame) and ``Seq2SeqLifter`` (the paper's
  LSTM encoder-decoder with residual decoder steps, which the first weights used);
* ``lift_window`` / ``lift_windows`` / ``load_lifter``: plain functions over numpy arrays.
* ``PoseLifter``: the LeafSystem that keeps the window of detections in abstract state.

The shipped weights are ``models/lifter/lifter.pt``, made by ``scripts/train_lifter.py`` (see
``models/lifter/README.md`` for data, held-out clips and accuracy).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem
from torch import nn

from ttl_drake.localization.camera_pose_history import PoseHistory
from ttl_drake.perception.messages import Skeleton2d, Skeleton3d
from ttl_drake.resources import models_dir
from ttl_drake.skeleton import JOINT_NAMES, NUM_JOINTS

LIFTER_WEIGHTS = models_dir() / "lifter" / "lifter.pt"

DEFAULT_WINDOW = 10
# Detector output is 5-30 Hz; training draws frame intervals in that range (scripts/train_lifter.py).
MAX_TRAINED_FRAME_INTERVAL = 0.2


def normalize_poses(joints: np.ndarray) -> np.ndarray:
    """``skeleton.normalize_pose`` applied to each pose of a batch (..., 14, D).

    Per pose: subtract the mean joint, divide by the standard deviation of all 14 * D centred
    coordinates. Degenerate poses (std 0) are left centred but unscaled rather than raising, so
    one bad sample cannot stop a batch.
    """
    joints = np.asarray(joints, dtype=float)
    centered = joints - joints.mean(axis=-2, keepdims=True)
    std = np.sqrt(np.mean(centered**2, axis=(-2, -1), keepdims=True))
    return centered / np.where(std > 1e-9, std, 1.0)


def _normalize_torch(y: torch.Tensor) -> torch.Tensor:
    """Same as ``normalize_poses`` for a tensor (..., 14, D), differentiable."""
    centered = y - y.mean(dim=-2, keepdim=True)
    std = centered.pow(2).mean(dim=(-2, -1), keepdim=True).add(1e-12).sqrt()
    return centered / std


class Seq2SeqLifter(nn.Module):
    """LSTM encoder-decoder from W normalized 2D poses to W normalized 3D poses (Hossain & Little).

    The encoder LSTM reads the W frames (each frame's 28 normalized coordinates, plus the 14
    ``observed`` flags when ``use_observed_mask``). Its final state starts the decoder LSTM,
    which emits the 3D poses in time order. As in Hossain & Little, the decoder's input at step t
    is its own previous output y_{t-1} (zeros before the first frame) and the step is residual:

        y_t = normalize(y_{t-1} + A h_t),

    so the decoder predicts the change of pose from one frame to the next, which is small at
    5-30 Hz. ``normalize`` keeps every y_t exactly zero mean / unit std, the convention of the
    targets. With ``decoder_sees_2d`` the decoder's input also carries frame t's 2D input (a skip
    that H&L do not have): the 3D pose of frame t then stays tied to its own 2D pose instead of
    passing entirely through the encoder's final state.

    Why the observed mask: a joint the detector missed is filled with the previous frame's value
    (paper Sec. III-A), which is indistinguishable from a joint that stands still. The 14 flags
    cost nothing at run time and let the network lean on the joint's other frames and on the
    rest of the body instead of trusting a stale value.
    """

    ARCHITECTURE = "seq2seq"
    # Keys of the config saved beside the state dict; they fully determine the module's shapes.
    ARCH_KEYS = ("window", "hidden_size", "num_layers", "use_observed_mask", "decoder_sees_2d")
    use_gravity = False  # it predates the camera's up input (``forward`` ignores ``up``)

    def __init__(
        self,
        window: int = DEFAULT_WINDOW,
        hidden_size: int = 192,
        num_layers: int = 1,
        use_observed_mask: bool = True,
        decoder_sees_2d: bool = True,
    ):
        super().__init__()
        if window < 1 or hidden_size < 1 or num_layers < 1:
            raise ValueError(f"bad lifter sizes: window={window} hidden={hidden_size} layers={num_layers}")
        self.window = int(window)
        self.hidden_size = int(hidden_size)
        self.num_layers = int(num_layers)
        self.use_observed_mask = bool(use_observed_mask)
        self.decoder_sees_2d = bool(decoder_sees_2d)
        # Measured after training on training windows (scripts/calibrate_lifter.py), not learned:
        # the pelvis depth ratio of the lifted pose at the true stature (Skeleton3d.depth_bias).
        self.depth_bias = 1.0
        in_size = NUM_JOINTS * 2 + (NUM_JOINTS if self.use_observed_mask else 0)
        out_size = NUM_JOINTS * 3
        self.encoder = nn.LSTM(in_size, hidden_size, num_layers, batch_first=True)
        dec_in = out_size + (in_size if self.decoder_sees_2d else 0)
        self.decoder = nn.ModuleList(
            [nn.LSTMCell(dec_in if i == 0 else hidden_size, hidden_size) for i in range(num_layers)]
        )
        self.head = nn.Linear(hidden_size, out_size)
        # Start with small residual steps: the first y_t are then driven by h_t, not by noise.
        nn.init.normal_(self.head.weight, std=1e-2)
        nn.init.zeros_(self.head.bias)

    def infer(self, uv: torch.Tensor, observed: torch.Tensor | None = None, up=None) -> torch.Tensor:
        """``forward`` for inference. One window (the live pipeline's case) runs through a trace
        of the forward pass, its decoder loop unrolled: 2.2 ms instead of 3.1 ms here, the time
        being op dispatch, not arithmetic. The trace shares the module's parameters, so it stays
        right when they change in place (training, ``load_state_dict``)."""
        if uv.shape[0] != 1 or torch.is_grad_enabled():
            return self(uv, observed)
        if observed is None:
            observed = torch.ones(uv.shape[:3], dtype=uv.dtype)
        observed = observed.to(uv.dtype)
        key = tuple(uv.shape)
        # A plain dict: a traced module set as an attribute would join the state dict.
        traces = self.__dict__.setdefault("_traces", {})
        if key not in traces:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # the tracer's note that the loop is unrolled
                traces[key] = torch.jit.trace(self, (uv, observed), check_trace=False)
        return traces[key](uv, observed)

    def config(self) -> dict:
        """The architecture keys saved with the weights (``load_lifter`` checks them)."""
        return {"architecture": self.ARCHITECTURE, **{k: getattr(self, k) for k in self.ARCH_KEYS}}

    def forward(self, uv: torch.Tensor, observed: torch.Tensor | None = None, up=None) -> torch.Tensor:
        """
        Args:
            uv: (B, W, 14, 2) 2D poses, each frame normalized (``normalize_poses``).
            observed: (B, W, 14) True/1 where the joint was seen in that frame; None = all seen.
            up: ignored (this network has no gravity input).
        Returns:
            (B, W, 14, 3) normalized 3D poses in camera coordinates, oldest frame first.
        """
        b, w = uv.shape[0], uv.shape[1]
        x = uv.reshape(b, w, NUM_JOINTS * 2)
        if self.use_observed_mask:
            m = torch.ones(b, w, NUM_JOINTS, dtype=x.dtype) if observed is None else observed.to(x.dtype)
            x = torch.cat([x, m], dim=-1)
        _, (h_n, c_n) = self.encoder(x)
        h = list(h_n.unbind(0))
        c = list(c_n.unbind(0))
        y = torch.zeros(b, NUM_JOINTS * 3, dtype=x.dtype)
        outputs = []
        for t in range(w):
            inp = torch.cat([y, x[:, t]], dim=-1) if self.decoder_sees_2d else y
            for i, cell in enumerate(self.decoder):
                h[i], c[i] = cell(inp, (h[i], c[i]))
                inp = h[i]
            y = _normalize_torch((y + self.head(inp)).view(b, NUM_JOINTS, 3)).view(b, NUM_JOINTS * 3)
            outputs.append(y)
        return torch.stack(outputs, dim=1).view(b, w, NUM_JOINTS, 3)


class WindowMlpLifter(nn.Module):
    """Residual MLP from a window of W normalized 2D poses to the last frame's normalized 3D pose.

    The lifter of Martinez et al. (ICCV 2017, "A simple yet effective baseline for 3D human pose
    estimation": Linear-LayerNorm-ReLU blocks with residual connections) fed the whole window at
    once: every frame's 28 normalized coordinates, its 14 ``observed`` flags (see
    ``Seq2SeqLifter``) and, with ``use_gravity``, the world's up direction in that frame's camera
    coordinates. The drone knows that direction (its attitude estimate and the gimbal angles)
    and a person stands in gravity: it tells a body leaning towards the camera from one seen
    from above, which the 2D pose alone cannot. Zeros mean "not known" (footage without
    attitude); training shows the network such windows too.

    Trained on the same data as the seq2seq lifter it reached the same accuracy without the
    gravity input and with it 7 % / 5 % lower MPJPE from exact / detector-like 2D (issue 11,
    models/lifter/README.md), in half the time a window (1.2 ms; one matrix product per layer
    instead of 2 W LSTM steps). 512 wide: 1024 was 2 mm better but 3.6x the file and 2.3 ms.
    """

    ARCHITECTURE = "window_mlp"
    ARCH_KEYS = ("window", "width", "blocks", "dropout", "use_gravity")

    def __init__(
        self,
        window: int = DEFAULT_WINDOW,
        width: int = 512,
        blocks: int = 2,
        dropout: float = 0.1,
        use_gravity: bool = True,
    ):
        super().__init__()
        if window < 1 or width < 1 or blocks < 0 or not 0.0 <= dropout < 1.0:
            raise ValueError(
                f"bad lifter sizes: window={window} width={width} blocks={blocks} dropout={dropout}"
            )
        self.window, self.width, self.blocks = int(window), int(width), int(blocks)
        self.dropout, self.use_gravity = float(dropout), bool(use_gravity)
        self.depth_bias = 1.0  # as Seq2SeqLifter.depth_bias
        per_frame = NUM_JOINTS * 3 + (3 if self.use_gravity else 0)  # uv, observed flag, up

        def layer():
            return [nn.Linear(width, width), nn.LayerNorm(width), nn.ReLU(), nn.Dropout(dropout)]

        self.inp = nn.Sequential(nn.Linear(self.window * per_frame, width), nn.LayerNorm(width), nn.ReLU())
        self.residual = nn.ModuleList([nn.Sequential(*layer(), *layer()) for _ in range(self.blocks)])
        self.head = nn.Linear(width, NUM_JOINTS * 3)

    def config(self) -> dict:
        """The architecture keys saved with the weights (``load_lifter`` checks them)."""
        return {"architecture": self.ARCHITECTURE, **{k: getattr(self, k) for k in self.ARCH_KEYS}}

    def forward(
        self, uv: torch.Tensor, observed: torch.Tensor | None = None, up: torch.Tensor | None = None
    ) -> torch.Tensor:
        """
        Args:
            uv: (B, W, 14, 2) 2D poses, each frame normalized (``normalize_poses``).
            observed: (B, W, 14) True/1 where the joint was seen in that frame; None = all seen.
            up: (B, W, 3) the world's up (+z) in each frame's camera coordinates (x right, y down,
                z forward), unit length, or zeros where unknown; None = unknown.
        Returns:
            (B, 1, 14, 3) the normalized 3D pose of the last frame in camera coordinates.
        """
        b, w = uv.shape[0], uv.shape[1]
        m = torch.ones(b, w, NUM_JOINTS, dtype=uv.dtype) if observed is None else observed.to(uv.dtype)
        parts = [uv.reshape(b, -1), m.reshape(b, -1)]
        if self.use_gravity:
            parts.append(
                torch.zeros(b, w * 3, dtype=uv.dtype) if up is None else up.to(uv.dtype).reshape(b, -1)
            )
        h = self.inp(torch.cat(parts, dim=-1))
        for block in self.residual:
            h = h + block(h)
        return _normalize_torch(self.head(h).view(b, 1, NUM_JOINTS, 3))

    def infer(self, uv, observed=None, up=None) -> torch.Tensor:
        """``forward`` for inference (a few layers: nothing to gain from a trace)."""
        return self(uv, observed, up)


LIFTERS = {cls.ARCHITECTURE: cls for cls in (Seq2SeqLifter, WindowMlpLifter)}
Lifter = Seq2SeqLifter | WindowMlpLifter


def lift_windows(
    model: Lifter, uv: np.ndarray, observed: np.ndarray | None = None, up: np.ndarray | None = None
) -> np.ndarray:
    """Lifts a batch of windows; returns the normalized 3D pose of each window's last frame.

    Args:
        model: the lifter (its ``window`` must equal W).
        uv: (B, W, 14, 2) pixel coordinates (any affine pixel frame: they are normalized here).
        observed: (B, W, 14) bool, or None (all observed).
        up: (B, W, 3) the world's up in each frame's camera coordinates, or None (unknown). A
            window with any frame's up unknown (not finite, or zero) is lifted without it, as in
            training.
    Returns:
        (B, 14, 3) normalized poses in the camera frame (x right, y down, z forward).
    """
    uv = np.asarray(uv, dtype=float)
    if uv.ndim != 4 or uv.shape[1:] != (model.window, NUM_JOINTS, 2):
        raise ValueError(f"expected uv of shape (B, {model.window}, {NUM_JOINTS}, 2), got {uv.shape}")
    if not np.all(np.isfinite(uv)):
        raise ValueError("uv window has non-finite coordinates (incomplete skeletons cannot be lifted)")
    x = torch.as_tensor(normalize_poses(uv), dtype=torch.float32)
    m = None if observed is None else torch.as_tensor(np.asarray(observed, dtype=bool))
    g = None if up is None else torch.as_tensor(known_up(up, uv.shape[:2]), dtype=torch.float32)
    with torch.inference_mode():
        y = model.infer(x, m, g)[:, -1].double().numpy()
    # Renormalize in float64 so the result meets normalize_pose's convention to machine precision.
    return normalize_poses(y)


def known_up(up: np.ndarray, batch_shape: tuple) -> np.ndarray:
    """(B, W, 3) up vectors with every window that has an unknown frame (non-finite or zero)
    set to zeros: the network was trained on windows with all or none."""
    up = np.asarray(up, dtype=float)
    if up.shape != (*batch_shape, 3):
        raise ValueError(f"expected up of shape {(*batch_shape, 3)}, got {up.shape}")
    norm = np.linalg.norm(np.where(np.isfinite(up), up, 0.0), axis=-1)
    known = np.all(np.isfinite(up).all(axis=-1) & (norm > 0.5), axis=-1)  # (B,)
    return np.where(known[:, None, None], up / np.where(norm > 0.5, norm, 1.0)[..., None], 0.0)


def lift_window(
    model: Lifter, uv_window: np.ndarray, observed: np.ndarray | None = None, up: np.ndarray | None = None
) -> np.ndarray:
    """The normalized 3D pose (14, 3) of the last frame of one window of 2D poses (W, 14, 2);
    ``up`` (W, 3) as ``lift_windows``."""
    uv_window = np.asarray(uv_window, dtype=float)
    obs = None if observed is None else np.asarray(observed, dtype=bool)[None]
    return lift_windows(model, uv_window[None], obs, None if up is None else np.asarray(up)[None])[0]


def save_lifter(model: Lifter, path: str | Path, training: dict | None = None) -> None:
    """Writes ``{"config": ..., "state_dict": ...}`` (float32 tensors, plain-type config)."""
    config = dict(
        model.config(),
        joint_names=list(JOINT_NAMES),
        training=dict(training or {}),
        depth_bias=float(model.depth_bias),
    )
    state = {k: v.detach().to(torch.float32).clone() for k, v in model.state_dict().items()}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"config": config, "state_dict": state}, path)


def load_lifter(path: str | Path | None = None) -> Lifter:
    """Loads lifter weights (default ``models/lifter/lifter.pt``) into an eval-mode model.

    Raises:
        FileNotFoundError: if the file is missing (the message says how to make it).
        ValueError: if the file is not a lifter checkpoint, its joints are not
            ``skeleton.JOINT_NAMES``, or its tensors do not match the architecture in its config.
    """
    path = Path(LIFTER_WEIGHTS if path is None else path)
    if not path.is_file():
        raise FileNotFoundError(
            f"lifter weights {path} not found; train them with scripts/train_lifter.py --out {path.parent}"
        )
    try:
        # weights_only: the file holds tensors and plain types only, so nothing is unpickled as code.
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise ValueError(f"lifter weights {path}: cannot be read as a torch checkpoint ({e})") from e
    if not (isinstance(data, dict) and "config" in data and "state_dict" in data):
        raise ValueError(f"lifter weights {path}: expected a dict with 'config' and 'state_dict'")
    config = data["config"]
    # Files written before the MLP have no "architecture": they are seq2seq weights.
    architecture = config.get("architecture", Seq2SeqLifter.ARCHITECTURE)
    if architecture not in LIFTERS:
        raise ValueError(
            f"lifter weights {path}: unknown architecture {architecture!r} (know {sorted(LIFTERS)})"
        )
    cls = LIFTERS[architecture]
    missing = [k for k in cls.ARCH_KEYS if k not in config]
    if missing:
        raise ValueError(f"lifter weights {path}: config lacks {missing}")
    names = tuple(config.get("joint_names", ()))
    if names != JOINT_NAMES:
        raise ValueError(f"lifter weights {path}: joint_names {names} != skeleton.JOINT_NAMES {JOINT_NAMES}")
    model = cls(**{k: config[k] for k in cls.ARCH_KEYS})
    try:
        model.load_state_dict(data["state_dict"])
    except RuntimeError as e:
        raise ValueError(
            f"lifter weights {path}: tensors do not match the config {model.config()}: {e}"
        ) from e
    model.depth_bias = float(config.get("depth_bias", 1.0))
    if not 0.5 < model.depth_bias < 2.0:
        raise ValueError(f"lifter weights {path}: depth_bias {model.depth_bias} outside 0.5-2")
    model.eval()
    return model


@dataclass(frozen=True, eq=False)
class LifterMemory:
    """PoseLifter's abstract state besides its output: the window and the miss bookkeeping.

    Attributes:
        uv: (n, 14, 2) the last n <= W complete skeletons, oldest first.
        observed: (n, 14) their observed flags.
        times: (n,) their capture times.
        last_time: capture time of the newest detection consumed (accepted or missed).
        misses: consecutive detections since the last accepted one that could not be used.
    """

    uv: np.ndarray = field(default_factory=lambda: np.zeros((0, NUM_JOINTS, 2)))
    observed: np.ndarray = field(default_factory=lambda: np.zeros((0, NUM_JOINTS), dtype=bool))
    times: np.ndarray = field(default_factory=lambda: np.zeros(0))
    last_time: float = -math.inf
    misses: int = 0

    def cleared(self, last_time: float, misses: int = 0) -> LifterMemory:
        return LifterMemory(last_time=last_time, misses=misses)


def update_memory(
    memory: LifterMemory,
    detection: Skeleton2d,
    window: int,
    max_misses: int,
    max_frame_interval: float,
) -> tuple[LifterMemory, bool]:
    """One step of PoseLifter's window bookkeeping, a pure function of (memory, detection).

    Returns the new memory and whether the detection was a new, usable frame. The rules:

    * A detection whose ``time`` is not later than the last one consumed (the same detection
      sampled again by a faster update, or a NaN time) changes nothing.
    * A new detection with ``person_found`` and every joint finite is appended (the oldest frame
      drops out beyond W). If it comes more than ``max_frame_interval`` after the previous frame
      of the window, the window restarts from it: the network was trained on frames 1/30 to
      1/5 s apart and a longer gap breaks the sequence it relies on.
    * Any other new detection (no person, or a joint never seen) is a miss. The window is kept
      through ``max_misses - 1`` consecutive misses; the ``max_misses``-th clears it.
    """
    t = float(detection.time)
    if not t > memory.last_time:
        return memory, False
    if not (detection.person_found and detection.complete):
        misses = memory.misses + 1
        if misses >= max_misses:
            return memory.cleared(t, misses), False
        return LifterMemory(memory.uv, memory.observed, memory.times, t, misses), False
    uv, observed, times = memory.uv, memory.observed, memory.times
    if times.size and t - times[-1] > max_frame_interval:
        uv, observed, times = uv[:0], observed[:0], times[:0]
    uv = np.concatenate([uv, np.asarray(detection.uv, float)[None]])[-window:]
    observed = np.concatenate([observed, np.asarray(detection.observed, bool)[None]])[-window:]
    times = np.concatenate([times, [t]])[-window:]
    return LifterMemory(uv, observed, times, t, 0), True


class PoseLifter(LeafSystem):
    """Lifts the detector's 2D skeletons to a normalized 3D pose (paper Sec. III-A).

    .. pydrake_system::

        name: PoseLifter
        input_ports:
        - joints_2d
        - camera_pose_history (optional)
        output_ports:
        - pose_3d_normalized

    ``joints_2d`` is a ``Skeleton2d``; ``pose_3d_normalized`` a ``Skeleton3d`` held in abstract
    state (a state output port: no direct feedthrough). Every ``period`` a periodic unrestricted
    update samples ``joints_2d`` and applies ``update_memory``: a detection is used once, however
    often it is sampled (its ``time`` must advance). When the window holds W frames the network
    lifts it and the output becomes the last frame's pose, ``valid`` True, ``time`` = that
    frame's capture time. A lifter with the up input (``WindowMlpLifter``) reads, for each frame
    of the window, the camera's attitude at that frame's capture time from
    ``camera_pose_history`` (the navigation estimate the localizer also uses); left unconnected,
    or with a frame outside the history, the window is lifted without it.

    Missed frames (no person, or an incomplete skeleton): for up to ``max_misses - 1``
    consecutive misses the output keeps the last lifted pose, still valid, its ``time`` telling
    its age (a short dropout should not make the drone lose the subject). At the
    ``max_misses``-th miss the window is cleared and the output turns invalid (joints kept for
    display); it becomes valid again after W new detections. A window restarted by a gap longer
    than ``max_frame_interval`` also invalidates the output until it is full again.

    The network's run time (about a millisecond) is not modelled as latency: the output changes
    at the update that sampled the detection.
    """

    def __init__(
        self,
        model: Lifter | str | Path | None = None,
        period: float = 1.0 / 30.0,
        max_misses: int = 3,
        max_frame_interval: float = 2.0 * MAX_TRAINED_FRAME_INTERVAL,
        offset: float = 0.0,
    ):
        """
        Args:
            model: a lifter network, or a path to its weights, or None for the shipped weights.
            period: update period [s]; at most the detector's frame interval, so no frame is lost.
            max_misses: consecutive missed frames that invalidate the output (>= 1).
            max_frame_interval: longest gap [s] between two frames of one window.
            offset: time of the first update [s] (just after the detector's result is released).
        Raises:
            ValueError: on a non-positive period or max_frame_interval, or max_misses < 1.
        """
        super().__init__()
        if not period > 0.0:
            raise ValueError(f"period must be positive, got {period}")
        if max_misses < 1:
            raise ValueError(f"max_misses must be at least 1, got {max_misses}")
        if not max_frame_interval > 0.0:
            raise ValueError(f"max_frame_interval must be positive, got {max_frame_interval}")
        # One thread: one window is too small a job to share, and torch's default pool
        # fights the renderer and BlazePose for the cores (235 ms instead of 2 ms a lift here).
        torch.set_num_threads(1)
        self._model = model if isinstance(model, nn.Module) else load_lifter(model)
        self._model.eval()
        self._window = self._model.window
        self._max_misses = int(max_misses)
        self._max_frame_interval = float(max_frame_interval)
        self._period = float(period)

        self._joints_2d = self.DeclareAbstractInputPort("joints_2d", AbstractValue.Make(Skeleton2d()))
        self._history = self.DeclareAbstractInputPort(
            "camera_pose_history", AbstractValue.Make(PoseHistory())
        )
        self._memory_index = self.DeclareAbstractState(AbstractValue.Make(LifterMemory()))
        self._pose_index = self.DeclareAbstractState(AbstractValue.Make(Skeleton3d()))
        self.DeclarePeriodicUnrestrictedUpdateEvent(self._period, offset, self._update)
        self._pose_3d = self.DeclareStateOutputPort("pose_3d_normalized", self._pose_index)

    @property
    def model(self) -> Lifter:
        return self._model

    @property
    def window(self) -> int:
        return self._window

    def _up(self, context, times: np.ndarray) -> np.ndarray | None:
        """(W, 3) the world's up in the camera frame at each capture time (NaN where the history
        has no pose), or None if the network has no up input or the port is not connected."""
        if not (getattr(self._model, "use_gravity", False) and self._history.HasValue(context)):
            return None
        history = self._history.Eval(context)
        poses = [history.at(float(t)) for t in times]
        return np.array([[np.nan] * 3 if X is None else X.rotation().matrix()[2] for X in poses])

    def _update(self, context, state):
        memory = context.get_abstract_state(self._memory_index).get_value()
        detection = self._joints_2d.Eval(context)
        new_memory, accepted = update_memory(
            memory, detection, self._window, self._max_misses, self._max_frame_interval
        )
        if new_memory is memory:
            return  # nothing new: leave both states untouched
        state.get_mutable_abstract_state(self._memory_index).set_value(new_memory)
        pose = context.get_abstract_state(self._pose_index).get_value()
        if accepted and new_memory.times.size == self._window:
            joints = lift_window(
                self._model, new_memory.uv, new_memory.observed, self._up(context, new_memory.times)
            )
            # The detection travels with its pose: localization needs the pair (Eq. 2-3).
            pose = Skeleton3d(
                joints=joints,
                valid=True,
                time=float(new_memory.times[-1]),
                source=detection,
                depth_bias=self._model.depth_bias,
            )
        elif new_memory.times.size < self._window and pose.valid:
            # The window was cleared (too many misses, or a gap): the old pose no longer holds.
            pose = Skeleton3d(
                joints=pose.joints,
                valid=False,
                time=pose.time,
                source=pose.source,
                depth_bias=pose.depth_bias,
            )
        state.get_mutable_abstract_state(self._pose_index).set_value(pose)
