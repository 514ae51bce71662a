"""The quadrotor's low-level controller: a commanded acceleration in, four rotor thrusts out.

The env's action is an acceleration command for a double integrator. The drone realises it by
tracking a reference trajectory, ``(p_ref, v_ref)``, that integrates the command exactly:

1. position loop: ``a_des = a_cmd + kp (p_ref - p) + kd (v_ref - v)``;
2. thrust vector ``F = m (a_des + g e_z)``; the desired body z axis is ``F / |F|`` (yaw held at
   0) and the collective thrust is ``F`` projected on the current body z axis;
3. attitude loop on SO(3) (Lee, Leok and McClamroch, 2010):
   ``tau = J (-k_R e_R - k_w w) + w x J w``, with ``k_R = omega^2`` and ``k_w = 2 zeta omega``;
4. mixer: the 4x4 allocation of the X layout inverted; where a rotor would leave
   [0, max_thrust] the torques are scaled down (tilt first, yaw with the room left) instead of
   clipping rotors one by one, which under saturation tilts the drone the wrong way.

The rotors are MuJoCo actuators with a 20 ms first-order lag (the model's ``dyntype="filter"``):
the controller commands them, it does not set thrust directly.

Everything is batched numpy in float64 (MuJoCo's state arrays): one call serves all N drones,
and the same function driven one drone at a time is the benchmark's Python-loop baseline.
The drone's physical parameters are read from the MJCF model, so the model is their one source.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

FloatArray = np.ndarray

ROTORS = ("rotor0", "rotor1", "rotor2", "rotor3")


@dataclass(frozen=True)
class QuadrotorParams:
    """Mass properties and rotor layout of the drone, as the MJCF model defines them."""

    mass: float
    inertia: FloatArray  # (3,) principal moments, body frame
    rotor_xy: FloatArray  # (4, 2) rotor positions in the body frame
    yaw_moment: FloatArray  # (4,) yaw torque per newton of thrust, per rotor
    max_thrust: float  # per rotor, N
    gravity: float

    @classmethod
    def from_model(cls, model: mujoco.MjModel) -> QuadrotorParams:
        body = model.body("drone")
        gear = np.stack([model.actuator(name).gear for name in ROTORS])
        rotor_xy = np.stack([model.site(name).pos[:2] for name in ROTORS])
        return cls(
            mass=float(body.mass[0]),
            inertia=np.array(body.inertia, dtype=np.float64),
            rotor_xy=rotor_xy.astype(np.float64),
            yaw_moment=gear[:, 5].astype(np.float64),
            max_thrust=float(model.actuator(ROTORS[0]).ctrlrange[1]),
            gravity=float(-model.opt.gravity[2]),
        )

    @property
    def hover_thrust(self) -> float:
        """Per-rotor thrust that holds the drone still."""
        return self.mass * self.gravity / len(ROTORS)


@dataclass(frozen=True)
class TrackingGains:
    """Position PD gains (1/s^2, 1/s) and the attitude loop's natural frequency and damping.

    Tuned for the smallest worst-case tracking error over the actuator box's worst command
    sequences (per-axis bang-bang at periods of 1-8 steps, uniform, random and held corners):
    22 mm. A faster attitude loop saturates the rotors' torque authority and does worse.
    """

    kp: float = 36.0
    kd: float = 12.0
    attitude_frequency: float = 25.0
    attitude_damping: float = 0.9


class TrackingController:
    """Batched reference-tracking controller; see the module docstring."""

    def __init__(self, params: QuadrotorParams, gains: TrackingGains | None = None):
        self.params = params
        self.gains = gains or TrackingGains()
        x, y = params.rotor_xy[:, 0], params.rotor_xy[:, 1]
        # [T, tau_x, tau_y, tau_z] = allocation @ f: a thrust f_i along body z at (x_i, y_i)
        # gives the torque (y_i f_i, -x_i f_i) and the rotor's yaw reaction.
        allocation = np.stack([np.ones(4), y, -x, params.yaw_moment])
        mixer = np.linalg.inv(allocation)
        self._per_thrust = mixer[:, 0]  # (4,) rotor thrusts per newton of collective
        self._torque_mix_t = mixer[:, 1:].T.copy()  # (3, 4) rotor thrusts per torque
        self._k_r = self.gains.attitude_frequency**2
        self._k_w = 2.0 * self.gains.attitude_damping * self.gains.attitude_frequency

    def __call__(
        self,
        qpos: FloatArray,
        qvel: FloatArray,
        p_ref: FloatArray,
        v_ref: FloatArray,
        a_ref: FloatArray,
    ) -> FloatArray:
        """Rotor thrusts (n, 4) for drones in free-joint state ``qpos`` (n, 7), ``qvel`` (n, 6)
        tracking ``p_ref``, ``v_ref`` with feed-forward acceleration ``a_ref`` (each (n, 3)).

        Written per component on (n,) columns: a few dozen numpy calls whatever n is, so the
        one-drone calls of the baseline loop are as lean as numpy allows.
        """
        p, g = self.params, self.gains
        rot = quaternion_to_matrix(qpos[:, 3:7])
        a_des = a_ref + g.kp * (p_ref - qpos[:, 0:3]) + g.kd * (v_ref - qvel[:, 0:3])
        fx, fy, fz = p.mass * a_des[:, 0], p.mass * a_des[:, 1], p.mass * (a_des[:, 2] + p.gravity)
        norm = np.sqrt(fx * fx + fy * fy + fz * fz)
        b3 = (fx / norm, fy / norm, fz / norm)
        # b2 = b3 x e_x (yaw held at 0), normalised; b1 = b2 x b3.
        side = np.sqrt(b3[1] * b3[1] + b3[2] * b3[2])
        b2 = (np.zeros_like(side), b3[2] / side, -b3[1] / side)
        b1 = (b2[1] * b3[2] - b2[2] * b3[1], b2[2] * b3[0], -b2[1] * b3[0])
        col = [rot[:, :, k] for k in range(3)]  # the body axes in the world frame

        def dot(u: tuple[FloatArray, ...], v: FloatArray) -> FloatArray:
            out: FloatArray = u[0] * v[:, 0] + u[1] * v[:, 1] + u[2] * v[:, 2]
            return out

        # e_R = vee(R_d^T R - R^T R_d) / 2, with (R_d^T R)_ik = b_i . col_k
        e_r = 0.5 * np.stack(
            [
                dot(b3, col[1]) - dot(b2, col[2]),
                dot(b1, col[2]) - dot(b3, col[0]),
                dot(b2, col[0]) - dot(b1, col[1]),
            ],
            axis=1,
        )
        omega = qvel[:, 3:6]  # body frame (MuJoCo's free joint)
        j_omega = p.inertia * omega
        gyro = np.stack(
            [
                omega[:, 1] * j_omega[:, 2] - omega[:, 2] * j_omega[:, 1],
                omega[:, 2] * j_omega[:, 0] - omega[:, 0] * j_omega[:, 2],
                omega[:, 0] * j_omega[:, 1] - omega[:, 1] * j_omega[:, 0],
            ],
            axis=1,
        )
        torque = p.inertia * (-self._k_r * e_r - self._k_w * omega) + gyro
        thrust = fx * col[2][:, 0] + fy * col[2][:, 1] + fz * col[2][:, 2]
        return self._mix(thrust, torque)

    def _mix(self, thrust: FloatArray, torque: FloatArray) -> FloatArray:
        """Rotor thrusts for a collective ``thrust`` (n,) and body ``torque`` (n, 3).

        Where rotors would leave [0, max_thrust], torques are scaled down rather than clipped
        per rotor, roll and pitch first and yaw with what room is left: the collective and the
        tilt torque's direction are kept, so saturation slows the attitude response without
        tilting the drone the wrong way.
        """
        top = self.params.max_thrust
        rotors = np.minimum(np.maximum(thrust[:, None] * self._per_thrust, 0.0), top)
        tilt = torque[:, 0:2] @ self._torque_mix_t[0:2]
        for part in (tilt, torque[:, 2:3] * self._torque_mix_t[2]):
            # how far each rotor can move in the part's direction, per unit of the part
            limit = np.where(part > 0, top - rotors, rotors)
            room = np.divide(limit, np.abs(part), out=np.full_like(part, np.inf), where=part != 0)
            rotors = rotors + np.minimum(room.min(axis=1, keepdims=True), 1.0) * part
        out: FloatArray = np.minimum(np.maximum(rotors, 0.0), top)  # rounding
        return out


def quaternion_to_matrix(quat: FloatArray) -> FloatArray:
    """(n, 3, 3) rotation matrices (body to world) of unit quaternions (n, 4), MuJoCo's w-x-y-z
    order."""
    w, x, y, z = quat[:, 0], quat[:, 1], quat[:, 2], quat[:, 3]
    rot = np.empty((quat.shape[0], 3, 3))
    rot[:, 0, 0] = 1.0 - 2.0 * (y * y + z * z)
    rot[:, 0, 1] = 2.0 * (x * y - w * z)
    rot[:, 0, 2] = 2.0 * (x * z + w * y)
    rot[:, 1, 0] = 2.0 * (x * y + w * z)
    rot[:, 1, 1] = 1.0 - 2.0 * (x * x + z * z)
    rot[:, 1, 2] = 2.0 * (y * z - w * x)
    rot[:, 2, 0] = 2.0 * (x * z - w * y)
    rot[:, 2, 1] = 2.0 * (y * z + w * x)
    rot[:, 2, 2] = 1.0 - 2.0 * (x * x + y * y)
    return rot
