"""One module per call kind -- ``plan``, ``imagine``, ``surprise`` -- each with its request and
answer schemas, its work item, and its handler in LitServe's shape: ``decode`` (a validated body
-> checked, typed work, errors naming the request's field, before anything is queued),
``predict`` (a batch of one kind's work -> the engine's results), ``encode`` (the results -> the
answer's JSON). ``common`` holds what they share (scenes, actions, editing options, field
errors). Decoding and encoding need the model's description alone (``model_core.ModelSpec``),
not its weights. The HTTP routes, the model runner (and so the Ray replicas) and the one-shot
CLI all go through ``HANDLERS``, so a call kind's rules live in its module once."""

from __future__ import annotations

from .imagine import ImagineHandler
from .plan import PlanHandler
from .surprise import SurpriseHandler

Handler = PlanHandler | ImagineHandler | SurpriseHandler
HANDLERS: dict[str, Handler] = {h.kind: h for h in (PlanHandler(), ImagineHandler(), SurpriseHandler())}

__all__ = ["HANDLERS", "Handler", "ImagineHandler", "PlanHandler", "SurpriseHandler"]
