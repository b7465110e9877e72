"""What the recording equipment and the operator make of the true motion.

- a magnetic motion tracker: white noise (about 0.5 mm, 0.1 degree, 0.3 mm on delta), and
  optionally the imperfections of real recordings (slow drift, rare outliers);
- force/torque sensors under each support: the reaction wrench of the contact forces (normal,
  and optionally Coulomb friction: :func:`contact_loads`), an impact spike when a contact forms,
  sensor noise, and optionally a bias per channel (a constant offset and a slow drift of it);
- an operator annotating contact states from video: the right formations, but each change
  time off by up to ``label_shift`` seconds, and too-brief states not noticed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pbd.task.contacts import FREE
from pbd.task.geometry import TaskGeometry


@dataclass(frozen=True)
class SensorModel:
    """Noise and error levels.

    position_noise [m], angle_noise [rad], delta_noise [m]: tracker white noise (1 sigma)
    drift [m]: random-walk tracker drift reached over a demonstration (0 = none)
    outlier_rate: fraction of samples replaced by a gross tracker error (0 = none)
    force_noise [N], moment_noise [N*m]: force sensor noise (1 sigma)
    spike_gain [N*s/m], spike_floor [N], spike_tau [s]: impact spike when a contact forms
    label_shift [s]: largest error of an operator's change time; label_min [s]: shortest
    state an operator notices

    Off by default (the embedded default set is made without them):

    drift_rms [m]: a slow tracker drift of y and z (a random walk smoothed over SLOW seconds)
    scaled to this rms over the samples and both axes (where ``drift`` scales a raw walk's
    peak); 0 = none
    force_bias [N], moment_bias [N*m]: force/torque sensor bias, a constant offset per channel
    per demonstration, of magnitude uniform in [0.5, 1.5] times the value, random sign
    force_bias_drift [N], moment_bias_drift [N*m]: a slow random walk of each channel's bias
    (smoothed over SLOW seconds), scaled to this rms over the demonstration, starting at the
    constant offset
    """

    position_noise: float = 0.0005
    angle_noise: float = np.deg2rad(0.1)
    delta_noise: float = 0.0003
    drift: float = 0.0
    outlier_rate: float = 0.0
    force_noise: float = 0.05
    moment_noise: float = 0.005
    spike_gain: float = 60.0
    spike_floor: float = 1.5
    spike_tau: float = 0.012
    label_shift: float = 0.25
    label_min: float = 0.08
    drift_rms: float = 0.0
    force_bias: float = 0.0
    moment_bias: float = 0.0
    force_bias_drift: float = 0.0
    moment_bias_drift: float = 0.0


def random_walk(n: int, dims: int, rms: float, rng: np.random.Generator, smooth: float = 0.0) -> np.ndarray:
    """A random walk (n, dims) starting at 0, scaled to ``rms`` over all its values (0 if n < 2).

    smooth: with a Gaussian of this many samples (1 sigma) taken over it, a slow walk: nothing
    left of the sample-to-sample steps, only what builds up over seconds (0 = the raw walk)."""
    if n < 2 or rms <= 0:
        return np.zeros((n, dims))
    walk = np.cumsum(rng.normal(size=(n, dims)), axis=0)
    if smooth > 0:
        half = int(np.ceil(3 * smooth))
        kernel = np.exp(-0.5 * (np.arange(-half, half + 1) / smooth) ** 2)
        kernel /= kernel.sum()
        padded = np.concatenate([np.repeat(walk[:1], half, 0), walk, np.repeat(walk[-1:], half, 0)])
        walk = np.column_stack([np.convolve(padded[:, j], kernel, mode="valid") for j in range(dims)])
    walk -= walk[0]
    size = float(np.sqrt(np.mean(walk * walk)))
    return walk * (rms / max(size, 1e-300))


#: time scale [s] (1 sigma of the Gaussian smoothing) of the slow drifts (drift_rms, bias drift)
SLOW = 0.5


def tracker_readings(q: np.ndarray, s: SensorModel, rng: np.random.Generator, rate_hz: float,
                     aux: np.random.Generator | None = None) -> np.ndarray:
    """Measured (y, z, theta, delta) for true configurations q (N, 4).

    aux: the generator of the options that are off by default (``drift_rms``), so that turning
    them on leaves every other draw as it was."""
    n = len(q)
    sigma = np.array([s.position_noise, s.position_noise, s.angle_noise, s.delta_noise])
    out = q + rng.normal(size=(n, 4)) * sigma
    if s.drift > 0 and n > 1:
        walk = np.cumsum(rng.normal(size=(n, 2)), axis=0)
        walk /= max(np.abs(walk).max(), 1e-12)
        out[:, :2] += s.drift * walk
    if s.outlier_rate > 0:
        hit = rng.random(n) < s.outlier_rate
        out[hit, :2] += rng.normal(scale=0.01, size=(hit.sum(), 2))
        out[hit, 2] += rng.normal(scale=0.05, size=hit.sum())
    if s.drift_rms > 0:
        out[:, :2] += random_walk(n, 2, s.drift_rms, aux if aux is not None else np.random.default_rng(0),
                                  smooth=SLOW * rate_hz)
    return out


@dataclass(frozen=True)
class ContactLoad:
    """What one touching contact puts on its support at one sample.

    point: contact point in the task frame [m]; normal: unit direction of the normal force on
    the support (into it); tangent: unit direction along the contact's edge; normal_force [N]
    (>= 0, the contact multiplier); slip [m/s]: velocity of the spindle's material point at the
    contact relative to the (fixed) support, along ``tangent``; tangential [N]: friction force on
    the spindle along ``tangent`` (opposing ``slip``; the support gets minus it).
    """

    contact: object
    point: np.ndarray
    normal: np.ndarray
    tangent: np.ndarray
    normal_force: float
    slip: float
    tangential: float

    @property
    def on_support(self) -> np.ndarray:
        """Force [N] (2,) that the spindle puts on the support here: normal plus friction."""
        return self.normal_force * self.normal - self.tangential * self.tangent


def coulomb(normal_force: float, slip: float, mu: float, slip_speed: float) -> float:
    """Smoothed Coulomb friction [N] on the sliding body along the slip direction:
    -mu f_n tanh(slip / slip_speed), inside the cone |f_t| <= mu f_n and opposing the slip."""
    if mu <= 0 or normal_force <= 0:
        return 0.0
    return -mu * normal_force * float(np.tanh(slip / slip_speed))


def contact_loads(task: TaskGeometry, q: np.ndarray, contacts: list, forces: list, rate_hz: float,
                  mu: float = 0.0, slip_speed: float = 0.005) -> list[list[ContactLoad]]:
    """Per sample, the load of each touching contact (:class:`ContactLoad`).

    q: (N, 4) true configurations; contacts[k], forces[k]: the touching primitive contacts of
    sample k and their normal forces [N] (the quasi-static model's multipliers). The slip is the
    velocity of the spindle's material point at the contact point (central differences of q at
    rate_hz [Hz]) along the contact's edge; the friction is :func:`coulomb` with ``mu`` and
    ``slip_speed`` [m/s] (mu = 0: none).
    """
    n = len(q)
    vel = np.gradient(q, axis=0) * rate_hz if n > 1 else np.zeros_like(q)
    axis = task.head.axis
    out: list[list[ContactLoad]] = []
    for k in range(n):
        c, s_ = np.cos(q[k, 2]), np.sin(q[k, 2])
        r = np.array([[c, -s_], [s_, c]])
        row = []
        for contact, lam in zip(contacts[k], forces[k]):
            sup = task.support(contact.support)
            part = task.part_polygon(contact.part)
            if contact.type == "VE":
                normal = sup.polygon.normals[contact.edge]
                x = task.to_task(q[k], contact.part, part.vertices[[contact.vertex]])[0]
                direction = -normal
                tangent = sup.polygon.edge_directions[contact.edge]
            else:
                x = sup.polygon.vertices[contact.vertex]
                direction = r @ part.normals[contact.edge]
                tangent = r @ part.edge_directions[contact.edge]
            arm = x - q[k, :2]
            v = vel[k, :2] + vel[k, 2] * np.array([-arm[1], arm[0]])
            if contact.part == "head":
                v = v - vel[k, 3] * (r @ axis)
            slip = float(v @ tangent)
            row.append(ContactLoad(contact, x, direction, tangent, float(lam), slip,
                                   coulomb(float(lam), slip, mu, slip_speed)))
        out.append(row)
    return out


def sensor_bias(n: int, rate_hz: float, names: tuple[str, ...], s: SensorModel,
                rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Bias of each wrench channel over n samples: a constant offset (``force_bias``,
    ``moment_bias``: magnitude uniform in [0.5, 1.5] times it, random sign) plus a slow random
    walk (``force_bias_drift``, ``moment_bias_drift`` rms); columns named as the wrench's."""
    out: dict[str, np.ndarray] = {}
    for nm in names:
        for col, size, drift in ((f"f_{nm}_y", s.force_bias, s.force_bias_drift),
                                 (f"f_{nm}_z", s.force_bias, s.force_bias_drift),
                                 (f"m_{nm}_x", s.moment_bias, s.moment_bias_drift)):
            offset = size * rng.uniform(0.5, 1.5) * rng.choice([-1.0, 1.0])
            out[col] = offset + random_walk(n, 1, drift, rng, smooth=SLOW * rate_hz)[:, 0]
    return out


def support_wrenches(task: TaskGeometry, q: np.ndarray, contacts: list, forces: list, rate_hz: float,
                     s: SensorModel, rng: np.random.Generator, loads: list[list[ContactLoad]] | None = None,
                     aux: np.random.Generator | None = None) -> dict[str, np.ndarray]:
    """Reaction wrench under each support: columns f_<name>_y, f_<name>_z [N], m_<name>_x [N*m].

    contacts[k], forces[k]: the touching primitive contacts of sample k and their forces [N].
    loads: the same contacts' :func:`contact_loads`, whose friction is added (None: none).
    aux: the generator of the sensor bias (drawn only when the model has one).
    The moment is about the support's sensor origin, positive about the task x axis.
    """
    n = len(q)
    names = task.support_names
    f = {nm: np.zeros((n, 2)) for nm in names}
    m = {nm: np.zeros(n) for nm in names}
    # contact point and direction of the force on the support, per sample
    events = []  # (sample, support, point, direction) of contacts that just formed
    prev: set = set()
    for k in range(n):
        now = set()
        c, s_ = np.cos(q[k, 2]), np.sin(q[k, 2])
        r = np.array([[c, -s_], [s_, c]])
        for contact, lam in zip(contacts[k], forces[k]):
            sup = task.support(contact.support)
            if contact.type == "VE":
                normal = sup.polygon.normals[contact.edge]
                x = task.to_task(q[k], contact.part, task.part_polygon(contact.part).vertices[[contact.vertex]])[0]
                direction = -normal
            else:
                x = sup.polygon.vertices[contact.vertex]
                direction = r @ task.part_polygon(contact.part).normals[contact.edge]
            force = lam * direction
            f[contact.support][k] += force
            arm = x - sup.sensor_origin
            m[contact.support][k] += arm[0] * force[1] - arm[1] * force[0]
            now.add(contact)
            if contact not in prev:
                events.append((k, contact.support, x, direction))
        prev = now
        if loads is not None:
            for load in loads[k]:
                if load.tangential == 0.0:
                    continue
                sup = task.support(load.contact.support)
                friction = -load.tangential * load.tangent
                f[sup.name][k] += friction
                arm = load.point - sup.sensor_origin
                m[sup.name][k] += arm[0] * friction[1] - arm[1] * friction[0]
    # impact spikes: proportional to how fast the contact closed, decaying quickly
    t_rel = np.arange(n) / rate_hz
    vel = np.gradient(q, axis=0) * rate_hz if n > 1 else np.zeros_like(q)
    for k, sup_name, x, direction in events:
        speed = float(np.linalg.norm(vel[max(k - 1, 0), :2])) + 0.1 * float(abs(vel[max(k - 1, 0), 2]))
        amp = s.spike_floor + s.spike_gain * speed
        rows = slice(k, min(n, k + int(8 * s.spike_tau * rate_hz) + 2))
        shape = amp * np.exp(-(t_rel[rows] - t_rel[k]) / s.spike_tau)
        sup = task.support(sup_name)
        f[sup_name][rows] += shape[:, None] * direction
        arm = x - sup.sensor_origin
        m[sup_name][rows] += shape * (arm[0] * direction[1] - arm[1] * direction[0])
    out: dict[str, np.ndarray] = {}
    for nm in names:
        out[f"f_{nm}_y"] = f[nm][:, 0] + rng.normal(scale=s.force_noise, size=n)
        out[f"f_{nm}_z"] = f[nm][:, 1] + rng.normal(scale=s.force_noise, size=n)
        out[f"m_{nm}_x"] = m[nm] + rng.normal(scale=s.moment_noise, size=n)
    if s.force_bias > 0 or s.moment_bias > 0 or s.force_bias_drift > 0 or s.moment_bias_drift > 0:
        bias = sensor_bias(n, rate_hz, names, s, aux if aux is not None else np.random.default_rng(0))
        for col in out:
            out[col] = out[col] + bias[col]
    return out


def _runs(states: list[str]) -> list[tuple[int, int, str]]:
    runs = []
    start = 0
    for k in range(1, len(states) + 1):
        if k == len(states) or states[k] != states[start]:
            runs.append((start, k, states[start]))
            start = k
    return runs


def operator_labels(t: np.ndarray, states: list[str], s: SensorModel, rng: np.random.Generator) -> list[str]:
    """An operator's annotation of the true states: brief states merged into the one before,
    each change time moved by up to ``label_shift``, order kept."""
    runs = [r for r in _runs(states) if t[min(r[1], len(t) - 1)] - t[r[0]] >= s.label_min or r[0] == 0]
    merged: list[tuple[int, str]] = []
    for start, _, label in runs:
        if merged and merged[-1][1] == label:
            continue
        merged.append((start, label))
    if not merged:
        return [FREE] * len(t)
    starts = [t[st] for st, _ in merged]
    shifted = [starts[0]]
    for ts in starts[1:]:
        moved = ts + rng.uniform(-s.label_shift, s.label_shift)
        shifted.append(max(moved, shifted[-1] + 1.0 / 120.0))
    idx = np.searchsorted(np.array(shifted), t, side="right") - 1
    idx = np.clip(idx, 0, len(merged) - 1)
    return [merged[i][1] for i in idx]
