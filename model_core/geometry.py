"""The rules a 4 s plan is judged by, in one place: the ego's box, the margins of the ranking of
candidates, the time-to-collision horizons. ``training.scoring`` judges the logs' scenes with them
(numpy, float64, exact); ``scene_head`` judges the served decisions against what the frames show
(torch, lean). Ego frame: x forward, y left, metres; poses every 0.1 s from 0.1 to 4.0 s."""

from __future__ import annotations

EGO_LENGTH, EGO_WIDTH = 5.0, 2.0  # highway-env's car, the ego's and the others'
DT = 0.1
TTC_HORIZONS_S = (0.2, 0.4, 0.6, 0.8, 1.0)
# The ranking of candidates for a policy that replans every 0.5 s (the oracle's): what the closed
# loop punishes, graded where PDMS is all-or-nothing.
ROAD_MARGIN_M = 1.5  # the car's centre and the points this far to either side of it on the road
COLLISION_MARGIN_M = (0.5, 0.3)  # the ego box grown by this much ahead and behind, to either side
PDMS_WEIGHTS = {"ep": 5.0, "ttc": 5.0, "c": 2.0}  # PDMS = NC * DAC * (5 EP + 5 TTC + 2 C) / 12
