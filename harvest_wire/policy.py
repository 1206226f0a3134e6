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
