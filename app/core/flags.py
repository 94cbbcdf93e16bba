"""Command-line flags generated from a (nested) dataclass configuration, and the one-line parser.

A configuration field carries its flag in its metadata
(`top_k: int = field(default=5, metadata=flag("--refine-top-k", type=positive_int, help=...))`);
`add_flags` puts every such field of a configuration (sections included) on a parser and
`given_changes` reads back the values the user gave, keyed by the field's dotted path, for
`replace_nested` to apply to a starting configuration (the defaults or a preset).

Why flags default to "not given" (`argparse.SUPPRESS`): a preset is then changed by exactly the
flags on the command line, whatever their values, and nothing downstream reads a default that
only looks like the configuration's. The help shows the default configuration's value instead.
Types are the checks of `app.core.validate`, so a bad value is the usual one-line error.
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

FLAG_KEY = "flag"
_VALUE = object()
"""`Flag.sets` of a flag that takes a value (not a switch)."""


@dataclass(frozen=True)
class Flag:
    names: tuple[str, ...]
    """Option strings; the first is the one the help leads with."""
    help: str
    type: Callable | None = None
    metavar: str | None = None
    sets: object = _VALUE
    """A switch (no value) sets the field to this, e.g. False for `--no-icp`."""

    @property
    def switch(self) -> bool:
        return self.sets is not _VALUE


def flag(*names: str, help: str, type: Callable | None = None, metavar: str | None = None,
         sets: object = _VALUE) -> dict:
    """Field metadata that puts the field on the command line."""
    return {FLAG_KEY: Flag(tuple(names), help, type, metavar, sets)}


def flag_fields(config, prefix: str = "") -> list[tuple[str, Flag, object]]:
    """(dotted path, flag, value in `config`) of every field of `config` that has a flag, in field
    order, sections (dataclass-valued fields) walked in place."""
    out = []
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        path = prefix + f.name
        if dataclasses.is_dataclass(value):
            out += flag_fields(value, path + ".")
        elif FLAG_KEY in f.metadata:
            out.append((path, f.metadata[FLAG_KEY], value))
    return out


def _default_text(value) -> str:
    if isinstance(value, bool):
        return "on" if value else "off"
    return f"{value:g}" if isinstance(value, float) else str(value)


def with_default(help_text: str, value) -> str:
    """`help_text` with "(default: value)" appended (merged into a closing parenthesis); unchanged
    for None, whose meaning the help text says."""
    if value is None:
        return help_text
    if help_text.endswith(")"):
        return f"{help_text[:-1]}; default: {_default_text(value)})"
    return f"{help_text} (default: {_default_text(value)})"


def add_flags(parser, defaults) -> None:
    """Every flagged field of `defaults` (a configuration instance) on `parser` (or a group), with
    `defaults`' values in the help; the parsed values land under the fields' dotted paths."""
    for path, fl, value in flag_fields(defaults):
        if fl.switch:
            parser.add_argument(*fl.names, dest=path, action="store_const", const=fl.sets,
                                default=argparse.SUPPRESS, help=fl.help)
        else:
            parser.add_argument(*fl.names, dest=path, type=fl.type, metavar=fl.metavar,
                                default=argparse.SUPPRESS, help=with_default(fl.help, value))


def given_changes(args: argparse.Namespace, defaults) -> dict[str, object]:
    """{dotted path: value} of the flags of `defaults`' fields that were on the command line."""
    return {path: getattr(args, path) for path, _, _ in flag_fields(defaults) if hasattr(args, path)}


def replace_nested(config, changes: dict[str, object]):
    """`config` with the fields at the dotted paths of `changes` replaced (a frozen configuration's
    `dataclasses.replace`, section by section)."""
    top: dict[str, object] = {}
    inner: dict[str, dict[str, object]] = {}
    for path, value in changes.items():
        head, _, rest = path.partition(".")
        if rest:
            inner.setdefault(head, {})[rest] = value
        else:
            top[head] = value
    for head, sub in inner.items():
        top[head] = replace_nested(top.get(head, getattr(config, head)), sub)
    return dataclasses.replace(config, **top)


def differences(config, reference, prefix: str = "") -> dict[str, object]:
    """{dotted path: value} of the (leaf) fields where `config` differs from `reference`."""
    out: dict[str, object] = {}
    for f in dataclasses.fields(config):
        a, b = getattr(config, f.name), getattr(reference, f.name)
        if dataclasses.is_dataclass(a):
            out.update(differences(a, b, prefix + f.name + "."))
        elif a != b:
            out[prefix + f.name] = a
    return out


class OneLineParser(argparse.ArgumentParser):
    """Argparse with its errors on one line, like every other user error of the CLI (exit 2)."""

    def error(self, message: str):
        self.exit(2, f"error: {message} (see '{self.prog} --help')\n")
