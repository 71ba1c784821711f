"""Errors that tell the user where the problem is, what was given and what is allowed."""

from __future__ import annotations

import difflib
from collections.abc import Iterable
from pathlib import Path


def did_you_mean(given: object, allowed: Iterable[str]) -> str | None:
    """Return the closest allowed name to ``given``, or None when nothing is close."""
    matches = difflib.get_close_matches(str(given), list(allowed), n=1, cutoff=0.6)
    return matches[0] if matches else None


class ConfigError(ValueError):
    """A suite or component configuration that cannot be run.

    The message reads ``file: dotted.path: given ...; allowed ...`` plus a did-you-mean when a
    close allowed name exists, so the user can fix the file without reading the code.

    Args:
        path: dotted location inside the file, e.g. ``agent[0].critic.id``.
        given: the value that was found (``None`` when the key is missing).
        allowed: what would be accepted, as a sentence fragment or a list of names.
        file: the file that holds the problem; may be attached later with :meth:`in_file`.
        hint: an extra sentence, e.g. the install command for a missing extra.
    """

    def __init__(
        self,
        path: str,
        given: object,
        allowed: str | Iterable[str],
        *,
        file: str | Path | None = None,
        hint: str | None = None,
        given_repr: str | None = None,
    ) -> None:
        self.path = path
        self.given = given
        self.given_repr = given_repr if given_repr is not None else _render_given(given)
        if isinstance(allowed, str):
            self.allowed = allowed
            suggestion = None
        else:
            names = sorted(str(a) for a in allowed)
            self.allowed = ", ".join(names) if names else "(nothing is registered)"
            suggestion = did_you_mean(given, names) if isinstance(given, str) else None
        self.suggestion = suggestion
        self.file = str(file) if file is not None else None
        self.hint = hint
        super().__init__(self._render())

    def in_file(self, file: str | Path) -> ConfigError:
        """Return the same error located in ``file`` (keeps an existing file)."""
        if self.file is not None:
            return self
        return ConfigError(
            self.path, self.given, self.allowed, file=file, hint=self.hint,
            given_repr=self.given_repr,
        )._with_suggestion(self.suggestion)

    def under(self, prefix: str) -> ConfigError:
        """Return the same error with ``prefix`` put in front of its dotted path."""
        path = f"{prefix}.{self.path}" if self.path else prefix
        return ConfigError(
            path, self.given, self.allowed, file=self.file, hint=self.hint,
            given_repr=self.given_repr,
        )._with_suggestion(self.suggestion)

    def _with_suggestion(self, suggestion: str | None) -> ConfigError:
        self.suggestion = suggestion
        self.args = (self._render(),)
        return self

    def _render(self) -> str:
        where = f"{self.file}: " if self.file else ""
        text = f"{where}{self.path or '<top>'}: given {self.given_repr}; allowed: {self.allowed}"
        if self.suggestion:
            text += f"; did you mean {self.suggestion!r}?"
        if self.hint:
            text += f" ({self.hint})"
        return text

    def __str__(self) -> str:
        return self._render()


class MissingExtraError(ImportError):
    """An optional backend (highway-env, metaworld, ray) is not installed."""

    def __init__(self, what: str, extra: str) -> None:
        self.extra = extra
        super().__init__(f"{what} needs the '{extra}' extra: pip install 'bellwether[{extra}]'")


def _render_given(given: object) -> str:
    if given is None:
        return "nothing"
    text = repr(given)
    if len(text) > 80:
        text = text[:77] + "..."
    return f"{text} ({type(given).__name__})"
