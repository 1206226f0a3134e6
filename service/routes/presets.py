"""GET /v1/presets: the paper's scenarios, usable as `preset:NAME` without uploading anything."""

from __future__ import annotations

from fastapi import APIRouter

from harvest_core.errors import UnknownPreset
from harvest_core.sim.scenario import PRESET_PREFIX, PRESETS, Scenario, find_preset, scenario_sha256
from harvest_wire.schemas import PresetPublic
from service.deps import CurrentOwner
from service.errors import core_problem, problem_responses

router = APIRouter(prefix="/v1/presets", tags=["presets"], responses=problem_responses(401, 422))


def preset_or_404(ref: str, *loc: str | int) -> Scenario | None:
    """The core's preset lookup (None when `ref` is no `preset:` reference); an unknown
    preset is a missing resource: 404, naming the field at `loc`."""
    try:
        return find_preset(ref)
    except UnknownPreset as exc:
        raise core_problem(exc, *loc, status=404) from None


def _public(name: str) -> PresetPublic:
    scenario = PRESETS[name]
    return PresetPublic(name=name, ref=PRESET_PREFIX + name, sha256=scenario_sha256(scenario), scenario=scenario)


@router.get("", name="list_presets", response_model=list[PresetPublic])
async def list_presets(_owner: CurrentOwner) -> list[PresetPublic]:
    return [_public(name) for name in sorted(PRESETS)]


@router.get("/{name}", name="get_preset", response_model=PresetPublic, responses=problem_responses(404))
async def get_preset(name: str, _owner: CurrentOwner) -> PresetPublic:
    preset_or_404(PRESET_PREFIX + name, "path", "name")
    return _public(name)
