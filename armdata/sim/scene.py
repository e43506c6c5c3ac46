"""MJCF of the arm and its table scene, generated from the D-H table (never typed by hand).

Body `link{i}` sits at D-H frame {i-1} and carries hinge i about its local z; its child is placed at
`pos = (a_i, 0, d_i)`, `quat = Rx(alpha_i)`, so `qpos[i] == theta_i` with no offsets and site `flange` is D-H frame
{6}. A parallel gripper (two coupled slide fingers, one position servo) hangs at the flange; site `tcp` sits between
the fingertips, 11 cm past the flange.

Collision groups (contype/conaffinity bits): 1 = table, arm and object; 2 = arm and obstacles. So obstacles hit
the arm but not the table or the object, and mocap obstacles parked under the table never generate contacts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from armdata.sim.dh import TABLES, DHTable

# Servo gains and force limits per joint (shoulder to wrist); position servos with gravity compensation.
KP = (1500, 1500, 800, 200, 200, 100)
FORCE = (150, 150, 80, 30, 30, 15)
MASS = (2.5, 3.0, 2.2, 1.2, 1.0, 0.7)
RADIUS = (0.05, 0.045, 0.04, 0.035, 0.035, 0.03)
MOTOR_RADIUS, MOTOR_HALF = 1.1, 1.2  # each joint's motor cylinder, in units of its link's radius
BASE_MOTOR_Z, BASE_MOTOR_HALF = 0.07, 0.02  # motor 1 stands on the base plate (m); link 1 rises from its centre
JOINT_RANGE_DEG = ((-170, 170), (-10, 190), (-170, 170), (-170, 170), (-170, 170), (-180, 180))

FINGER_OPEN = 0.04  # m per finger (8 cm between the pads)
PALM_HALF, PALM_Z = (0.025, 0.06, 0.015), 0.045  # palm box half sizes and centre along the flange's z (m)
PAD_HALF, FINGER_Y, FINGER_Z, PAD_Z = (0.012, 0.006, 0.03), 0.006, 0.09, 0.01  # pad box; finger body; pad in it
TCP_OFFSET = 0.11  # m from the flange along its z
TABLE_HALF = (0.8, 1.0)  # m; the table top is z = 0, the arm's base at the origin
PARK = (0.0, 0.0, -2.0)  # where unused mocap bodies wait (below the table, out of every collision group)

# Home: TCP at (0.5, 0, 0.30), gripper pointing straight down. Only reachable with the spherical wrist; the
# paper's arm gets the closest pose its 5 effective DOF allow (see dh.py).
HOME_Q = {
    "spherical_wrist": (0.0, 1.8292, -0.8971, 0.0, 0.9321, 0.0),
    # closest collision-free pose to the same TCP point with the tool as far down as 5 DOF allow (49 deg tilt)
    "paper": (0.0, 1.3047, -0.5877, 0.0, 1.5707, 0.9065),
}


@dataclass(frozen=True)
class SceneSpec:
    """What a task needs in the scene besides the arm and the table."""

    n_obstacles: int = 0  # mocap spheres (radius set per episode through geom_size)
    obstacle_radius: float = 0.06
    object_size: float = 0.0  # 0 = no object; else a free cube of this edge
    n_targets: int = 0  # mocap marker spheres without collision (goal / cued targets)
    obstacle_margin: float = 0.0


def collision_capsules(arm: str) -> list[tuple[int, tuple[float, float, float], tuple[float, float, float], float]]:
    """Capsules that contain every arm geom of `build_xml` (gripper open), for a collision check without MuJoCo:
    (frame, p, q, radius) with the ends p, q in the frame's coordinates. Frame i < 6 is body link{i+1}'s after
    its joint turned (D-H frame {i} turned by theta_{i+1} about its z); frame 6 is the flange (D-H {6}), with the
    fingers open. Links are capsules already; a motor cylinder gets the capsule of its whole axis, with the
    cylinder's radius (so its rims are inside); a box gets a capsule along its longest axis."""
    table = TABLES[arm]
    out = []
    for i in range(table.n):
        d, a, r = table.d[i], table.a[i], RADIUS[i]
        z, half = (BASE_MOTOR_Z, BASE_MOTOR_HALF) if i == 0 else (0.0, MOTOR_HALF * r)
        out.append((i, (0.0, 0.0, z - half), (0.0, 0.0, z + half), MOTOR_RADIUS * r))
        if d > 1e-9:
            out.append((i, (0.0, 0.0, BASE_MOTOR_Z if i == 0 else 0.0), (0.0, 0.0, d), r))
        if a > 1e-9:
            out.append((i, (0.0, 0.0, d), (a, 0.0, d), r))
    hx, hy, hz = PALM_HALF  # along y, ends hz in from the faces: radius |(hx, hz, hz)| reaches the corners
    out.append((6, (0.0, -(hy - hz), PALM_Z), (0.0, hy - hz, PALM_Z), float(np.linalg.norm((hx, hz, hz)))))
    px, py, pz = PAD_HALF  # along z, likewise
    for sign in (1.0, -1.0):
        y, z = sign * (FINGER_Y + FINGER_OPEN), FINGER_Z + PAD_Z
        out.append((6, (0.0, y, z - (pz - py)), (0.0, y, z + (pz - py)), float(np.linalg.norm((px, py, py)))))
    return out


def _quat_rx(alpha: float) -> tuple[float, float, float, float]:
    return (np.cos(alpha / 2), np.sin(alpha / 2), 0.0, 0.0)


def _fmt(v) -> str:
    return " ".join(f"{x:.10g}" for x in v)


def _lookat_xyaxes(pos, target) -> str:
    """MuJoCo camera xyaxes for a camera at `pos` looking at `target` with world z up."""
    fwd = np.asarray(target, float) - np.asarray(pos, float)
    fwd /= np.linalg.norm(fwd)
    x = np.cross(fwd, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(x, fwd)
    return _fmt(np.concatenate([x, y]))


def build_xml(arm: str, physics_dt: float, spec: SceneSpec) -> str:
    table: DHTable = TABLES[arm]
    body_open, body_close = [], []
    indent = "    "
    for i in range(table.n):
        lo, hi = JOINT_RANGE_DEG[i]
        d, a = table.d[i], table.a[i]
        r = RADIUS[i]
        pad = indent * (i + 2)
        geoms = [f'<geom name="motor{i + 1}" type="cylinder" size="{r * MOTOR_RADIUS:.3f} {r * MOTOR_HALF:.3f}" '
                 f'pos="0 0 0" class="arm"/>']
        if i == 0:
            # the first motor would sit in the base plate: lift it onto the base
            geoms = [f'<geom name="motor1" type="cylinder" size="{r * MOTOR_RADIUS:.3f} {BASE_MOTOR_HALF}" '
                     f'pos="0 0 {BASE_MOTOR_Z}" class="arm"/>']
        if d > 1e-9:
            z0 = BASE_MOTOR_Z if i == 0 else 0.0
            geoms.append(f'<geom name="link{i + 1}_d" type="capsule" fromto="0 0 {z0} 0 0 {d}" size="{r}" class="arm"/>')
        if a > 1e-9:
            geoms.append(f'<geom name="link{i + 1}_a" type="capsule" fromto="0 0 {d} {a} 0 {d}" size="{r}" class="arm"/>')
        pos = "0 0 0" if i == 0 else f"{table.a[i - 1]:.10g} 0 {table.d[i - 1]:.10g}"
        quat = "1 0 0 0" if i == 0 else _fmt(_quat_rx(float(table.alpha[i - 1])))
        body_open.append(
            f'{pad}<body name="link{i + 1}" pos="{pos}" quat="{quat}" gravcomp="1">\n'
            f'{pad}  <joint name="j{i + 1}" class="arm" range="{lo} {hi}"/>\n'
            f'{pad}  <inertial pos="{a / 2:.4f} 0 {d / 2:.4f}" mass="{MASS[i]}" '
            f'diaginertia="{MASS[i] * 0.01:.4f} {MASS[i] * 0.01:.4f} {MASS[i] * 0.005:.4f}"/>\n'
            + "".join(f"{pad}  {g}\n" for g in geoms))
        body_close.append(f"{pad}</body>\n")
    pad = indent * (table.n + 2)
    a6, d6, al6 = table.a[-1], table.d[-1], float(table.alpha[-1])
    gripper = f"""{pad}<site name="flange" pos="{a6:.10g} 0 {d6:.10g}" quat="{_fmt(_quat_rx(al6))}" size="0.01"/>
{pad}<body name="gripper" pos="{a6:.10g} 0 {d6:.10g}" quat="{_fmt(_quat_rx(al6))}" gravcomp="1">
{pad}  <inertial pos="0 0 0.04" mass="0.3" diaginertia="0.0005 0.0005 0.0003"/>
{pad}  <geom name="palm" type="box" size="{_fmt(PALM_HALF)}" pos="0 0 {PALM_Z}" class="arm"/>
{pad}  <site name="tcp" pos="0 0 {TCP_OFFSET}" size="0.006" rgba="1 0.3 0.3 1"/>
{pad}  <camera name="wrist" pos="0.055 0 0.03" quat="0 1 0 0" fovy="70"/>
{pad}  <body name="finger_left" pos="0 {FINGER_Y} {FINGER_Z}" gravcomp="1">
{pad}    <joint name="finger_left" type="slide" axis="0 1 0" range="0 {FINGER_OPEN}" damping="5" armature="0.01"/>
{pad}    <inertial pos="0 0 0" mass="0.05" diaginertia="1e-5 1e-5 1e-5"/>
{pad}    <geom name="pad_left" type="box" size="{_fmt(PAD_HALF)}" pos="0 0 {PAD_Z}" class="pad"/>
{pad}  </body>
{pad}  <body name="finger_right" pos="0 -{FINGER_Y} {FINGER_Z}" gravcomp="1">
{pad}    <joint name="finger_right" type="slide" axis="0 -1 0" range="0 {FINGER_OPEN}" damping="5" armature="0.01"/>
{pad}    <inertial pos="0 0 0" mass="0.05" diaginertia="1e-5 1e-5 1e-5"/>
{pad}    <geom name="pad_right" type="box" size="{_fmt(PAD_HALF)}" pos="0 0 {PAD_Z}" class="pad"/>
{pad}  </body>
{pad}</body>
"""
    arm_xml = "".join(body_open) + gripper + "".join(reversed(body_close))

    world = []
    if spec.object_size > 0:
        h = spec.object_size / 2
        world.append(f"""    <body name="object" pos="0.5 0 {h}">
      <freejoint name="object"/>
      <geom name="object" type="box" size="{h} {h} {h}" mass="0.1" rgba="0.9 0.5 0.1 1" friction="1.2 0.01 0.001"
            contype="1" conaffinity="1" condim="4"/>
    </body>""")
    for k in range(spec.n_obstacles):
        world.append(f"""    <body name="obstacle{k}" mocap="true" pos="{_fmt(PARK)}">
      <geom name="obstacle{k}" type="sphere" size="{spec.obstacle_radius + spec.obstacle_margin}" rgba="0.8 0.2 0.2 0.8"
            contype="2" conaffinity="2"/>
    </body>""")
    for k in range(spec.n_targets):
        world.append(f"""    <body name="target{k}" mocap="true" pos="{_fmt(PARK)}">
      <geom name="target{k}" type="sphere" size="0.025" rgba="0.2 0.8 0.3 0.35" contype="0" conaffinity="0"/>
    </body>""")
    front_pos = (1.25, -0.7, 0.75)
    return f"""<mujoco model="armdata_{arm}">
  <compiler angle="degree" autolimits="true"/>
  <option timestep="{physics_dt}" integrator="implicitfast" cone="elliptic" impratio="5"/>
  <visual>
    <quality offsamples="0" shadowsize="0"/>
    <global offwidth="640" offheight="480"/>
  </visual>
  <default>
    <default class="arm">
      <joint type="hinge" axis="0 0 1" damping="2" armature="0.05" frictionloss="0.1"/>
      <geom contype="3" conaffinity="3" rgba="0.75 0.75 0.8 1" mass="0" group="1"/>
    </default>
    <default class="pad">
      <geom contype="3" conaffinity="3" friction="1.5 0.01 0.001" condim="4" rgba="0.2 0.2 0.2 1" mass="0"/>
    </default>
  </default>
  <worldbody>
    <light pos="0.5 0 2.5" dir="0 0 -1" directional="true"/>
    <geom name="table" type="box" pos="0.4 0 -0.025" size="{TABLE_HALF[0]} {TABLE_HALF[1]} 0.025" rgba="0.55 0.45 0.35 1"
          contype="1" conaffinity="1"/>
    <geom name="base" type="cylinder" pos="0 0 0.025" size="0.09 0.025" rgba="0.3 0.3 0.35 1" contype="1" conaffinity="1"/>
    <camera name="front" pos="{_fmt(front_pos)}" xyaxes="{_lookat_xyaxes(front_pos, (0.35, 0.0, 0.12))}" fovy="50"/>
{arm_xml}{chr(10).join(world)}
  </worldbody>
  <contact>
    <exclude body1="world" body2="link1"/>
    <exclude body1="link4" body2="link6"/>
    <exclude body1="link3" body2="link5"/>
    <exclude body1="link4" body2="gripper"/>
    <exclude body1="link5" body2="gripper"/>
    <exclude body1="link4" body2="finger_left"/>
    <exclude body1="link4" body2="finger_right"/>
    <exclude body1="link5" body2="finger_left"/>
    <exclude body1="link5" body2="finger_right"/>
    <exclude body1="finger_left" body2="finger_right"/>
  </contact>
  <equality>
    <joint joint1="finger_left" joint2="finger_right" polycoef="0 1 0 0 0"/>
  </equality>
  <actuator>
{chr(10).join(f'    <position name="a{i + 1}" joint="j{i + 1}" kp="{KP[i]}" dampratio="1" forcerange="-{FORCE[i]} {FORCE[i]}" inheritrange="1"/>' for i in range(table.n))}
    <position name="gripper" joint="finger_left" kp="600" dampratio="1" forcerange="-40 40" ctrlrange="0 {FINGER_OPEN}"/>
  </actuator>
  <sensor>
    <framepos name="tcp_pos" objtype="site" objname="tcp"/>
    <framelinvel name="tcp_linvel" objtype="site" objname="tcp"/>
    <frameangvel name="tcp_angvel" objtype="site" objname="tcp"/>
    <framelinacc name="tcp_linacc" objtype="site" objname="tcp"/>
  </sensor>
  <keyframe>
    <key name="home" qpos="{_fmt(list(HOME_Q[arm]) + [FINGER_OPEN, FINGER_OPEN] + ([0.5, 0, spec.object_size / 2, 1, 0, 0, 0] if spec.object_size > 0 else []))}"
         ctrl="{_fmt(list(HOME_Q[arm]) + [FINGER_OPEN])}"
         {'mpos="' + _fmt(list(PARK) * (spec.n_obstacles + spec.n_targets)) + '"' if spec.n_obstacles + spec.n_targets else ''}/>
  </keyframe>
</mujoco>
"""
