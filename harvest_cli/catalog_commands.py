"""What a new user needs to discover: `harvest presets show NAME` (a scenario file) and
`harvest attacks` (every attack with its settings, their defaults and bounds)."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from harvest_core.errors import HarvestError


def emit_scenario(scenario: Any, out: str | None) -> int:
    """A scenario file (SPEC §1 JSON) written to `out`, or to stdout when there is none; the
    exit status of the command that made it (`presets show`, `scenario generate`)."""
    from harvest_cli.output import write_atomic

    text = json.dumps(scenario.model_dump(mode="json"), indent=2) + "\n"
    if out:
        write_atomic(out, text.encode())
    else:
        sys.stdout.write(text)
    return 0


def cmd_presets_show(args: argparse.Namespace) -> int:
    from harvest_core.sim.scenario import load_scenario

    # Through load_scenario, so an unknown name gets the same message as everywhere else.
    return emit_scenario(load_scenario(f"preset:{args.name.removeprefix('preset:')}"), args.out)


def attack_catalog(policy: Any = None) -> list[dict[str, Any]]:
    """[{name, description, stochastic, disrupts, epsilon_means, components, applies_to, settings:
    {field: {default, type, description, bounds}}}] read off each attack's registration and
    pydantic settings model, so it cannot drift from what is accepted. Given a policy bundle,
    each entry also says whether the attack, with its default settings, applies to it
    (`applies`) and, where not, why (`refused`): the attack's own check_bundle."""
    from harvest_core.attacks import ATTACKS

    catalog = []
    for attack in ATTACKS.values():
        schema = attack.settings_model.model_json_schema()
        settings = {}
        for field, spec in schema.get("properties", {}).items():
            entry = {
                k: spec[k]
                for k in (
                    "default",
                    "type",
                    "enum",
                    "minimum",
                    "maximum",
                    "exclusiveMinimum",
                    "exclusiveMaximum",
                    "description",
                )
                if k in spec
            }
            if "$ref" in spec or "anyOf" in spec or "allOf" in spec:  # Literal aliases etc.
                ref = (spec.get("$ref") or (spec.get("allOf") or [{}])[0].get("$ref", "")).split("/")[-1]
                entry.update({k: v for k, v in schema.get("$defs", {}).get(ref, {}).items() if k in ("enum", "type")})
            if "default" not in entry:
                default = attack.settings_model.model_fields[field].get_default(call_default_factory=True)
                entry["default"] = default
            settings[field] = entry
        entry = {
            "name": attack.name,
            "description": attack.description,
            "stochastic": attack.stochastic,
            "disrupts": attack.target,
            "epsilon_means": attack.epsilon_means,
            "components": attack.has_components,
            "applies_to": attack.applies_to,
            "settings": settings,
        }
        if policy is not None:
            try:
                attack.check_bundle(policy, attack.settings_model())
                entry["applies"] = True
            except HarvestError as exc:
                entry["applies"], entry["refused"] = False, str(exc)
        catalog.append(entry)
    return catalog


def cmd_attacks(args: argparse.Namespace) -> int:
    policy = None
    if args.policy:
        from harvest_core.policies.bundle import load_bundle

        policy = load_bundle(args.policy)
    catalog = attack_catalog(policy)
    if args.json:
        sys.stdout.write(json.dumps(catalog, indent=2) + "\n")
        return 0
    for attack in catalog:
        print(f"{attack['name']}: {attack['description']}")
        print(f"  disrupts the {attack['disrupts']}; epsilon: {attack['epsilon_means']}")
        if policy is None:
            print(f"  applies to: {attack['applies_to']}")
        else:
            print(f"  applies to {args.policy}: yes" if attack["applies"] else f"  REFUSED: {attack['refused']}")
        for field, spec in attack["settings"].items():
            bounds = [
                f"{op} {spec[key]}"
                for key, op in (
                    ("minimum", ">="),
                    ("exclusiveMinimum", ">"),
                    ("maximum", "<="),
                    ("exclusiveMaximum", "<"),
                )
                if key in spec
            ]
            choices = f" one of {', '.join(map(str, spec['enum']))}" if "enum" in spec else ""
            extra = f" ({', '.join(bounds)})" if bounds else ""
            print(f"  {field} = {json.dumps(spec['default'])}{choices}{extra}  {spec.get('description', '')}".rstrip())
    print(
        '\nSet them with --attack-settings \'{"pgd": {"steps": 20}}\' (JSON or a file); give an attack its own '
        "epsilons with --attack-epsilons '{\"delay\": [1, 2]}'; --json for this list as JSON."
    )
    return 0


def register_presets_show(presets: argparse.ArgumentParser) -> None:
    """`show` under the existing `presets` command (which still lists without it)."""
    sub = presets.add_subparsers(dest="presets_command", metavar="SUBCOMMAND")
    p = sub.add_parser("show", help="print one preset as a scenario file (edit it, pass it as --scenario FILE)")
    p.add_argument("name", help="preset name, e.g. paper-4-targets")
    p.add_argument("--out", metavar="FILE", help="write the scenario here instead of stdout")
    p.set_defaults(func=cmd_presets_show)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "attacks",
        help="list the attacks, their settings and defaults",
        description="Every attack that --attack accepts, with each setting's default, bounds and meaning (SPEC §6).",
    )
    p.add_argument("--json", action="store_true", help="as JSON")
    p.add_argument(
        "--policy",
        metavar="P.safetensors",
        help="also say which attacks apply to this bundle and why others are refused",
    )
    p.set_defaults(func=cmd_attacks)
