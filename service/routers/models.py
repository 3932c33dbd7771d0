"""``GET /models``: what is loaded, how long it trained and how well it measured."""

from __future__ import annotations

from fastapi import APIRouter

from service.deps import ServiceDep
from service.errors import responses
from service.registry import model_info
from service.schemas import ModelInfo, ModelsResponse

router = APIRouter(tags=["models"])


@router.get("/models", response_model=ModelsResponse, responses=responses(401, 503))
async def list_models(state: ServiceDep) -> ModelsResponse:
    registry = state.registry
    return ModelsResponse(models=[ModelInfo(**model_info(name, policy))
                                  for name, policy in sorted(registry.models.items())],
                          primitives=registry.primitives, unresolved=registry.unresolved,
                          tilted=registry.tilted, handover=registry.handover,
                          sequence_table=registry.sequence_table_info())
