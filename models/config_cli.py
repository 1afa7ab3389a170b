"""Command-line options from a frozen config dataclass, so that each setting is written once: its field
holds the default, and its ``field(metadata=option(...))`` the help text and how it is given.

    @dataclass(frozen=True)
    class Config:
        epochs: int = field(default=18, metadata=option(help="passes over the training frames"))  # --epochs
        warmup: float = 0.03  # not on the command line

``add_options(parser, Config)`` adds the options in field order (fields without ``option`` are left out);
``config_from_options(Config, args)`` builds the config from the parsed arguments, every field without an
option at its default. Errors of the config's own checks (``__post_init__``) are the caller's to report.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Collection, Iterator, Sequence
from dataclasses import MISSING, Field, dataclass, fields
from typing import Any

#: The metadata key of a field's ``Option``.
OPTION = "option"
#: ``Option.const`` of an option that takes a value.
TAKES_VALUE: Any = object()


@dataclass(frozen=True)
class Option:
    """How one config field is given on the command line.

    - ``help``: the help text (argparse's ``%(default)s`` shows the default).
    - ``flag``: the option; by default ``--`` and the field's name with dashes for underscores.
    - ``type``: parses the text; by default the type of the field's default (int, float or str).
    - ``choices``, ``metavar``: as for ``argparse.add_argument``.
    - ``const``: a flag without a value that sets the field to ``const`` (the field's default without it).
    - ``append``: the option may be repeated; ``convert`` gets the list of texts (``None`` when not given).
    - ``convert``: the parsed value -> the field's value.
    - ``fields``: the option sets these fields together (the first is its own), its parsed value a tuple
      with one item a field; its default is their defaults joined by ``sep``, parsed by ``type``.
    """

    help: str
    flag: str = ""
    type: Callable[[str], Any] | None = None
    choices: Sequence[Any] | None = None
    metavar: str | None = None
    const: Any = TAKES_VALUE
    append: bool = False
    convert: Callable[[Any], Any] | None = None
    fields: tuple[str, ...] = ()
    sep: str = "x"


def option(**spec: Any) -> dict[str, Option]:
    """The ``metadata`` of a dataclass field that is the command-line ``Option(**spec)``."""
    return {OPTION: Option(**spec)}


def _default(f: Field[Any]) -> Any:
    return f.default_factory() if f.default_factory is not MISSING else f.default


def _options(cls: type) -> Iterator[tuple[Field[Any], Option]]:
    for f in fields(cls):
        if OPTION in f.metadata:
            yield f, f.metadata[OPTION]


def _argument(f: Field[Any], opt: Option, defaults: dict[str, Any]) -> dict[str, Any]:
    """The keywords of ``parser.add_argument`` for field ``f``."""
    kwargs: dict[str, Any] = {"dest": f.name, "help": opt.help}
    if opt.metavar is not None:
        kwargs["metavar"] = opt.metavar
    if opt.const is not TAKES_VALUE:
        return kwargs | {"action": "store_const", "const": opt.const, "default": defaults[f.name]}
    if opt.append:
        return kwargs | {"action": "append"}
    if opt.fields:
        default = opt.sep.join(str(defaults[name]) for name in opt.fields)
    else:
        default = defaults[f.name]
    parse = opt.type
    if parse is None:
        assert type(default) in (int, float, str), f"{f.name}: give the option a type"
        parse = type(default)
    kwargs |= {"type": parse, "default": default}
    if opt.choices is not None:
        kwargs["choices"] = tuple(opt.choices)
    return kwargs


def add_options(parser: argparse.ArgumentParser, cls: type) -> None:
    """Add an option for every field of the dataclass ``cls`` made by ``option``, in field order."""
    defaults = {
        f.name: _default(f) for f in fields(cls) if f.default is not MISSING or f.default_factory is not MISSING
    }
    for f, opt in _options(cls):
        parser.add_argument(opt.flag or "--" + f.name.replace("_", "-"), **_argument(f, opt, defaults))


def config_from_options(cls: type, args: argparse.Namespace) -> Any:
    """``cls`` with the values of the options ``add_options`` added (parsed into ``args``)."""
    values: dict[str, Any] = {}
    for f, opt in _options(cls):
        value = getattr(args, f.name)
        if opt.convert is not None:
            value = opt.convert(value)
        if opt.fields:
            values.update(zip(opt.fields, value, strict=True))
        else:
            values[f.name] = value
    return cls(**values)


def check_choices(*checks: tuple[str, Any, Collection[Any]]) -> None:
    """For the first ``(what, value, valid)`` whose ``value`` is not in ``valid``, raise ``ValueError``
    ``unknown <what> '<value>'; valid: a, b``."""
    for what, value, valid in checks:
        if value not in valid:
            raise ValueError(f"unknown {what} {value!r}; valid: {', '.join(valid)}")
