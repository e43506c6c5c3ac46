"""`fuzzy`: a Mamdani fuzzy controller (scikit-fuzzy) for the four tasks.

Two inputs, each step:

* `distance`: the measured TCP's distance (m) to the route's current waypoint (`armdata.baselines.common.Route`:
  above the cube / grasp / lift; vias and goal; the latched target), the TCP from the encoder channels (held
  over dropped readings and spikes) through the robot's own forward kinematics;
* `clearance`: the smallest gap (m) between the arm's geoms (own model, at the current command target) and the
  nearest obstacle: path_planning's observed spheres; dynamic_obstacles' spheres at their positions predicted
  `horizon` s ahead from their observed velocities; delayed_reach's targets that were not cued (touching one
  fails), as spheres of the goal tolerance; none in grasp (the input then sits at the top of its range).

Two outputs, Mamdani (AND = min, min implication, max aggregation, centroid defuzzification; `Mamdani`,
on scikit-fuzzy's membership and defuzzification functions):

* `step`: how far (m) the TCP moves this step towards the waypoint: the joint change is the IK direction, the
  damped-least-squares IK solution (own model; top-down for grasp and delayed_reach) of the point `step` along
  the straight line to the waypoint, minus the command target;
* `repulse`: how far (m) to push the arm away from the nearest obstacle: along the clearance's joint gradient
  (central differences on the own model), scaled so that the first-order clearance gain is `repulse`.

Rules (D = distance, C = clearance):
  C safe & D far -> step large; C safe & D mid -> step medium; D near -> step small;
  C close -> step small, repulse some; C danger -> step zero, repulse strong; C safe -> repulse none.
While the route holds (delayed_reach before `go`) the command holds the home targets.

The universes' scales (`FuzzyParams`: `step_max`, `d_far`, `c_safe`, `repulse_max`) were tuned on seeds 0..29 (below
HELD_OUT_SEED); the grid and the success of each setting: docs/experiments/baselines.md ("fuzzy").
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from armdata.baselines.common import ClassicController, Goal, RouteParams, controller_env


@dataclass(frozen=True)
class FuzzyParams:
    step_max: float = 0.02  # m per step: the top of the `step` universe
    d_far: float = 0.15  # m: distance from which the waypoint is "far" (mid peaks at d_far / 2.5)
    c_safe: float = 0.08  # m: clearance from which the arm is "safe" (danger below c_safe / 4)
    repulse_max: float = 0.02  # m per step: the top of the `repulse` universe
    horizon: float = 0.3  # dynamic_obstacles: s ahead the obstacles are predicted
    route: RouteParams = field(default_factory=RouteParams)


# Tuned on seeds 0..29 by grid search (docs/experiments/baselines.md, "fuzzy"; ties go to the first setting of
# the grid). Fields not named keep the defaults above.
PARAMS: dict[str, FuzzyParams] = {
    "grasp": FuzzyParams(step_max=0.01, d_far=0.08),  # 30/30
    "path_planning": FuzzyParams(step_max=0.03, c_safe=0.04, repulse_max=0.005),  # 26/30
    "dynamic_obstacles": FuzzyParams(step_max=0.03, c_safe=0.12, horizon=0.3),  # 27/30
    "delayed_reach": FuzzyParams(step_max=0.02),  # 30/30 at a 30 s delay
}


def membership(p: FuzzyParams) -> dict:
    """The universes and membership functions (scikit-fuzzy trimf / trapmf) of the two inputs and two outputs."""
    import skfuzzy as fuzz

    d_top, c_top, s, r = 4 * p.d_far, 2 * p.c_safe, p.step_max, p.repulse_max
    D, C = np.linspace(0.0, d_top, 201), np.linspace(0.0, c_top, 201)
    S, R = np.linspace(0.0, s, 101), np.linspace(0.0, r, 101)
    return {
        "distance": (D, {"near": fuzz.trapmf(D, [0, 0, p.d_far / 10, p.d_far / 4]),
                         "mid": fuzz.trimf(D, [p.d_far / 10, p.d_far / 2.5, p.d_far]),
                         "far": fuzz.trapmf(D, [p.d_far / 2.5, p.d_far, d_top, d_top])}),
        "clearance": (C, {"danger": fuzz.trapmf(C, [0, 0, p.c_safe / 8, p.c_safe / 4]),
                          "close": fuzz.trimf(C, [p.c_safe / 8, p.c_safe / 2, p.c_safe]),
                          "safe": fuzz.trapmf(C, [p.c_safe / 2, p.c_safe, c_top, c_top])}),
        "step": (S, {"zero": fuzz.trimf(S, [0, 0, s / 8]), "small": fuzz.trimf(S, [0, s / 6, s / 3]),
                     "medium": fuzz.trimf(S, [s / 4, s / 2, 3 * s / 4]),
                     "large": fuzz.trapmf(S, [s / 2, 3 * s / 4, s, s])}),
        "repulse": (R, {"none": fuzz.trimf(R, [0, 0, r / 8]), "some": fuzz.trimf(R, [r / 8, r / 3, 2 * r / 3]),
                        "strong": fuzz.trapmf(R, [r / 3, 2 * r / 3, r, r])}),
    }


# the rule base: ((input, term) ANDed ...) -> (output, term)
RULES = (
    ((("clearance", "safe"), ("distance", "far")), ("step", "large")),
    ((("clearance", "safe"), ("distance", "mid")), ("step", "medium")),
    ((("distance", "near"),), ("step", "small")),
    ((("clearance", "close"),), ("step", "small")),
    ((("clearance", "danger"),), ("step", "zero")),
    ((("clearance", "safe"),), ("repulse", "none")),
    ((("clearance", "close"),), ("repulse", "some")),
    ((("clearance", "danger"),), ("repulse", "strong")),
)


class Mamdani:
    """Mamdani inference over `RULES` with scikit-fuzzy's primitives: memberships by `interp_membership`, AND =
    min, min implication (clipping), max aggregation, `defuzz(..., "centroid")`. The same result as
    `skfuzzy.control.ControlSystemSimulation` on the same rules (`control_system`, tested), ~8x cheaper per call
    (its graph machinery costs ~8 ms a step)."""

    def __init__(self, p: FuzzyParams):
        self.mf = membership(p)
        self.top = {k: float(u[-1]) for k, (u, _) in self.mf.items()}

    def __call__(self, distance: float, clearance: float) -> tuple[float, float]:
        import skfuzzy as fuzz

        x = {"distance": float(np.clip(distance, 0.0, self.top["distance"])),
             "clearance": float(np.clip(clearance, 0.0, self.top["clearance"]))}
        mu = {(v, t): float(fuzz.interp_membership(self.mf[v][0], m, x[v]))
              for v in x for t, m in self.mf[v][1].items()}
        agg = {o: np.zeros_like(self.mf[o][0]) for o in ("step", "repulse")}
        for ante, (o, t) in RULES:
            w = min(mu[a] for a in ante)
            if w > 0:
                agg[o] = np.fmax(agg[o], np.fmin(w, self.mf[o][1][t]))
        return tuple(float(fuzz.defuzz(self.mf[o][0], agg[o], "centroid")) if agg[o].any() else 0.0
                     for o in ("step", "repulse"))


def control_system(p: FuzzyParams):
    """The same rule base as a `skfuzzy.control.ControlSystemSimulation` (the reference `Mamdani` is checked
    against)."""
    from skfuzzy import control as ctrl

    mf = membership(p)
    var = {k: (ctrl.Antecedent if k in ("distance", "clearance") else ctrl.Consequent)(u, k)
           for k, (u, _) in mf.items()}
    for k, (_, terms) in mf.items():
        for t, m in terms.items():
            var[k][t] = m
    rules = []
    for ante, (o, t) in RULES:
        term = var[ante[0][0]][ante[0][1]]
        for v, tt in ante[1:]:
            term = term & var[v][tt]
        rules.append(ctrl.Rule(term, var[o][t]))
    return ctrl.ControlSystemSimulation(ctrl.ControlSystem(rules), cache=False)


class FuzzyController(ClassicController):
    """Mamdani fuzzy step + repulsion on the IK direction (see the module docstring)."""

    def __init__(self, env, params: FuzzyParams | None = None, **overrides):
        task = controller_env(env)[0].task.name
        self.params = replace(params or PARAMS[task], **overrides)
        super().__init__(env, self.params.route)
        self.infer = Mamdani(self.params)  # (distance, clearance) m -> (step, repulse) m
        self.c_top = self.infer.top["clearance"]

    def spheres(self) -> tuple[np.ndarray, np.ndarray]:
        """The obstacles the clearance input measures, as spheres (centres (n, 3), radii (n,))."""
        task, obs = self.task, self.obs
        if task == "path_planning":
            o = obs.obstacles()
            return o[:, :3], o[:, 3]
        if task == "dynamic_obstacles":
            o = obs.obstacles()
            return o[:, :3] + self.params.horizon * o[:, 3:], np.full(len(o), self.env_config.task.obstacle_radius)
        if task == "delayed_reach" and self.route.cued is not None:
            t = self.route.others(obs)
            return t, np.full(len(t), self.env_config.task.goal_tolerance)
        return np.zeros((0, 3)), np.zeros(0)

    def move(self, goal: Goal) -> np.ndarray:
        q_cmd = self.obs.q_cmd
        if goal.hold_q is not None:
            return goal.hold_q - q_cmd
        tcp = self.measured_tcp()
        tcp_cmd = self.model.fk(q_cmd)
        centres, radii = self.spheres()
        clearance, grad = self.model.clearance_gradient(q_cmd, centres, radii)
        e = goal.pos - tcp
        dist = float(np.linalg.norm(e))
        step, repulse = self.infer(dist, clearance if np.isfinite(clearance) else self.c_top)
        # the IK direction: the point `step` along the line to the waypoint (from the command target's TCP, so
        # the step is where the arm is being sent), solved with the own model
        e_cmd = goal.pos - tcp_cmd
        n_cmd = float(np.linalg.norm(e_cmd))
        point = goal.pos if n_cmd <= step else tcp_cmd + e_cmd * (step / n_cmd)
        dq = self.model.solve(point, goal.quat, q_cmd) - q_cmd
        g2 = float(grad @ grad)
        if repulse > 0 and g2 > 1e-12:
            dq = dq + grad * (repulse / g2)
        return dq
