"""BlazePose's two networks (pose detector, full landmark model) as torch modules.

The architecture and weights are MediaPipe's, read from its ``.tflite`` flatbuffers by
``scripts/convert_blazepose.py`` into ``models/blazepose/*.pt`` (see models/blazepose/SOURCE.md).
Each file holds the graph's operator list and its float32 constants; ``TfliteGraph`` builds one
``nn.Conv2d`` per convolution and runs the list in order. Tensors are NCHW inside; the module
takes and returns TFLite's layout (NHWC for images) so its outputs compare one to one with
TensorFlow Lite's.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn
from torch.nn import functional as F  # noqa: N812 (torch's own spelling)

from ttl_drake.resources import models_dir

BLAZEPOSE_MODELS = models_dir() / "blazepose"
DETECTOR_FILE = "pose_detection.pt"
LANDMARK_FILE = "pose_landmark_full.pt"

_NHWC_TO_NCHW_AXIS = {0: 0, 1: 2, 2: 3, 3: 1}


def _activate(x: torch.Tensor, activation: str | None) -> torch.Tensor:
    """The fused activation, in place (x is always an operator's fresh output)."""
    if activation == "relu":
        return x.clamp_(min=0.0)
    if activation == "relu6":
        return x.clamp_(0.0, 6.0)
    return x


def _to_nhwc(x: torch.Tensor) -> torch.Tensor:
    return x.permute(0, 2, 3, 1) if x.dim() == 4 else x


def _to_nchw(x: torch.Tensor) -> torch.Tensor:
    return x.permute(0, 3, 1, 2) if x.dim() == 4 else x


# Fused activations as oneDNN post-ops (the names and scalars of mkldnn::_convolution_pointwise).
_ONEDNN_ACTIVATIONS = {None: ("none", []), "relu": ("relu", []), "relu6": ("hardtanh", [0.0, 6.0])}


def fuse_residual_adds(program: list[dict]) -> list[dict]:
    """A convolution without activation read only by an ADD whose other operand exists already
    takes the ADD in: y = activation(conv(x) + other), one step (and one oneDNN call)."""
    program = [dict(step) for step in program]
    readers: dict[int, list[int]] = {}
    produced_at: dict[int, int] = {}
    for k, step in enumerate(program):
        produced_at[step["output"]] = k
        for i in step.get("inputs", [step.get("input")]):
            readers.setdefault(i, []).append(k)
    removed = set()
    for k, step in enumerate(program):
        users = readers.get(step["output"], [])
        if step["op"] != "conv" or step["activation"] is not None or len(users) != 1:
            continue
        add = program[users[0]]
        if add["op"] != "add" or add["inputs"][0] == add["inputs"][1]:
            continue
        other = add["inputs"][1] if add["inputs"][0] == step["output"] else add["inputs"][0]
        if produced_at.get(other, -1) < k:  # the graph input (-1) or computed before the conv
            step.update(residual=other, activation=add["activation"], output=add["output"])
            removed.add(users[0])
    return [step for k, step in enumerate(program) if k not in removed]


class TfliteGraph(nn.Module):
    """A converted TFLite graph (``scripts/convert_blazepose.py``'s dict) run as a torch module.

    ``forward(x)`` takes the graph's input in TFLite's layout, (N, H, W, C) float32, and returns
    {output name: tensor} in TFLite's layout; the batch may be larger than the file's 1.

    Speed: on a single image (the detector's case) each convolution runs as one oneDNN call
    with its weights reordered once at load time for the graph's fixed input size and its
    activation and residual ADD fused in (``mkldnn::_convolution_pointwise``, what
    ``torch.compile`` emits for this graph, without the compile). Other batch sizes, or a torch
    without oneDNN, take the plain ``nn.Conv2d`` path (same numbers to float rounding).
    """

    def __init__(self, graph: dict):
        super().__init__()
        self.input_shape = tuple(graph["input_shape"])
        self._input = int(graph["input"])
        self._outputs = dict(graph["outputs"])
        self._program = fuse_residual_adds(graph["program"])
        constants = graph["constants"]
        self.convs = nn.ModuleList()
        for step in self._program:
            if step["op"] != "conv":
                continue
            weight = constants[step["weight"]]
            out_c, in_per_group, k_h, k_w = weight.shape
            left, right, top, bottom = step["padding"]
            # Symmetric padding goes into the convolution; TensorFlow's asymmetric SAME padding
            # (stride 2, even input) is an explicit pad before it.
            symmetric = left == right and top == bottom
            conv = nn.Conv2d(
                in_per_group * step["groups"],
                out_c,
                (k_h, k_w),
                stride=step["stride"],
                padding=(top, left) if symmetric else 0,
                groups=step["groups"],
            )
            with torch.no_grad():
                conv.weight.copy_(weight)
                conv.bias.copy_(constants[step["bias"]])
            step["conv"] = len(self.convs)
            step["explicit_padding"] = None if symmetric else (left, right, top, bottom)
            self.convs.append(conv)
        self.eval()
        self._packed = self._pack_weights()

    def _pack_weights(self) -> list[torch.Tensor] | None:
        """oneDNN's layout of each convolution's weights for a single input image (None without
        oneDNN)."""
        if not torch.backends.mkldnn.is_available():
            return None
        input_shapes: dict[int, list[int]] = {}
        with torch.inference_mode():
            self._run(torch.zeros(1, *self.input_shape[1:]), conv_inputs=input_shapes)
            packed = []
            for k, conv in enumerate(self.convs):
                packed.append(
                    torch.ops.mkldnn._reorder_convolution_weight(
                        conv.weight,
                        list(conv.padding),
                        list(conv.stride),
                        [1, 1],
                        conv.groups,
                        input_shapes[k],
                    )
                )
        return packed

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        return self._run(x, packed=self._packed if x.shape[0] == 1 else None)

    def _convolve(self, step: dict, x: torch.Tensor, values: dict, packed, conv_inputs) -> torch.Tensor:
        conv = self.convs[step["conv"]]
        if step["explicit_padding"] is not None:
            x = F.pad(x, step["explicit_padding"])
        if conv_inputs is not None:
            conv_inputs[step["conv"]] = list(x.shape)
        residual = values[step["residual"]] if "residual" in step else None
        if packed is None:
            y = conv(x) if residual is None else conv(x) + residual
            return _activate(y, step["activation"])
        attr, scalars = _ONEDNN_ACTIVATIONS[step["activation"]]
        args = (list(conv.padding), list(conv.stride), [1, 1], conv.groups)
        if residual is None:
            return torch.ops.mkldnn._convolution_pointwise(
                x, packed[step["conv"]], conv.bias, *args, attr, scalars, ""
            )
        # oneDNN fuses no activation after the sum here ("Unary Fusion behavior undefined").
        y = torch.ops.mkldnn._convolution_pointwise.binary(
            x, residual, packed[step["conv"]], conv.bias, *args, "add", None, None, [], None
        )
        return _activate(y, step["activation"])

    def _run(self, x: torch.Tensor, packed=None, conv_inputs: dict | None = None) -> dict[str, torch.Tensor]:
        values: dict[int, torch.Tensor] = {self._input: _to_nchw(x)}
        for step in self._program:
            op, out = step["op"], step["output"]
            if op == "conv":
                y = self._convolve(step, values[step["input"]], values, packed, conv_inputs)
            elif op == "add":
                a, b = (values[i] for i in step["inputs"])
                y = _activate(a + b, step["activation"])
            elif op == "pad":
                y = F.pad(values[step["input"]], step["padding"])
            elif op == "max_pool":
                y = F.max_pool2d(values[step["input"]], step["kernel"], step["stride"])
            elif op == "resize_bilinear":
                y = F.interpolate(
                    values[step["input"]], size=step["size"], mode="bilinear", align_corners=False
                )
            elif op == "depth_to_space":
                y = _depth_to_space(values[step["input"]], step["block"])
            elif op == "reshape":
                flat = _to_nhwc(values[step["input"]]).reshape(-1, *step["shape"][1:])
                y = _to_nchw(flat)
            elif op == "concat":
                axis = step["axis"] % step["rank"]
                if step["rank"] == 4:
                    axis = _NHWC_TO_NCHW_AXIS[axis]
                y = torch.cat([values[i] for i in step["inputs"]], dim=axis)
            elif op == "sigmoid":
                y = torch.sigmoid(values[step["input"]])
            else:
                raise ValueError(f"unknown operator {op!r}")
            values[out] = y
        return {name: _to_nhwc(values[i]) for name, i in self._outputs.items()}


def _depth_to_space(x: torch.Tensor, block: int) -> torch.Tensor:
    """TensorFlow's DEPTH_TO_SPACE (NHWC, channels ordered block row, block column, channel)."""
    n, c, h, w = x.shape
    out_c = c // (block * block)
    x = x.view(n, block, block, out_c, h, w).permute(0, 3, 4, 1, 5, 2)
    return x.reshape(n, out_c, h * block, w * block)


def load_graph(file_name: str, models: Path = BLAZEPOSE_MODELS) -> TfliteGraph:
    """One of the converted BlazePose graphs (``DETECTOR_FILE`` or ``LANDMARK_FILE``)."""
    path = Path(models) / file_name
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing: run scripts/convert_blazepose.py")
    return TfliteGraph(torch.load(path, weights_only=False))
