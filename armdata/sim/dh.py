"""Standard Denavit-Hartenberg kinematics of the paper's arm (Table 2), in numpy.

T_i = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i); the flange is frame {6}. This module is the reference the MuJoCo
model is generated from and tested against.

Known defect of Table 2: alpha_4 = 0 with a_4 = 0 makes joints 4 and 5 coaxial, so the arm has 5 effective DOF
(Jacobian rank 5 everywhere) and no top-down grasp on the table is reachable. alpha_4 = 90 deg gives a spherical
wrist (axes 4, 5, 6 meet at one point; rank 6). "spherical_wrist" is the default; "paper" is Table 2 verbatim.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class DHTable:
    d: tuple[float, ...]  # m
    a: tuple[float, ...]  # m
    alpha_deg: tuple[float, ...]

    @property
    def alpha(self) -> np.ndarray:
        return np.deg2rad(np.asarray(self.alpha_deg))

    @property
    def n(self) -> int:
        return len(self.d)


PAPER = DHTable(d=(0.1, 0.0, 0.0, 0.2, 0.0, 0.15), a=(0.25, 0.35, 0.3, 0.0, 0.0, 0.0),
                alpha_deg=(90.0, 0.0, 90.0, 0.0, -90.0, 0.0))
SPHERICAL_WRIST = DHTable(d=PAPER.d, a=PAPER.a, alpha_deg=(90.0, 0.0, 90.0, 90.0, -90.0, 0.0))
TABLES = {"paper": PAPER, "spherical_wrist": SPHERICAL_WRIST}


def dh_transform(theta: float, d: float, a: float, alpha: float) -> np.ndarray:
    """(4, 4) homogeneous transform Rz(theta) Tz(d) Tx(a) Rx(alpha)."""
    ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
    return np.array([[ct, -st * ca, st * sa, a * ct],
                     [st, ct * ca, -ct * sa, a * st],
                     [0.0, sa, ca, d],
                     [0.0, 0.0, 0.0, 1.0]])


def forward_kinematics(table: DHTable, q: np.ndarray) -> list[np.ndarray]:
    """Frames {1..n} in the base frame, as (4, 4) transforms, for joint angles q (n,)."""
    T = np.eye(4)
    frames = []
    for i in range(table.n):
        T = T @ dh_transform(q[i], table.d[i], table.a[i], table.alpha[i])
        frames.append(T)
    return frames


def mirror_signs(table: DHTable, trials: int = 8) -> tuple[int, ...] | None:
    """Joint signs s (+1 or -1 each) under which the arm is its own mirror image in the base's x-z plane:
    forward_kinematics(s * q) is the reflection (y -> -y) of forward_kinematics(q), every frame's origin and the
    flange's axes included (R_6(s * q) = M R_6(q) M, M = diag(1, -1, 1)), for all q. None if no signs do.

    Found by trying the 2^n sign vectors on a few fixed random configurations: a chain of z-turns and x-offsets
    has at most a few candidates, and the check is exact (1e-9) where they hold."""
    import itertools

    rng = np.random.default_rng(0)
    qs = rng.uniform(-np.pi, np.pi, (trials, table.n))
    M = np.diag([1.0, -1.0, 1.0])
    ref = [forward_kinematics(table, q) for q in qs]
    for s in itertools.product((1, -1), repeat=table.n):
        ok = True
        for q, frames in zip(qs, ref):
            mirrored = forward_kinematics(table, np.asarray(s) * q)
            ok = all(np.allclose(M @ a[:3, 3], b[:3, 3], atol=1e-9) for a, b in zip(frames, mirrored)) and \
                np.allclose(M @ frames[-1][:3, :3] @ M, mirrored[-1][:3, :3], atol=1e-9)
            if not ok:
                break
        if ok:
            return tuple(int(x) for x in s)
    return None
