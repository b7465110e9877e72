"""The demonstration simulator: a person showing the spindle assembly, with ground truth.

Pipeline for one demonstration:

1. a strategy (:mod:`pbd.sim.strategies`) gives the hand's commanded configuration at the
   simulation rate, with the deliberately injected suboptimal phases marked;
2. a slight physiological tremor is added to the command;
3. the quasi-static contact model (:mod:`pbd.sim.quasistatic`) gives the true configuration,
   its contacts and their forces;
4. sensors (:mod:`pbd.sim.sensors`) give what a magnetic tracker, the supports' force
   sensors and an operator watching the video would have recorded.

Friction (``SimulatorConfig.friction`` > 0) is in the support wrenches: each touching contact
carries, besides its normal force (the quasi-static model's multiplier), a smoothed Coulomb
force along its edge opposing the contact's slip (:func:`pbd.sim.sensors.contact_loads`). The
motion is the frictionless model's: the friction's generalized force on (y, z, theta) is taken up
by the hand (the teacher pushes that much harder along the slide: a command shifted by
K^-1 F_friction, under a millimetre, gives exactly this motion with these normal forces); only
the head's spring does not feel the friction along the head's axis.

Named sets with these options (and other holders, teachers and sensor models) are in
:mod:`pbd.sim.variants`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from pbd.errors import SimulationError
from pbd.io.demo import Demonstration, truth_geometry
from pbd.sim.features import task_features
from pbd.sim.quasistatic import GripModel, QuasiStaticContact
from pbd.sim.sensors import (ContactLoad, SensorModel, contact_loads, operator_labels, support_wrenches,
                             tracker_readings)
from pbd.sim.strategies import strategy_plan
from pbd.task.contacts import formation_label
from pbd.task.geometry import TaskGeometry

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SimulatorConfig:
    """rate_hz: output sample rate [Hz]; tremor: hand tremor amplitude (y, z [m], theta [rad]);
    round_off_probe: every command scaled by 1 + round_off_probe * N(0, 1) from a generator of its
    own (``probe_seed``), to show that no result hinges on rounding (another CPU or BLAS kernel
    changes the last bits; tools/eval_reproduction.py); 0 = none.

    Off by default (the embedded default set is made without them):

    friction: Coulomb friction coefficient mu of every contact (0 = frictionless supports);
    slip_speed [m/s]: the slip speed over which friction is smoothed (tanh(slip / slip_speed))
    strategies: names of the teaching strategies (:data:`pbd.sim.strategies.STRATEGY_BY_NAME`)
    taken in turn by demonstration number; empty = :data:`pbd.sim.strategies.STRATEGIES`
    """

    rate_hz: float = 120.0
    tremor: tuple[float, float, float] = (0.00015, 0.00015, 0.0015)
    grip: GripModel = field(default_factory=GripModel)
    sensors: SensorModel = field(default_factory=SensorModel)
    round_off_probe: float = 0.0
    probe_seed: int = 0
    friction: float = 0.0
    slip_speed: float = 0.005
    strategies: tuple[str, ...] = ()


class SimTrace(NamedTuple):
    """What a simulation knows beyond the recording: per sample the commanded configuration, the
    touching contacts, their normal forces [N] and loads (with friction, :class:`ContactLoad`);
    the strategy's phases as (name, first sample, end sample)."""

    command: np.ndarray
    contacts: list
    forces: list
    loads: list[list[ContactLoad]]
    phases: list[tuple[str, int, int]]


def _tremor(n: int, rate_hz: float, amp, rng: np.random.Generator) -> np.ndarray:
    """Band-limited (about 2-8 Hz) tremor, (n, 4), zero on delta."""
    out = np.zeros((n, 4))
    t = np.arange(n) / rate_hz
    for j, a in enumerate(amp):
        f = rng.uniform(2.0, 8.0, size=4)
        ph = rng.uniform(0, 2 * np.pi, size=4)
        out[:, j] = a / 2 * np.sin(2 * np.pi * f[None, :] * t[:, None] + ph[None, :]).sum(axis=1)
    return out


def simulate_demo(task: TaskGeometry, index: int, seed: int, config: SimulatorConfig | None = None,
                  name: str | None = None) -> Demonstration:
    """Simulate demonstration number ``index`` of a set made with ``seed``.

    Deterministic for (task, index, seed, config). Raises SimulationError if the strategy
    cannot be carried out on this geometry.
    """
    return simulate_trace(task, index, seed, config, name)[0]


def simulate_trace(task: TaskGeometry, index: int, seed: int, config: SimulatorConfig | None = None,
                   name: str | None = None) -> tuple[Demonstration, SimTrace]:
    """:func:`simulate_demo`, with the simulation's own record of contacts and forces."""
    cfg = config or SimulatorConfig()
    rng = np.random.default_rng([seed, index])
    # draws of the options that are off by default come from a generator of their own, so that
    # the default set stays what it was and an option changes nothing but itself
    aux = np.random.default_rng([seed, index, 1])
    feat = task_features(task)
    plan = strategy_plan(index, feat, rng, cfg.strategies)
    t, cmd, noise = plan.sample(cfg.rate_hz)
    # tremor fades in after the start and out as the hand lets go in the final phase
    release = t[-1] - plan.phases[-1].duration
    envelope = np.clip(t / 0.3, 0, 1) * np.clip((release - t) / 0.3, 0, 1)
    cmd = cmd + _tremor(len(t), cfg.rate_hz, cfg.tremor, rng) * envelope[:, None]
    if cfg.round_off_probe:
        probe = np.random.default_rng([cfg.probe_seed, seed, index])
        cmd = cmd * (1 + cfg.round_off_probe * probe.standard_normal(cmd.shape))
    if any(p.pin is not None for p in plan.phases):
        cmd = plan.hold_pins(t, cmd)  # a pivoting hand's tremor turns the spindle about the pivot
    model = QuasiStaticContact(task, cfg.grip)
    n = len(t)
    q = np.empty((n, 4))
    states: list[str] = []
    contacts, forces = [], []
    current = cmd[0].copy()
    current[3] = 0.0
    for k in range(n):
        try:
            st = model.project(current, cmd[k])
        except SimulationError as exc:
            raise SimulationError(f"demo {index} ({plan.name}) at t = {t[k]:.3f} s: {exc}") from None
        current = st.q
        q[k] = current
        contacts.append(st.contacts)
        forces.append(st.forces)
        states.append(formation_label(st.contacts))
    loads = contact_loads(task, q, contacts, forces, cfg.rate_hz, cfg.friction, cfg.slip_speed)
    wrench = support_wrenches(task, q, contacts, forces, cfg.rate_hz, cfg.sensors, rng,
                              loads if cfg.friction > 0 else None, aux)
    measured = tracker_readings(q, cfg.sensors, rng, cfg.rate_hz, aux)
    labels = operator_labels(t, states, cfg.sensors, rng)
    demo = Demonstration(
        name=name or f"demo{index + 1}",
        t=t,
        q=measured,
        wrench=wrench,
        label=labels,
        true_q=q,
        true_state=states,
        true_noise=noise.astype(int),
        rate_hz=cfg.rate_hz,
        source="simulator",
        seed=seed,
        truth_geometry=truth_geometry(task),
        meta={"task": task.name, "strategy": plan.name, "demo_index": index},
    )
    log.info("simulated %s (%s): %d samples, %.1f s", demo.name, plan.name, n, t[-1])
    return demo, SimTrace(cmd, contacts, forces, loads, plan.phase_rows(t))
