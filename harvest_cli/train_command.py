"""`harvest train`: PPO with the Lagrangian (or another) terminal penalty, optionally SR²L
smoothing; writes a SPEC §5 bundle plus its learning curve (CSV + PNG) and a checkpoint.

Also runnable on its own: `python -m harvest_cli.train_command --scenario ... --out ...`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any

from harvest_core.training import PENALTIES


def _positive_int(text: str) -> int:
    try:
        value = int(float(text))  # accept 3e6
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if value < 1 or value != float(text):
        raise argparse.ArgumentTypeError(f"must be a positive integer: {text!r}")
    return value


POLICIES_DIR = Path(__file__).resolve().parents[1] / "policies"


def shipped_horizon(preset: str | None) -> int | None:
    """train_max_steps of the shipped policy for a preset, read from its own harvest.training
    metadata (policies/NAME.safetensors), so the default cannot drift from the recipe of the
    files shipped; None outside a checkout or for other scenarios. The training horizon is the
    one setting of the shipped recipe (policies/README.md) chosen per scenario."""
    path = POLICIES_DIR / f"{preset}.safetensors"
    if preset is None or not path.is_file():
        return None
    from harvest_core.bundle import load_bundle

    try:
        return int(json.loads(load_bundle(path).metadata["harvest.training"])["config"]["train_max_steps"])
    except (KeyError, TypeError, ValueError):  # BundleError is a ValueError
        return None


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", required=True, help="scenario JSON file or preset:NAME")
    p.add_argument("--out", required=True, type=Path, help="where to write the policy (.safetensors); missing folders are created")
    p.add_argument("--steps", type=_positive_int, default=None, help="total env steps (default: PPOConfig.total_steps, 4.5e6)")
    p.add_argument("--seed", type=int, default=None, help="seed (default 0)")
    p.add_argument("--penalty", choices=PENALTIES, default=None, help="terminal penalty (SPEC §4; default lagrangian)")
    p.add_argument("--lambda-travel", type=float, default=None, help="Lagrangian weight on travel_time (default 1: the return of a done episode is -ECT; the authors use 20)")
    p.add_argument("--lambda-data", type=float, default=None, help="Lagrangian weight on ||D - d||_2 (default 10)")
    p.add_argument("--large-penalty", type=float, default=None, help="constant of --penalty large (default 100)")
    p.add_argument("--smooth", action="store_true", help="SR²L policy smoothing")
    p.add_argument("--smooth-epsilon", type=float, default=None, help="training perturbation radius (default 0.05)")
    p.add_argument("--smooth-coef", type=float, default=None, help="weight of the smoothing loss")
    p.add_argument("--train-max-steps", type=_positive_int, default=None,
                   help="training episode horizon (default: on a paper preset, the shipped policy's, read from policies/PRESET.safetensors; else 30)")
    p.add_argument("--num-envs", type=_positive_int, default=None)
    p.add_argument("--lr", type=float, default=None)
    p.add_argument("--config", default=None, help='JSON object of further PPOConfig fields, e.g. \'{"update_epochs": 5}\'')
    p.add_argument("--resume", type=Path, default=None, help="continue from this checkpoint, with its own settings (no need to repeat the flags; only --steps may change)")
    p.add_argument("--checkpoint", type=Path, default=None, help="checkpoint path (default: OUT with .ckpt.pt)")
    p.add_argument("--threads", type=_positive_int, default=1, help="torch threads (default 1)")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")


def build_config(args: argparse.Namespace, base: Any = None, preset: str | None = None) -> Any:
    """PPOConfig from the flags given, over `base` (a checkpoint's config) or the defaults."""
    from harvest_core.training.ppo import PPOConfig
    from harvest_core.training.smoothing import SmoothingConfig

    base = base or PPOConfig()
    extra: dict[str, Any] = {}
    if args.config:
        try:
            extra = json.loads(args.config)
        except json.JSONDecodeError as exc:
            raise ValueError(f"--config is not valid JSON: {exc}") from None
        if not isinstance(extra, dict):
            raise ValueError("--config must be a JSON object")
    known = set(PPOConfig.__dataclass_fields__) - {"penalty", "smooth"}
    unknown = sorted(set(extra) - known)
    if unknown:
        raise ValueError(f"--config: unknown field(s) {', '.join(unknown)}")
    for key in ("hidden", "critic_hidden"):
        if key in extra:
            extra[key] = tuple(extra[key])
    penalty_kw = {k: v for k, v in (("kind", args.penalty), ("lambda_travel", args.lambda_travel), ("lambda_data", args.lambda_data), ("large_penalty", args.large_penalty)) if v is not None}
    smooth = base.smooth
    if args.smooth:
        smooth_kw = {k: v for k, v in (("epsilon", args.smooth_epsilon), ("coef", args.smooth_coef)) if v is not None}
        smooth = dataclasses.replace(smooth or SmoothingConfig(), **smooth_kw)
    elif args.smooth_epsilon is not None or args.smooth_coef is not None:
        raise ValueError("--smooth-epsilon/--smooth-coef need --smooth")
    fields = {k: v for k, v in (("seed", args.seed), ("total_steps", args.steps), ("train_max_steps", args.train_max_steps), ("num_envs", args.num_envs), ("lr", args.lr)) if v is not None}
    horizon = shipped_horizon(preset) if base == PPOConfig() else None
    if horizon is not None and "train_max_steps" not in fields and "train_max_steps" not in extra:
        fields["train_max_steps"] = horizon
    return dataclasses.replace(base, penalty=dataclasses.replace(base.penalty, **penalty_kw), smooth=smooth, **{**extra, **fields})


def resume_config(args: argparse.Namespace) -> Any:
    """The checkpoint's own config; flags that repeat it are fine, flags that change it other
    than --steps are refused (the saved optimiser, env batch and schedule depend on them)."""
    from harvest_core.training.checkpoint import load_checkpoint
    from harvest_core.training.ppo import PPOConfig

    saved = PPOConfig.from_dict(load_checkpoint(args.resume)["config"])
    cfg = build_config(args, base=saved)
    changed = sorted(k for k, v in cfg.to_dict().items() if k != "total_steps" and v != saved.to_dict()[k])
    if changed:
        raise ValueError(f"--resume continues the checkpoint's run with its own settings; these flags would change them: {', '.join(changed)} (only --steps may)")
    return cfg


def run(args: argparse.Namespace) -> int:
    try:
        return _run(args)
    except KeyboardInterrupt:
        print("harvest: interrupted", file=sys.stderr)
        return 2
    except Exception as exc:  # noqa: BLE001 - the contract is one line on stderr, never a traceback
        print(f"harvest: error: {exc}", file=sys.stderr)
        return 2


def _run(args: argparse.Namespace) -> int:
    import torch

    from harvest_core.scenario import PRESET_PREFIX, load_scenario
    from harvest_core.training import curves
    from harvest_core.training.ppo import train

    torch.set_num_threads(args.threads)
    scenario = load_scenario(args.scenario)
    preset = args.scenario.removeprefix(PRESET_PREFIX) if args.scenario.startswith(PRESET_PREFIX) else None
    cfg = resume_config(args) if args.resume else build_config(args, preset=preset)
    out: Path = args.out
    if out.is_dir():
        raise ValueError(f"--out {str(out)!r} is a folder; give a file name such as {str(out / 'policy.safetensors')!r}")
    out.parent.mkdir(parents=True, exist_ok=True)  # as `evaluate --out` does
    checkpoint = args.checkpoint or out.with_name(out.stem + ".ckpt.pt")
    log = None if args.quiet else (lambda line: print(line, file=sys.stderr, flush=True))
    if log is not None and not args.resume:
        log(f"training {scenario.name}: {cfg.total_steps} env steps, {cfg.num_updates} updates of {cfg.batch_size}, horizon {cfg.train_max_steps}, "
            f"penalty {cfg.penalty.kind}{', SR2L smoothing' if cfg.smooth else ''}, seed {cfg.seed}; nominal ECT every {cfg.eval_every} updates")
    started = time.perf_counter()
    result = train(scenario, cfg, resume=args.resume, checkpoint=checkpoint, log=log)
    metadata = {"harvest.training": json.dumps({"scenario": scenario.name, "config": cfg.to_dict(), "env_steps": result.env_steps, "nominal_ect": result.nominal_ect}, sort_keys=True)}
    _, data = result.net.to_bundle(metadata=metadata)
    out.write_bytes(data)
    curve_csv = out.with_suffix(".curve.csv")
    curves.write_csv(curve_csv, result.curve)
    curves.plot_png(out.with_suffix(".curve.png"), result.curve, f"{scenario.name} ({cfg.penalty.kind}{', smooth' if cfg.smooth else ''}, seed {cfg.seed})")
    if log is not None:
        log(f"wrote {out} (nominal ECT {result.nominal_ect:.3f}, last {result.final_ect:.3f}); {result.env_steps} env steps "
            f"in {result.wall_s:.0f} s of training ({result.steps_per_s:.0f} steps/s), {time.perf_counter() - started:.0f} s in all; "
            f"curve {curve_csv}; checkpoint {checkpoint}")
    return 0


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add `train` to an argparse subparsers object."""
    p = subparsers.add_parser("train", help="train a policy with PPO", description=__doc__)
    add_arguments(p)
    p.set_defaults(func=run)
    return p


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # type: ignore[override]
        # One line, exit 2 (argparse's default prints the whole usage first).
        print(f"harvest train: error: {message}", file=sys.stderr)
        raise SystemExit(2)


def main(argv: list[str] | None = None) -> int:
    parser = _Parser(prog="harvest train", description=__doc__)
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
