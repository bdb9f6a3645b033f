"""``dwam serve --ray``: a local Ray instance bound to 127.0.0.1 (node, Serve proxy; no dashboard)
and the Serve application on it, until SIGTERM or SIGINT."""

from __future__ import annotations

import logging
import os
import signal
import sys
import threading

# Ray resolves 127.0.0.1 to the machine's network address (and binds its servers there) unless
# this is set before it is first imported: then the node, its agents and every gRPC server bind
# 127.0.0.1 only. A local instance is all this module starts.
if "ray" not in sys.modules:
    os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")

import ray  # noqa: E402
from ray import serve  # noqa: E402

from ..settings import Settings  # noqa: E402
from .app import APP_NAME, build_app  # noqa: E402

log = logging.getLogger("dwam.ray")


def start_local(settings: Settings, replicas: int, threads_per_replica: int | None = None) -> None:
    """Ray on this machine only, and the app on it; returns once the app answers."""
    if os.environ.get("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER") != "0":
        raise RuntimeError("import service.ray.launch before ray, so that Ray binds 127.0.0.1 only")
    ray.init(
        _node_ip_address="127.0.0.1",
        include_dashboard=False,
        num_cpus=os.cpu_count(),
        log_to_driver=False,
        configure_logging=False,
    )
    serve.start(http_options={"host": settings.host, "port": settings.port}, logging_config={"log_level": "WARNING"})
    serve.run(build_app(settings, replicas, threads_per_replica), name=APP_NAME, route_prefix="/", blocking=False)


def stop_local() -> None:
    serve.shutdown()
    ray.shutdown()


def serve_on_ray(settings: Settings, replicas: int, threads_per_replica: int | None = None) -> int:
    start_local(settings, replicas, threads_per_replica)
    log.info("serving on Ray: http://%s:%d with %d model replica(s)", settings.host, settings.port, replicas)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    stop.wait()
    log.info("shutting down: the replicas finish their work (graceful_shutdown_timeout_s)")
    stop_local()
    return 0
