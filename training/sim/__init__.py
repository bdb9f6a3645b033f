"""highway-env as this project drives it, one home for the simulator.

- ``env``: the scenarios, ``make_env``, the headless camera, the drivable area;
- ``record``: the simulator recorded as a log (``LogRows``, ``log_meta``);
- ``expert``: the IDM + MOBIL expert at the ego's wheel, pushes, the route, the expert's future;
- ``driver``: the closed loop (``drive``), its plan-following controller and policies;
- ``forks``: forks of the simulator (``ForkRecorder``, ``offset_log``);
- ``rollout``: a plan driven from a snapshot of the simulator, then the expert (``drive_plan``): what the
  closed loop makes of a candidate.

The data commands (``collect``, ``dagger``, ``offsets``), the evaluation and post-training
(``grpo``) are thin modules over these.
"""
