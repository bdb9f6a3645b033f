"""The simulator's process stays stoppable: after highway-env has rendered a frame, SIGTERM ends it."""

import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

RENDER_THEN_WAIT = """
import time
from training.sim.env import SCENARIOS, make_env
env, _ = make_env(next(iter(SCENARIOS)))
env.reset(seed=0)
assert env.render().any()
print("rendered", flush=True)
time.sleep(60)
"""


def test_sigterm_stops_a_process_that_has_rendered():
    proc = subprocess.Popen([sys.executable, "-c", RENDER_THEN_WAIT], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "rendered"
        proc.send_signal(signal.SIGTERM)
        t = time.monotonic()
        assert proc.wait(timeout=10) == -signal.SIGTERM
        assert time.monotonic() - t < 10
    finally:
        proc.kill()
        proc.wait()
