"""A policy file's manifest (the `harvest.policy` entry of its header), as the API shows it; the
file itself is read by harvest_core.policies.bundle."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field


class PolicyManifest(BaseModel):
    """The `harvest.policy` metadata entry."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    format_version: Literal[1]
    n_agents: int = Field(ge=1, le=1024)
    n_targets: int = Field(ge=1, le=1024)
    hidden: list[Annotated[int, Field(ge=1, le=4096)]] = Field(max_length=16)
    activation: Literal["tanh", "relu"]
    action_head: Literal["polar_clip", "unit_squash"]

    @property
    def obs_dim(self) -> int:
        return 2 * self.n_agents + self.n_targets

    @property
    def action_dim(self) -> int:
        return 2 * self.n_agents
