"""A policy file's manifest (the `harvest.policy` entry of its header), as the API shows it; the
file itself is read by harvest_core.policies.bundle."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

ActionHead = Literal["polar_clip", "unit_squash", "lattice"]
ACTION_HEADS: tuple[str, ...] = ("polar_clip", "unit_squash", "lattice")
# The lattice head has one output per joint move, 5^M: 5^6 = 15625 outputs already take 4 MB of
# float32 weights behind a hidden layer of 64, a quarter of the default upload limit.
LATTICE_MOVES = 5
MAX_LATTICE_AGENTS = 6

# A policy's hidden layers: at most this many, each at most this wide (the CLI's --hidden reads
# these).
MAX_HIDDEN_LAYERS = 16
MAX_HIDDEN_WIDTH = 4096


class PolicyManifest(BaseModel):
    """The `harvest.policy` metadata entry."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    format_version: Literal[1]
    n_agents: int = Field(ge=1, le=1024)
    n_targets: int = Field(ge=1, le=1024)
    hidden: list[Annotated[int, Field(ge=1, le=MAX_HIDDEN_WIDTH)]] = Field(max_length=MAX_HIDDEN_LAYERS)
    activation: Literal["tanh", "relu"]
    action_head: ActionHead

    @model_validator(mode="after")
    def _lattice_size(self) -> PolicyManifest:
        if self.action_head == "lattice" and self.n_agents > MAX_LATTICE_AGENTS:
            raise ValueError(
                f"action_head 'lattice' has 5^M outputs; at most {MAX_LATTICE_AGENTS} agents, got {self.n_agents}"
            )
        return self

    @property
    def obs_dim(self) -> int:
        return 2 * self.n_agents + self.n_targets

    @property
    def action_dim(self) -> int:
        """(rho, alpha) per agent: what the head turns the outputs into."""
        return 2 * self.n_agents

    @property
    def output_dim(self) -> int:
        """Outputs of the actor's last layer: 2M, or one per joint move (5^M) for `lattice`."""
        return LATTICE_MOVES**self.n_agents if self.action_head == "lattice" else self.action_dim


# A policy's name and version (its tags): set at upload, shown with it, and what the dashboard's
# history page groups by (one name, its versions). Letters, digits and . _ - (a version also +),
# starting with a letter or digit: safe in a URL, a file name and a CSV cell as they are.
POLICY_TAGS: tuple[str, ...] = ("name", "version")
MAX_POLICY_NAME_CHARS = 100
MAX_POLICY_VERSION_CHARS = 64
POLICY_NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._-]*$"
POLICY_VERSION_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._+-]*$"
_TAG_RULES = {
    "name": (MAX_POLICY_NAME_CHARS, POLICY_NAME_PATTERN, "letters, digits and . _ -"),
    "version": (MAX_POLICY_VERSION_CHARS, POLICY_VERSION_PATTERN, "letters, digits and . _ + -"),
}


def tag_problem(tag: str, value: str) -> str | None:
    """What is wrong with `value` as the policy tag `tag` ("name" or "version"), or None.

    Args:
        tag: one of POLICY_TAGS.
        value: the tag's text as given.

    Returns:
        A message naming the rule broken, or None for a valid value.

    Raises:
        KeyError: `tag` is not one of POLICY_TAGS.

    Example:
        >>> tag_problem("name", "ppo-smooth"), tag_problem("version", "1.2+rc1")
        (None, None)
        >>> tag_problem("name", "a b")
        "must start with a letter or digit and hold only letters, digits and . _ - (got 'a b')"
    """
    import re

    limit, pattern, allowed = _TAG_RULES[tag]
    if not value:
        return "must not be empty"
    if len(value) > limit:
        return f"at most {limit} characters, got {len(value)}"
    if re.fullmatch(pattern[1:-1], value) is None:
        return f"must start with a letter or digit and hold only {allowed} (got {value[:40]!r})"
    return None


def version_order(version: str | None) -> tuple[tuple[int, int | str], ...]:
    """A sort key that orders versions as people number them: "2" before "10", "1.9" before
    "1.10" (digit runs compare as numbers, the rest as text); None (no version) first.

    Args:
        version: a policy's version tag, or None.

    Returns:
        The key; equal versions give equal keys.

    Example:
        >>> sorted(["1.10", "1.9", "2", "1.9.1"], key=version_order)
        ['1.9', '1.9.1', '1.10', '2']
    """
    import re

    if version is None:
        return ()
    return tuple((0, int(part)) if part.isdigit() else (1, part) for part in re.findall(r"\d+|[^\d.+_-]+", version))
