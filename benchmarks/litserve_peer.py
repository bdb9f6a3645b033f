"""The peer for benchmarks/service.py: a plain LitServe wrapper of our own engine, as a user would
write it -- decode a plan request with the service's schema and conversion, ``engine.plan`` on the
batch, encode with the service's answer code; dynamic batching up to 32 with a 5 ms timeout, one
worker.

    python benchmarks/litserve_peer.py --checkpoint checkpoints/default --port 8100
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import litserve as ls

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from model_core import load_checkpoint  # noqa: E402
from service.calls.common import to_scene  # noqa: E402
from service.calls.plan import PlanRequest, plan_options, plan_result_out  # noqa: E402
from service.settings import Settings  # noqa: E402


class PlanAPI(ls.LitAPI):
    def __init__(self, checkpoint: str, **kw) -> None:
        super().__init__(**kw)
        self.checkpoint = checkpoint

    def setup(self, device) -> None:
        self.engine = load_checkpoint(self.checkpoint)
        self.max_pixels = Settings().max_image_pixels

    def decode_request(self, request):
        body = PlanRequest.model_validate(request)
        scene = to_scene(body.all_scenes()[0], "body.scene", self.engine, self.max_pixels)
        return scene, plan_options(body.options, body.include), body.include

    def predict(self, batch):
        results = self.engine.plan([b[0] for b in batch], [b[1] for b in batch])
        return [(r, b[2]) for r, b in zip(results, batch, strict=True)]

    def encode_response(self, output):
        result, include = output
        return {"results": [plan_result_out(self.engine, result, include)]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default=str(ROOT / "checkpoints" / "default"))
    ap.add_argument("--port", type=int, default=8100)
    args = ap.parse_args()
    api = PlanAPI(args.checkpoint, max_batch_size=32, batch_timeout=0.005, api_path="/v1/plan")
    server = ls.LitServer(api, accelerator="cpu", workers_per_device=1, healthcheck_path="/readyz")
    server.run(host="127.0.0.1", port=args.port, generate_client_file=False, log_level="warning")


if __name__ == "__main__":
    main()
