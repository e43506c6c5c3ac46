"""Named access to the generated scene: ids, joint slices and contact classification."""

from __future__ import annotations

import mujoco
import numpy as np

from armdata.sim.scene import FINGER_OPEN, HOME_Q, SceneSpec, build_xml


class ArmPhysics:
    """A compiled scene plus the ids the envs, experts and viewer need."""

    def __init__(self, arm: str, physics_dt: float, spec: SceneSpec):
        self.arm = arm
        self.spec = spec
        self.xml = build_xml(arm, physics_dt, spec)
        self.model = mujoco.MjModel.from_xml_string(self.xml)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.n_joints = 6
        self.joint_ids = np.array([m.joint(f"j{i + 1}").id for i in range(6)])
        self.qpos_idx = m.jnt_qposadr[self.joint_ids]
        self.dof_idx = m.jnt_dofadr[self.joint_ids]
        self.finger_qpos = m.jnt_qposadr[m.joint("finger_left").id]
        self.joint_low, self.joint_high = m.jnt_range[self.joint_ids].T.copy()
        self.tcp = m.site("tcp").id
        self.flange = m.site("flange").id
        self.home_q = np.array(HOME_Q[arm])
        self.finger_open = FINGER_OPEN
        self.key_home = m.key("home").id
        self.obstacle_bodies = [m.body(f"obstacle{k}").id for k in range(spec.n_obstacles)]
        self.obstacle_mocap = np.array([m.body_mocapid[b] for b in self.obstacle_bodies], dtype=int)
        self.obstacle_geoms = np.array([m.geom(f"obstacle{k}").id for k in range(spec.n_obstacles)], dtype=int)
        self.target_mocap = np.array([m.body_mocapid[m.body(f"target{k}").id] for k in range(spec.n_targets)],
                                     dtype=int)
        self.target_geoms = np.array([m.geom(f"target{k}").id for k in range(spec.n_targets)], dtype=int)
        self.object_body = m.body("object").id if spec.object_size > 0 else -1
        self.object_qpos = m.jnt_qposadr[m.joint("object").id] if spec.object_size > 0 else -1
        self.object_geom = m.geom("object").id if spec.object_size > 0 else -1
        arm_bodies = {m.body(f"link{i + 1}").id for i in range(6)} | {
            m.body(n).id for n in ("gripper", "finger_left", "finger_right")}
        self.pad_geoms = {m.geom("pad_left").id, m.geom("pad_right").id}
        self.is_arm_geom = np.array([m.geom_bodyid[g] in arm_bodies for g in range(m.ngeom)])
        self.is_obstacle_geom = np.zeros(m.ngeom, bool)
        self.is_obstacle_geom[self.obstacle_geoms] = True
        self.world_geoms = {m.geom("table").id, m.geom("base").id}

    def reset_home(self) -> None:
        mujoco.mj_resetDataKeyframe(self.model, self.data, self.key_home)
        mujoco.mj_forward(self.model, self.data)

    @property
    def q(self) -> np.ndarray:
        return self.data.qpos[self.qpos_idx].copy()

    def contacts(self, data: mujoco.MjData | None = None) -> dict[str, bool]:
        """Classify current contacts: arm-obstacle, arm-world (table/base), arm-arm (self), arm-object."""
        d = self.data if data is None else data
        out = {"obstacle": False, "world": False, "self": False, "object": False}
        if d.ncon == 0:
            return out
        g = d.contact.geom[: d.ncon]  # (ncon, 2)
        arm = self.is_arm_geom[g]
        obs = self.is_obstacle_geom[g]
        out["obstacle"] = bool(np.any((arm[:, 0] & obs[:, 1]) | (arm[:, 1] & obs[:, 0])))
        both_arm = arm[:, 0] & arm[:, 1]
        out["self"] = bool(np.any(both_arm))
        for (g1, g2), a1, a2 in zip(g, arm[:, 0], arm[:, 1]):
            if a1 != a2:
                other, own = (g2, g1) if a1 else (g1, g2)
                if other in self.world_geoms:
                    out["world"] = True
                elif other == self.object_geom and own not in self.pad_geoms:
                    out["object"] = True
        return out

    def config_collides(self, q: np.ndarray, data: mujoco.MjData, obstacles: bool = True) -> bool:
        """Whether arm configuration q touches the world, itself or (optionally) the obstacles, in `data`."""
        data.qpos[self.qpos_idx] = q
        data.qpos[self.finger_qpos: self.finger_qpos + 2] = self.finger_open
        mujoco.mj_kinematics(self.model, data)
        mujoco.mj_collision(self.model, data)
        c = self.contacts(data)
        return c["world"] or c["self"] or (obstacles and c["obstacle"])
