"""The reference plan of a step: the previous plan shifted by one step (formulation.md §3).

The previous plan is shifted by ``N_E = 1`` step: ``a_1 .. a_{N-1}`` and a last step
with zero acceleration, rolled out again from the *measured* state (so the positions
are those the vehicle can really fly). It seeds the warm start
(:mod:`planner.horizon.warm`), centres the search tube
(:func:`planner.horizon.reach.tube_boxes`) and is what the corridor fallback tracks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from planner.horizon.brake import safe_rollout
from planner.horizon.types import StepInput

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class Reference:
    """A limit-safe plan from the current state: the shifted previous plan or a brake plan."""

    positions: FloatArray
    velocities: FloatArray
    accelerations: FloatArray


def shifted_plan(inp: StepInput) -> Reference | None:
    """The previous plan shifted by one step and rolled out from the measured state."""
    w = inp.warm
    if w is None or w.accelerations.shape[0] == 0:
        return None
    n = inp.options.horizon
    d = inp.dim
    prev = w.accelerations[1:]
    acc = np.zeros((n, d))
    m = min(n, prev.shape[0])
    acc[:m] = prev[:m]
    pos, vel, acc = safe_rollout(inp.position, inp.velocity, acc, inp.limits, inp.options.dt,
                                 inp.floor_z)
    return Reference(pos, vel, acc)
