"""nac-export: a nac-train policy as ONNX or TorchScript, with its observation spec as JSON beside it.

    nac-export --checkpoint runs/X/policy.pt --format onnx   # -> runs/X/policy.onnx + policy.onnx.json

The exported network needs no nac_ros (onnxruntime or torch alone runs it); the JSON says what goes
in (frame stack, size, grey and crop/resize rule, normalisation) and what comes out (Q of the 9
actions, the action table and Twist rule). policy_node drives with the ONNX file directly:
``policy_node --ros-args -p checkpoint:=runs/X/policy.onnx`` (needs requirements-onnx.txt).
"""
from __future__ import annotations

import argparse
from pathlib import Path

from nac_ros.bags.images import IMAGE_FITS
from nac_ros.cli.common import fail
from nac_ros.learning.checkpoint import checkpoint_problem
from nac_ros.learning.export import FORMATS, ExportError, export_policy

PROG = "nac-export"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--checkpoint", type=Path, required=True, help="a policy.pt (or checkpoint.pt) from nac-train")
    p.add_argument("--format", choices=FORMATS, default="onnx")
    p.add_argument("--out", type=Path, default=None,
                   help="model file (default: beside the checkpoint, policy.onnx / policy.torchscript.pt); "
                        "the spec is written to <out>.json")
    p.add_argument("--image-fit", choices=IMAGE_FITS, default=None,
                   help="the crop/resize rule the spec declares for pixel policies (as policy_node's image_fit); "
                        "default: the one the run trained with (nac-train --image-fit)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if problem := checkpoint_problem(args.checkpoint):  # a folder, results.json, an .onnx: what to pass instead
        return fail(PROG, f"--checkpoint: {problem}")
    try:
        model, spec = export_policy(args.checkpoint, args.format, args.out, image_fit=args.image_fit)
    except ExportError as exc:
        return fail(PROG, str(exc))
    print(f"model: {model}   ({args.format})")
    print(f"spec:  {spec}")
    if args.format == "onnx":
        print(f"drive: ros2 run nac_ros policy_node --ros-args -p checkpoint:={model}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
