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
import typing
from pathlib import Path
from typing import Any

from harvest_cli.errors import OneLineParser, integer_at_least, run_command
from harvest_core.errors import HarvestError
from harvest_core.training.config import (
    DisruptionConfig,
    PenaltyConfig,
    PPOConfig,
    SmoothingConfig,
    field_docs,
    parse_component,
)

POLICIES_DIR = Path(__file__).resolve().parents[1] / "policies"


def shipped_horizon(preset: str | None) -> int | None:
    """train_max_steps of the shipped policy for a preset, read from its own harvest.training
    metadata (policies/NAME.safetensors), so the default cannot drift from the recipe of the
    files shipped; None outside a checkout or for other scenarios. The training horizon is the
    one setting of the shipped recipe (policies/README.md) chosen per scenario."""
    path = POLICIES_DIR / f"{preset}.safetensors"
    if preset is None or not path.is_file():
        return None
    from harvest_core.policies.bundle import load_bundle

    try:
        return int(json.loads(load_bundle(path).metadata["harvest.training"])["config"]["train_max_steps"])
    except (KeyError, TypeError, ValueError):  # BundleError is a ValueError
        return None


def _float_or_none(text: str) -> float | None:
    if text.lower() == "none":
        return None
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number or none: {text!r}") from None


def _component(text: str) -> str:
    try:
        parse_component(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


# Fields whose option is not --FIELD-NAME: the shorter names the command has always had.
FLAGS = {
    ("PPOConfig", "total_steps"): ("--steps", "--total-steps"),
    ("PenaltyConfig", "kind"): ("--penalty",),
    ("DisruptionConfig", "components"): ("--disrupt",),
}
# PPOConfig's nested configs: their own fields get the options (the groups in add_arguments).
NO_FLAG = {"penalty", "smooth", "disrupt"}
# Whole-number fields for which 0 means something (a seed; off).
ZERO_ALLOWED = {"seed", "adversarial_every"}


def _add_fields(group: argparse._ArgumentGroup, cls: type, prefix: str = "") -> None:
    """One option per field of the config dataclass `cls`, with its type and its doc as help
    (harvest_core.training.config: one definition). An option not given leaves no attribute
    (None is a value: --log-std-final none); the help shows the dataclass's default. Each
    lands on args as PREFIX + field name."""
    hints, docs = typing.get_type_hints(cls), field_docs(cls)
    for f in dataclasses.fields(cls):
        if f.name in NO_FLAG:
            continue
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        flags = FLAGS.get((cls.__name__, f.name), (f"--{prefix.replace('_', '-')}{f.name.replace('_', '-')}",))
        kind = hints[f.name]
        shown = (
            "none" if default in (None, ()) else " ".join(map(str, default)) if isinstance(default, tuple) else default
        )
        options: dict[str, Any] = {
            "dest": prefix + f.name,
            "default": argparse.SUPPRESS,
            "help": f"{docs.get(f.name, f.name)} (default: {shown})",
        }
        if kind is bool:
            options["action"] = argparse.BooleanOptionalAction
        elif kind is int:
            options["type"] = integer_at_least(0 if f.name in ZERO_ALLOWED else 1)
        elif kind is float:
            options["type"] = float
        elif kind == float | None:
            options.update(type=_float_or_none, metavar="FLOAT|none")
        elif kind == tuple[int, ...]:
            options.update(type=integer_at_least(1), nargs="+", metavar="WIDTH")
        elif kind == tuple[str, ...] and f.name == "best_worst_max":  # checked by the config
            options.update(type=str, nargs="+", metavar="NAME:EPS=RATIO")
        elif kind == tuple[str, ...]:
            options.update(type=_component, nargs="+", metavar="NAME:EPS")
        elif kind == str | None:
            options.update(type=str, metavar="FILE")
        elif typing.get_origin(kind) is typing.Literal:
            options["choices"] = typing.get_args(kind)
        group.add_argument(*flags, **options)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", required=True, help="scenario JSON file or preset:NAME")
    p.add_argument(
        "--out", required=True, type=Path, help="where to write the policy (.safetensors); missing folders are created"
    )
    p.add_argument(
        "--config",
        default=None,
        help="JSON object of PPOConfig fields, e.g. '{\"update_epochs\": 5}' (the options below win)",
    )
    p.add_argument(
        "--resume",
        type=Path,
        default=None,
        help="continue from this checkpoint, with its own settings (no need to repeat the flags; only --steps may "
        "change)",
    )
    p.add_argument("--checkpoint", type=Path, default=None, help="checkpoint path (default: OUT with .ckpt.pt)")
    p.add_argument("--threads", type=integer_at_least(1), default=1, help="torch threads (default 1)")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    _add_fields(
        p.add_argument_group("PPO (PPOConfig; --train-max-steps defaults, on a paper preset, to the shipped policy's)"),
        PPOConfig,
    )
    _add_fields(p.add_argument_group("terminal penalty (PenaltyConfig)"), PenaltyConfig)
    smooth = p.add_argument_group("SR²L smoothing (SmoothingConfig; the --smooth-* options need --smooth)")
    smooth.add_argument("--smooth", action="store_true", help="train with SR²L policy smoothing")
    _add_fields(smooth, SmoothingConfig, prefix="smooth_")
    disrupt = p.add_argument_group(
        "training under SPEC §6b disruptions (DisruptionConfig; the --disrupt-* options need --disrupt)"
    )
    _add_fields(disrupt, DisruptionConfig, prefix="disrupt_")


def _given(args: argparse.Namespace, cls: type, prefix: str = "") -> dict[str, Any]:
    """The fields of `cls` given on the command line."""
    values = {
        f.name: getattr(args, prefix + f.name)
        for f in dataclasses.fields(cls)
        if f.name not in NO_FLAG and hasattr(args, prefix + f.name)
    }
    return {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}


def build_config(args: argparse.Namespace, base: Any = None, preset: str | None = None) -> Any:
    """PPOConfig from the flags given, over `base` (a checkpoint's config) or the defaults."""
    base = base or PPOConfig()
    extra: dict[str, Any] = {}
    if args.config:
        try:
            extra = json.loads(args.config)
        except json.JSONDecodeError as exc:
            raise HarvestError(f"--config is not valid JSON: {exc}") from None
        if not isinstance(extra, dict):
            raise HarvestError("--config must be a JSON object")
    known = set(PPOConfig.__dataclass_fields__) - NO_FLAG
    unknown = sorted(set(extra) - known)
    if unknown:
        raise HarvestError(f"--config: unknown field(s) {', '.join(unknown)}")
    hints = typing.get_type_hints(PPOConfig)
    for key, value in extra.items():
        extra[key] = _json_value(key, hints[key], value)
    smooth = base.smooth
    smooth_kw = _given(args, SmoothingConfig, prefix="smooth_")
    if args.smooth:
        smooth = dataclasses.replace(smooth or SmoothingConfig(), **smooth_kw)
    elif smooth_kw:
        raise HarvestError(f"--smooth-{next(iter(smooth_kw)).replace('_', '-')} needs --smooth")
    disrupt = base.disrupt
    disrupt_kw = _given(args, DisruptionConfig, prefix="disrupt_")
    if "components" in disrupt_kw or (disrupt is not None and disrupt_kw):
        try:
            disrupt = DisruptionConfig(**disrupt_kw) if disrupt is None else dataclasses.replace(disrupt, **disrupt_kw)
        except ValueError as exc:
            raise HarvestError(f"--disrupt: {exc}") from None
    elif disrupt_kw:
        raise HarvestError(f"--disrupt-{next(iter(disrupt_kw)).replace('_', '-')} needs --disrupt")
    fields = _given(args, PPOConfig)
    horizon = shipped_horizon(preset) if base == PPOConfig() else None
    if horizon is not None and "train_max_steps" not in fields and "train_max_steps" not in extra:
        fields["train_max_steps"] = horizon
    penalty = dataclasses.replace(base.penalty, **_given(args, PenaltyConfig))
    return dataclasses.replace(base, penalty=penalty, smooth=smooth, disrupt=disrupt, **{**extra, **fields})


def _json_value(name: str, kind: Any, value: Any) -> Any:
    """A --config value checked against its field's type, as the options are by argparse."""
    number = isinstance(value, int | float) and not isinstance(value, bool)
    if kind == str | None and (value is None or isinstance(value, str)):
        return value
    if (
        kind == tuple[int, ...]
        and isinstance(value, list)
        and all(isinstance(v, int) and not isinstance(v, bool) and v >= 1 for v in value)
    ):
        return tuple(value)
    ok = {
        bool: isinstance(value, bool),
        int: number and value == int(value) and value >= (0 if name == "seed" else 1),
        float: number,
    }.get(kind, kind == float | None and (value is None or number) or value in typing.get_args(kind))
    if not ok:
        raise HarvestError(f"--config: {name} must be {getattr(kind, '__name__', str(kind))}, not {json.dumps(value)}")
    return int(value) if kind is int else value


# What a resumed run may change: the length of the run, which parameters it writes, and how
# often it logs and checkpoints; none of them moves the training itself.
RESUMABLE = ("total_steps", "keep_best", "log_every", "checkpoint_every")


def resume_config(args: argparse.Namespace) -> Any:
    """The checkpoint's own config; flags that repeat it are fine, flags that change it are
    refused (the saved optimiser, env batch and schedule depend on them) except RESUMABLE's."""
    from harvest_core.training.checkpoint import load_checkpoint

    saved = PPOConfig.from_dict(load_checkpoint(args.resume)["config"])
    cfg = build_config(args, base=saved)
    changed = sorted(k for k, v in cfg.to_dict().items() if k not in RESUMABLE and v != saved.to_dict()[k])
    if changed:
        raise HarvestError(
            "--resume continues the checkpoint's run with its own settings; these flags would change them: "
            f"{', '.join(changed)} (only --steps, --[no-]keep-best, --log-every and --checkpoint-every may)"
        )
    return cfg


def _disrupt_words(cfg: PPOConfig) -> str:
    d = cfg.disrupt
    if d is None:
        return ""
    adversarial = f", worst cases every {d.adversarial_every} updates" if d.adversarial_every else ""
    return f", disruptions {' '.join(d.components)} (nominal share {d.nominal_share:g}{adversarial})"


def _sha256(path: str | None) -> str | None:
    """sha256 of the starting bundle's bytes (recorded in the trained bundle's metadata)."""
    if path is None:
        return None
    import hashlib

    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def run(args: argparse.Namespace) -> int:
    import torch

    from harvest_core.sim.scenario import PRESET_PREFIX, load_scenario
    from harvest_core.training import curves
    from harvest_core.training.ppo import train

    torch.set_num_threads(args.threads)
    scenario = load_scenario(args.scenario)
    preset = args.scenario.removeprefix(PRESET_PREFIX) if args.scenario.startswith(PRESET_PREFIX) else None
    cfg = resume_config(args) if args.resume else build_config(args, preset=preset)
    out: Path = args.out
    if out.is_dir():
        raise HarvestError(
            f"--out {str(out)!r} is a folder; give a file name such as {str(out / 'policy.safetensors')!r}"
        )
    try:
        out.parent.mkdir(parents=True, exist_ok=True)  # as `evaluate --out` does
    except OSError as exc:
        raise HarvestError(f"cannot create the folder of --out {str(out)!r}: {exc.strerror or exc}") from None
    checkpoint = args.checkpoint or out.with_name(out.stem + ".ckpt.pt")
    log = None if args.quiet else (lambda line: print(line, file=sys.stderr, flush=True))
    if log is not None and not args.resume:
        log(
            f"training {scenario.name}: {cfg.total_steps} env steps, {cfg.num_updates} updates of "
            f"{cfg.batch_size}, horizon {cfg.train_max_steps}, "
            f"penalty {cfg.penalty.kind}{', SR2L smoothing' if cfg.smooth else ''}{_disrupt_words(cfg)}, "
            f"seed {cfg.seed}{f', from {cfg.init_from}' if cfg.init_from else ''}; nominal "
            f"ECT every {cfg.eval_every} updates"
        )
    # The starting bundle's digest is read before the run: the file may move during a long one.
    # A resumed run whose starting file is gone records none rather than fail at the end.
    from_file = cfg.init_from is not None and (not args.resume or Path(cfg.init_from).is_file())
    init_sha256 = _sha256(cfg.init_from) if from_file else None
    started = time.perf_counter()
    result = train(scenario, cfg, resume=args.resume, checkpoint=checkpoint, log=log)
    metadata = {
        "harvest.training": json.dumps(
            {
                "scenario": scenario.name,
                "config": cfg.to_dict(),
                "env_steps": result.env_steps,
                "nominal_ect": result.nominal_ect,
                "init_from_sha256": init_sha256,
            },
            sort_keys=True,
        )
    }
    _, data = result.net.to_bundle(metadata=metadata)
    out.write_bytes(data)
    curve_csv = out.with_suffix(".curve.csv")
    curves.write_csv(curve_csv, result.curve)
    curves.plot_png(
        out.with_suffix(".curve.png"),
        result.curve,
        f"{scenario.name} ({cfg.penalty.kind}{', smooth' if cfg.smooth else ''}"
        f"{', disrupted' if cfg.disrupt else ''}, seed {cfg.seed})",
    )
    if log is not None:
        log(
            f"wrote {out} (nominal ECT {result.nominal_ect:.3f}, last {result.final_ect:.3f}); "
            f"{result.env_steps} env steps "
            f"in {result.wall_s:.0f} s of training ({result.steps_per_s:.0f} steps/s), "
            f"{time.perf_counter() - started:.0f} s in all; "
            f"curve {curve_csv}; checkpoint {checkpoint}"
        )
    return 0


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add `train` to an argparse subparsers object."""
    p = subparsers.add_parser("train", help="train a policy with PPO", description=__doc__)
    add_arguments(p)
    p.set_defaults(func=run)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = OneLineParser(prog="harvest train", description=__doc__)
    add_arguments(parser)
    return run_command(run, parser.parse_args(argv))  # what `harvest train` gets from main


if __name__ == "__main__":
    sys.exit(main())
