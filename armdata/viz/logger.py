"""Log episodes to rerun: the arm in 3D, camera video, sensors, commands and rewards on shared timelines.

One recording holds any number of episodes, each in its own entity subtree `/<name>/` (default `episode_<i>`), and
the blueprint has one tab per episode. Every episode starts at 0 on the two timelines, `frame_index` (sequence)
and `sim_time` (simulated seconds, frame / fps), so switching tabs compares episodes at the same moment.

Entities of one episode (`/<name>/...`):

    world/scene/<geom>            table and base (static)
    world/arm/<body>              per-frame pose of each arm body (Transform3D); its geoms below it (static shapes)
    world/objects/<body>          Grasp's cube, posed likewise
    world/obstacles, world/targets   mocap spheres per frame (moving obstacles animate; parked ones are hidden)
    world/cue                     DelayedReach: a ring on the cued target while the cue is visible
    world/tcp, world/tcp_path     current TCP point; the whole TCP trajectory (line strip)
    camera/<name>                 video (AV1 samples from a dataset) or images (rollouts)
    sensors/raw/<group>, sensors/cleaned/<group>   every channel, e.g. sensors/raw/tcp_pos with series x, y, z
    command/bin/<joint>           discrete command per joint: the bin index (an integer), gripper 0/1
    command/joint_target          continuous joint position targets (rad)
    gripper/opening, gripper/command   measured finger opening (m) and the open/close command
    reward/total, reward/terms    reward and its terms; reward/events/{success,done}: markers
    status/done, status/success   0/1 flags
    events                        text log: start, cue shown/hidden, go signal, success, end (with the reason)
    policy/probs/<dim>, policy/q_values/<dim>   optional: a policy's output per action dimension, one series per bin

Whole episodes are sent column-wise (`send_columns`), about ten times faster than logging frame by frame.
"""

from __future__ import annotations

import os
import re
import uuid
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from armdata.viz.episode import EpisodeData
from armdata.viz.scene import ArmScene, Geom

INSTALL_HINT = "rerun-sdk is not installed; install the viewer extra: pip install 'armdata[viz]'"
try:
    import rerun as rr
    import rerun.blueprint as rrb
except ImportError as e:  # an optional stack: fail loudly with the install hint
    raise ImportError(INSTALL_HINT) from e

FRAME = "frame_index"  # timeline: frame number within the episode
TIME = "sim_time"  # timeline: simulated time (s)
APP_ID = "armdata"

_TCP_RGBA = (230, 60, 60, 255)
_TRAIL_RGBA = (230, 120, 120, 160)
_CUE_RGBA = (255, 230, 25, 255)
_LIT_RGBA = (255, 230, 25, 255)  # the cued target while the cue is on (as DelayedReach renders it)
_SOLID = rr.components.FillMode.Solid
# the dataset's `front` camera side, a little closer: arm, table top and workspace fill the view
_DEFAULT_EYE = dict(position=(1.3, -0.95, 0.8), look_target=(0.35, 0.0, 0.12), eye_up=(0.0, 0.0, 1.0))


def _name_ok(name: str) -> str:
    if not re.fullmatch(r"[A-Za-z0-9_.-]+", name):
        raise ValueError(f"episode name {name!r} is invalid: allowed letters, digits, '_', '.', '-'")
    return name


def joint_names(n_action: int) -> list[str]:
    """j1..jN then gripper: the MJCF joint names (action column 0 commands joint j1)."""
    return [f"j{i + 1}" for i in range(n_action - 1)] + ["gripper"]


def sensor_groups(names: Sequence[str]) -> dict[str, list[int]]:
    """Channel indices by prefix: 'tcp_pos.x' -> 'tcp_pos'; a name without a dot is its own group."""
    groups: dict[str, list[int]] = {}
    for i, n in enumerate(names):
        groups.setdefault(n.split(".", 1)[0], []).append(i)
    return groups


def _tab_of(group: str) -> str:
    """Sensor tab of a channel group: numbered groups share one (obstacle0..7 -> obstacle, target0..3 -> target)."""
    return re.sub(r"\d+$", "", group) or group


class EpisodeLogger:
    """Logs episodes of one scene into a recording and builds the matching blueprint."""

    def __init__(self, scene: ArmScene, recording: rr.RecordingStream):
        self.scene = scene
        self.rec = recording
        self._views: list[rrb.Container] = []
        self._names: set[str] = set()

    # --- public -----------------------------------------------------------------------------------------------
    def log_episode(self, ep: EpisodeData, name: str) -> str:
        """Log a whole episode under `/<name>/`; returns that prefix. Adds the episode's tab to the blueprint."""
        if name in self._names:
            raise ValueError(f"episode name {name!r} is already in this recording: names must be distinct")
        p = "/" + _name_ok(name)
        self._names.add(name)
        T = ep.length
        idx = self._index(np.arange(T), ep.fps)
        poses = self.scene.poses(ep.qpos, ep.mocap_pos, ep.sensor_names, ep.sensors)
        self._log_world(p, ep, poses, idx)
        self._log_cameras(p, ep, idx)
        self._log_sensors(p, ep, idx)
        self._log_commands(p, ep, poses, idx)
        self._log_rewards(p, ep, idx)
        self._log_events(p, ep)
        self._log_policy(p, ep, idx)
        self._views.append(episode_layout(p, ep, name=name.replace("_", " ")))
        return p

    def blueprint(self) -> rrb.Blueprint:
        return default_blueprint(self._views)

    # --- helpers ----------------------------------------------------------------------------------------------
    @staticmethod
    def _index(frames: np.ndarray, fps: float) -> list:
        frames = np.asarray(frames, dtype=np.int64)
        return [rr.TimeColumn(FRAME, sequence=frames), rr.TimeColumn(TIME, duration=frames / fps)]

    def _series(self, path: str, values: np.ndarray, idx, names: Sequence[str] | None = None,
                step: bool = False) -> None:
        values = np.asarray(values, dtype=np.float64)
        values = values.reshape(len(values), -1)
        style = {"interpolation_mode": rr.components.InterpolationMode.StepAfter} if step else {}
        if names is not None or style:
            self.rec.log(path, rr.SeriesLines(names=list(names) if names is not None else None, **style),
                         static=True)
        self.rec.send_columns(path, indexes=idx, columns=rr.Scalars.columns(scalars=values))

    def _log_world(self, p: str, ep: EpisodeData, poses, idx) -> None:
        rec, scene = self.rec, self.scene
        rec.log(f"{p}/world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        for body in scene.bodies:
            base = f"{p}/world/scene" if body.group == "scene" else f"{p}/world/{body.group}/{body.name}"
            for g in body.geoms:
                path = f"{base}/{g.name}"
                rec.log(path, rr.Transform3D(translation=g.pos, quaternion=rr.Quaternion(xyzw=g.quat_xyzw)),
                        _shape(g), static=True)
        for j, body in enumerate(scene.moving_bodies):
            rec.send_columns(f"{p}/world/{body.group}/{body.name}", indexes=idx,
                             columns=rr.Transform3D.columns(translation=poses.body_pos[:, j],
                                                            quaternion=poses.body_quat_xyzw[:, j]))
        rec.log(f"{p}/world/tcp_path", rr.LineStrips3D([poses.tcp], colors=[_TRAIL_RGBA], radii=[0.003]),
                static=True)
        rec.log(f"{p}/world/tcp", rr.Points3D.from_fields(colors=[_TCP_RGBA], radii=[0.012]), static=True)
        rec.send_columns(f"{p}/world/tcp", indexes=idx, columns=rr.Points3D.columns(positions=poses.tcp))

        if scene.n_obstacles:
            self._spheres(f"{p}/world/obstacles", poses.obstacles, idx, radii=poses.obstacle_radii,
                          colors=[_rgba(scene.model.geom_rgba[scene.physics.obstacle_geoms[0]])],
                          labels=[f"obstacle {k}" for k in range(scene.n_obstacles)], show_labels=False)
        if scene.n_targets:
            n, T = scene.n_targets, ep.length
            base = np.array(_rgba(scene.model.geom_rgba[scene.physics.target_geoms[0]]), np.uint8)
            cued = cued_target(ep.sensor_names, ep.sensors, n)
            shown = cued >= 0
            labels = ["goal"] if scene.task in ("path_planning", "dynamic_obstacles") else [
                f"target {k}" for k in range(n)]
            frame_colors = None
            if shown.any():  # DelayedReach lights the cued target while the cue is on, as its renders do
                frame_colors = np.tile(base, (T, n, 1))
                frame_colors[shown, cued[shown]] = _LIT_RGBA
            self._spheres(f"{p}/world/targets", poses.targets, idx, radii=np.full(n, poses.target_radius),
                          colors=[base], frame_colors=frame_colors, labels=labels, show_labels=True)
            if shown.any():
                centres = np.full((T, 1, 3), np.nan)
                centres[shown, 0] = poses.targets[shown, cued[shown]]
                self._spheres(f"{p}/world/cue", centres, idx, radii=np.array([2.2 * poses.target_radius]),
                              colors=[_CUE_RGBA], labels=["cue"], show_labels=True,
                              fill_mode=rr.components.FillMode.MajorWireframe, line_radii=[0.003])

    def _spheres(self, path: str, centres: np.ndarray, idx, *, radii: np.ndarray, frame_colors=None,
                 fill_mode=_SOLID, **style) -> None:
        """Spheres per frame: centres (T, n, 3), NaN = hidden at that frame; radii (n,); frame_colors (T, n, 4).

        Sizes, labels and colours are static, by instance index: hidden spheres are always the trailing ones
        (parked obstacles, the cue when off), so they stay aligned with the visible instances.
        """
        visible = np.all(np.isfinite(centres), axis=2)  # (T, n)
        half_sizes = np.repeat(np.asarray(radii, dtype=np.float64)[:, None], 3, axis=1)
        self.rec.log(path, rr.Ellipsoids3D.from_fields(half_sizes=half_sizes, fill_mode=fill_mode, **style),
                     static=True)
        cols = {"centers": centres[visible]}
        if frame_colors is not None:
            cols["colors"] = frame_colors[visible]
        self.rec.send_columns(path, indexes=idx,
                              columns=rr.Ellipsoids3D.columns(**cols).partition(visible.sum(axis=1)))

    def _log_cameras(self, p: str, ep: EpisodeData, idx) -> None:
        for cam, vid in ep.videos.items():
            path = f"{p}/camera/{cam}"
            self.rec.log(path, rr.VideoStream(codec=_VIDEO_CODECS[vid.codec]), static=True)
            self.rec.send_columns(path, indexes=idx, columns=rr.VideoStream.columns(sample=vid.samples))
        for cam, imgs in ep.images.items():
            path = f"{p}/camera/{cam}"
            T, H, W, _ = imgs.shape
            fmt = rr.components.ImageFormat(width=W, height=H, color_model="RGB", channel_datatype="U8")
            self.rec.log(path, rr.Image.from_fields(format=fmt), static=True)
            self.rec.send_columns(path, indexes=idx,
                                  columns=rr.Image.columns(buffer=np.ascontiguousarray(imgs).reshape(T, -1)))

    def _log_sensors(self, p: str, ep: EpisodeData, idx) -> None:
        for kind, names, values in (("raw", ep.sensor_names, ep.sensors), ("cleaned", ep.state_names, ep.state)):
            if values is None:
                continue
            for group, cols in sensor_groups(names).items():
                self._series(f"{p}/sensors/{kind}/{group}", np.asarray(values)[:, cols], idx,
                             names=[names[c].split(".", 1)[-1] for c in cols])

    def _log_commands(self, p: str, ep: EpisodeData, poses, idx) -> None:
        joints = joint_names(ep.action.shape[1])
        for j, name in enumerate(joints):
            self._series(f"{p}/command/bin/{name}", ep.action[:, j], idx, names=[f"{name} bin"], step=True)
        self._series(f"{p}/command/joint_target", ep.joint_target[:, :-1], idx, names=joints[:-1], step=True)
        self._series(f"{p}/gripper/opening", poses.gripper_opening, idx, names=["opening (m)"])
        self._series(f"{p}/gripper/command", ep.joint_target[:, -1], idx, names=["closed (command)"], step=True)

    def _log_rewards(self, p: str, ep: EpisodeData, idx) -> None:
        self._series(f"{p}/reward/total", ep.reward, idx, names=["reward"], step=True)
        self._series(f"{p}/reward/terms", ep.reward_terms, idx, names=list(ep.reward_term_names), step=True)
        self._series(f"{p}/status/done", ep.done, idx, names=["done"], step=True)
        self._series(f"{p}/status/success", ep.success, idx, names=["success"], step=True)
        for flag, values, marker, color in (("success", ep.success, "Circle", (40, 200, 80, 255)),
                                            ("done", ep.done, "Cross", (220, 50, 50, 255))):
            frames = np.flatnonzero(values)
            if len(frames):
                path = f"{p}/reward/events/{flag}"
                self.rec.log(path, rr.SeriesPoints(names=[flag], markers=[marker], colors=[color],
                                                   marker_sizes=[6.0]), static=True)
                self.rec.send_columns(path, indexes=self._index(frames, ep.fps),
                                      columns=rr.Scalars.columns(scalars=np.asarray(ep.reward, np.float64)[frames]))

    def _log_events(self, p: str, ep: EpisodeData) -> None:
        events: list[tuple[int, str, str]] = [(0, ep.description or "start", "INFO")]
        n_targets = self.scene.n_targets
        cued = cued_target(ep.sensor_names, ep.sensors, n_targets) if n_targets else np.full(ep.length, -1)
        on = cued >= 0
        for t in np.flatnonzero(on & ~np.r_[False, on[:-1]]):
            events.append((int(t), f"cue shown: target {cued[t]}", "INFO"))
        for t in np.flatnonzero(~on & np.r_[False, on[:-1]]):
            events.append((int(t), "cue hidden", "INFO"))
        if "go" in ep.sensor_names:
            go = np.asarray(ep.sensors)[:, ep.sensor_names.index("go")] > 0.5
            for t in np.flatnonzero(go & ~np.r_[False, go[:-1]]):
                events.append((int(t), "go signal", "INFO"))
        if ep.success.any():
            events.append((int(np.argmax(ep.success)), "success", "INFO"))
        ends = np.flatnonzero(ep.done)
        if len(ends):
            end = int(ends[0])
            if ep.success[end]:
                events.append((end, "end: success", "INFO"))
            else:
                events.append((end, f"end: failed ({ep.reason})" if ep.reason else "end: no success", "WARN"))
        events.sort(key=lambda e: e[0])
        frames = np.array([e[0] for e in events])
        self.rec.send_columns(f"{p}/events", indexes=self._index(frames, ep.fps),
                              columns=rr.TextLog.columns(text=[e[1] for e in events], level=[e[2] for e in events]))

    def _log_policy(self, p: str, ep: EpisodeData, idx) -> None:
        joints = joint_names(ep.action.shape[1])
        deltas = self.scene.joint_deltas
        for attr, label in _POLICY_OUTPUTS:
            for d, values in enumerate(ep.policy_output(attr)):
                dim = _dim_name(joints, d)
                K = values.shape[1]
                if d < len(joints) - 1 and K == len(deltas):
                    names = [f"{k} ({deltas[k]:+.3f} rad)" for k in range(K)]
                else:
                    names = [str(k) for k in range(K)]
                self._series(f"{p}/policy/{label}/{dim}", values, idx, names=names)


_POLICY_OUTPUTS = (("command_probs", "probs"), ("q_values", "q_values"))  # EpisodeData field, entity name
_NO_LEGEND = rrb.PlotLegend(visible=False)  # small per-joint plots: the title names the joint, hover names bins


def _dim_name(joints: list[str], d: int) -> str:
    return joints[d] if d < len(joints) else f"dim{d}"


_VIDEO_CODECS = {"av1": rr.VideoCodec.AV1, "h264": rr.VideoCodec.H264, "h265": rr.VideoCodec.H265}


def _rgba(rgba_float) -> tuple[int, int, int, int]:
    return tuple(int(x) for x in np.clip(np.round(np.asarray(rgba_float) * 255), 0, 255))


def _shape(g: Geom):
    color = [g.rgba]
    if g.kind == "capsule":
        r, h = g.size[0], g.size[1]
        return rr.Capsules3D(lengths=[2 * h], radii=[r], translations=[[0.0, 0.0, -h]], colors=color,
                             fill_mode=_SOLID)
    if g.kind == "cylinder":
        r, h = g.size[0], g.size[1]
        return rr.Cylinders3D(lengths=[2 * h], radii=[r], colors=color, fill_mode=_SOLID)
    if g.kind == "box":
        return rr.Boxes3D(half_sizes=[g.size], colors=color, fill_mode=_SOLID)
    if g.kind == "sphere":
        return rr.Ellipsoids3D(half_sizes=[[g.size[0]] * 3], colors=color, fill_mode=_SOLID)
    return rr.Ellipsoids3D(half_sizes=[g.size], colors=color, fill_mode=_SOLID)  # ellipsoid


def cued_target(sensor_names: Sequence[str], sensors: np.ndarray, n_targets: int) -> np.ndarray:
    """(T,) index of the target DelayedReach cues at each frame, -1 where no cue is visible (or no cue channels)."""
    sensors = np.asarray(sensors)
    cols = [sensor_names.index(f"cue.{k}") for k in range(n_targets) if f"cue.{k}" in sensor_names]
    if len(cols) != n_targets or n_targets == 0:
        return np.full(len(sensors), -1)
    cue = np.nan_to_num(sensors[:, cols], nan=0.0)
    return np.where(cue.max(axis=1) > 0.5, cue.argmax(axis=1), -1)


# --- blueprint ----------------------------------------------------------------------------------------------------
def episode_layout(p: str, ep: EpisodeData, name: str) -> rrb.Container:
    """One episode's tab: the 3D scene large on the left, cameras and events under it; plots on the right."""
    joints = joint_names(ep.action.shape[1])
    threed = rrb.Spatial3DView(name="arm (3D)", origin=f"{p}/world", eye_controls=rrb.EyeControls3D(**_DEFAULT_EYE))
    under = [rrb.Spatial2DView(name=f"camera {cam}", origin=f"{p}/camera/{cam}") for cam in ep.cameras]
    under.append(rrb.TextLogView(name="events", origin=f"{p}/events"))
    left = rrb.Vertical(threed, rrb.Horizontal(*under), row_shares=[3, 1])

    commands = rrb.Vertical(
        rrb.Grid(*[rrb.TimeSeriesView(name=f"bin {j}", origin=f"{p}/command/bin/{j}", plot_legend=_NO_LEGEND)
                   for j in joints],
                 grid_columns=4),
        rrb.TimeSeriesView(name="joint targets (rad)", origin=f"{p}/command/joint_target"),
        rrb.TimeSeriesView(name="gripper", origin=f"{p}/gripper"),
        row_shares=[2, 1.2, 0.8], name="commands")
    raw_groups = sensor_groups(ep.sensor_names)
    clean_groups = sensor_groups(ep.state_names) if ep.state is not None else {}
    tabs: dict[str, list[str]] = {}
    for g in raw_groups:
        tabs.setdefault(_tab_of(g), []).append(g)
    sensor_tabs = []
    for tab, groups in tabs.items():
        cleaned = [g for g in groups if g in clean_groups]
        dropped = ep.state is not None and not cleaned
        panes = [rrb.TimeSeriesView(name=f"{tab} raw" + (" (dropped by cleaning)" if dropped else ""),
                                    contents=[f"{p}/sensors/raw/{g}" for g in groups])]
        if cleaned:
            panes.append(rrb.TimeSeriesView(name=f"{tab} cleaned",
                                            contents=[f"{p}/sensors/cleaned/{g}" for g in cleaned]))
        sensor_tabs.append(rrb.Horizontal(*panes, name=tab))
    right_tabs = [commands, rrb.Tabs(*sensor_tabs, name="sensors")]
    for attr, label in _POLICY_OUTPUTS:
        dims = [_dim_name(joints, d) for d in range(len(ep.policy_output(attr)))]
        if dims:
            right_tabs.append(rrb.Grid(*[rrb.TimeSeriesView(name=f"{label} {dim}", origin=f"{p}/policy/{label}/{dim}",
                                                            plot_legend=_NO_LEGEND) for dim in dims],
                                       grid_columns=4, name=f"policy {label}"))
    rewards = rrb.TimeSeriesView(name="reward, terms, done / success",
                                 contents=[f"{p}/reward/**", f"{p}/status/**"])
    right = rrb.Vertical(rrb.Tabs(*right_tabs, active_tab=0), rewards, row_shares=[3, 1])
    return rrb.Horizontal(left, right, column_shares=[3, 2], name=name)


def default_blueprint(episode_views: Sequence[rrb.Container]) -> rrb.Blueprint:
    return rrb.Blueprint(rrb.Tabs(*episode_views, active_tab=0), rrb.BlueprintPanel(state="collapsed"),
                         rrb.SelectionPanel(state="collapsed"), rrb.TimePanel(state="collapsed", timeline=TIME),
                         collapse_panels=False)


# --- recordings ---------------------------------------------------------------------------------------------------
class Recording:
    """A rerun recording of episodes, written to an .rrd file (`save=`) or streamed to a spawned viewer.

        with Recording(scene, save="rollouts.rrd") as rec:
            rec.log_episode(EpisodeData.from_rollout(ep, fps=10, command_probs=probs), "episode_0")

    `spawn=True` starts a local viewer, `connect=URL` streams to a running one (e.g. `rerun+http://host:9876/proxy`).
    The blueprint (one tab per episode) is sent when the recording closes. A saved file is written under a
    temporary name and renamed into place at the end, so it is never left half-written.
    """

    def __init__(self, scene: ArmScene, *, save: str | Path | None = None, spawn: bool = False,
                 connect: str | None = None, app_id: str = APP_ID, recording_id: str | None = None):
        if sum([save is not None, spawn, connect is not None]) != 1:
            raise ValueError("Recording needs exactly one of save=PATH, spawn=True or connect=URL")
        if "/" in app_id:
            raise ValueError(f"app_id={app_id!r} is invalid: rerun application ids must not contain '/'")
        self.path = Path(save) if save is not None else None
        self._tmp = None
        self.rec = rr.RecordingStream(app_id, recording_id=recording_id or str(uuid.uuid4()))
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
            self.rec.save(self._tmp)
        elif spawn:
            self.rec.spawn()
        else:
            self.rec.connect_grpc(connect)
        self.logger = EpisodeLogger(scene, self.rec)

    def log_episode(self, ep: EpisodeData, name: str) -> str:
        return self.logger.log_episode(ep, name)

    def close(self) -> Path | None:
        self.rec.send_blueprint(self.logger.blueprint(), make_active=True, make_default=True)
        # a viewer that went away must not hang the caller forever (the SDK's default flush timeout is infinite)
        self.rec.flush(timeout_sec=1e9 if self._tmp is not None else 60.0)
        self.rec.disconnect()
        if self._tmp is not None:
            os.replace(self._tmp, self.path)
            self._tmp = None
        return self.path

    def abort(self) -> None:
        self.rec.disconnect()
        if self._tmp is not None:
            self._tmp.unlink(missing_ok=True)
            self._tmp = None

    def __enter__(self) -> Recording:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()
