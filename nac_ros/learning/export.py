"""A trained policy as a file other programs can run: the Q network as ONNX or TorchScript, and its
observation spec as JSON beside it (``<model file>.json``), so that no nac_ros is needed to use it.

The network keeps its own input convention: pixels go in as ``uint8`` (B, k, H, W) stacked frames,
oldest first, and the network divides by 255 itself; state vectors go in as ``float32`` (B, D) as
``sim.observation.state_observation`` computes them (already scaled, see ``STATE_FIELDS``). It
returns Q(s, ·) as ``float32`` (B, 9); the spec says how an action index becomes a Twist. The batch
dimension is dynamic.

The spec's ``observation`` block is what a camera pipeline must reproduce: frame size, stack, grey
rule and the crop/resize rule (``image_fit``; nac_ros/bags/images.py implements it, for policy_node
and the bag reader alike).

``load_onnx_policy`` runs an exported ONNX file as a :class:`~nac_ros.learning.policy.Policy`
through onnxruntime (an optional extra, requirements-onnx.txt), so policy_node drives with it the
same way as with a ``policy.pt``. onnxruntime and the exporter are imported only when used.
"""
from __future__ import annotations

import json
from pathlib import Path

import torch
from torch import nn

from nac_ros.learning.checkpoint import CheckpointError
from nac_ros.learning.policy import ObservationSpec, Policy, check_state_dim, load_policy
from sim import actions
from sim.observation import STATE_FIELDS

SPEC_FORMAT = "nac_ros.policy-spec/1"
FORMATS = ("onnx", "torchscript")
SUFFIXES = {"onnx": ".onnx", "torchscript": ".torchscript.pt"}
INPUT_NAME, OUTPUT_NAME = "obs", "q_values"
ONNX_OPSET = 18
MAX_SPEC_BYTES = 1_000_000
GREY_RULE = "mono8 = (77*R + 150*G + 29*B + 128) >> 8 (BT.601 luma, sim.observation.rgb_to_mono8)"
FIT_RULES = {
    "center_crop": "the central min(H, W) square, then resize",
    "stretch": "the whole frame resized to a square (distorts a non-square frame)",
    "pad": "black bars to a max(H, W) square, centred, then resize",
}


class ExportError(ValueError):
    """A policy that cannot be exported or an exported file that cannot be used; names the file."""


def spec_path(model_path: str | Path) -> Path:
    """Where a model's spec lies: beside it, its file name + ``.json``."""
    model_path = Path(model_path)
    return model_path.with_name(model_path.name + ".json")


def observation_spec(spec: ObservationSpec, image_fit: str) -> dict:
    """The ``observation`` block of the spec JSON."""
    if spec.mode == "pixels":
        if image_fit not in FIT_RULES:
            raise ExportError(f"image_fit must be one of {', '.join(FIT_RULES)}, got {image_fit!r}")
        return {
            "mode": "pixels", "frame_stack": spec.frame_stack, "image_size": spec.image_size, "encoding": "mono8",
            "grey": GREY_RULE, "image_fit": image_fit, "image_fit_rule": FIT_RULES[image_fit],
            "resize": "area interpolation (cv2.INTER_AREA) to image_size x image_size, before the grey conversion",
            "normalisation": "none outside the network: uint8 0..255 in, the network divides by 255",
            "stacking": "the last frame_stack frames, oldest first; at an episode start the first frame fills the stack",
        }
    return {
        "mode": "state", "frame_stack": spec.frame_stack, "state_dim": spec.state_dim, "fields": list(STATE_FIELDS),
        "normalisation": "none outside the network: the fields as sim.observation.state_observation scales them",
        **({} if spec.frame_stack == 1 else {
            "stacking": "the last frame_stack state vectors, oldest first; at an episode start the first fills the stack"}),
    }


def action_table() -> dict:
    """The 9 actions and the Twist rule (sim/actions.py), for a program that has no nac_ros."""
    return {
        "actions": [{"index": a, "name": actions.ACTION_NAMES[a], "steer": actions.STEER_NAMES[a // 3],
                     "throttle": actions.THROTTLE_NAMES[a % 3]} for a in range(actions.NUM_ACTIONS)],
        "twist": {
            "speed_step": actions.SPEED_STEP, "max_speed": actions.MAX_SPEED, "yaw_rate": actions.YAW_RATE,
            "rule": "index = 3*steer + throttle; linear.x = clamp(setpoint + (+1, 0, -1)[throttle]*speed_step, 0, "
                    "max_speed), the new set-point (0 at an episode start); angular.z = (+1, 0, -1)[steer]*yaw_rate",
        },
    }


def build_spec(spec: ObservationSpec, alpha: float, method: str, model_file: str, fmt: str, source: str,
               image_fit: str) -> dict:
    pixels = spec.mode == "pixels"
    shape = ["batch", *input_shape(spec)]
    return {
        "format": SPEC_FORMAT,
        "model": model_file, "model_format": fmt, "source_checkpoint": source, "method": method,
        "input": {"name": INPUT_NAME, "dtype": "uint8" if pixels else "float32", "shape": shape},
        "output": {"name": OUTPUT_NAME, "dtype": "float32", "shape": ["batch", actions.NUM_ACTIONS],
                   "meaning": "Q(s, a) for the 9 actions"},
        "observation": observation_spec(spec, image_fit),
        "policy": {"alpha": alpha, "greedy": "argmax_a Q(s, a)",
                   "sample": "pi_Q(a|s) = softmax(Q(s, .) / alpha)"},
        **action_table(),
    }


def input_shape(spec: ObservationSpec) -> list[int]:
    """One observation's shape as the network takes it (a batch dimension goes before)."""
    if spec.mode == "pixels":
        return [spec.frame_stack, spec.image_size, spec.image_size]
    return [spec.state_dim] if spec.frame_stack == 1 else [spec.frame_stack, spec.state_dim]


def _example_input(spec: ObservationSpec) -> torch.Tensor:
    return torch.zeros((1, *input_shape(spec)), dtype=torch.uint8 if spec.mode == "pixels" else torch.float32)


def export_policy(checkpoint: str | Path, fmt: str, out: str | Path | None = None, *,
                  image_fit: str | None = None) -> tuple[Path, Path]:
    """Write ``checkpoint``'s network as ``fmt`` to ``out`` (default: beside the checkpoint,
    ``policy.onnx`` / ``policy.torchscript.pt``) and its spec beside it; returns (model, spec) paths.
    ``image_fit`` (pixels) declares another crop/resize rule than the one the run trained with."""
    if fmt not in FORMATS:
        raise ExportError(f"format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    checkpoint = Path(checkpoint)
    try:
        policy = Policy.from_checkpoint(checkpoint)
        _, cfg = load_policy(checkpoint)
    except CheckpointError as exc:  # names the file, and what to pass instead
        raise ExportError(str(exc)) from exc
    except OSError as exc:
        raise ExportError(f"cannot load {checkpoint}: {exc}") from exc
    except ValueError as exc:  # a table policy
        raise ExportError(str(exc)) from exc
    out = Path(out) if out is not None else checkpoint.with_name(checkpoint.stem + SUFFIXES[fmt])
    out.parent.mkdir(parents=True, exist_ok=True)
    example = _example_input(policy.spec)
    net = policy.q_net.eval()
    if fmt == "onnx":
        _export_onnx(net, example, out)
    else:
        with torch.no_grad():
            traced = torch.jit.trace(net, (example,), check_trace=False)
        traced.save(str(out))
    doc = build_spec(policy.spec, cfg.alpha, cfg.method, out.name, fmt, str(checkpoint), image_fit or cfg.image_fit)
    spec_file = spec_path(out)
    spec_file.write_text(json.dumps(doc, indent=2) + "\n")
    return out, spec_file


def _export_onnx(net: nn.Module, example: torch.Tensor, out: Path) -> None:
    """One self-contained .onnx file (no external weights file), dynamic batch."""
    import warnings

    try:
        import onnxscript  # noqa: F401  (torch's exporter needs it; a clear line if the extra is missing)
    except ImportError as exc:
        raise ExportError("--format onnx needs the optional extra: pip install -r requirements-onnx.txt") from exc
    batch = torch.export.Dim("batch", min=1, max=4096)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(net, (example,), str(out), input_names=[INPUT_NAME], output_names=[OUTPUT_NAME],
                          dynamic_shapes={"obs": {0: batch}}, opset_version=ONNX_OPSET, external_data=False,
                          verbose=False)


MAX_FRAME_STACK, IMAGE_SIZES, MAX_STATE_DIM = 64, (8, 1024), 4096  # what a spec may declare
MAX_ALPHA = 1e3  # the temperature of pi_Q; the paper's is 0.1
_MAX_NAME = 128  # an ONNX input/output name


def _refuse_constant(name: str):
    raise ValueError(f"{name} is not a JSON number")


def _at(doc, field: str):
    """The value at a dotted ``field`` of a parsed spec (KeyError naming the field when one is missing)."""
    value = doc
    for key in field.split("."):
        if not isinstance(value, dict):
            raise _SpecFieldError(field, f"must sit in an object, but {field.rsplit('.', 1)[0]!r} is not one")
        if key not in value:
            raise _SpecFieldError(field, "is missing")
        value = value[key]
    return value


class _SpecFieldError(Exception):
    def __init__(self, field: str, problem: str):
        super().__init__(f"field {field!r} {problem}")


def _shown(value) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _int(doc, field: str, low: int, high: int) -> int:
    value = _at(doc, field)
    if type(value) is not int or not low <= value <= high:
        raise _SpecFieldError(field, f"must be an integer in {low}..{high}, got {_shown(value)}")
    return value


def _str(doc, field: str, choices=None) -> str:
    value = _at(doc, field)
    if not isinstance(value, str) or not 0 < len(value) <= _MAX_NAME or (choices and value not in choices):
        want = f"one of {', '.join(map(repr, choices))}" if choices else f"a name of 1..{_MAX_NAME} characters"
        raise _SpecFieldError(field, f"must be {want}, got {_shown(value)}")
    return value


def _shape(doc, field: str, want: list) -> None:
    value = _at(doc, field)
    if value != want or not isinstance(value, list) or any(type(v) is bool for v in value):
        raise _SpecFieldError(field, f"must be {want} (the observation block's), got {_shown(value)}")


def _check_spec(doc) -> ObservationSpec:
    """The ObservationSpec a parsed spec declares, after checking every field a runner reads: types,
    ranges, and that input/output shapes agree with the observation block and the 9 actions."""
    if not isinstance(doc, dict):
        raise _SpecFieldError("(top level)", f"must be a JSON object, got {type(doc).__name__}")
    if doc.get("format") != SPEC_FORMAT:
        raise _SpecFieldError("format", f"must be {SPEC_FORMAT!r}, got {_shown(doc.get('format'))}")
    mode = _str(doc, "observation.mode", ("pixels", "state"))
    if mode == "pixels":
        k = _int(doc, "observation.frame_stack", 1, MAX_FRAME_STACK)
        size = _int(doc, "observation.image_size", *IMAGE_SIZES)
        fit = _str(doc, "observation.image_fit", tuple(FIT_RULES))
        spec, dtype, shape = ObservationSpec("pixels", k, size, None, fit), "uint8", ["batch", k, size, size]
    else:
        dim = _int(doc, "observation.state_dim", 1, MAX_STATE_DIM)
        k = _int(doc, "observation.frame_stack", 1, MAX_FRAME_STACK)
        spec, dtype = ObservationSpec("state", k, None, dim), "float32"
        shape = ["batch", *input_shape(spec)]
    _str(doc, "input.name")
    _str(doc, "input.dtype", (dtype,))
    _shape(doc, "input.shape", shape)
    _str(doc, "output.name")
    _str(doc, "output.dtype", ("float32",))
    _shape(doc, "output.shape", ["batch", actions.NUM_ACTIONS])
    alpha = _at(doc, "policy.alpha")
    if type(alpha) not in (int, float) or not 0 < alpha <= MAX_ALPHA:
        raise _SpecFieldError("policy.alpha", f"must be a number in (0, {MAX_ALPHA:g}], got {_shown(alpha)}")
    return spec


def load_spec(model_path: str | Path) -> dict:
    """The spec JSON beside an exported model, every field a runner reads checked (:func:`_check_spec`);
    errors are one :class:`ExportError` line naming the file and the field."""
    path = spec_path(model_path)
    try:
        with path.open("rb") as f:
            text = f.read(MAX_SPEC_BYTES + 1)
    except OSError as exc:
        raise ExportError(f"{path}: cannot read the observation spec of {Path(model_path).name} ({exc.strerror}); "
                          "nac-export writes it beside the model") from exc
    if len(text) > MAX_SPEC_BYTES:
        raise ExportError(f"{path}: more than {MAX_SPEC_BYTES} bytes; not a spec nac-export wrote")
    try:
        doc = json.loads(text, parse_constant=_refuse_constant)  # no NaN / Infinity
    except (ValueError, RecursionError) as exc:  # UnicodeDecodeError is a ValueError
        raise ExportError(f"{path}: not a JSON policy spec ({type(exc).__name__}: {str(exc)[:120]})") from exc
    try:
        spec = _check_spec(doc)
    except _SpecFieldError as exc:
        raise ExportError(f"{path}: {exc}") from None
    doc["_spec"] = spec
    return doc


class OnnxQNet(nn.Module):
    """An onnxruntime session behind the torch module interface Policy uses (tensor in, tensor out)."""

    def __init__(self, session, input_name: str, output_name: str):
        super().__init__()
        self.session, self.input_name, self.output_name = session, input_name, output_name

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        out = self.session.run([self.output_name], {self.input_name: obs.numpy()})[0]
        return torch.from_numpy(out)


def onnx_session(model_path: str | Path, threads: int = 1):
    """An onnxruntime CPU session; ``threads`` intra-op threads (0: onnxruntime's default)."""
    try:
        import onnxruntime as ort
    except ImportError as exc:
        raise ExportError(f"{model_path}: running ONNX needs the optional extra: "
                          "pip install -r requirements-onnx.txt") from exc
    options = ort.SessionOptions()
    options.log_severity_level = 3  # errors only: its warnings are not about the policy
    if threads:
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
    try:
        return ort.InferenceSession(str(model_path), options, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own Fail/InvalidGraph/NoSuchFile types
        raise ExportError(f"{model_path}: onnxruntime cannot load it: {str(exc).splitlines()[0][:300]}") from exc


def load_onnx_policy(model_path: str | Path, seed: int = 0, threads: int = 1) -> tuple[Policy, dict]:
    """(a Policy that runs the ONNX file through onnxruntime, its spec) — frame stacking, greedy and
    π_Q sampling as with a ``policy.pt``."""
    doc = load_spec(model_path)
    session = onnx_session(model_path, threads)
    spec: ObservationSpec = doc["_spec"]
    inputs = {i.name: i for i in session.get_inputs()}
    name = doc["input"]["name"]
    if name not in inputs or doc["output"]["name"] not in {o.name for o in session.get_outputs()}:
        raise ExportError(f"{model_path}: the model's inputs/outputs are not the spec's {name!r} -> "
                          f"{doc['output']['name']!r}")
    want = input_shape(spec)
    if list(inputs[name].shape[1:]) != want:
        raise ExportError(f"{model_path}: input shape {inputs[name].shape} does not match the spec's {want}")
    if spec.mode == "state":
        try:
            check_state_dim(model_path, spec.state_dim)
        except CheckpointError as exc:
            raise ExportError(str(exc)) from None
    net = OnnxQNet(session, name, doc["output"]["name"])
    return Policy(net, float(doc["policy"]["alpha"]), spec, seed), doc
