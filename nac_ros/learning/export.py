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

import numpy as np
import torch
from torch import nn

from nac_ros.learning.checkpoint import CheckpointError
from nac_ros.learning.policy import ObservationSpec, Policy, load_policy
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
        "mode": "state", "frame_stack": 1, "state_dim": spec.state_dim, "fields": list(STATE_FIELDS),
        "normalisation": "none outside the network: the fields as sim.observation.state_observation scales them",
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
    shape = ["batch", spec.frame_stack, spec.image_size, spec.image_size] if pixels else ["batch", spec.state_dim]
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


def _example_input(spec: ObservationSpec) -> torch.Tensor:
    if spec.mode == "pixels":
        return torch.zeros((1, spec.frame_stack, spec.image_size, spec.image_size), dtype=torch.uint8)
    return torch.zeros((1, spec.state_dim), dtype=torch.float32)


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
    except (CheckpointError, OSError) as exc:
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


def load_spec(model_path: str | Path) -> dict:
    """The spec JSON beside an exported model, checked enough to drive with; errors name the file."""
    path = spec_path(model_path)
    try:
        text = path.read_bytes()
    except OSError as exc:
        raise ExportError(f"{path}: cannot read the observation spec of {Path(model_path).name} ({exc.strerror}); "
                          "nac-export writes it beside the model") from exc
    if len(text) > MAX_SPEC_BYTES:
        raise ExportError(f"{path}: more than {MAX_SPEC_BYTES} bytes; not a spec nac-export wrote")
    try:
        doc = json.loads(text)
        if doc.get("format") != SPEC_FORMAT:
            raise ExportError(f"{path}: format {doc.get('format')!r}, expected {SPEC_FORMAT!r}")
        obs, alpha = doc["observation"], float(doc["policy"]["alpha"])
        if obs["mode"] == "pixels":
            spec = ObservationSpec("pixels", int(obs["frame_stack"]), int(obs["image_size"]), None, obs["image_fit"])
            if spec.image_fit not in FIT_RULES:
                raise ExportError(f"{path}: image_fit {spec.image_fit!r} is not one of {', '.join(FIT_RULES)}")
            if not (1 <= spec.frame_stack <= 64 and 8 <= spec.image_size <= 1024):
                raise ExportError(f"{path}: frame_stack {spec.frame_stack} / image_size {spec.image_size} out of range")
        elif obs["mode"] == "state":
            spec = ObservationSpec("state", 1, None, int(obs["state_dim"]))
        else:
            raise ExportError(f"{path}: observation mode {obs['mode']!r} is neither pixels nor state")
        if not (np.isfinite(alpha) and alpha > 0):
            raise ExportError(f"{path}: policy alpha {alpha} is not a positive number")
    except ExportError:
        raise
    except (ValueError, KeyError, TypeError, AttributeError) as exc:
        raise ExportError(f"{path}: not a usable policy spec ({type(exc).__name__}: {exc})") from exc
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
    want = ([spec.frame_stack, spec.image_size, spec.image_size] if spec.mode == "pixels" else [spec.state_dim])
    if list(inputs[name].shape[1:]) != want:
        raise ExportError(f"{model_path}: input shape {inputs[name].shape} does not match the spec's {want}")
    net = OnnxQNet(session, name, doc["output"]["name"])
    return Policy(net, float(doc["policy"]["alpha"]), spec, seed), doc
