"""Dataset recipes: what `armdata build` simulates, how it cleans the sensors and where it writes the dataset.

A recipe is a YAML file parsed by draccus into `RecipeConfig`, the same object the command line spells as
`--field=value` (`armdata build recipes/grasp.yaml --episodes=4 --env.task.lift_height=0.12`). A suite
(`SuiteConfig`, e.g. recipes/paper.yaml) lists member recipes, each with its own overrides, and builds them all.

Not to be confused with LeRobot's own "recipes" (`lerobot/configs/recipe.py`): those are chat-message templates
for language annotations, not dataset recipes.

Every value is checked before any simulation starts; a bad one raises `ConfigError` naming the field, the value
and what is allowed.
"""

from __future__ import annotations

import contextlib
import dataclasses
import difflib
import hashlib
import io
import json
import re
import typing
from dataclasses import dataclass, field
from pathlib import Path

import draccus
import yaml

from armdata.cleaning import CleaningConfig
from armdata.config import EnvConfig, TaskConfig
from armdata.errors import ConfigError, check

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
# Recipe fields that change where or how fast a dataset is built, not what is in it: not part of the hash.
_NOT_HASHED = ("root", "workers", "overwrite")


@dataclass
class CameraConfig:
    enabled: bool = False  # record `observation.images.<name>` videos
    names: list[str] = field(default_factory=lambda: ["front"])  # cameras, from armdata.rollout.CAMERAS
    width: int = 96  # px
    height: int = 96

    def __post_init__(self):
        from armdata.rollout import CAMERAS

        check(isinstance(self.enabled, bool), "camera.enabled", self.enabled, "true or false")
        check(isinstance(self.names, list) and all(n in CAMERAS for n in self.names)
              and len(set(self.names)) == len(self.names), "camera.names", self.names,
              f"a list of distinct camera names from {list(CAMERAS)}")
        check(not self.enabled or len(self.names) > 0, "camera.names", self.names,
              "at least one camera when camera.enabled is true")
        for f_ in ("width", "height"):
            v = getattr(self, f_)
            check(isinstance(v, int) and 16 <= v <= 1024 and v % 2 == 0, f"camera.{f_}", v,
                  "an even integer in 16..1024 (yuv420p video needs even sizes)")

    @property
    def active(self) -> tuple[str, ...]:
        return tuple(self.names) if self.enabled else ()


LABELS = ("expert", "driver", "teacher")


@dataclass
class DaggerConfig:
    """DAgger (Ross et al. 2011): a policy drives the episodes and the expert labels every state it reaches."""

    policy: str | None = None  # policy folder (armdata pretrain --output) that drives; None: the expert drives
    expert_prob: float = 0.0  # chance per step that the expert's own command is executed instead (DAgger's beta)
    # the expert plans again wherever the rest of its plan no longer holds from the state the policy reached (its
    # `replan`); false: it answers by the plan it made at reset, from wherever the arm is (its feedback along it)
    replan: bool = True
    # who labels: "expert" (DAgger: `action` is the expert's answer in every state, every attempt is kept),
    # "driver" (filtered self-imitation, as in expert iteration: `action` is the executed command and only the
    # successful attempts are kept, so a policy acting with its shield teaches its own weights what the shield did)
    # or "teacher" (a policy folder, acting with teacher_acting, answers every state and every attempt is kept:
    # e.g. the same policy with its shield labels the states its unshielded self drives into)
    label: str = "expert"
    # acting-only fields set on the driver (policies.txl.configuration_txl.ACTING_FIELDS), e.g.
    # --dagger.acting='{shield: true, shield_unstick: true}'; {} acts as the folder was saved
    acting: dict[str, bool | int | float] = field(default_factory=dict)
    teacher: str | None = None  # label=teacher: the labelling policy folder (None: the driving policy's)
    teacher_acting: dict[str, bool | int | float] = field(default_factory=dict)  # its acting fields

    def __post_init__(self):
        check(self.policy is None or (isinstance(self.policy, str) and self.policy.strip() != ""), "dagger.policy",
              self.policy, "a policy folder path, or null")
        check(isinstance(self.expert_prob, (int, float)) and not isinstance(self.expert_prob, bool)
              and 0.0 <= self.expert_prob <= 1.0, "dagger.expert_prob", self.expert_prob, "a probability in 0..1")
        check(isinstance(self.replan, bool), "dagger.replan", self.replan, "true or false")
        check(self.label in LABELS, "dagger.label", self.label, " or ".join(repr(c) for c in LABELS))
        for name in ("acting", "teacher_acting"):
            check(isinstance(getattr(self, name), dict), f"dagger.{name}", getattr(self, name),
                  "a mapping of acting fields to values")
        check(self.teacher is None or (isinstance(self.teacher, str) and self.teacher.strip() != ""),
              "dagger.teacher", self.teacher, "a policy folder path, or null")
        check(self.teacher is None or self.label == "teacher", "dagger.teacher", self.teacher,
              "only with dagger.label=teacher")

    @property
    def teacher_folder(self) -> str | None:
        """The labelling policy of label=teacher (None for the other labels)."""
        return (self.teacher or self.policy) if self.label == "teacher" else None

    @property
    def active(self) -> bool:
        return self.policy is not None


@dataclass
class RecipeConfig:
    name: str = "grasp"  # dataset name: default root datasets/<name>/, default repo_id local/<name>
    env: EnvConfig = field(default_factory=EnvConfig)  # task, control rate, discretisation, sensor noise
    episodes: int = 20  # episodes in the dataset (successful ones, unless keep_failed)
    seed: int = 0  # per-episode seeds derive from it: armdata.rollout.episode_seed(seed, attempt)
    keep_failed: bool = False  # keep failed expert episodes (marked: next.success stays false, meta says so)
    # DART (Laskey et al. 2017): chance, per joint and step, that the command executed is one bin off the expert's.
    # `action` keeps the expert's label, so a policy sees the drift it will cause and the expert's correction;
    # `command.joint_target` holds what was executed.
    expert_noise: float = 0.0
    # DAgger: with dagger.policy set, that policy drives, the expert only labels (`action`), and every attempt is
    # kept whatever its outcome (the states before a failure are the ones worth labelling)
    dagger: DaggerConfig = field(default_factory=DaggerConfig)
    max_attempts: int = 0  # expert episodes to try at most (0 = 3 x episodes + 10)
    # keep only the scenes the expert plans with one of these kinds of plan (its PLANS; PathPlanning: cartesian,
    # direct, detour, rrt, none), e.g. [detour, rrt] for more of the scenes a policy finds hardest; the
    # others stop once planned. [] keeps every scene
    plans: list[str] = field(default_factory=list)
    cleaning: CleaningConfig = field(default_factory=CleaningConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    workers: int = 0  # simulation processes (0 = all cores); the dataset does not depend on it
    root: str | None = None  # output directory (default datasets/<name>)
    repo_id: str | None = None  # LeRobot repo id (default local/<name>)
    overwrite: bool = False  # replace a different dataset at root (only once the new one is complete)

    def __post_init__(self):
        check(isinstance(self.name, str) and bool(_NAME.match(self.name)), "name", self.name,
              "letters, digits, '_', '.', '-' (it names a directory)")
        _check_int("episodes", self.episodes, 1)
        _check_int("seed", self.seed, 0)
        _check_int("workers", self.workers, 0, "an integer >= 0 (0 = all cores)")
        _check_int("max_attempts", self.max_attempts, 0, "an integer >= 0 (0 = 3 x episodes + 10)")
        check(self.max_attempts == 0 or self.max_attempts >= self.episodes, "max_attempts", self.max_attempts,
              f"0 or at least episodes ({self.episodes})")
        check(isinstance(self.expert_noise, (int, float)) and 0.0 <= self.expert_noise <= 0.5, "expert_noise",
              self.expert_noise, "a probability in 0..0.5")
        for f_ in ("keep_failed", "overwrite"):
            check(isinstance(getattr(self, f_), bool), f_, getattr(self, f_), "true or false")
        check(self.root is None or (isinstance(self.root, str) and self.root.strip() != ""), "root", self.root,
              "a directory path")
        check(self.repo_id is None or (isinstance(self.repo_id, str) and re.match(r"^[\w.-]+/[\w.-]+$", self.repo_id)
                                       is not None), "repo_id", self.repo_id, "'owner/name', e.g. local/grasp")
        check(float(self.env.sim.control_hz).is_integer(), "env.sim.control_hz", self.env.sim.control_hz,
              "an integer rate (the dataset's fps)")
        self._check_plans()

    def _check_plans(self) -> None:
        plans = self.plans
        check(isinstance(plans, list) and all(isinstance(p, str) for p in plans), "plans", plans,
              "a list of plan kinds, e.g. [detour, rrt], or [] for every scene")
        if not plans:
            return
        from armdata.experts import EXPERTS  # the simulator: only when asked

        kinds = EXPERTS[self.env.task.name].PLANS if self.env.task.name in EXPERTS else ()
        check(bool(kinds), "plans", plans, f"[] for the {self.env.task.name} task: its expert has one kind of plan")
        bad = [p for p in plans if p not in kinds]
        check(not bad, "plans", plans, f"kinds of the {self.env.task.name} expert's plans: {', '.join(kinds)} "
              f"({', '.join(map(repr, bad))} is not one)")
        check(not self.dagger.active, "plans", plans,
              "[] with dagger.policy set (a DAgger build keeps every attempt the policy drives)")

    # --- derived -----------------------------------------------------------------------------------------------
    @property
    def root_path(self) -> Path:
        return Path(self.root) if self.root else Path("datasets") / self.name

    @property
    def dataset_repo_id(self) -> str:
        return self.repo_id or f"local/{self.name}"

    @property
    def fps(self) -> int:
        return int(self.env.sim.control_hz)

    @property
    def attempts_limit(self) -> int:
        return self.max_attempts or 3 * self.episodes + 10

    @property
    def task(self) -> str:
        return self.env.task.name


def _check_int(name: str, v, lo: int, allowed: str | None = None) -> None:
    check(isinstance(v, int) and not isinstance(v, bool) and v >= lo, name, v, allowed or f"an integer >= {lo}")


@dataclass
class SuiteMember:
    recipe: str  # recipe file, relative to the suite file
    name: str | None = None  # dataset name (default: the recipe's); also the sub-directory of the suite root
    args: list[str] = field(default_factory=list)  # overrides, spelt as on the command line


@dataclass
class SuiteConfig:
    """Several datasets built by one command, e.g. the paper's experiments (recipes/paper.yaml)."""

    suite: str = "paper"
    root: str | None = None  # member datasets go to <root>/<member name> (default datasets/<suite>)
    members: list[SuiteMember] = field(default_factory=list)

    def __post_init__(self):
        check(isinstance(self.suite, str) and bool(_NAME.match(self.suite)), "suite", self.suite,
              "letters, digits, '_', '.', '-'")
        check(len(self.members) > 0, "members", self.members, "a non-empty list of {recipe, name, args}")
        names = [m.name for m in self.members if m.name]
        check(len(set(names)) == len(names), "members", names, "distinct member names")


# --- parsing -------------------------------------------------------------------------------------------------
def recipe_to_dict(cfg: RecipeConfig) -> dict:
    return draccus.encode(cfg)


def recipe_hash(cfg: RecipeConfig | dict) -> str:
    """Identifies the dataset a recipe produces (fields that only affect where/how fast are left out). A DAgger
    policy counts by its weights, not its path; without one the `dagger` block is left out (hashes of recipes
    from before it existed stay the same)."""
    d = recipe_to_dict(cfg) if isinstance(cfg, RecipeConfig) else cfg
    d = {k: v for k, v in d.items() if k not in _NOT_HASHED}
    if not d.get("plans"):  # every scene: the hashes of datasets from before `plans` existed stay the same
        d.pop("plans", None)
    dagger = d.pop("dagger", None) or {}
    # defaults are left out: hashes of DAgger datasets from before these options stay the same
    for key, default in (("replan", True), ("label", "expert"), ("acting", {}), ("teacher", None),
                         ("teacher_acting", {})):
        if dagger.get(key, default) == default:
            dagger.pop(key, None)
    if dagger.get("policy") is not None:
        d["dagger"] = {**dagger, "policy": policy_fingerprint(dagger["policy"])}
        if dagger.get("teacher") is not None:
            d["dagger"]["teacher"] = policy_fingerprint(dagger["teacher"])
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


def policy_fingerprint(folder: str | Path) -> str:
    """sha256 prefix of a policy folder's weights and config ("missing" when it has none)."""
    h = hashlib.sha256()
    for name in ("config.json", "model.safetensors"):
        p = Path(folder) / name
        if not p.is_file():
            return "missing"
        h.update(p.read_bytes())
    return h.hexdigest()[:16]


def is_suite_file(path: str | Path) -> bool:
    data = _load_yaml(Path(path))
    return isinstance(data, dict) and "members" in data


def _load_yaml(path: Path):
    if not path.is_file():
        raise ConfigError(f"recipe file {str(path)!r} does not exist" +
                          (" (it is a directory)" if path.is_dir() else ""))
    try:
        return yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise ConfigError(f"recipe file {str(path)!r} is not valid YAML: {e}") from None


def parse_recipe(path: str | Path | None, args: list[str] = ()) -> RecipeConfig:
    """RecipeConfig from a YAML file (or None: defaults) plus command-line overrides; ConfigError on bad input."""
    if path is not None:
        _check_keys(RecipeConfig, _load_yaml(Path(path)), str(path))
    source = f"{path}" + (" with the command-line overrides" if args else "") if path else "the command line"
    return parse_config(RecipeConfig, path, list(args), source=source)


def parse_suite(path: str | Path, args: list[str] = ()) -> list[RecipeConfig]:
    """The member recipes of a suite file. `--root` / `--suite` set suite fields; other args go to every member."""
    suite_fields = {f.name for f in dataclasses.fields(SuiteConfig)} - {"members"}
    own = [a for a in args if a.lstrip("-").split("=", 1)[0] in suite_fields]
    rest = [a for a in args if a not in own]
    _check_keys(SuiteConfig, _load_yaml(Path(path)), str(path))
    suite = parse_config(SuiteConfig, path, own, source=str(path))
    root = Path(suite.root) if suite.root else Path("datasets") / suite.suite
    recipes = []
    for i, m in enumerate(suite.members):
        member_path = (Path(path).parent / m.recipe)
        try:
            cfg = parse_recipe(member_path, [*m.args, *rest])
        except ConfigError as e:
            raise ConfigError(f"suite member {i} ({m.recipe}): {e}") from None
        name = m.name or cfg.name
        root_given = any(a.lstrip("-").startswith("root=") for a in [*m.args, *rest])
        cfg = dataclasses.replace(cfg, name=name, root=cfg.root if root_given else str(root / name))
        recipes.append(cfg)
    names = [r.name for r in recipes]
    dup = sorted({n for n in names if names.count(n) > 1})
    check(not dup, "members", dup, "distinct dataset names (set `name` on members that share a recipe)")
    return recipes


def load_build_plan(path: str | Path, args: list[str] = ()) -> list[RecipeConfig]:
    """Recipes to build for `armdata build PATH ARGS...` (one, or a suite's members)."""
    return parse_suite(path, args) if is_suite_file(path) else [parse_recipe(path, args)]


def _check_keys(cls, data, source: str) -> None:
    """Every unknown key of a recipe file at once (draccus stops at the first), with the valid ones."""
    if data is None:
        return
    if not isinstance(data, dict):
        raise ConfigError(f"recipe file {source!r} must hold a mapping of fields, got {type(data).__name__}")
    problems: list[str] = []
    _unknown_keys(cls, data, (), problems)
    if problems:
        raise ConfigError(f"{source}: " + "; ".join(problems))


def _unknown_keys(cls, data: dict, path: tuple[str, ...], out: list[str]) -> None:
    if issubclass(cls, draccus.ChoiceRegistry):
        choices = cls.get_known_choices()
        if data.get("type") not in choices:
            return  # draccus reports a missing or unknown type, with the choices
        cls = choices[data["type"]]
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    valid = sorted(names | ({"type"} if issubclass(cls, draccus.ChoiceRegistry) else set()))
    for key, value in data.items():
        where = ".".join((*path, str(key)))
        if key not in valid:
            near = difflib.get_close_matches(str(key), valid, n=1)
            out.append(f"unknown key {where!r}" + (f" (did you mean {near[0]!r}?)" if near else "")
                       + f"; valid keys{' under ' + repr('.'.join(path)) if path else ''} ({cls.__name__}): "
                       + ", ".join(valid))
            continue
        if key == "type":
            continue
        t = hints[key]
        sub = next((a for a in (t, *typing.get_args(t)) if dataclasses.is_dataclass(a)), None)
        if sub is not None and isinstance(value, dict):
            _unknown_keys(sub, value, (*path, key), out)
        elif typing.get_origin(t) is list and isinstance(value, list):
            (item,) = typing.get_args(t) or (None,)
            if dataclasses.is_dataclass(item):
                for i, v in enumerate(value):
                    if isinstance(v, dict):
                        _unknown_keys(item, v, (*path, f"{key}[{i}]"), out)


def parse_config(cls, path, args: list[str], source: str):
    """draccus.parse with every failure turned into one ConfigError naming the field, value and what is allowed."""
    stderr = io.StringIO()
    try:
        with contextlib.redirect_stderr(stderr):
            return draccus.parse(cls, config_path=str(path) if path else None, args=args)
    except ConfigError as e:
        raise ConfigError(_prefix_env(str(e))) from None
    except SystemExit as e:  # argparse: unknown option, bad choice
        raise ConfigError(_argparse_message(cls, stderr.getvalue(), args)) from e
    except draccus.utils.DecodingError as e:
        raise ConfigError(_decoding_message(cls, e, source)) from None
    except draccus.utils.ParsingError as e:
        cause = e.__cause__ or e.__context__
        while cause is not None and not isinstance(cause, ConfigError) and (cause.__cause__ or cause.__context__):
            cause = cause.__cause__ or cause.__context__
        if isinstance(cause, ConfigError):
            raise ConfigError(_prefix_env(str(cause))) from None
        raise ConfigError(f"{source}: {e}") from None


def _prefix_env(msg: str) -> str:
    """EnvConfig's own checks name fields relative to env (`task.delay_s`); in a recipe they live under env."""
    if msg.split(".", 1)[0] in {f.name for f in dataclasses.fields(EnvConfig)}:
        return "env." + msg
    return msg


def _argparse_message(cls, err: str, args: list[str]) -> str:
    line = next((ln.split("error:", 1)[1].strip() for ln in err.splitlines() if "error:" in ln), err.strip())
    if line.startswith("unrecognized arguments"):
        valid = sorted(_all_keys(cls))
        bad = [a.lstrip("-").split("=", 1)[0] for a in line.split(":", 1)[1].split() if a.startswith("--")]
        parts = []
        for b in bad:
            near = difflib.get_close_matches(b, valid, n=3)
            parts.append(f"unknown option --{b}" + (f" (did you mean {', '.join('--' + n for n in near)}?)"
                                                     if near else ""))
        top = sorted({k.split(".")[0] for k in valid})
        nested = next((k for k in sorted(valid, key=len) if k.count(".") >= 2), None) or \
            next((k for k in valid if "." in k), None)
        return ("; ".join(parts) + f". Valid options: --{', --'.join(top)}"
                + (f" and their sub-fields, e.g. --{nested}" if nested else ""))
    return line


def _decoding_message(cls, e, source: str) -> str:
    path = tuple(e.args[0]) if e.args and isinstance(e.args[0], tuple | list) else ()
    msg = str(e.args[1]) if len(e.args) > 1 else str(e)
    m = re.match(r"The fields (.*) are not valid for (\w+)", msg)
    where = ".".join(path)
    if m:
        bad = [b.strip(" `") for b in m.group(1).split(",")]
        target = _find_dataclass(cls, m.group(2))
        valid = sorted(f.name for f in dataclasses.fields(target)) if target else []
        if target is not None and issubclass(target, TaskConfig):
            valid = ["type", *valid]
        keys = ", ".join(repr(".".join((*path, b))) for b in bad)
        return (f"unknown key {keys} in {source}: valid keys" + (f" under {where!r}" if where else "")
                + f" ({m.group(2)}) are: {', '.join(valid)}")
    m = re.match(r"Couldn't parse (.*) into (?:an? )?(\w+)", msg)
    if m:
        return f"{where}={m.group(1)} is invalid: allowed {_type_phrase(m.group(2))} (in {source})"
    return f"{where + ': ' if where else ''}{msg} (in {source})"


def _type_phrase(t: str) -> str:
    return {"int": "an integer", "float": "a number", "bool": "true or false", "str": "a string"}.get(t, f"a {t}")


def _dataclasses_in(cls, seen=None):
    seen = set() if seen is None else seen
    if cls in seen:
        return seen
    seen.add(cls)
    if isinstance(cls, type) and issubclass(cls, draccus.ChoiceRegistry):
        for sub in cls.get_known_choices().values():
            _dataclasses_in(sub, seen)
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        for t in (hints[f.name], *typing.get_args(hints[f.name])):
            if dataclasses.is_dataclass(t):
                _dataclasses_in(t, seen)
    return seen


def _find_dataclass(root, name: str):
    return next((c for c in _dataclasses_in(root) if c.__name__ == name), None)


def _all_keys(cls, prefix: str = "") -> set[str]:
    keys = set()
    hints = typing.get_type_hints(cls)
    subs = [cls]
    if issubclass(cls, draccus.ChoiceRegistry):
        keys.add(prefix + "type")
        subs = list(cls.get_known_choices().values())
    for sub in subs:
        hints = typing.get_type_hints(sub)
        for f in dataclasses.fields(sub):
            t = hints[f.name]
            keys.add(prefix + f.name)
            if dataclasses.is_dataclass(t):
                keys |= _all_keys(t, prefix + f.name + ".")
    return keys
