"""Converts MediaPipe's BlazePose ``.tflite`` models into the torch graphs ttl_drake runs.

    python scripts/convert_blazepose.py --mediapipe-modules <site-packages>/mediapipe/modules

reads ``pose_detection/pose_detection.tflite`` and ``pose_landmark/pose_landmark_full.tflite``
(the files in the ``mediapipe`` 0.10.x wheel; ``model_complexity=1`` is the full landmark model)
and writes ``models/blazepose/{pose_detection,pose_landmark_full}.pt``: the operator list of each
flatbuffer graph with its constant tensors (``ttl_drake.perception.blazepose_net``
runs them as ``torch.nn.Module``s). Only the operators the pipeline's outputs depend on are kept
(the landmark model's segmentation and world-landmark branches are dropped).

The flatbuffer is read with the ``tflite`` package (this script's only use of it); fp16 weights
(DEQUANTIZE) and sparse ones (DENSIFY) are folded into dense constants here,
kept in fp16 (their source precision, exact in the float32 the module computes in).

``--check`` also runs each converted graph beside TensorFlow Lite's own interpreter
(``ai-edge-litert``, when installed) on random inputs and prints the largest output difference.
"""

from __future__ import annotations

import argparse
import hashlib
import sys
from pathlib import Path

import numpy as np
import torch

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))

from ttl_drake.perception.blazepose_net import (  # noqa: E402
    BLAZEPOSE_MODELS,
    DETECTOR_FILE,
    LANDMARK_FILE,
    TfliteGraph,
)

MODELS = {
    # ours (.pt) -> (mediapipe's .tflite, the outputs the pipeline reads)
    DETECTOR_FILE: ("pose_detection/pose_detection.tflite", ["Identity", "Identity_1"]),
    # Identity: 39 landmarks x (x, y, z, visibility, presence); Identity_1: pose presence;
    # Identity_3: the 64x64 heatmaps the landmarks are refined with.
    LANDMARK_FILE: ("pose_landmark/pose_landmark_full.tflite", ["Identity", "Identity_1", "Identity_3"]),
}

_NUMPY_TYPES = {0: np.float32, 1: np.float16, 2: np.int32, 3: np.uint8, 4: np.int64, 9: np.int8}
_ACTIVATIONS = {0: None, 1: "relu", 3: "relu6"}
_SAME, _VALID = 0, 1


def _options(op, cls):
    import tflite

    table = op.BuiltinOptions()
    options = getattr(tflite, cls)()
    options.Init(table.Bytes, table.Pos)
    return options


def _index_vector(metadata, kind: str) -> np.ndarray:
    """A sparse dimension's segments or indices (a flatbuffer union of integer vectors)."""
    import tflite

    kinds = {1: tflite.Int32Vector, 2: tflite.Uint16Vector, 3: tflite.Uint8Vector}
    union_type = getattr(metadata, f"{kind}Type")()
    table = getattr(metadata, kind)()
    vector = kinds[union_type]()
    vector.Init(table.Bytes, table.Pos)
    return vector.ValuesAsNumpy().astype(np.int64)


def densify(values: np.ndarray, shape: tuple[int, ...], sparsity) -> np.ndarray:
    """TFLite's sparse tensor format to a dense array (the DENSIFY operator, done once here).

    The stored values are traversed level by level in ``traversal_order`` over the expanded
    dimensions (the original ones followed by one block dimension per ``block_map`` entry); a
    DENSE level enumerates its ``dense_size``, a SPARSE_CSR level the indices of its segment.
    """
    order = sparsity.TraversalOrderAsNumpy().astype(int)
    block_map = sparsity.BlockMapAsNumpy().astype(int) if sparsity.BlockMapLength() else np.zeros(0, int)
    levels = []
    for level in range(sparsity.DimMetadataLength()):
        meta = sparsity.DimMetadata(level)
        if meta.Format() == 0:
            levels.append(("dense", meta.DenseSize()))
        else:
            levels.append(
                ("csr", (_index_vector(meta, "ArraySegments"), _index_vector(meta, "ArrayIndices")))
            )
    rank = len(shape)
    block_sizes = [levels[int(np.where(order == rank + k)[0][0])][1] for k in range(len(block_map))]
    dense = np.zeros(shape, values.dtype)
    coordinate = np.zeros(len(order), int)

    def visit(level: int, position: int) -> None:
        if level == len(levels):
            expanded = np.zeros(len(order), int)
            expanded[order] = coordinate
            index = expanded[:rank].copy()
            for k, dim in enumerate(block_map):
                index[dim] = index[dim] * block_sizes[k] + expanded[rank + k]
            dense[tuple(index)] = values[position]
            return
        kind, data = levels[level]
        if kind == "dense":
            for i in range(data):
                coordinate[level] = i
                visit(level + 1, position * data + i)
        else:
            segments, indices = data
            for j in range(segments[position], segments[position + 1]):
                coordinate[level] = indices[j]
                visit(level + 1, j)

    visit(0, 0)
    return dense


def _same_padding(size: int, kernel: int, stride: int) -> tuple[int, int]:
    """TensorFlow's SAME padding (before, after) for one axis; the extra pixel goes after."""
    out = -(-size // stride)
    total = max((out - 1) * stride + kernel - size, 0)
    return total // 2, total - total // 2


def read_graph(path: Path, wanted_outputs: list[str]) -> dict:
    """The flatbuffer's operators (those the wanted outputs depend on) and dense constants."""
    import tflite

    model = tflite.Model.GetRootAsModel(path.read_bytes(), 0)
    graph = model.Subgraphs(0)
    names = {v: k for k, v in tflite.BuiltinOperator.__dict__.items() if not k.startswith("_")}
    tensor = [graph.Tensors(i) for i in range(graph.TensorsLength())]
    shape = [tuple(int(s) for s in t.ShapeAsNumpy()) if t.ShapeLength() else () for t in tensor]
    name_of = [t.Name().decode() for t in tensor]

    constants: dict[int, np.ndarray] = {}
    for i, t in enumerate(tensor):
        data = model.Buffers(t.Buffer()).DataAsNumpy()
        if isinstance(data, np.ndarray) and data.size:
            values = np.frombuffer(data.tobytes(), _NUMPY_TYPES[t.Type()])
            sparsity = t.Sparsity()
            constants[i] = (
                densify(values, shape[i], sparsity) if sparsity is not None else values.reshape(shape[i])
            )

    raw_ops = []
    for k in range(graph.OperatorsLength()):
        op = graph.Operators(k)
        code = model.OperatorCodes(op.OpcodeIndex())
        kind = names[max(code.BuiltinCode(), code.DeprecatedBuiltinCode())]
        raw_ops.append(
            (kind, [int(i) for i in op.InputsAsNumpy()], [int(i) for i in op.OutputsAsNumpy()], op)
        )

    # Fold the weight decoding: DENSIFY and DEQUANTIZE of constants become constants.
    ops = []
    for kind, inputs, outputs, op in raw_ops:
        if kind in ("DEQUANTIZE", "DENSIFY") and inputs[0] in constants:
            constants[outputs[0]] = constants[inputs[0]]
            continue
        ops.append((kind, inputs, outputs, op))

    # Keep what the wanted outputs depend on.
    output_ids = [graph.Outputs(i) for i in range(graph.OutputsLength())]
    wanted = [i for i in output_ids if name_of[i] in wanted_outputs]
    needed, kept = set(wanted), []
    for kind, inputs, outputs, op in reversed(ops):
        if needed & set(outputs):
            kept.append((kind, inputs, outputs, op))
            needed |= {i for i in inputs if i >= 0 and i not in constants}
    kept.reverse()

    program, used_constants = [], {}

    def const(i: int) -> str:
        used_constants[f"t{i}"] = constants[i]
        return f"t{i}"

    for kind, inputs, outputs, op in kept:
        x, y = inputs[0], outputs[0]
        step = {"output": y}
        if kind in ("CONV_2D", "DEPTHWISE_CONV_2D"):
            depthwise = kind == "DEPTHWISE_CONV_2D"
            options = _options(op, "DepthwiseConv2DOptions" if depthwise else "Conv2DOptions")
            if options.DilationHFactor() != 1 or options.DilationWFactor() != 1:
                raise ValueError(f"{path.name}: dilated convolutions are not supported")
            weight = constants[inputs[1]]  # conv: O H W I; depthwise: 1 H W (I * multiplier)
            weight = weight.transpose(3, 0, 1, 2) if depthwise else weight.transpose(0, 3, 1, 2)
            k_h, k_w = weight.shape[2:]
            s_h, s_w = options.StrideH(), options.StrideW()
            _, in_h, in_w, in_c = shape[x]
            if options.Padding() == _SAME:
                top, bottom = _same_padding(in_h, k_h, s_h)
                left, right = _same_padding(in_w, k_w, s_w)
            else:
                top = bottom = left = right = 0
            used_constants[f"w{y}"] = np.ascontiguousarray(weight)
            step.update(
                op="conv",
                input=x,
                weight=f"w{y}",
                bias=const(inputs[2]),
                stride=(s_h, s_w),
                padding=(left, right, top, bottom),
                groups=in_c if depthwise else 1,
                activation=_ACTIVATIONS[options.FusedActivationFunction()],
            )
        elif kind == "ADD":
            options = _options(op, "AddOptions")
            if any(i in constants for i in inputs):
                raise ValueError(f"{path.name}: ADD of a constant is not supported")
            step.update(op="add", inputs=inputs, activation=_ACTIVATIONS[options.FusedActivationFunction()])
        elif kind == "PAD":
            (n0, n1), (h0, h1), (w0, w1), (c0, c1) = constants[inputs[1]].astype(int).tolist()
            if n0 or n1:
                raise ValueError(f"{path.name}: padding of the batch axis is not supported")
            step.update(op="pad", input=x, padding=(w0, w1, h0, h1, c0, c1))
        elif kind == "MAX_POOL_2D":
            options = _options(op, "Pool2DOptions")
            f_h, f_w, s_h, s_w = (
                options.FilterHeight(),
                options.FilterWidth(),
                options.StrideH(),
                options.StrideW(),
            )
            if options.Padding() == _SAME:
                top, bottom = _same_padding(shape[x][1], f_h, s_h)
                left, right = _same_padding(shape[x][2], f_w, s_w)
            else:
                top = bottom = left = right = 0
            if top or bottom or left or right:
                raise ValueError(f"{path.name}: padded max pooling is not supported")
            step.update(op="max_pool", input=x, kernel=(f_h, f_w), stride=(s_h, s_w))
        elif kind == "RESIZE_BILINEAR":
            options = _options(op, "ResizeBilinearOptions")
            if options.AlignCorners() or not options.HalfPixelCenters():
                raise ValueError(f"{path.name}: only half-pixel-centre bilinear resizing is supported")
            step.update(op="resize_bilinear", input=x, size=tuple(int(v) for v in constants[inputs[1]]))
        elif kind == "DEPTH_TO_SPACE":
            step.update(op="depth_to_space", input=x, block=_options(op, "DepthToSpaceOptions").BlockSize())
        elif kind == "RESHAPE":
            step.update(op="reshape", input=x, shape=shape[y])
        elif kind == "CONCATENATION":
            options = _options(op, "ConcatenationOptions")
            if options.FusedActivationFunction():
                raise ValueError(f"{path.name}: fused activations on CONCATENATION are not supported")
            step.update(op="concat", inputs=inputs, axis=options.Axis(), rank=len(shape[y]))
        elif kind == "LOGISTIC":
            step.update(op="sigmoid", input=x)
        else:
            raise ValueError(f"{path.name}: operator {kind} is not supported")
        program.append(step)

    program = _fold_pads(program)
    graph_input = graph.Inputs(0)
    return {
        "input": graph_input,
        "input_shape": shape[graph_input],
        "outputs": {name_of[i]: i for i in wanted},
        "output_shapes": {name_of[i]: shape[i] for i in wanted},
        "program": program,
        # Stored in their source precision (the weights are fp16: exact in float32 at load time).
        "constants": {k: torch.from_numpy(np.array(v)) for k, v in used_constants.items()},
    }


def _fold_pads(program: list[dict]) -> list[dict]:
    """A zero PAD of height and width read only by one convolution becomes that convolution's
    padding (the same numbers, without materializing the padded tensor)."""
    readers: dict[int, list[dict]] = {}
    for step in program:
        for i in step.get("inputs", [step.get("input")]):
            readers.setdefault(i, []).append(step)
    folded = []
    for step in program:
        users = readers.get(step["output"], [])
        if (
            step["op"] == "pad"
            and step["padding"][4:] == (0, 0)
            and len(users) == 1
            and users[0]["op"] == "conv"
        ):
            conv = users[0]
            conv["input"] = step["input"]
            conv["padding"] = tuple(a + b for a, b in zip(conv["padding"], step["padding"][:4], strict=True))
            continue
        folded.append(step)
    return folded


def check_against_tflite(tflite_path: Path, graph: TfliteGraph, trials: int = 3) -> float:
    """Largest |ours - TFLite| over the outputs on random inputs (NaN if litert is missing)."""
    try:
        from ai_edge_litert.interpreter import Interpreter
    except ImportError:
        print("  ai-edge-litert is not installed: skipping the interpreter comparison")
        return float("nan")
    interpreter = Interpreter(model_path=str(tflite_path))
    interpreter.allocate_tensors()
    detail_in = interpreter.get_input_details()[0]
    by_name = {d["name"]: d["index"] for d in interpreter.get_output_details()}
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(trials):
        x = rng.uniform(-1.0, 1.0, detail_in["shape"]).astype(np.float32)
        interpreter.set_tensor(detail_in["index"], x)
        interpreter.invoke()
        with torch.no_grad():
            ours = graph(torch.from_numpy(x))
        for name, value in ours.items():
            reference = interpreter.get_tensor(by_name[name])
            worst = max(worst, float(np.max(np.abs(value.numpy() - reference))))
    return worst


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--mediapipe-modules",
        type=Path,
        required=True,
        help="the modules/ folder of an installed mediapipe wheel (holds pose_detection/, pose_landmark/)",
    )
    parser.add_argument("--out", type=Path, default=BLAZEPOSE_MODELS)
    parser.add_argument("--check", action="store_true", help="compare with TFLite's interpreter")
    args = parser.parse_args()

    args.out.mkdir(parents=True, exist_ok=True)
    for ours, (theirs, outputs) in MODELS.items():
        source = args.mediapipe_modules / theirs
        if not source.is_file():
            sys.exit(f"{source} not found: pass the modules/ folder of the mediapipe wheel")
        graph = read_graph(source, outputs)
        graph["source"] = {"file": theirs, "sha256": hashlib.sha256(source.read_bytes()).hexdigest()}
        torch.save(graph, args.out / ours)
        module = TfliteGraph(graph)
        n_params = sum(p.numel() for p in module.parameters())
        print(f"{theirs} -> {args.out / ours}: {len(graph['program'])} operators, {n_params} parameters")
        if args.check:
            print(f"  largest difference to TFLite's interpreter: {check_against_tflite(source, module):.2e}")


if __name__ == "__main__":
    main()
