"""`--tag KEY=VALUE[,KEY=VALUE]`: a policy's name and version as `remote evaluate` uploads it
(harvest_wire.policy's rules, checked here before anything is sent)."""

from __future__ import annotations

import argparse

from harvest_core.errors import HarvestError
from harvest_wire.policy import POLICY_TAGS, tag_problem


def add_tag_argument(p: argparse.ArgumentParser) -> None:
    """Add the repeatable --tag option (parsed by parse_tags)."""
    p.add_argument(
        "--tag",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="tag the uploaded policy: name=NAME and version=VERSION (comma-separated or repeated, e.g. "
        "--tag name=ppo-smooth,version=3); the dashboard's history plots one name over its versions",
    )


def parse_tags(values: list[str]) -> dict[str, str]:
    """The tags of every --tag given, as {"name": ..., "version": ...} (only those given).

    Args:
        values: the --tag arguments, each "KEY=VALUE" or several joined by commas.

    Returns:
        The tags by key.

    Raises:
        HarvestError: an unknown key (the known ones listed), a key given twice, a value that
            breaks its rule, or a version without a name.

    Example:
        >>> parse_tags(["name=ppo-smooth,version=3"])
        {'name': 'ppo-smooth', 'version': '3'}
        >>> parse_tags(["release=1"])
        Traceback (most recent call last):
        ...
        harvest_core.errors.HarvestError: --tag release=1: unknown key 'release'; known: name, version
    """
    tags: dict[str, str] = {}
    for value in values:
        for part in value.split(","):
            key, equals, text = part.partition("=")
            key = key.strip()
            if not equals:
                raise HarvestError(f"--tag {part!r}: write KEY=VALUE, e.g. --tag name=ppo-smooth,version=3")
            if key not in POLICY_TAGS:
                raise HarvestError(f"--tag {part}: unknown key {key!r}; known: {', '.join(POLICY_TAGS)}")
            if key in tags:
                raise HarvestError(f"--tag: {key} given twice ({tags[key]!r} and {text!r})")
            problem = tag_problem(key, text)
            if problem is not None:
                raise HarvestError(f"--tag {key}: {problem}")
            tags[key] = text
    if "version" in tags and "name" not in tags:
        raise HarvestError("--tag version needs a name too, e.g. --tag name=ppo-smooth,version=3")
    return tags
