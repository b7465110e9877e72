"""The controlled stop (IEC 60204-1 category 1): from the last commanded state, Ruckig's
velocity interface brings every joint to rest within its acceleration and jerk limits, one
sample per cycle (the community Ruckig's online update; no waypoints, no cloud)."""

from __future__ import annotations

import numpy as np
from ruckig import ControlInterface, InputParameter, OutputParameter, Result, Ruckig


class StopRamp:
    """q, v, a: the commanded position [joint units], velocity [/s] and acceleration [/s^2] when
    the stop begins; acceleration, jerk: per-joint limits; dt: the cycle [s]."""

    def __init__(self, q, v, a, acceleration, jerk, dt: float):
        n = len(q)
        self.otg = Ruckig(n, dt)
        self.inp = InputParameter(n)
        self.out = OutputParameter(n)
        self.inp.control_interface = ControlInterface.Velocity
        self.inp.current_position = list(map(float, q))
        a_lim = np.asarray(acceleration, dtype=float)
        self.inp.current_velocity = list(map(float, v))
        self.inp.current_acceleration = list(map(float, np.clip(a, -a_lim, a_lim)))
        self.inp.target_velocity = [0.0] * n
        self.inp.target_acceleration = [0.0] * n
        self.inp.max_velocity = [1e6] * n
        self.inp.max_acceleration = list(map(float, a_lim))
        self.inp.max_jerk = list(map(float, jerk))
        self.done = False
        self.position = np.asarray(q, dtype=float)

    def step(self) -> np.ndarray:
        """The next cycle's setpoint; after rest, the rest position again."""
        if self.done:
            return self.position
        res = self.otg.update(self.inp, self.out)
        self.position = np.array(self.out.new_position)
        if res == Result.Finished:
            self.done = True
        elif res != Result.Working:
            # Should not happen with consistent limits; stop where we are rather than guess.
            self.done = True
            return self.position
        self.out.pass_to_input(self.inp)
        return self.position
