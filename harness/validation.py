"""Pydantic's validation errors as located :class:`~harness.errors.ConfigError` messages.

The dotted path is the one in the user's file, never pydantic's internal location parts
(union member tags such as ``constrained-int``, the ``[key]`` marker of a dict key).
"""

from __future__ import annotations

import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ValidationError

from harness.errors import ConfigError, did_you_mean


def config_error_from_validation(exc: ValidationError, model: type[BaseModel]) -> ConfigError:
    """Turn pydantic's errors into one located ConfigError with what is allowed.

    The path is the one in the user's file: pydantic's union member tags
    (``list[constrained-int]``) and dict-key markers (``[key]``) are dropped. Of a union's
    errors, a member's plain type mismatch gives way to a member that accepted the type and
    failed further in; when every member refused the type, the union's alternatives are listed
    together. An unknown key is reported before any other error (a misspelled key also leaves
    its intended key missing), with the closest known key.
    """
    errors = _union_collapsed(model, exc.errors())
    errors.sort(key=lambda err: err[1]["type"] != "extra_forbidden")
    walked, err = errors[0]
    path = _dotted(walked.path)
    kind = err["type"]
    if kind == "extra_forbidden":
        owner = walked.owner
        allowed = sorted(owner.model_fields) if owner is not None else []
        return ConfigError(path, None, allowed, given_repr=f"unknown key {walked.path[-1]!r}") \
            ._with_suggestion(_suggest(str(walked.path[-1]), allowed))
    if kind == "missing":
        return ConfigError(path, None, "this key is required")
    if walked.key_error:
        keys = walked.key_choices
        allowed_keys: str | list[str] = keys if keys else _allowed_text(err)
        return ConfigError(path, None, allowed_keys,
                           given_repr=f"unknown key {walked.path[-1]!r}") \
            ._with_suggestion(_suggest(str(walked.path[-1]), keys) if keys else None)
    return ConfigError(path, err.get("input"), err.get("allowed") or _allowed_text(err))


def _allowed_text(err: Mapping[str, Any]) -> str:
    return str(err["msg"]).replace("Input should be", "a value that is").replace(
        "Value error, ", "")


def _suggest(given: str, allowed: list[str]) -> str | None:
    return did_you_mean(given, allowed)


def _dotted(loc: Sequence[Any]) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += f".{part}" if out else str(part)
    return out


@dataclass(frozen=True)
class _Walked:
    """A pydantic error location followed through the model's types.

    Attributes:
        path: the location in the user's file (union tags and key markers dropped).
        union_at: ``len(path)`` where the first union member tag was dropped, else None.
        owner: the model that holds the last part of ``path``, when it is a model field.
        key_error: the error is about the last part of ``path`` as a dict key.
        key_choices: that dict's allowed keys when its key type is a ``Literal``.
    """

    path: tuple[Any, ...]
    union_at: int | None
    owner: type[BaseModel] | None
    key_error: bool
    key_choices: list[str]


def _walk(model: type[BaseModel], loc: Sequence[Any]) -> _Walked:
    """Follow ``loc`` through ``model``'s annotations (see :class:`_Walked`)."""
    current: Any = model
    path: list[Any] = []
    union_at: int | None = None
    owner: type[BaseModel] | None = None
    key_type: Any = None
    key_error = False
    tagged = False
    for part in loc:
        if part == "[key]":
            key_error = True
            break
        current = _unwrapped(current)
        if _is_union(current) and not tagged:
            # pydantic names the union member that failed: not a key of the user's file
            union_at = len(path) if union_at is None else union_at
            tagged = True
            continue
        tagged = False
        owner = current if _is_model(current) else None
        key_type = _dict_key_type(current)
        current = _step(current, part)
        path.append(part)
    choices = [str(a) for a in typing.get_args(_unwrapped(key_type))] if (
        key_error and typing.get_origin(_unwrapped(key_type)) is Literal) else []
    return _Walked(path=tuple(path), union_at=union_at, owner=owner, key_error=key_error,
                   key_choices=choices)


def _unwrapped(annotation: Any) -> Any:
    """``annotation`` without ``Annotated`` metadata and without ``| None``."""
    while True:
        origin = typing.get_origin(annotation)
        if origin is Annotated:
            annotation = typing.get_args(annotation)[0]
            continue
        if _is_union_origin(origin):
            members = [a for a in typing.get_args(annotation) if a is not type(None)]
            if len(members) == 1:
                annotation = members[0]
                continue
        return annotation


def _is_union_origin(origin: Any) -> bool:
    return origin is typing.Union or origin is types.UnionType


def _is_union(annotation: Any) -> bool:
    return _is_union_origin(typing.get_origin(annotation))


def _is_model(annotation: Any) -> bool:
    return isinstance(annotation, type) and issubclass(annotation, BaseModel)


def _dict_key_type(annotation: Any) -> Any:
    origin = typing.get_origin(annotation)
    if isinstance(origin, type) and issubclass(origin, Mapping):
        return typing.get_args(annotation)[0]
    return None


def _step(annotation: Any, part: Any) -> Any:
    """The type of ``part`` inside ``annotation`` (a union: of the member that has it); None
    when ``part`` leads out of the known types (an unknown key, ``Any``)."""
    annotation = _unwrapped(annotation)
    if _is_union(annotation):
        found = (_step(member, part) for member in typing.get_args(annotation))
        return next((t for t in found if t is not None), None)
    if _is_model(annotation):
        field = annotation.model_fields.get(str(part))
        return field.annotation if field is not None else None
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if not isinstance(origin, type) or not args:
        return None
    if issubclass(origin, Mapping) and isinstance(part, str):
        return args[-1]
    if issubclass(origin, (list, tuple, set, frozenset)) and isinstance(part, int):
        return args[0]
    return None


def _is_type_mismatch(walked: _Walked, err: Mapping[str, Any]) -> bool:
    """A union member that refused the value's type outright (nothing inside it checked)."""
    return len(walked.path) == walked.union_at and (
        err["type"].endswith("_type") or err["type"] == "literal_error")


def _union_collapsed(model: type[BaseModel], errors: Sequence[Mapping[str, Any]]
                     ) -> list[tuple[_Walked, dict[str, Any]]]:
    """Pydantic's errors located by :func:`_walk`, with each union's member errors reduced to
    the ones a user can act on (see :func:`config_error_from_validation`)."""
    walked = [(_walk(model, err["loc"]), dict(err)) for err in errors]
    groups: dict[tuple[Any, ...], list[tuple[_Walked, dict[str, Any]]]] = {}
    for w, err in walked:
        if w.union_at is not None:
            groups.setdefault(w.path[:w.union_at], []).append((w, err))
    out = []
    done: set[tuple[Any, ...]] = set()
    for w, err in walked:
        if w.union_at is None:
            out.append((w, err))
            continue
        prefix = w.path[:w.union_at]
        members = groups[prefix]
        if all(_is_type_mismatch(m, e) for m, e in members):
            if prefix not in done:
                done.add(prefix)
                allowed = ", or ".join(dict.fromkeys(
                    str(e["msg"]).replace("Input should be ", "") for _, e in members))
                out.append((w, {**err, "type": "union", "allowed": f"a value that is {allowed}"}))
        elif not _is_type_mismatch(w, err):
            out.append((w, err))
    return out
