"""The conventions every layer shares: headings and actions.

A leaf module (numpy only, no project imports), so that scenes, audio, envs and models can all
import it without import cycles, and a convention is stated once instead of in each of them.

* Heading ``h`` in {0,1,2,3} faces the unit vector ``(cos(h*pi/2), sin(h*pi/2))`` in the scenes'
  (x east, y north) frame: 0 = east, 1 = north, 2 = west, 3 = south, counter-clockwise.
* Actions are SoundSpaces' four: STOP, MoveForward, TurnLeft, TurnRight. TurnLeft is
  counter-clockwise (``h + TURN_LEFT mod 4``), TurnRight clockwise (``h + TURN_RIGHT mod 4``),
  by 90 degrees on the grid.
"""

from __future__ import annotations

import numpy as np

NUM_HEADINGS = 4
HEADING_NAMES = ("E", "N", "W", "S")
# Unit grid steps (x, y) per heading, in heading order: east, north, west, south. Read-only, as it
# is shared by every importer.
HEADING_STEPS = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]], dtype=np.int64)
HEADING_STEPS.setflags(write=False)

STOP, FORWARD, LEFT, RIGHT = 0, 1, 2, 3
NUM_ACTIONS = 4
ACTION_NAMES = ("STOP", "FORWARD", "LEFT", "RIGHT")

# Heading offsets, added mod NUM_HEADINGS: what LEFT and RIGHT do to the heading, and the heading
# that faces back (the reverse of a move: ``neighbors[neighbors[n, h], h + TURN_BACK] == n``).
TURN_LEFT = 1
TURN_RIGHT = NUM_HEADINGS - 1  # -1 mod 4, kept non-negative so that ``%`` and table lookups agree
TURN_BACK = NUM_HEADINGS // 2
