"""The arm's scene rebuilt from an env config, and the per-frame pose of everything in it.

A dataset stores the full simulator state of every frame (`sim.qpos`, `sim.mocap_pos`) and, in meta/armdata.json,
the env config that built the scene. `ArmScene` compiles the same MJCF (through `armdata.envs.make_env`, so it is
the scene the episode ran in), and `ArmScene.poses` replays an episode through `mj_kinematics`: per frame, the pose
of every body that carries geometry, the TCP position and the positions of the mocap spheres (obstacles, targets).
No rerun here: this module is plain MuJoCo and numpy, so it is tested without the viewer stack.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from armdata.config import EnvConfig

# MuJoCo geom types we draw, by the rerun primitive that draws them
_KIND = {
    int(mujoco.mjtGeom.mjGEOM_CAPSULE): "capsule",
    int(mujoco.mjtGeom.mjGEOM_CYLINDER): "cylinder",
    int(mujoco.mjtGeom.mjGEOM_BOX): "box",
    int(mujoco.mjtGeom.mjGEOM_SPHERE): "sphere",
    int(mujoco.mjtGeom.mjGEOM_ELLIPSOID): "ellipsoid",
}
_PARKED_Z = -1.0  # mocap bodies below this height are parked (armdata.sim.scene.PARK) and not drawn


@dataclass(frozen=True)
class Geom:
    """One drawable geom, posed in its body's frame."""

    name: str
    kind: str  # "capsule" | "cylinder" | "box" | "sphere" | "ellipsoid"
    size: tuple[float, float, float]  # MuJoCo geom_size: radius, half-length or half-sizes, by kind
    pos: tuple[float, float, float]  # in the body frame
    quat_xyzw: tuple[float, float, float, float]  # in the body frame (rerun's order)
    rgba: tuple[int, int, int, int]


@dataclass(frozen=True)
class Body:
    name: str
    group: str  # "arm" | "objects" | "scene" (the world body: table and base, never moves)
    body_id: int
    geoms: tuple[Geom, ...]


@dataclass
class EpisodePoses:
    """Per-frame poses of one episode (T frames)."""

    body_pos: np.ndarray  # (T, n_bodies, 3) world positions of `ArmScene.moving_bodies`
    body_quat_xyzw: np.ndarray  # (T, n_bodies, 4)
    tcp: np.ndarray  # (T, 3) TCP site position
    gripper_opening: np.ndarray  # (T,) m between the fingers
    obstacles: np.ndarray  # (T, n_obstacles, 3); NaN where an obstacle is parked (not in the episode)
    obstacle_radii: np.ndarray  # (n_obstacles,) m, as drawn
    targets: np.ndarray  # (T, n_targets, 3); NaN where parked
    target_radius: float


def _wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


class ArmScene:
    """The compiled scene of one env config, with the drawable geometry split into bodies."""

    def __init__(self, env_cfg: EnvConfig):
        from armdata.envs import make_env

        env = make_env(env_cfg)
        try:
            self.env_cfg = env_cfg
            self.task = env_cfg.task.name
            self.physics = env.physics
            self.sensor_names = list(env.sensor_names)
            self.joint_deltas = env.codec.deltas.copy()  # rad per command bin
        finally:
            env.close()
        p, m = self.physics, self.physics.model
        self.model = m
        self.data = mujoco.MjData(m)
        mocap_geoms = set(p.obstacle_geoms.tolist()) | set(p.target_geoms.tolist())
        by_body: dict[int, list[Geom]] = {}
        for g in range(m.ngeom):
            kind = _KIND.get(int(m.geom_type[g]))
            if kind is None or g in mocap_geoms:  # planes/meshes: none in our scenes; mocap spheres: see poses()
                continue
            rgba = np.clip(np.round(m.geom_rgba[g] * 255), 0, 255).astype(int)
            by_body.setdefault(int(m.geom_bodyid[g]), []).append(Geom(
                name=m.geom(g).name or f"geom{g}", kind=kind, size=tuple(float(x) for x in m.geom_size[g]),
                pos=tuple(float(x) for x in m.geom_pos[g]),
                quat_xyzw=tuple(float(x) for x in _wxyz_to_xyzw(m.geom_quat[g])), rgba=tuple(int(x) for x in rgba)))
        object_body = p.object_body
        self.bodies: list[Body] = []
        for b, geoms in sorted(by_body.items()):
            group = "scene" if b == 0 else "objects" if b == object_body else "arm"
            self.bodies.append(Body(name=m.body(b).name or f"body{b}", group=group, body_id=b, geoms=tuple(geoms)))
        self.moving_bodies = [b for b in self.bodies if b.group != "scene"]
        self._moving_ids = np.array([b.body_id for b in self.moving_bodies], dtype=int)

    # --- what each task adds --------------------------------------------------------------------------------
    @property
    def n_obstacles(self) -> int:
        return len(self.physics.obstacle_mocap)

    @property
    def n_targets(self) -> int:
        return len(self.physics.target_mocap)

    def obstacle_radii(self, sensor_names: list[str], sensors: np.ndarray) -> np.ndarray:
        """Drawn radius of each obstacle: PathPlanning's per-episode `obstacle{k}.r` channel, else the model's."""
        margin = self.env_cfg.sim.obstacle_margin
        radii = self.model.geom_size[self.physics.obstacle_geoms, 0] - margin
        for k in range(self.n_obstacles):
            name = f"obstacle{k}.r"
            if name in sensor_names:
                col = sensors[:, sensor_names.index(name)]
                valid = col[np.isfinite(col) & (col > 0)]
                if len(valid):
                    radii[k] = valid[0]
        return radii

    # --- replay -----------------------------------------------------------------------------------------------
    def poses(self, qpos: np.ndarray, mocap_pos: np.ndarray | None, sensor_names: list[str] | None = None,
              sensors: np.ndarray | None = None) -> EpisodePoses:
        """Forward kinematics of every frame. qpos (T, nq); mocap_pos (T, nmocap * 3) or None (no mocap bodies)."""
        m, d, p = self.model, self.data, self.physics
        qpos = np.asarray(qpos, dtype=np.float64)
        T = len(qpos)
        if qpos.ndim != 2 or qpos.shape[1] != m.nq:
            raise ValueError(f"qpos must have shape (T, {m.nq}) for this scene, got {qpos.shape}")
        if m.nmocap:
            if mocap_pos is None or np.asarray(mocap_pos).shape != (T, 3 * m.nmocap):
                got = None if mocap_pos is None else np.asarray(mocap_pos).shape
                raise ValueError(f"mocap_pos must have shape ({T}, {3 * m.nmocap}) for this scene, got {got}")
            mocap = np.asarray(mocap_pos, dtype=np.float64).reshape(T, m.nmocap, 3)
        else:
            mocap = np.zeros((T, 0, 3))
        nb = len(self._moving_ids)
        body_pos, body_quat = np.empty((T, nb, 3)), np.empty((T, nb, 4))
        tcp = np.empty((T, 3))
        for t in range(T):
            d.qpos[:] = qpos[t]
            if m.nmocap:
                d.mocap_pos[:] = mocap[t]
            mujoco.mj_kinematics(m, d)
            body_pos[t] = d.xpos[self._moving_ids]
            body_quat[t] = d.xquat[self._moving_ids]
            tcp[t] = d.site_xpos[p.tcp]

        def spheres(ids: np.ndarray) -> np.ndarray:
            pos = mocap[:, ids, :].copy() if len(ids) else np.zeros((T, 0, 3))
            pos[pos[..., 2] < _PARKED_Z] = np.nan
            return pos

        if sensor_names is not None and sensors is not None:
            radii = self.obstacle_radii(sensor_names, np.asarray(sensors))
        else:
            radii = self.model.geom_size[p.obstacle_geoms, 0] - self.env_cfg.sim.obstacle_margin
        target_radius = float(self.model.geom_size[p.target_geoms[0], 0]) if self.n_targets else 0.0
        return EpisodePoses(body_pos=body_pos, body_quat_xyzw=_wxyz_to_xyzw(body_quat), tcp=tcp,
                            gripper_opening=2.0 * qpos[:, p.finger_qpos], obstacles=spheres(p.obstacle_mocap),
                            obstacle_radii=np.asarray(radii, dtype=np.float64), targets=spheres(p.target_mocap),
                            target_radius=target_radius)
