"""`RunSpec`: one experiment as a frozen value, read from a TOML (or JSON) file or built in code.

A spec names the environment, the method, the seeds and episodes, and every setting of
the method: the `DDPGConfig`, Stable-Baselines3 keyword arguments, the safety wrapper's
options and the reward shaping. `adrctl train --config run.toml` reads one, `adrctl sweep`
varies its fields, and every run folder keeps the resolved spec in ``config.json``.

Example ``run.toml``::

    env = "keep-straight"            # or a gymnasium id, or "my_pkg.tasks:Waypoint-v0"
    method = "ddpg+adr"
    seeds = "0-2"                    # or [0, 1, 2]
    episodes = 300
    imports = ["my_pkg.tasks"]       # imported in every worker (registers envs, methods)

    [ddpg]
    batch_size = 64
    learning_starts = 1000           # [transitions]

    [safety]                         # keyword arguments of ADRSafetyWrapper
    solver = "daqp"

Unknown keys, at the top level or inside a table, raise `ConfigError` naming the key.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import os
import re
import sys
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib
import tomllib

from adrctl.errors import ConfigError
from adrctl.rl.ddpg import DDPGConfig
from adrctl.rl.runs import read_json_object

TASKS: dict[str, str] = {
    "keep-straight": "adrctl/KeepStraight-v0",
    "intermediate-station": "adrctl/IntermediateStation-v0",
}
"""Task names of the paper and their gymnasium ids."""

VARIANTS: tuple[str, ...] = ("openai", "mpe2")
"""Particle physics variants of `adrctl.models.particle` (built-in tasks only)."""

DEFAULT_CHECKPOINT_EVERY = 1000
"""Episodes between checkpoints unless told otherwise."""


MAX_SEEDS = 10_000
"""Most seeds one `parse_seeds` text may name (checked before the ranges are expanded)."""

MAX_SEED = 2**32 - 1
"""Largest seed (numpy's and torch's seeding take 32-bit values everywhere)."""


def parse_seeds(text: str) -> list[int]:
    """Parse "0-4", "0,2,5-7" or "3" into a sorted list of distinct non-negative seeds.

    At most `MAX_SEEDS` seeds, each at most `MAX_SEED`, both checked before expanding.
    """
    seeds: set[int] = set()
    count = 0
    parts = [p.strip() for p in str(text).split(",")]
    if not any(parts):
        raise ConfigError(f"seeds: expected e.g. '0-4' or '0,2,5-7', got {text!r}")
    for part in parts:
        if not part:
            raise ConfigError(f"seeds: empty item in {text!r}")
        lo_text, sep, hi_text = part.partition("-")
        try:
            lo = int(lo_text)
            hi = int(hi_text) if sep else lo
        except ValueError as exc:
            raise ConfigError(
                f"seeds: expected integers or ranges like '0-4', got {part!r} in {text!r}"
            ) from exc
        if lo < 0 or hi < lo:
            raise ConfigError(f"seeds: expected a range 'a-b' with 0 <= a <= b, got {part!r}")
        if hi > MAX_SEED:
            raise ConfigError(f"seeds: expected seeds <= {MAX_SEED}, got {part!r}")
        count += hi - lo + 1
        if count > MAX_SEEDS:
            raise ConfigError(
                f"seeds: expected at most {MAX_SEEDS} seeds, got {text!r} (at least {count})"
            )
        seeds.update(range(lo, hi + 1))
    return sorted(seeds)


def _seeds(value: Any) -> tuple[int, ...]:
    if isinstance(value, str):
        return tuple(parse_seeds(value))
    if isinstance(value, bool):
        raise ConfigError(f"seeds: expected an integer, a list or a text like '0-4', got {value!r}")
    if isinstance(value, int):
        value = [value]
    try:
        items = list(value)
    except TypeError as exc:
        raise ConfigError(f"seeds: expected a list of integers, got {value!r}") from exc
    if not all(
        isinstance(s, (int, np.integer)) and not isinstance(s, (bool, np.bool_)) for s in items
    ):  # 1.5 ran seed 1 before
        raise ConfigError(f"seeds: expected a list of integers, got {value!r}")
    seeds = [int(s) for s in items]
    if not seeds or min(seeds) < 0:
        raise ConfigError(f"seeds: expected one or more integers >= 0, got {value!r}")
    if max(seeds) > MAX_SEED:  # as `parse_seeds` (the command line's --seeds)
        raise ConfigError(f"seeds: expected seeds <= {MAX_SEED}, got {max(seeds)}")
    if len(seeds) > MAX_SEEDS:
        raise ConfigError(f"seeds: expected at most {MAX_SEEDS} seeds, got {len(seeds)}")
    if len(set(seeds)) != len(seeds):
        raise ConfigError(f"seeds: expected distinct seeds, got {value!r}")
    return tuple(seeds)


MAX_EPISODES = 10**9
"""Most episodes of one run (and checkpoint interval): far beyond any run, below overflow."""


def _positive_int(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ConfigError(f"{name}: expected an integer >= 1, got {value!r}")
    if value > MAX_EPISODES:
        raise ConfigError(f"{name}: expected at most {MAX_EPISODES:_}, got {value:_}")
    return int(value)


def _table(name: str, value: Any) -> dict[str, Any]:
    if not isinstance(value, Mapping):
        raise ConfigError(f"{name}: expected a table of options, got {value!r}")
    return {str(k): v for k, v in value.items()}


@dataclass(frozen=True)
class RunSpec:
    """One experiment: environment, method, seeds, episodes and all the method's settings.

    The dict fields are copied at construction; treat them as read-only.
    """

    env: str = "keep-straight"
    """A task name ("keep-straight", "intermediate-station"), a registered gymnasium id,
    or "module:EnvId" (the module is imported first, in every worker)."""
    method: str = "ddpg"
    """A registered method (`adrctl.rl.methods.METHODS`), e.g. "ddpg+adr" or "sb3-sac+adr"."""
    seeds: tuple[int, ...] = (0,)
    """Seeds; one run per seed."""
    episodes: int = 100
    """Episodes per run."""
    variant: str = "openai"
    """Particle physics variant of the built-in tasks ("openai" or "mpe2"); ignored otherwise."""
    env_options: dict[str, Any] = field(default_factory=dict)
    """Keyword arguments of `gymnasium.make` (for the built-in tasks, besides `variant`)."""
    imports: tuple[str, ...] = ()
    """Modules imported before the env is made, in every process (registering envs, methods)."""
    ddpg: DDPGConfig = field(default_factory=DDPGConfig)
    """DDPG hyperparameters (methods "ddpg*")."""
    sb3: dict[str, Any] = field(default_factory=dict)
    """Keyword arguments of the Stable-Baselines3 algorithm (methods "sb3-*")."""
    safety: dict[str, Any] = field(default_factory=dict)
    """Keyword arguments of `ADRSafetyWrapper`, over the method's own (methods "*+adr*")."""
    shaping: dict[str, Any] = field(default_factory=dict)
    """Options of `RewardShapingWrapper` ("potential" as "module:function", "until", "term")."""
    checkpoint_every: int = DEFAULT_CHECKPOINT_EVERY
    """Episodes between checkpoints (one is also written at the end)."""

    def __post_init__(self) -> None:
        if not isinstance(self.env, str) or not self.env:
            raise ConfigError(f"env: expected a task name or gymnasium id, got {self.env!r}")
        if not isinstance(self.method, str) or not self.method:
            raise ConfigError(f"method: expected a method name, got {self.method!r}")
        object.__setattr__(self, "seeds", _seeds(self.seeds))
        object.__setattr__(self, "episodes", _positive_int("episodes", self.episodes))
        object.__setattr__(
            self, "checkpoint_every", _positive_int("checkpoint_every", self.checkpoint_every)
        )
        if self.variant not in VARIANTS:
            raise ConfigError(
                f"variant: expected one of {', '.join(VARIANTS)}, got {self.variant!r}"
            )
        imports = (self.imports,) if isinstance(self.imports, str) else self.imports
        if not isinstance(imports, (list, tuple)) or not all(
            isinstance(m, str) and m for m in imports
        ):
            raise ConfigError(f"imports: expected a list of module names, got {self.imports!r}")
        object.__setattr__(self, "imports", tuple(imports))
        if not isinstance(self.ddpg, DDPGConfig):
            raise ConfigError(f"ddpg: expected a DDPGConfig, got {self.ddpg!r}")
        for name in ("env_options", "sb3", "safety", "shaping"):
            object.__setattr__(self, name, _table(name, getattr(self, name)))

    def replace(self, **changes: Any) -> RunSpec:
        """A copy with `changes`; dotted names set one field of a table ("ddpg.tau", "safety.x")."""
        return RunSpec.from_dict(_set_dotted(self.to_dict(), changes))

    def to_dict(self) -> dict[str, Any]:
        """JSON- and TOML-compatible dict of every field (the resolved spec)."""
        return {
            "env": self.env,
            "method": self.method,
            "seeds": list(self.seeds),
            "episodes": self.episodes,
            "variant": self.variant,
            "env_options": dict(self.env_options),
            "imports": list(self.imports),
            "ddpg": self.ddpg.to_dict(),
            "sb3": dict(self.sb3),
            "safety": dict(self.safety),
            "shaping": dict(self.shaping),
            "checkpoint_every": self.checkpoint_every,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, where: str = "spec") -> RunSpec:
        """Build a spec from a dict such as a parsed TOML file; unknown keys raise `ConfigError`.

        Args:
            data: the fields; "task" is accepted for "env", and "ddpg" is a table of
                `DDPGConfig` fields.
            where: named in error messages (e.g. the file).
        """
        d = dict(data)
        if "task" in d:
            if "env" in d:
                raise ConfigError(f"{where}: give 'env' or 'task', not both")
            d["env"] = d.pop("task")
        known = {f.name for f in dataclasses.fields(cls)}
        for key in d:
            if key not in known:
                raise ConfigError(
                    f"{where}: unknown key {key!r}; expected one of {', '.join(sorted(known))}"
                )
        if "ddpg" in d and not isinstance(d["ddpg"], DDPGConfig):
            table = _table("ddpg", d["ddpg"])
            fields = {f.name for f in dataclasses.fields(DDPGConfig)}
            for key in table:
                if key not in fields:
                    raise ConfigError(
                        f"{where}: unknown key 'ddpg.{key}'; expected one of "
                        f"{', '.join(sorted(fields))}"
                    )
            try:
                d["ddpg"] = DDPGConfig.from_dict(table)
            except ConfigError as exc:
                raise _located(exc, where) from exc
        if "imports" in d and isinstance(d["imports"], list):
            d["imports"] = tuple(d["imports"])
        try:
            return cls(**d)
        except ConfigError as exc:  # a bad value: named with the file it came from
            raise _located(exc, where) from exc


def _located(exc: ConfigError, where: str) -> ConfigError:
    """`exc` with `where` (a file) in front of its message; as it is for the default "spec"."""
    return exc if where == "spec" else ConfigError(f"{where}: {exc}")


def _set_dotted(base: dict[str, Any], changes: Mapping[str, Any]) -> dict[str, Any]:
    """`base` with `changes` applied; "a.b" sets key b of table a."""
    out = json.loads(json.dumps(base))
    for key, value in changes.items():
        head, dot, tail = key.partition(".")
        if not dot:
            out[key] = value
            continue
        if head not in out or not isinstance(out[head], dict):
            raise ConfigError(f"{key}: {head!r} is not a table of the spec")
        out[head][tail] = value
    return out


def read_toml(path: Path) -> dict[str, Any]:
    """The parsed TOML file (`tomllib`); an unreadable or malformed file is a `ConfigError`."""
    try:
        return tomllib.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{path}: cannot read the file: {exc}") from exc


def toml_value(text: str) -> Any:
    """`text` read as a TOML value (true, 1e-3, "a", [1, 2]); text that is none is kept as is."""
    try:
        return tomllib.loads(f"v = {text.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        return text.strip()


def load_spec(
    path: str | os.PathLike[str], *, required: Iterable[str] = (), **overrides: Any
) -> RunSpec:
    """Read a `RunSpec` from a TOML file (or a JSON file such as a run's config.json spec).

    Args:
        path: the file.
        required: fields the file must set (or `overrides`), instead of taking their
            defaults silently (`adrctl train --config` asks for those of env, method and
            episodes that its command line does not give; "task" counts as "env").
        overrides: fields that replace the file's (dotted names for table fields).

    Raises:
        ConfigError: an unreadable file, one that sets no field, a required field missing,
            or a bad field (named).
    """
    p = Path(path)
    if p.suffix.lower() == ".json":
        data = read_json_object(p, "the run spec")
        data = data.get("spec", data)
        if not isinstance(data, dict):
            raise ConfigError(f"{p}: expected `spec` to be an object, got {type(data).__name__}")
    else:
        data = read_toml(p)
    if not data:  # an empty file would silently run the defaults (keep-straight, ddpg, ...)
        raise ConfigError(f"{p}: the file sets no field; expected at least env and method")
    merged = _set_dotted(data, overrides)
    missing = [k for k in required if k not in merged and not (k == "env" and "task" in merged)]
    if missing:
        raise ConfigError(
            f"{p}: expected {', '.join(missing)} in the file (or on the command line: "
            f"{', '.join('--' + k for k in missing)}); it sets {', '.join(sorted(merged))}"
        )
    # A bad value may come from the file or from `overrides` (the command line): say both.
    return RunSpec.from_dict(
        merged, where=f"{p} (with the command line's settings)" if overrides else str(p)
    )


def import_modules(modules: Iterable[str]) -> None:
    """Import each module (they register envs or methods).

    Raises:
        ConfigError: a path instead of a module name, a missing module, or an error raised
            while importing it (its type, message and place: file and line); also a
            `SystemExit` there (a script's `sys.exit()` at import), which would end the
            command with its status and nothing run.
    """
    for name in modules:
        if not isinstance(name, str) or not name or "/" in name or name.endswith(".py"):
            raise ConfigError(
                f"imports: expected a module name such as 'own_task' (its folder current or on "
                f"PYTHONPATH), got {name!r}"
            )
        try:
            importlib.import_module(name)
        except ImportError as exc:
            raise ConfigError(f"imports: cannot import {name!r}: {exc}") from exc
        except (Exception, SystemExit) as exc:  # a bug in the module (or its exit): say where
            raise ConfigError(
                f"imports: importing {name!r} raised {type(exc).__name__}: {exc}{error_place(exc)}"
            ) from exc


def error_place(exc: BaseException) -> str:
    """Where `exc` was raised, " (at file:line)"; "" for a SyntaxError (its message says).

    That is its innermost frame, or the last frame of the traceback that a process pool's
    worker sent with it.
    """
    if isinstance(exc, SyntaxError) and exc.filename:
        return ""
    remote = getattr(exc.__cause__, "tb", None)  # concurrent.futures' _RemoteTraceback
    if isinstance(remote, str):
        frames = re.findall(r'File "([^"]+)", line (\d+)', remote)
        return f" (at {frames[-1][0]}:{frames[-1][1]})" if frames else ""
    tb = exc.__traceback__
    while tb is not None and tb.tb_next is not None:
        tb = tb.tb_next
    return "" if tb is None else f" (at {tb.tb_frame.f_code.co_filename}:{tb.tb_lineno})"


def env_id(env: str, imports: Iterable[str] = ()) -> str:
    """The gymnasium id of a task name, a registered id or "module:EnvId" (module imported)."""
    import_modules(imports)
    if env in TASKS:
        return TASKS[env]
    module, colon, name = env.rpartition(":")
    if colon:
        import_modules([module])
        env = name
    if env in gym.registry:
        return env
    raise ConfigError(
        f"env: expected one of {', '.join(TASKS)}, a registered gymnasium id or "
        f"'module:EnvId', got {env!r}; if a module registers it, pass --import MODULE "
        "(imports = [...] in a run file, in [base] of a sweep file) or write it as "
        "'module:EnvId'"
    )


__all__ = [
    "DEFAULT_CHECKPOINT_EVERY",
    "TASKS",
    "VARIANTS",
    "RunSpec",
    "env_id",
    "error_place",
    "import_modules",
    "load_spec",
    "parse_seeds",
    "read_toml",
    "toml_value",
]
