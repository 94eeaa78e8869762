"""Reading a TOML config with ``--set`` overrides into :class:`VilmaConfig`, and writing the resolved one."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from ..errors import ConfigError
from ..files import input_problem
from .vilma import VilmaConfig


def parse_override(text: str) -> tuple[list[str], Any]:
    """``section.key=value`` -> (["section", "key"], value); value parsed as a TOML literal."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(f"--set {text!r}: expected section.key=value")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return key.split("."), value


def _apply(data: dict[str, Any], path: list[str], value: Any) -> None:
    node = data
    for part in path[:-1]:
        node = node.setdefault(part, {})
        if not isinstance(node, dict):
            raise ConfigError(f"--set {'.'.join(path)}: {part} is not a section")
    node[path[-1]] = value


def _source(loc: tuple, path: str | Path | None, set_keys: list[list[str]]) -> str:
    """Who gave the value at ``loc``: ``--set`` when an override reaches it, else the config file.
    The defaults alone are always valid, so without a file the culprit is an override."""
    loc_keys = [str(p) for p in loc]
    reaching = [keys for keys in set_keys if keys[: len(loc_keys)] == loc_keys[: len(keys)]]
    if path is None:
        return "--set"
    if not reaching:
        return str(path)
    # a section's own check (min < max, ...) also saw the file's values of that section
    if any(len(keys) > len(loc_keys) for keys in reaching):
        return f"{path} with --set"
    return "--set"


def _one_line(err: ValidationError, path: str | Path | None, set_keys: list[list[str]]) -> str:
    first = err.errors()[0]
    where = _source(first["loc"], path, set_keys)
    loc = ".".join(str(p) for p in first["loc"]) or "config"
    msg = first["msg"].removeprefix("Value error, ")
    if first["type"] == "extra_forbidden":
        msg = "unknown key (check its spelling and section)"
    more = f" (and {err.error_count() - 1} more problems)" if err.error_count() > 1 else ""
    return f"{where}: {loc}: {msg}{more}"


# A config is a few kilobytes; anything far larger is the wrong file (a capture, /dev/zero).
MAX_CONFIG_BYTES = 1_000_000


def _read_config_text(path: Path) -> str:
    """The config's text, refused unless a regular file within :data:`MAX_CONFIG_BYTES`: read
    bounded too, for files whose size the system does not tell (``/proc``, one still growing)."""
    problem = input_problem(path, max_bytes=MAX_CONFIG_BYTES)
    if problem == "file not found":
        raise FileNotFoundError(path)
    if problem is not None:
        raise ConfigError(f"{path}: cannot read the config file ({problem})")
    with open(path, encoding="utf-8") as fh:
        text = fh.read(MAX_CONFIG_BYTES + 1)
    if len(text) > MAX_CONFIG_BYTES:
        raise ConfigError(f"{path}: more than {MAX_CONFIG_BYTES:,} bytes, not a config file")
    return text


def load_config(
    path: str | Path | None = None, overrides: list[str] | tuple[str, ...] = ()
) -> VilmaConfig:
    """Read a TOML config (or the defaults when ``path`` is None) and apply ``--set`` overrides."""
    data: dict[str, Any] = {}
    if path is not None:
        try:
            data = tomllib.loads(_read_config_text(Path(path)))
        except FileNotFoundError:
            raise ConfigError(f"{path}: config file not found") from None
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise ConfigError(f"{path}: not valid TOML ({exc})") from None
        except OSError as exc:  # a folder, no permission, ...
            raise ConfigError(
                f"{path}: cannot read the config file ({exc.strerror or exc})"
            ) from None
    set_keys = []
    for text in overrides:
        keys, value = parse_override(text)
        _apply(data, keys, value)
        set_keys.append(keys)
    try:
        return VilmaConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_one_line(exc, path, set_keys)) from None


def config_to_toml(config: VilmaConfig) -> str:
    """The resolved configuration as TOML, as written beside every run's outputs."""
    import tomli_w

    return tomli_w.dumps(config.model_dump(mode="json"))
