"""String modes as ``typing.Literal`` types, checked at runtime: one place says which values a mode takes.

A config dataclass annotates a mode field with a Literal alias (``Curriculum = Literal["iterations",
"performance"]``) and calls :func:`check_literals` in ``__post_init__``; tyro shows and enforces the same
choices on the command line, and the tuple of allowed values comes from the alias (``typing.get_args``), so
the choices are written once.
"""

from __future__ import annotations

import dataclasses
import functools
import typing


@functools.cache
def _literal_fields(cls: type) -> tuple[tuple[str, tuple], ...]:
    hints = typing.get_type_hints(cls)
    return tuple((f.name, typing.get_args(hints[f.name])) for f in dataclasses.fields(cls)
                 if typing.get_origin(hints.get(f.name)) is typing.Literal)


def check_literals(obj) -> None:
    """Every field of the dataclass ``obj`` annotated ``Literal[...]`` holds one of its values; a ValueError
    names the class, the field, the value and the choices."""
    for name, choices in _literal_fields(type(obj)):
        value = getattr(obj, name)
        if value not in choices:
            raise ValueError(f"{type(obj).__name__}.{name}={value!r}; choose one of {choices}")


__all__ = ["check_literals"]
