"""The MuJoCo face model: loads sim/face.xml and exposes its servo joints in degrees.

Each servo of the sim head is a hinge joint driven by a stiff position actuator of the same
name. The actuator stands in for the servo's own inner position loop, so it is tuned to track
its setpoint within a couple of milliseconds — much faster than the servo's time constant,
which animaface.sim.servo models on top of it. Gains come from each joint's actual inertia,
so the tracking is the same for every joint and every profile.

(animaface.sim's __init__ has already picked the GL backend before mujoco is imported here.)
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import resources

import mujoco
import numpy as np

from animaface.controller.profile import HeadProfile
from animaface.controller.errors import ProfileError

log = logging.getLogger(__name__)

MODEL_FILE = "face.xml"
DEFAULT_TIMESTEP_S = 0.001
DEFAULT_TRACKING_LAG_S = 0.002  # at a 1 ms timestep; never below 2 timesteps


@dataclass(frozen=True)
class _Joint:
    """Where one servo's joint and actuator live in the MuJoCo arrays."""

    name: str
    qpos_adr: int
    dof_adr: int
    actuator_id: int


def load_model_xml() -> str:
    """The face MJCF text, read from package data (works from a wheel or a checkout)."""
    return (resources.files("animaface.sim") / MODEL_FILE).read_text(encoding="utf-8")


class FaceModel:
    """The simulated head: MuJoCo model and data, with servo joints addressed by name in degrees.

    With a profile, the actuators' ctrlrange (the joint setpoint limits) comes from the servos'
    min_deg..max_deg, their forcerange from torque_limit_nm, and the joints start at neutral_deg.
    """

    def __init__(
        self,
        profile: HeadProfile | None = None,
        *,
        timestep_s: float = DEFAULT_TIMESTEP_S,
        tracking_lag_s: float | None = None,
    ) -> None:
        if not 0.0005 <= timestep_s <= 0.002:
            raise ValueError(f"timestep_s must be 0.5..2 ms, not {timestep_s * 1e3:g} ms")
        # Critically damped tracking, lag ≈ 2/ω; with explicit stiffness ω·dt must stay well below 2.
        if tracking_lag_s is None:
            tracking_lag_s = max(DEFAULT_TRACKING_LAG_S, 2.0 * timestep_s)
        omega = 2.0 / tracking_lag_s
        if omega * timestep_s > 1.2:
            raise ValueError(
                f"tracking_lag_s {tracking_lag_s * 1e3:g} ms is too short for a {timestep_s * 1e3:g} ms "
                f"timestep; use at least {2.0 * timestep_s / 1.2 * 1e3:.2g} ms"
            )
        self.model = mujoco.MjModel.from_xml_string(load_model_xml())
        self.model.opt.timestep = timestep_s
        self.data = mujoco.MjData(self.model)
        self.tracking_lag_s = tracking_lag_s
        self._joints = self._index_joints()
        self._neutral = {name: 0.0 for name in self._joints}
        if profile is not None:
            self._apply_profile(profile)
        self._tune_gains(omega)
        self._gains = (self.model.actuator_gainprm.copy(), self.model.actuator_biasprm.copy())
        self._torque = {name: True for name in self._joints}
        self.reset()

    def _index_joints(self) -> dict[str, _Joint]:
        m = self.model
        joints: dict[str, _Joint] = {}
        for a in range(m.nu):
            name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_ACTUATOR, a)
            j = int(m.actuator_trnid[a, 0])
            joint_name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j)
            if m.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE or joint_name != name:
                raise ValueError(f"{MODEL_FILE}: actuator {name!r} must drive the hinge joint of the same name")
            joints[name] = _Joint(name, int(m.jnt_qposadr[j]), int(m.jnt_dofadr[j]), a)
        if len(joints) != m.njnt:
            raise ValueError(f"{MODEL_FILE}: every joint needs a position actuator of the same name")
        return joints

    def _apply_profile(self, profile: HeadProfile) -> None:
        m = self.model
        for servo in profile.servos:
            if servo.joint not in self._joints:
                raise ProfileError(
                    f"profile {profile.name!r}: servo {servo.name!r} has no joint {servo.joint!r} in the sim "
                    f"face ({MODEL_FILE}); set its sim_joint to one of: {', '.join(self._joints)}"
                )
            a = self._joints[servo.joint].actuator_id
            m.actuator_ctrlrange[a] = np.deg2rad([servo.min_deg, servo.max_deg])
            m.actuator_ctrllimited[a] = 1
            m.actuator_forcerange[a] = [-servo.torque_limit_nm, servo.torque_limit_nm]
            m.actuator_forcelimited[a] = 1
            self._neutral[servo.joint] = servo.neutral_deg

    def _tune_gains(self, omega: float) -> None:
        """kp = I·ω², kv = 2·I·ω (less the joint's own damping): critically damped, lag ≈ 2/ω."""
        m, d = self.model, self.data
        mujoco.mj_forward(m, d)
        inertia = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, inertia)
        for jt in self._joints.values():
            i_eff = float(inertia[jt.dof_adr, jt.dof_adr])
            kp = i_eff * omega**2
            kv = max(0.0, 2.0 * i_eff * omega - float(m.dof_damping[jt.dof_adr]))
            a = jt.actuator_id
            m.actuator_gainprm[a, 0] = kp
            m.actuator_biasprm[a, :3] = [0.0, -kp, -kv]

    @property
    def joint_names(self) -> tuple[str, ...]:
        """The servo joints, in actuator order."""
        return tuple(self._joints)

    @property
    def timestep_s(self) -> float:
        return float(self.model.opt.timestep)

    @property
    def time_s(self) -> float:
        return float(self.data.time)

    def _joint(self, name: str) -> _Joint:
        try:
            return self._joints[name]
        except KeyError:
            raise KeyError(f"no joint {name!r} in the sim face; joints are: {', '.join(self._joints)}") from None

    def actuator_id(self, name: str) -> int:
        """Index of the joint's actuator in model/data arrays (for fast inner loops)."""
        return self._joint(name).actuator_id

    def joint_deg(self, name: str) -> float:
        """Present joint angle in degrees."""
        return math.degrees(float(self.data.qpos[self._joint(name).qpos_adr]))

    def joint_dps(self, name: str) -> float:
        """Present joint velocity in degrees per second."""
        return math.degrees(float(self.data.qvel[self._joint(name).dof_adr]))

    def actuator_force_nm(self, name: str) -> float:
        """Torque the joint's actuator applies now (0 with torque off)."""
        return float(self.data.actuator_force[self._joint(name).actuator_id])

    def setpoint_range_deg(self, name: str) -> tuple[float, float]:
        """The setpoint limits (the actuator's ctrlrange) in degrees."""
        lo, hi = self.model.actuator_ctrlrange[self._joint(name).actuator_id]
        return math.degrees(float(lo)), math.degrees(float(hi))

    def set_setpoint_deg(self, name: str, deg: float) -> None:
        """Set the joint's position setpoint; clamped to its limits, non-finite values refused."""
        if not math.isfinite(deg):
            raise ValueError(f"setpoint for {name!r} must be finite, not {deg!r}")
        lo, hi = self.setpoint_range_deg(name)
        self.data.ctrl[self._joint(name).actuator_id] = math.radians(min(max(deg, lo), hi))

    def set_torque(self, name: str, enabled: bool) -> None:
        """Enable the joint's actuator or make it produce no force at all (a limp servo)."""
        a = self._joint(name).actuator_id
        gain, bias = self._gains
        self.model.actuator_gainprm[a] = gain[a] if enabled else 0.0
        self.model.actuator_biasprm[a] = bias[a] if enabled else 0.0
        self._torque[name] = enabled
        mujoco.mj_forward(self.model, self.data)  # so actuator_force shows the change at once

    def torque_enabled(self, name: str) -> bool:
        return self._torque[self._joint(name).name]

    def set_pose_deg(self, pose: Mapping[str, float]) -> None:
        """Put joints at these angles at rest, setpoints too (for stills and test set-ups)."""
        for name, deg in pose.items():
            jt = self._joint(name)
            self.data.qpos[jt.qpos_adr] = math.radians(deg)
            self.data.qvel[jt.dof_adr] = 0.0
            self.set_setpoint_deg(name, deg)
        mujoco.mj_forward(self.model, self.data)

    def reset(self) -> None:
        """Time 0, every joint at rest at its neutral angle."""
        mujoco.mj_resetData(self.model, self.data)
        self.set_pose_deg(self._neutral)

    def step(self, n: int = 1) -> None:
        """Advance the physics by n timesteps with the present setpoints."""
        mujoco.mj_step(self.model, self.data, nstep=n)

    def site_pos_m(self, site: str) -> np.ndarray:
        """World position of a named site, in metres (a copy)."""
        return self.data.site(site).xpos.copy()

    def lip_aperture_mm(self) -> float:
        """How open the lips are: the vertical gap from the lower lip's top to the upper lip's bottom.

        Signed: 0 when the lips just touch (as at neutral), negative when they press together,
        so a closure can be told from a near-closure.
        """
        upper = self.data.site("lip_upper_mid").xpos
        lower = self.data.site("lip_lower_mid").xpos
        return float((upper[2] - lower[2]) * 1000.0)

    def mouth_width_mm(self) -> float:
        """Distance between the two mouth corners."""
        gap = self.data.site("corner_left").xpos - self.data.site("corner_right").xpos
        return float(np.linalg.norm(gap) * 1000.0)
