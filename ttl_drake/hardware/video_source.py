"""``VideoSource``: camera frames from OpenCV (a file, a device, an RTSP/UDP stream) into the diagram.

Live sources (and files paced by the wall clock) are read by a background thread that keeps only
the newest frame: a reader that falls behind drops frames, it never queues them (OpenCV's own
buffer is also asked to hold one frame). A file paced by simulated time is read in the periodic
event instead: the frame shown at time t is frame ``floor(t * fps_file)``, so a run is repeatable.

What enters the Context is latched in a periodic discrete update at the camera rate: the frame's
sequence number and its capture time. The pixels stay in a small ring of recent frames keyed by
that number (STYLE: keep images on ports, not in state), from which ``color_image`` is computed.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from pathlib import Path

import cv2
import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem
from pydrake.systems.sensors import ImageRgba8U

# How many recent frames stay addressable by sequence number.
_RING = 4
# A live source that fails this many reads in a row is reopened.
_MAX_FAILURES = 50


def _open_capture(source: str) -> cv2.VideoCapture:
    """A device index ("0") or a path/URL."""
    return cv2.VideoCapture(int(source)) if source.isdigit() else cv2.VideoCapture(source)


class VideoSource(LeafSystem):
    """Frames from OpenCV's VideoCapture, newest only.

    .. pydrake_system::

        name: VideoSource
        output_ports:
        - color_image
        - frame_time

    ``color_image``: ImageRgba8U at ``size`` (frames are resized to it), black until the first
    frame. ``frame_time``: when the latched frame was captured [s]: the file's own time for a file
    paced by simulated time, else ``time.monotonic()`` at capture minus the source's start; NaN
    before the first frame.

    Args:
        source: a file path, a device index ("0"), an OpenCV URL (rtsp://..., udp://...), or "" for
            black frames (no camera).
        fps: the camera rate (the latch period is 1/fps).
        size: (width, height) of the output image.
        pace: for a file, "wall" (the file's fps on the wall clock) or "sim" (simulated time).
        loop: for a file, start over at its end (else the last frame stays).
    """

    def __init__(
        self, source: str, fps: float, size: tuple[int, int], *, pace: str = "wall", loop: bool = False
    ):
        super().__init__()
        if pace not in ("wall", "sim"):
            raise ValueError(f"pace must be 'wall' or 'sim', got {pace!r}")
        self._source = source
        self._size = (int(size[0]), int(size[1]))
        self._loop = loop
        self._is_file = bool(source) and Path(source).is_file()
        if source and not source.isdigit() and "://" not in source and not self._is_file:
            raise FileNotFoundError(f"video source {source!r} is not a file, a device index or a URL")
        self._sim_paced = self._is_file and pace == "sim"
        self._lock = threading.Lock()
        self._ring: OrderedDict[int, np.ndarray] = OrderedDict()
        self._newest: tuple[int, float] = (-1, np.nan)  # seq, capture time
        self._seq = 0
        self._latched_seq = -1  # the newest frame a latch has seen (for the dropped count)
        self._stop = threading.Event()
        self._t0 = time.monotonic()
        self._cap: cv2.VideoCapture | None = None
        self._file_fps = float(fps)
        self._file_index = -1  # the frame the sim-paced reader last decoded
        self._frames_read = 0
        self._frames_dropped = 0
        self._thread = None
        if self._is_file:
            probe = _open_capture(source)
            file_fps = probe.get(cv2.CAP_PROP_FPS)
            self._frame_count = int(probe.get(cv2.CAP_PROP_FRAME_COUNT))
            probe.release()
            if np.isfinite(file_fps) and file_fps > 0:
                self._file_fps = float(file_fps)
        if self._sim_paced:
            self._cap = _open_capture(source)
        elif source:
            self._thread = threading.Thread(target=self._run, name=f"video {source}", daemon=True)
            self._thread.start()

        self._seq_state = self.DeclareDiscreteState(np.array([-1.0]))
        self._time_state = self.DeclareDiscreteState(np.array([np.nan]))
        self.DeclarePeriodicDiscreteUpdateEvent(1.0 / fps, 0.0, self._latch)
        self.DeclareAbstractOutputPort(
            "color_image",
            lambda: AbstractValue.Make(ImageRgba8U(*self._size)),
            self._calc_image,
            prerequisites_of_calc={self.xd_ticket()},
        )
        self.DeclareStateOutputPort("frame_time", self._time_state)

    @property
    def frames_read(self) -> int:
        return self._frames_read

    @property
    def frames_dropped(self) -> int:
        """Frames replaced by a newer one before any latch saw them."""
        return self._frames_dropped

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._cap is not None:
            self._cap.release()

    def _store(self, frame_bgr: np.ndarray, capture_time: float) -> None:
        """Converts once (BGR -> RGBA at the output size) and makes it the newest frame."""
        if frame_bgr.shape[1::-1] != self._size:
            frame_bgr = cv2.resize(frame_bgr, self._size, interpolation=cv2.INTER_AREA)
        rgba = cv2.cvtColor(frame_bgr, cv2.COLOR_BGR2RGBA)
        with self._lock:
            self._seq += 1
            self._ring[self._seq] = rgba
            while len(self._ring) > _RING:
                self._ring.popitem(last=False)
            if self._newest[0] > self._latched_seq:
                self._frames_dropped += 1
            self._newest = (self._seq, capture_time)
            self._frames_read += 1

    def _run(self) -> None:
        """The reader thread: read as fast as frames come (a file: at its fps), keep the newest."""
        cap, failures, n, start = None, 0, 0, time.monotonic()
        while not self._stop.is_set():
            if cap is None:
                cap = _open_capture(self._source)
                if not self._is_file:
                    cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
                if not cap.isOpened():
                    cap.release()
                    cap = None
                    self._stop.wait(1.0)
                    continue
            if self._is_file:
                # Pace by the file's frame rate on the wall clock.
                self._stop.wait(max(0.0, start + n / self._file_fps - time.monotonic()))
            ok, frame = cap.read()
            if not ok:
                if self._is_file:
                    if not self._loop:
                        break
                    cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                    ok, frame = cap.read()
                    if not ok:
                        break
                else:
                    failures += 1
                    if failures > _MAX_FAILURES:
                        cap.release()
                        cap, failures = None, 0
                    self._stop.wait(0.02)
                    continue
            failures = 0
            n += 1
            self._store(frame, time.monotonic() - self._t0)
        if cap is not None:
            cap.release()

    def _read_until(self, index: int) -> None:
        """Sim pacing: decode forward to file frame ``index`` (wrapping if looping)."""
        if self._frame_count > 0 and index >= self._frame_count:
            if not self._loop:
                index = self._frame_count - 1
            else:
                index %= self._frame_count
        if index < self._file_index:  # looped round: start over
            self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
            self._file_index = -1
        frame = None
        while self._file_index < index:
            ok, f = self._cap.read()
            if not ok:
                break
            self._file_index += 1
            frame = f
        if frame is not None:
            self._store(frame, self._file_index / self._file_fps)

    def _latch(self, context, discrete_state):
        if self._sim_paced:
            self._read_until(int(np.floor(context.get_time() * self._file_fps + 1e-9)))
        with self._lock:
            seq, t = self._newest
            self._latched_seq = seq
        discrete_state.set_value(self._seq_state, [float(seq)])
        discrete_state.set_value(self._time_state, [t])

    def _calc_image(self, context, output):
        seq = int(context.get_discrete_state(self._seq_state).get_value()[0])
        image = output.get_mutable_value()
        if image.width() != self._size[0] or image.height() != self._size[1]:
            image.resize(*self._size)
        with self._lock:
            # The ring holds the latched frame unless it has been evaluated very late; then the
            # oldest kept one is the closest available.
            rgba = self._ring.get(seq)
            if rgba is None and self._ring and seq >= 0:
                rgba = next(iter(self._ring.values()))
        if rgba is None:
            image.mutable_data[:] = 0
            image.mutable_data[:, :, 3] = 255
        else:
            image.mutable_data[:] = rgba
