"""Options declared once: a dataclass field per option carries its flag, help, choices and check.

``option(...)`` returns the ``dataclasses.field`` of one option; from it ``add_arguments`` makes the
argparse flag, ``from_args`` the instance, ``check`` the one-line error naming the flag, ``as_record``
the report's options section and ``with_changes`` the library's keyword arguments. A new option is then
one field (plus its test). ``nested(Cls)`` embeds another options class (``InferenceOptions``) whose
flags sit at the same level.

``cli`` says which flags a command gets: ``True`` for the options every refining command shares, a
section name (``"refine"``) for those only ``add_arguments(..., section=that)`` adds, ``False`` for none.
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

from .. import XRefineError

SHARED = True  # the ``cli`` of options every refining command has


def option(
    default: Any = dataclasses.MISSING,
    *,
    help: str,
    flag: str | None = None,
    choices: dict[str, str] | tuple[str, ...] | None = None,
    check: Callable[[Any], str | None] | None = None,
    check_choices: bool = True,
    type: Callable[[str], Any] | None = None,
    cli: bool | str = SHARED,
) -> Any:
    """The field of one option. ``check(value)`` returns what is wrong (None: fine; None values are never
    checked, they mean "unset"); ``choices`` given as a dict are explained in the help after ``help: ``;
    ``check_choices=False`` leaves them to the CLI (the library takes more, e.g. ``cuda:1``). A bool
    option is a switch; a ``flag`` of ``--no-NAME`` switches a True default off."""
    metadata = {
        "help": help,
        "flag": flag,
        "choices": choices,
        "check": check,
        "check_choices": check_choices,
        "type": type,
        "cli": cli,
    }
    return dataclasses.field(default=default, metadata=metadata)


def nested(cls: type) -> Any:
    """A field holding another options class, whose options are flags of their own at the same level."""
    return dataclasses.field(default_factory=cls, metadata={"nested": cls})


def float_or_none(text: str) -> float | None:
    """A number, or ``none``: unset, to lift a default that one command sets (refine-hloc's --max-shift)."""
    return None if text.strip().lower() == "none" else float(text)


def at_least(low: float, problem: str | None = None) -> Callable[[Any], str | None]:
    return lambda value: None if value >= low else (problem or f"must be at least {low}")


def between(low: float, high: float, problem: str | None = None) -> Callable[[Any], str | None]:
    return lambda value: None if low <= value <= high else (problem or f"must be between {low} and {high}")


def positive(value: float) -> str | None:
    return None if value > 0 else "must be positive"


def flag_of(f: dataclasses.Field) -> str:
    return f.metadata.get("flag") or "--" + f.name.replace("_", "-")


def _options(cls: type) -> list[dataclasses.Field]:
    """The option fields of ``cls``, nested classes' fields in their place."""
    out = []
    for f in dataclasses.fields(cls):
        inner = f.metadata.get("nested")
        out.extend(_options(inner) if inner else [f] if "help" in f.metadata else [])
    return out


def _in_section(f: dataclasses.Field, section: bool | str) -> bool:
    return f.metadata["cli"] is not False and f.metadata["cli"] == section


def _help(f: dataclasses.Field, choices) -> str:
    if isinstance(choices, dict):
        return f"{f.metadata['help']}: " + "; ".join(f"{k}: {v}" for k, v in choices.items())
    return f.metadata["help"]


def add_arguments(
    parser: argparse.ArgumentParser | argparse._ArgumentGroup,
    cls: type,
    section: bool | str = SHARED,
    choices: dict[str, dict[str, str] | tuple[str, ...]] | None = None,
) -> None:
    """Add the flags of ``cls``'s options in ``section`` to ``parser``, in field order; ``choices`` narrows
    an option's choices for this command (field name -> choices)."""
    for f in _options(cls):
        if not _in_section(f, section):
            continue
        allowed = (choices or {}).get(f.name, f.metadata["choices"])
        kwargs: dict[str, Any] = {"dest": f.name, "help": _help(f, allowed)}
        if f.default is False or f.default is True:
            kwargs["action"] = "store_true" if f.default is False else "store_false"
            if f.default is True:
                kwargs["default"] = argparse.SUPPRESS  # a --no-X switch: "(default: True)" would confuse
        else:
            kwargs["default"] = f.default
            kind = f.metadata["type"] or (type(f.default) if isinstance(f.default, (int, float)) else None)
            if kind is not None:
                kwargs["type"] = kind
            if allowed is not None:
                kwargs["choices"] = tuple(allowed)
        parser.add_argument(flag_of(f), **kwargs)


def from_args(cls: type, args: argparse.Namespace, sections: tuple = (SHARED,), **extra):
    """An instance of ``cls`` from the flags of ``sections`` in ``args`` (others keep their defaults),
    then ``extra`` (field names, nested ones included) on top."""
    values = {
        f.name: getattr(args, f.name, f.default)
        for f in _options(cls)
        if any(_in_section(f, s) for s in sections)
    }
    return with_changes(cls(), **{**values, **extra})


def with_changes(instance, **changes):
    """A copy of ``instance`` with ``changes`` (field names, nested options' names included); an unknown
    name is a TypeError, as for a function's keyword arguments."""
    own = {}
    for f in dataclasses.fields(instance):
        inner = f.metadata.get("nested")
        if inner:
            names = {g.name for g in dataclasses.fields(inner)}
            mine = {k: changes.pop(k) for k in list(changes) if k in names}
            own[f.name] = with_changes(changes.pop(f.name, getattr(instance, f.name)), **mine)
    return dataclasses.replace(instance, **own, **changes)


def check(instance) -> None:
    """Raise a one-line XRefineError naming the flag of the first option whose value is wrong."""
    for f, value in _items(instance):
        if value is None:
            continue
        allowed = f.metadata["choices"]
        if allowed is not None and f.metadata["check_choices"] and value not in allowed:
            raise XRefineError(f"{flag_of(f)} {value!r}: unknown; choose from {', '.join(allowed)}")
        problem = f.metadata["check"] and f.metadata["check"](value)
        if problem:
            raise XRefineError(f"{flag_of(f)} {value}: {problem}")


def as_record(instance) -> dict[str, Any]:
    """{option name: value} of every option, nested ones flattened, paths as strings (JSON-ready)."""
    return {f.name: str(value) if isinstance(value, Path) else value for f, value in _items(instance)}


def names_in(cls: type, section: bool | str = SHARED) -> list[str]:
    """The names of ``cls``'s options in ``section`` (nested ones flattened, as ``as_record`` has them)."""
    return [f.name for f, _ in _items(cls()) if _in_section(f, section)]


def _items(instance) -> list[tuple[dataclasses.Field, Any]]:
    """(field, value) of each option of ``instance``, nested options' in their place."""
    out = []
    for f in dataclasses.fields(instance):
        value = getattr(instance, f.name)
        out.extend(_items(value) if "nested" in f.metadata else [(f, value)] if "help" in f.metadata else [])
    return out
