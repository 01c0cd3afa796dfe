"""Loading frozen pydantic configs from YAML/JSON files with ``key.sub=value`` overrides.

Shared by the simulator, the training code and the companion so every ``--config`` flag behaves
the same: the file is read first, then each override replaces one (possibly nested) field, then the
whole model is validated. A bad value fails with the field's dotted name and the allowed range.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, TypeVar

import yaml
from pydantic import BaseModel, ValidationError

M = TypeVar("M", bound=BaseModel)


class ConfigError(ValueError):
    """A config file or override that does not validate; the message names the field."""


def _format_validation_error(exc: ValidationError, model: type[BaseModel]) -> str:
    lines = [f"invalid {model.__name__}:"]
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"]) or "(root)"
        secret = any("key" in str(p) for p in err["loc"])  # never echo a (nearly right) secret to a terminal
        got = "" if secret else f" (got {err.get('input')!r})"
        lines.append(f"  {loc}: {err['msg'].removeprefix('Value error, ')}{got}")
    return "\n".join(lines)


def read_mapping(path: str | Path) -> dict[str, Any]:
    """Read a YAML or JSON file that holds one mapping."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    try:
        text = path.read_text()
        data = json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)
    except (OSError, UnicodeDecodeError, ValueError, yaml.YAMLError) as exc:  # JSONDecodeError is a ValueError
        where = getattr(exc, "problem_mark", None)
        at = f" (line {where.line + 1}, column {where.column + 1})" if where is not None else ""
        reason = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ConfigError(f"{path}: not valid {'JSON' if path.suffix == '.json' else 'YAML'}{at}: {reason}") from None
    if data is None:
        return {}
    if not isinstance(data, Mapping):
        raise ConfigError(f"{path}: expected a mapping at the top level, got {type(data).__name__}")
    return dict(data)


def apply_overrides(data: dict[str, Any], overrides: Iterable[str]) -> dict[str, Any]:
    """Apply ``a.b=value`` strings; values are parsed as YAML (numbers, bools, lists)."""
    out = json.loads(json.dumps(data))  # deep copy of plain data
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} is not of the form key=value")
        key, raw = item.split("=", 1)
        parts = [p for p in key.strip().split(".") if p]
        if not parts:
            raise ConfigError(f"override {item!r} has an empty key")
        node = out
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override {item!r}: {p} is not a section")
        try:
            node[parts[-1]] = yaml.safe_load(raw)
        except yaml.YAMLError:
            raise ConfigError(f"override {item!r}: the value is not valid YAML") from None
    return out


def build_config(model: type[M], data: Mapping[str, Any] | None = None) -> M:
    """Validate plain data into ``model``, raising :class:`ConfigError` naming bad fields."""
    try:
        return model.model_validate(dict(data or {}))
    except ValidationError as exc:
        raise ConfigError(_format_validation_error(exc, model)) from None


def load_config(
    model: type[M], path: str | Path | None = None, overrides: Iterable[str] = (), base: BaseModel | None = None
) -> M:
    """File (optional) + overrides -> validated model. ``base`` supplies defaults other than the model's."""
    data: dict[str, Any] = base.model_dump(mode="json") if base is not None else {}
    if path is not None:
        data.update(read_mapping(path))
    return build_config(model, apply_overrides(data, overrides))
