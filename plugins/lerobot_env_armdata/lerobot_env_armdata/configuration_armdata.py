"""`--env.type=armdata`: armdata's tasks as a LeRobot `EnvConfig` (registered with lerobot's env registry).

    lerobot-eval --policy.path=pretrained/grasp --env.type=armdata --env.task=grasp --eval.n_episodes=10 \\
        --eval.batch_size=1 --policy.device=cpu --output_dir=out/lerobot_eval/grasp

Which simulation, and which cleaning statistics (the env hands stock policies `observation.state` and
`observation.environment_state` cleaned as their training dataset was), come from the first of:

1. `--env.dataset=ROOT`: an armdata dataset (its recipe's `env` block and its cleaning statistics);
2. the policy being evaluated (`--env.policy_path`, by default lerobot-eval's own `--policy.path`): an armdata
   policy folder (`armdata pretrain`: its training env, as `armdata eval` runs it) or a `lerobot-train` checkpoint
   (its `train_config.json` names the dataset it learnt from);
3. the task's defaults (clean sensors; raw sensors only, no cleaned state).

`--env.overrides='[task.delay_s=60, sensors.noise_std=0.0]'` then changes any field of armdata's EnvConfig (the
spelling of `armdata eval --env.<field>=value`). When the policy's folder is known its features are checked against
the task's before anything runs: a policy whose inputs or action do not fit is refused, naming the feature.

Seeds: lerobot-eval's episode i runs `reset(seed=--seed + i)`, the env's own seed, so `--seed=1000000` runs the
held-out seeds `armdata eval` starts from (armdata.eval.seeds).
"""

from __future__ import annotations

import json
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig

from armdata.constants import ARMDATA_META, OBS_ENV_STATE, OBS_IMAGES, OBS_SENSORS, OBS_STATE, TASKS
from armdata.errors import ConfigError, check_choice

GYM_PACKAGE = "gym_armdata"  # lerobot's gym ids are "<package>/<task>"
CAMERAS = ("front", "wrist")


def _dataset_source(root: Path) -> tuple[dict, dict | None, str]:
    """(env block, cleaning stats, what) of an armdata dataset."""
    from armdata.dataset.layout import check_format

    if not (root / ARMDATA_META).is_file():
        raise ConfigError(f"env.dataset={str(root)!r} is invalid: no {ARMDATA_META} there; allowed the root of a "
                          "dataset written by `armdata build`")
    meta = check_format(root)
    return meta["recipe"]["env"], (meta.get("cleaning") or {}).get("stats"), f"dataset {str(root)!r}"


def _policy_source(path: Path) -> tuple[dict, dict | None, str] | None:
    """(env block, cleaning stats, what) a policy folder records, or None for a folder that records none."""
    meta_file = path / "training" / "dataset_meta.json"
    if meta_file.is_file():  # `armdata pretrain`: the training env, as `armdata eval` uses it
        meta = json.loads(meta_file.read_text()).get("armdata", {})
        cleaning = (meta.get("cleaning") or {}).get("stats")
        return meta.get("recipe", {}).get("env", {}), cleaning, f"policy {str(path)!r}"
    train_cfg = path / "train_config.json"
    if train_cfg.is_file():  # `lerobot-train`: the dataset it learnt from
        root = (json.loads(train_cfg.read_text()).get("dataset") or {}).get("root")
        if root and (Path(root) / ARMDATA_META).is_file():
            env, cleaning, _ = _dataset_source(Path(root))
            return env, cleaning, f"policy {str(path)!r} (trained on dataset {root!r})"
        raise ConfigError(f"env.dataset is missing: policy {str(path)!r} was trained on dataset {root!r}, which is "
                          "not an armdata dataset here; allowed --env.dataset=ROOT, the armdata dataset it learnt "
                          "from (its cleaning statistics clean the observations)")
    return None


def _policy_features(path: Path) -> dict | None:
    cfg = path / "config.json"
    return json.loads(cfg.read_text()) if cfg.is_file() else None


def _txl_cleaning(path: Path) -> dict | None:
    """The cleaning statistics a Transformer-XL folder's preprocessor keeps (it cleans raw sensors itself)."""
    pre = path / "policy_preprocessor.json"
    if not pre.is_file():
        return None
    for step in json.loads(pre.read_text()).get("steps", []):
        if step.get("registry_name") == "txl_clean_sensors":
            return (step.get("config") or {}).get("cleaning")
    return None


@EnvConfig.register_subclass("armdata")
@dataclass
class ArmdataEnv(EnvConfig):
    task: str | None = "grasp"  # one of armdata.constants.TASKS
    fps: int = 10  # the control rate (set from the resolved env's sim.control_hz)
    dataset: str | None = None  # an armdata dataset: the env settings and the cleaning statistics to use
    policy_path: str | None = None  # the policy evaluated (default: --policy.path): its env, checked features
    overrides: list[str] = field(default_factory=list)  # armdata EnvConfig fields, e.g. [task.delay_s=60]
    features: dict[str, PolicyFeature] = field(default_factory=dict)  # set from the task (below)
    features_map: dict[str, str] = field(default_factory=dict)

    def __post_init__(self):
        check_choice("env.task", self.task, TASKS)
        if not (isinstance(self.overrides, list) and all(isinstance(o, str) and "=" in o for o in self.overrides)):
            raise ConfigError(f"env.overrides={self.overrides!r} is invalid: allowed a list of field=value of "
                              "armdata's EnvConfig, e.g. '[task.delay_s=60, sensors.noise_std=0.0]'")
        policy = self.policy_path
        if policy is None:
            from lerobot.configs import parser

            policy = parser.get_path_arg("policy")
        self._policy = Path(policy) if policy and Path(policy).is_dir() else None
        env_block, cleaning, what = {}, None, f"the defaults of task {self.task!r}"
        source = None
        if self.dataset:
            source = _dataset_source(Path(self.dataset))
        elif self._policy is not None:
            source = _policy_source(self._policy)
        if source is not None:
            env_block, cleaning, what = source
        self.source = what
        self._env = self._armdata_env(env_block, what)
        self.fps = int(self._env.sim.control_hz)
        self._sensor_names = self._channel_names()
        from armdata.cleaning import CleaningStats
        from armdata.dataset.layout import split_names

        self._cleaning = cleaning
        robot, task = ([], [])
        if cleaning is not None:
            stats = CleaningStats.from_dict(cleaning)
            if stats.names_in != self._sensor_names:
                raise ConfigError(f"env.task={self.task!r} is invalid for {what}: its cleaning statistics read "
                                  f"{len(stats.names_in)} sensor channels, the task's env has "
                                  f"{len(self._sensor_names)}; allowed the env it was built with")
            robot, task = split_names(stats.names_out)
        self._n_robot, self._n_task = len(robot), len(task)
        self._cameras: dict[str, tuple[int, int]] = {}
        pol = _policy_features(self._policy) if self._policy is not None else None
        if pol is not None:
            self._check_policy(pol)
        self.features, self.features_map = self._features()

    # --- resolution --------------------------------------------------------------------------------------------
    def _armdata_env(self, block: dict, what: str):
        import draccus

        from armdata.config import EnvConfig as ArmEnvConfig
        from armdata.config import task_config

        block = dict(block or {})
        if not block.get("task"):
            block["task"] = draccus.encode(task_config(self.task))
            block["task"]["type"] = self.task
        built_for = (block.get("task") or {}).get("type")
        if built_for != self.task:
            raise ConfigError(f"env.task={self.task!r} is invalid for {what}: it was made for task {built_for!r}; "
                              f"allowed --env.task={built_for!r} (or --env.dataset=ROOT of a {self.task} dataset)")
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "env.json"
            path.write_text(json.dumps(block))
            from armdata.dataset.recipe import parse_config

            with draccus.config_type("json"):
                try:  # every failure one ConfigError naming the field (armdata's own parsing)
                    return parse_config(ArmEnvConfig, path, [f"--{o.lstrip('-')}" for o in self.overrides],
                                        source=f"env.overrides for {what}")
                except ConfigError as e:
                    raise ConfigError(f"env.overrides={self.overrides!r} is invalid: {e}") from None

    def _channel_names(self) -> list[str]:
        from armdata.envs import ENV_CLASSES
        from armdata.envs.base import ARM_CHANNELS

        cls = ENV_CLASSES[self.task]
        return [c.name for c in ARM_CHANNELS] + [c.name for c in cls.task_class(self._env.task, self._env).channels()]

    def _check_policy(self, pol: dict) -> None:
        """ConfigError unless the policy's inputs and action are what this task's env gives and takes."""
        name = f"policy {str(self._policy)!r}"
        from armdata.actions import CommandCodec

        n_act = len(CommandCodec(self._env.actions).nvec)
        outs, ins = pol.get("output_features") or {}, pol.get("input_features") or {}
        act = outs.get("action")
        if act is None or list(act.get("shape", [])) != [n_act]:
            raise ConfigError(f"{name} does not fit env.task={self.task!r}: it predicts 'action' of shape "
                              f"{None if act is None else act.get('shape')}; the task's env takes ({n_act},): 6 joints' "
                              "bins or targets (rad), then the gripper")
        for key, ft in ins.items():
            shape = list(ft.get("shape", []))
            if key.startswith(OBS_IMAGES + "."):
                cam = key.removeprefix(OBS_IMAGES + ".")
                if cam not in CAMERAS or len(shape) != 3:
                    raise ConfigError(f"{name} does not fit env.task={self.task!r}: it reads {key!r} {shape}; the "
                                      f"env renders cameras {list(CAMERAS)} as (3, height, width)")
                self._cameras[cam] = (int(shape[1]), int(shape[2]))
        if pol.get("type") == "txl":  # it cleans the raw sensors with its own statistics
            cleaning = _txl_cleaning(self._policy)
            names = (cleaning or {}).get("names_in")
            if names is not None and list(names) != self._sensor_names:
                raise ConfigError(f"{name} does not fit env.task={self.task!r}: it reads {len(names)} sensor "
                                  f"channels ({', '.join(names[:4])}, ...), the task's env has "
                                  f"{len(self._sensor_names)} ({', '.join(self._sensor_names[:4])}, ...)")
            return
        given = {OBS_STATE: self._n_robot, OBS_ENV_STATE: self._n_task}
        for key, ft in ins.items():
            if key.startswith(OBS_IMAGES + "."):
                continue
            shape = list(ft.get("shape", []))
            if key not in given:
                raise ConfigError(f"{name} does not fit env.task={self.task!r}: it reads {key!r}, which the env does "
                                  f"not give; allowed inputs {OBS_STATE!r}, {OBS_ENV_STATE!r}, "
                                  f"{OBS_IMAGES}.<{'|'.join(CAMERAS)}>")
            if self._cleaning is None:
                raise ConfigError(f"{name} reads {key!r}, the state cleaned with its training dataset's statistics, "
                                  f"and {self.source} gives none; allowed --env.dataset=ROOT, the armdata dataset it "
                                  "learnt from")
            if shape != [given[key]]:
                raise ConfigError(f"{name} does not fit env.task={self.task!r}: its input {key!r} has shape "
                                  f"{tuple(shape)}, the task's env gives ({given[key]},) (cleaned as {self.source})")

    def _features(self) -> tuple[dict, dict]:
        from armdata.actions import CommandCodec

        n_act = len(CommandCodec(self._env.actions).nvec)
        feats = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(n_act,)),
                 "sensors": PolicyFeature(type=FeatureType.STATE, shape=(len(self._sensor_names),))}
        fmap = {"action": "action", "sensors": OBS_SENSORS}
        if self._n_robot:
            feats["agent_pos"] = PolicyFeature(type=FeatureType.STATE, shape=(self._n_robot,))
            fmap["agent_pos"] = OBS_STATE
        if self._n_task:
            feats["environment_state"] = PolicyFeature(type=FeatureType.ENV, shape=(self._n_task,))
            fmap["environment_state"] = OBS_ENV_STATE
        for cam, (h, w) in self._cameras.items():
            feats[f"pixels/{cam}"] = PolicyFeature(type=FeatureType.VISUAL, shape=(h, w, 3))
            fmap[f"pixels/{cam}"] = f"{OBS_IMAGES}.{cam}"
        return feats, fmap

    # --- what lerobot calls ------------------------------------------------------------------------------------
    @property
    def package_name(self) -> str:
        return GYM_PACKAGE

    @property
    def gym_kwargs(self) -> dict:
        return {"config": self._env, "cleaning": self._cleaning, "n_robot": self._n_robot,
                "cameras": dict(self._cameras)}

    @property
    def armdata_env(self):
        """armdata's EnvConfig of the env this config makes."""
        return self._env
