"""`harvest policy import`: an SB3 PPO / SB3 DQN / CleanRL / plain state_dict / ONNX network as a
SPEC §5 bundle."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from harvest_core.errors import HarvestError

IMPORT_DESCRIPTION = """\
Convert an MLP actor trained elsewhere into a SPEC §5 safetensors bundle (then `harvest
evaluate` it, or upload it to the service, which accepts bundles and ONNX). Tensor files are
read with torch.load(weights_only=True), SB3 zips by their policy.pth and JSON only, ONNX
graphs as protobuf data (never executed): nothing in the file is unpickled as an object or
run, so importing cannot run its code.

The actor must have been trained on harvest/DataHarvesting-v0 (or the same spaces): input the
observation x = [positions, collected] (2M + T), output the mean (rho, alpha) per agent (2M).
Observation normalisation kept outside the network (VecNormalize, NormalizeObservation) is
not in these files and is not imported: train without it, or the bundle sees raw inputs.

  --from sb3 model.zip        PPO/A2C MlpPolicy (activation read from the zip)
  --from sb3-dqn model.zip    DQN MlpPolicy trained on the env's actions="lattice": a lattice bundle
  --from cleanrl agent.pt     torch.save(agent.state_dict()) of ppo_continuous_action.py
  --from state_dict FILE      torch.save(nn.Sequential(...).state_dict()); --prefix if ambiguous
  --from onnx model.onnx      Gemm or MatMul+Add, Tanh/Relu, Sub/Div of the input (needs --scenario)"""


def refuse_overwrite(path: str | Path, force: bool) -> None:
    """Policies are results: never replace one silently."""
    if not force and Path(path).exists():
        raise HarvestError(f"{str(path)!r} exists; give --force to overwrite it")


def cmd_policy_import(args: argparse.Namespace) -> int:
    from harvest_cli.output import write_atomic
    from harvest_core.policies.imports import import_policy
    from harvest_core.sim.scenario import load_scenario

    refuse_overwrite(args.out, args.force)
    if args.source == "onnx" and not args.scenario:
        raise HarvestError(
            "--from onnx needs --scenario (file or preset:NAME): the graph's widths are checked against it"
        )
    scenario = load_scenario(args.scenario) if args.scenario else None
    if args.source == "onnx":
        from harvest_core.policies.onnx_import import read_onnx_file

        bundle, data = read_onnx_file(args.file, action_head=args.action_head or "polar_clip", scenario=scenario)
    else:
        bundle, data = import_policy(
            args.file,
            args.source,
            activation=args.activation,
            prefix=args.prefix,
            action_head=args.action_head,
            scenario=scenario,
        )
    write_atomic(args.out, data)
    print(
        json.dumps(
            {
                "out": args.out,
                "sha256": bundle.sha256,
                "manifest": bundle.manifest.model_dump(),
                "tensors": sorted(bundle.tensors),
            }
        )
    )
    return 0


# harvest_core.policies.imports.SOURCES, repeated so that building the parser (every command,
# `--version` included) does not import torch; a test checks they agree.
SOURCES = ("sb3", "sb3-dqn", "cleanrl", "state_dict")
ACTION_HEADS = ("polar_clip", "unit_squash", "lattice")  # harvest_core.policies.bundle.ACTION_HEADS


def register_import(psub: argparse._SubParsersAction) -> None:
    """Add `import` under `harvest policy`."""
    p = psub.add_parser(
        "import",
        help="convert an SB3 PPO or DQN / CleanRL / state_dict / ONNX network into a bundle",
        description=IMPORT_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("file", help="model.zip (sb3, sb3-dqn), a torch.save file (cleanrl, state_dict) or a .onnx graph")
    p.add_argument("--from", dest="source", required=True, choices=(*SOURCES, "onnx"), help="what the file is")
    p.add_argument("--out", required=True, help="where to write the .safetensors bundle")
    p.add_argument("--scenario", help="check the actor's sizes against this scenario (file or preset:NAME)")
    p.add_argument(
        "--activation", choices=["tanh", "relu"], help="hidden activation (default: read from an SB3 zip, else tanh)"
    )
    p.add_argument("--prefix", help="state_dict: the actor's layer names before the index, e.g. 'actor.' or 'pi.'")
    p.add_argument(
        "--action-head",
        choices=ACTION_HEADS,
        default=None,
        help="how outputs become (rho, alpha) (SPEC §5); default lattice for sb3-dqn, polar_clip otherwise (SB3 PPO "
        "and CleanRL on the harvest env: polar_clip)",
    )
    p.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    p.set_defaults(func=cmd_policy_import)
