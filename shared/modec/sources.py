"""Where a command's settings come from, and the record of it.

Precedence, highest first: the command line (``--sac.batch-size 64``), the environment
(``MODEC_UP_SAC__BATCH_SIZE=64``), the ``--config`` TOML file (same keys as the options, in
kebab- or snake-case: ``[sac]`` / ``batch-size = 64``), a preset (``--sac-preset``: the starting
point of every ``--sac.*`` value), then the field's default. :func:`load` returns the validated
settings and, for every leaf setting, the source its value came from; :func:`record` is what the
run folder's ``settings.json`` holds. Secrets (``SecretStr`` fields) are masked in the record.
"""

from __future__ import annotations

import json
import os
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Generic, TypeVar, get_args, get_origin

from pydantic import BaseModel, SecretStr, ValidationError
from pydantic_settings import BaseSettings, CliSettingsSource, EnvSettingsSource
from pydantic_settings.exceptions import SettingsError
from pydantic_settings.sources.utils import parse_env_vars

from modec.errors import ConfigError

S = TypeVar("S", bound=BaseSettings)

CLI, ENV, CONFIG, PRESET, DEFAULT = "cli", "env", "config", "preset", "default"


@dataclass(frozen=True)
class Loaded(Generic[S]):
    """Validated settings, and the source of every leaf setting (dotted path -> source)."""

    settings: S
    sources: Mapping[str, str] = field(default_factory=dict)


class BadSettings(ConfigError):
    """Settings that did not validate; ``problems`` are (dotted path, message, source) triples."""

    def __init__(self, problems: list[tuple[str, str, str]]) -> None:
        self.problems = problems
        super().__init__("; ".join(f"bad setting {path!r}: {msg} (from {src})" for path, msg, src in problems))


def _model_of(annotation: Any) -> type[BaseModel] | None:
    """The BaseModel a field holds, if it is one (``X`` or ``X | None``)."""
    candidates = [annotation, *get_args(annotation)] if get_origin(annotation) is not None else [annotation]
    for candidate in candidates:
        if isinstance(candidate, type) and issubclass(candidate, BaseModel):
            return candidate
    return None


def normalise_keys(
    model: type[BaseModel], data: Mapping[str, Any], where: str, prefix: str = "", strict: bool = True
) -> dict[str, Any]:
    """``data`` with kebab-case keys turned into field names, level by level of ``model``.

    Only keys that are field names are rewritten: the keys of mapping-valued settings (actor ids
    such as ``orin-0``) are kept. An unknown key raises ConfigError naming it and ``where``
    (``strict``), or is kept with its dashes turned into underscores.
    """
    out: dict[str, Any] = {}
    for key, value in data.items():
        name = key.replace("-", "_")
        info = model.model_fields.get(name)
        if info is None:
            if not strict:
                out[name] = (
                    normalise_keys(BaseModel, value, where, strict=False) if isinstance(value, Mapping) else value
                )
                continue
            known = ", ".join(f.replace("_", "-") for f in model.model_fields)
            raise ConfigError(f"{where}: unknown setting '{prefix}{key}'; known here: {known}")
        nested = _model_of(info.annotation)
        if nested is not None and isinstance(value, Mapping):
            value = normalise_keys(nested, value, where, f"{prefix}{name}.", strict)
        out[name] = value
    return out


def read_config(model: type[BaseModel], path: Path) -> dict[str, Any]:
    """A TOML settings file, keys normalised; ConfigError if unreadable, a refused or unknown key."""
    try:
        data = tomllib.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ConfigError(f"--config {path}: no such file") from None
    except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"--config {path} is not a readable TOML file: {exc}") from exc
    refuse = getattr(model, "refuse_keys", None)
    if refuse is not None:  # a wired setting is named as such, not as an unknown one
        refuse(normalise_keys(model, data, str(path), strict=False), str(path))
    data = normalise_keys(model, data, str(path))
    if "config" in data:
        raise ConfigError(f"{path}: a config file cannot name another config file")
    return data


def merge(model: type[BaseModel], low: Mapping[str, Any], high: Mapping[str, Any]) -> dict[str, Any]:
    """``high`` laid over ``low``: settings groups merge key by key, every other value is replaced
    whole (a mapping-valued setting such as ``budget_presets`` comes from one source)."""
    out = dict(low)
    for key, value in high.items():
        info = model.model_fields.get(key)
        nested = _model_of(info.annotation) if info is not None else None
        if nested is not None and isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = merge(nested, out[key], value)
        else:
            out[key] = value
    return out


def leaves(model: type[BaseModel], data: Mapping[str, Any], prefix: str = "") -> set[str]:
    """Dotted paths of the settings ``data`` gives (a mapping-valued setting is one leaf)."""
    paths: set[str] = set()
    for name, value in data.items():
        info = model.model_fields.get(name)
        nested = _model_of(info.annotation) if info is not None else None
        if nested is not None and isinstance(value, Mapping):
            paths |= leaves(nested, value, f"{prefix}{name}.")
        else:
            paths.add(f"{prefix}{name}")
    return paths


def _all_leaves(model: BaseModel, prefix: str = "") -> list[str]:
    paths: list[str] = []
    for name in type(model).model_fields:
        value = getattr(model, name)
        if isinstance(value, BaseModel):
            paths += _all_leaves(value, f"{prefix}{name}.")
        else:
            paths.append(f"{prefix}{name}")
    return paths


def _all_paths(model: type[BaseModel], prefix: str = "") -> set[str]:
    paths: set[str] = set()
    for name, info in model.model_fields.items():
        nested = _model_of(info.annotation)
        paths |= _all_paths(nested, f"{prefix}{name}.") if nested is not None else {f"{prefix}{name}"}
    return paths


class _Environment(EnvSettingsSource):
    """pydantic-settings' environment source, over a given mapping instead of ``os.environ``."""

    def __init__(self, cls: type[BaseSettings], environ: Mapping[str, str]) -> None:
        self._given = environ
        super().__init__(cls, env_prefix=cls.model_config.get("env_prefix", ""), env_nested_delimiter="__")

    def _load_env_vars(self) -> Mapping[str, str | None]:
        return parse_env_vars(self._given, self.case_sensitive, self.env_ignore_empty, self.env_parse_none_str)


def _environment(cls: type[BaseSettings], environ: Mapping[str, str]) -> dict[str, Any]:
    try:
        return dict(_Environment(cls, environ)())
    except SettingsError as exc:
        raise ConfigError(f"environment: {exc}") from exc


def _command_line(cls: type[BaseSettings], argv: Sequence[str], prog: str) -> dict[str, Any]:
    source: CliSettingsSource[Any] = CliSettingsSource(
        cls,
        cli_parse_args=list(argv),
        cli_prog_name=prog,
        cli_kebab_case=True,
        cli_implicit_flags=True,
        cli_use_class_docs_for_groups=True,
        cli_exit_on_error=False,
        cli_hide_none_type=True,
    )
    return dict(source())


def env_name(cls: type[BaseSettings], path: str) -> str:
    return cls.model_config.get("env_prefix", "") + path.replace(".", "__").upper()


def load(
    cls: type[S],
    argv: Sequence[str] = (),
    environ: Mapping[str, str] | None = None,
    prog: str = "modec",
) -> Loaded[S]:
    """Build ``cls`` from the command line, the environment and ``--config``; record the sources.

    ``cls.PRESET_GROUPS`` maps a settings group (``"sac"``) to the setting that names its preset
    (``"sac_preset"``): the group's values not set otherwise come from the preset. A class may
    define ``refuse_keys(data, where)`` to stop settings it must not take (``modec up`` wires ids
    and endpoints itself). Raises ConfigError (a :class:`BadSettings` for validation errors)
    naming each bad value and where it came from.
    """
    presets: dict[str, str] = {}
    for klass in reversed(cls.__mro__):  # every settings group's presets (sac, modec, ...)
        presets.update(vars(klass).get("PRESET_GROUPS", {}) or {})
    environ = os.environ if environ is None else environ
    refuse = getattr(cls, "refuse_keys", None)
    try:
        cli = _command_line(cls, argv, prog)
    except SettingsError as exc:
        message = str(exc).removeprefix("error parsing CLI: ")
        for flag in re.findall(r"--[\w.-]+", message):
            if refuse is not None:
                refuse({flag[2:]: None}, "the command line")  # a wired or shared setting: say so
        raise ConfigError(f"{prog}: {message} (see {prog} --help)") from None
    env = _environment(cls, environ)
    config_path = cli.get("config") or env.get("config")
    config = read_config(cls, Path(config_path)) if config_path else {}
    given = {CLI: leaves(cls, cli), ENV: leaves(cls, env), CONFIG: leaves(cls, config)}
    if refuse is not None:
        for data, where in ((cli, "the command line"), (env, "the environment"), (config, str(config_path))):
            refuse(data, where)
    merged = merge(cls, merge(cls, config, env), cli)

    def source_of(path: str) -> str:
        if path in given[CLI] or any(path.startswith(f"{p}.") for p in given[CLI]):
            return CLI
        if path in given[ENV] or any(path.startswith(f"{p}.") for p in given[ENV]):
            return f"{ENV}:{env_name(cls, path)}"
        if path in given[CONFIG] or any(path.startswith(f"{p}.") for p in given[CONFIG]):
            return f"{CONFIG}:{config_path}"
        group = path.split(".", 1)[0]
        if group in presets and "." in path:
            setting = presets[group]
            return f"{PRESET}:{merged.get(setting, cls.model_fields[setting].default)}"
        return DEFAULT

    try:
        settings = cls(**merged)
    except BadSettings:
        raise
    except ConfigError as exc:  # a validator's own message, e.g. "sac.batch_size = 0: must be >= 1"
        named = re.match(r"([a-z_][\w.]*) = ", str(exc))
        if named is None or named.group(1) not in _all_paths(cls):
            raise
        raise ConfigError(f"{exc} (from {source_of(named.group(1))})") from None
    except ValidationError as exc:
        problems = []
        for error in exc.errors():
            path = ".".join(str(p) for p in error["loc"]) or "settings"
            problems.append((path, f"{error['msg']} (got {error.get('input')!r})", source_of(path)))
        raise BadSettings(problems) from None
    return Loaded(settings, {path: source_of(path) for path in _all_leaves(settings)})


def _json_value(value: Any) -> Any:
    if isinstance(value, SecretStr):
        return "**********"
    if isinstance(value, BaseModel):
        return {k: _json_value(getattr(value, k)) for k in type(value).model_fields}
    if isinstance(value, Mapping):
        return {str(k): _json_value(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_value(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    return value


def record(command: str, loaded: Loaded[Any]) -> dict[str, Any]:
    """What ``settings.json`` holds: the effective settings (secrets masked) and their sources."""
    return {
        "command": command,
        "settings": _json_value(loaded.settings),
        "sources": dict(sorted(loaded.sources.items())) or "set in code",
    }


def to_argv(settings: BaseModel, skip: Sequence[str] = ("config",)) -> list[str]:
    """Command-line options that rebuild ``settings`` exactly (what ``modec up`` gives a child).

    Every field is passed, so the child does not depend on its defaults or environment.
    """
    argv: list[str] = []
    for name, info in type(settings).model_fields.items():
        if name in skip:
            continue
        value, flag = getattr(settings, name), "--" + name.replace("_", "-")
        if isinstance(value, bool):
            argv.append(flag if value else "--no-" + name.replace("_", "-"))
        elif value is None:
            if info.default is not None:
                argv += [flag, "null"]
        elif isinstance(value, SecretStr):
            raise ConfigError(f"{name} is a secret: it is not passed on a command line")
        elif isinstance(value, BaseModel | Mapping | list | tuple):
            argv += [flag, json.dumps(_json_value(value))]
        else:
            argv += [flag, str(value)]
    return argv
