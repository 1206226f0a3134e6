"""GET /v1/presets: the paper's scenarios, usable as `preset:NAME` without uploading anything."""

from __future__ import annotations

from fastapi import APIRouter

from harvest_core.scenario import PRESET_PREFIX, PRESETS, scenario_sha256
from service.deps import CurrentOwner
from service.errors import Problem, problem_responses
from service.routes.common import shown
from service.schemas import PresetPublic

router = APIRouter(prefix="/v1/presets", tags=["presets"], responses=problem_responses(401, 422))


def unknown_preset(name: str) -> Problem:
    return Problem(404, f"no preset {shown(name)}; known: {', '.join(sorted(PRESETS))}")


def _public(name: str) -> PresetPublic:
    scenario = PRESETS[name]
    return PresetPublic(name=name, ref=PRESET_PREFIX + name, sha256=scenario_sha256(scenario), scenario=scenario)


@router.get("", name="list_presets", response_model=list[PresetPublic])
async def list_presets(_owner: CurrentOwner) -> list[PresetPublic]:
    return [_public(name) for name in sorted(PRESETS)]


@router.get("/{name}", name="get_preset", response_model=PresetPublic, responses=problem_responses(404))
async def get_preset(name: str, _owner: CurrentOwner) -> PresetPublic:
    if name not in PRESETS:
        raise unknown_preset(name)
    return _public(name)
