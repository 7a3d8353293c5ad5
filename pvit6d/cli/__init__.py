"""The `pvit6d` command line: one subcommand per workflow step.

Each subcommand's arguments and work live in the module named below, with the role it belongs to
(training, evaluation, client, synth); only the module of the subcommand being run is imported, so
`pvit6d --help` stays fast and needs no torch. The command line is the composition root: it sits
on top of the library (and, for `serve`, of service/), and nothing in the library imports it.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence

# name -> (help, module, function adding the arguments, function running it)
COMMANDS: dict[str, tuple[str, str, str, str]] = {
    "demo-objects": ("write the project's procedural demo parts as a BOP models/ folder",
                     "pvit6d.synth.demo_objects", "add_demo_objects_arguments", "run_demo_objects"),
    "demo-scene": ("render one scene of the demo parts, with detections, for `pvit6d predict`",
                   "pvit6d.synth.demo_scene", "add_demo_scene_arguments", "run_demo_scene"),
    "synth": ("render a BOP-format synthetic dataset from object meshes",
              "pvit6d.synth.generate", "add_synth_arguments", "run_synth"),
    "train": ("train PViT-6D: pvit6d train CONFIG [--key=value ...]",
              "pvit6d.training.train", "add_train_arguments", "run_train"),
    "average": ("one checkpoint whose weights are the mean of several trained from the same start",
                "pvit6d.training.average", "add_average_arguments", "run_average"),
    "evaluate": ("predict and score every target of a BOP test split",
                 "pvit6d.evaluation.evaluate", "add_evaluate_arguments", "run_evaluate"),
    "calibrate": ("per-object confidence thresholds that keep a promised precision, stored with the model",
                  "pvit6d.evaluation.calibrate", "add_calibrate_arguments", "run_calibrate"),
    "crop-stats": ("compare the look of RoI crops (detail, contrast, brightness, saturation) between BOP splits",
                   "pvit6d.training.crop_statistics", "add_crop_stats_arguments", "run_crop_stats"),
    "eval-results": ("score a BOP19 results CSV against a BOP test split",
                     "pvit6d.evaluation.scoring", "add_eval_results_arguments", "run_eval_results"),
    "serve": ("start the REST + gRPC service", "pvit6d.cli.serve", "add_serve_arguments", "run_serve"),
    "predict": ("ask a running service for the poses in one image",
                "pvit6d.client.predict", "add_predict_arguments", "run_predict"),
}


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(prog="pvit6d", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    chosen = next((a for a in argv if not a.startswith("-")), None)
    if chosen == "train":
        # OpenMP threads that spin while waiting stall badly when the cores are shared (data loader
        # workers, other jobs): a training step ran 4x slower here. Must be set before torch loads.
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    for name, (help_text, module, add, _) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == chosen:
            getattr(importlib.import_module(module), add)(p)
    args, extra = parser.parse_known_args(argv)
    if extra and args.command != "train":
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    if args.command == "train":
        args.overrides = extra
    run = getattr(importlib.import_module(COMMANDS[args.command][1]), COMMANDS[args.command][3])
    try:
        return int(run(args) or 0)
    except KeyboardInterrupt:
        return 130
    except (ValueError, FileNotFoundError, OSError) as exc:
        print(f"pvit6d {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
