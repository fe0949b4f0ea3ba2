"""Convert a policy trained elsewhere into a ragdp bundle.

    python -m ragdp.convert lerobot --checkpoint DIR --out BUNDLE [--data DATASET_DIR]
        [--filter SPLIT] [--task NAME] [--name diffusion] [--index Flat]

The bundle's default request is ragdp-warm at ragdp.sampling.PARTIAL_DEFAULTS["vp"] (2 network
evaluations) when DATASET_DIR gives it a knowledge base, else the checkpoint's own scheduler
(the ragdp samplers need a knowledge base); the command says which and why. With --task naming
one of ragdp's tasks (or a dataset written by python -m envs.to_lerobot, whose task is the
default) the policy's features are checked against the task's (TaskSpec.lerobot_features).

DIR is the directory LeRobot's save_pretrained wrote (config.json, model.safetensors and its
policy_preprocessor / policy_postprocessor files), of a state or an image (ResNet-18) policy;
DATASET_DIR a LeRobotDataset directory (v2.x or v3.0) whose state features become the bundle's
knowledge base, for image policies too (and whose meta/stats.json normalises a checkpoint that
carries no statistics). The bundle is written atomically: on any error nothing is left behind.
Exit status 0 on success, 2 with `error: ...` on a checkpoint or dataset that cannot be
converted exactly.
"""

from __future__ import annotations

import argparse
import json
import sys

from ..bundle import load_bundle
from ..errors import cli
from .lerobot import convert, registry_tasks


@cli("python -m ragdp.convert", needs=("lerobot",))
def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m ragdp.convert", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="source", required=True)
    lr = sub.add_parser("lerobot", help="a LeRobot DiffusionPolicy checkpoint directory")
    lr.add_argument("--checkpoint", required=True, help="directory written by save_pretrained")
    lr.add_argument("--out", required=True, help="the bundle directory to write")
    lr.add_argument("--data", default=None, help="LeRobotDataset directory for the knowledge base")
    lr.add_argument("--filter", default=None, help="a split of the dataset (default: all)")
    lr.add_argument("--task", default=None, help="task name (default: the dataset's directory)")
    lr.add_argument("--name", default="diffusion", help="the policy's name in the bundle")
    lr.add_argument("--index", default="Flat", help="FAISS factory string of the knowledge base")
    lr.add_argument("--search-params", default="", help='e.g. "efSearch=128"')
    args = ap.parse_args(argv)
    out = convert(args.checkpoint, args.out, data=args.data, task=args.task, name=args.name,
                  filter=args.filter, index=args.index, search_params=args.search_params)
    policy = load_bundle(out).policies[args.name]      # the written bundle loads and verifies
    prov = policy.spec.provenance
    for note in prov.get("notes", []):
        print(f"python -m ragdp.convert: note: {note}", file=sys.stderr)
    tasks = registry_tasks()
    if policy.task not in tasks:
        print(f"python -m ragdp.convert: note: the bundle's task is {policy.task!r}, which is "
              f"none of ragdp's tasks ({', '.join(tasks)}): client.rollout --task NAME looks "
              "policies up by task; pass --task NAME to convert for one", file=sys.stderr)
    print(f"python -m ragdp.convert: default request: {prov.get('default_request')}",
          file=sys.stderr)
    d = policy.spec.defaults
    print(json.dumps({"bundle": str(out), "task": policy.task, "policy": policy.name,
                      "samplers": policy.samplers,
                      "default_sampler": d.sampler, "num_steps": d.num_steps,
                      "start_sigma": d.start_sigma, "leap_ratio": d.leap_ratio,
                      "default_nfe": policy.plan().expected_nfe,
                      **({"task_features": prov["task_features"]}
                         if "task_features" in prov else {}),
                      "observation_dims": dict(policy.observation.dims),
                      "image_shapes": {k: list(s.shape) for k, s in policy.images.items()},
                      "action_dim": policy.action_dim,
                      "knowledge_base_entries": len(policy.kb) if policy.kb else 0}),
          file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
