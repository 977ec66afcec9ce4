"""Command-line options made from a config dataclass: one per field, its type, default and help the field's.

Field ``seq_len`` is the option ``--seq-len``; a nested config's fields are options by their own names
(``learner.gamma`` is ``--gamma``) unless ``names`` spells one otherwise. The annotation types it: a
``Literal`` is a choice, a ``bool`` a ``--x/--no-x`` pair, a tuple a comma-separated list, ``int | None``
an int that may be left out; the help is the field's attribute docstring. A default or a meaning is
written once, in the config, so the command line cannot disagree with the library.
"""

from __future__ import annotations

import dataclasses
import itertools
import re
import types
import typing
from collections.abc import Callable, Collection, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal, TypeVar

import click
from click.core import ParameterSource

from backchannel.config import config_from_dict, field_docs
from backchannel.errors import ParameterError

__all__ = ["FieldOption", "SettingsCommand", "field_options", "option_error", "settings_configs"]

_C = TypeVar("_C")


class FieldOption(click.Option):
    """An option that sets one field of a config."""

    def __init__(self, decls: list[str], *, path: tuple[str, ...], field: str, several: bool, **attrs: Any) -> None:
        super().__init__(decls, **attrs)
        self.path = path
        """the field's names from the top config down: ("learner", "gamma")"""
        self.field = field
        """the field as the config's errors name it: ``LearnerConfig.gamma``"""
        self.several = several
        """it takes one value or several, comma-separated: one config per combination (:func:`settings_configs`)"""


def field_options(
    defaults: Any,
    *,
    names: Mapping[str, str] | None = None,
    several: Collection[str] = (),
    only: Collection[str] | None = None,
    at: tuple[str, ...] = (),
) -> list[FieldOption]:
    """An option for each field of the config ``defaults`` (and of the configs nested in it), in field order.

    ``names`` spells a field's option (dotted path -> ``--option``) where its own name is not wanted;
    ``several`` are the fields (dotted) that take several values; ``only`` the fields to make options of
    (default: every one); ``at`` is the path of ``defaults`` in the top config.
    """
    docs, hints = field_docs(type(defaults)), typing.get_type_hints(type(defaults))
    options: list[FieldOption] = []
    for f in dataclasses.fields(defaults):
        path, default, hint = (*at, f.name), getattr(defaults, f.name), hints[f.name]
        dotted = ".".join(path)
        if dataclasses.is_dataclass(default):
            options += field_options(default, names=names, several=several, only=only, at=path)
        elif only is None or dotted in only:
            decl = (names or {}).get(dotted, "--" + f.name.replace("_", "-"))
            option = FieldOption(
                [f"{decl}/--no-{decl[2:]}" if hint is bool else decl],
                path=path,
                field=f"{type(defaults).__name__}.{f.name}",
                several=dotted in several,
                show_default=True,
                **_typed(hint, default, dotted in several, docs.get(f.name, "").replace("``", "")),
            )
            options.append(option)
    return options


def _typed(hint: Any, default: Any, several: bool, help: str) -> dict[str, Any]:
    """click's type, default, check and help of an option for a field annotated ``hint``."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    choices = args if origin is Literal else None
    if several:
        help = f"{'|'.join(choices) + ': ' if choices else ''}{help}; or several, comma-separated"
        return {"default": str(default), "callback": _items(type(default), choices), "help": help}
    if origin is tuple:
        return {"default": ",".join(map(str, default)), "callback": _items(args[0]), "help": help}
    if origin in (typing.Union, types.UnionType) and len(args) == 2 and type(None) in args:
        hint = next(a for a in args if a is not type(None))
    elif choices:
        hint = click.Choice(choices)
    elif hint not in (bool, int, float, str):
        raise TypeError(f"no option for a field of type {hint}")
    return {"type": hint, "default": default, "help": help}


def _items(item: type, choices: Sequence[str] | None = None) -> Callable[[click.Context, click.Parameter, str], Any]:
    """A click callback: the comma-separated text as a tuple of ``item``s, each one of ``choices`` if given,
    none repeated."""

    def parse(ctx: click.Context, param: click.Parameter, value: str) -> tuple[Any, ...]:
        texts = [text.strip() for text in str(value).split(",")]
        for text in texts:
            if choices is not None and text not in choices:
                raise click.BadParameter(f"{text!r} is not one of {', '.join(map(repr, choices))}.")
        try:
            items = tuple(item(text) for text in texts)
        except ValueError:
            raise click.BadParameter(f"{value!r}: expected {item.__name__} values separated by commas") from None
        if len(set(items)) != len(items):
            raise click.BadParameter(f"{value!r} repeats a value.")
        return items

    return parse


def option_error(exc: ParameterError) -> ParameterError:
    """A config field's error as the option the user set it with: ``--seq-len 5000: TrainConfig.seq_len=...``.

    The library names the field (``TrainConfig.samples=0 must be >= 1``); the user typed an option, so
    the line starts with that option and its value where one of the fields named was given on the line.
    """
    ctx = click.get_current_context()
    given: dict[str, click.Option] = {}
    for p in ctx.command.params:  # a field's option by its field (``LearnerConfig.gamma``) and its bare name
        if isinstance(p, click.Option) and p.name and ctx.get_parameter_source(p.name) is ParameterSource.COMMANDLINE:
            names = (p.path[-1], p.field) if isinstance(p, FieldOption) else (p.name,)
            given.update(dict.fromkeys(names, p))
    for owner, name in re.findall(r"\b(\w+\.)?(\w+)=", str(exc)):
        option = given.get(owner + name) or given.get(name)
        if option is not None and option.name:
            value = ctx.params[option.name]
            return ParameterError(
                f"{option.opts[0]} {','.join(map(str, value)) if isinstance(value, tuple) else value}: {exc}"
            )
    return exc


class SettingsCommand(click.Command):
    """A command whose settings options, ``settings()``, are made when it is first parsed or helped (put
    before its ``--config``, or after its arguments): ``backchannel --help`` imports no config module, nor PyTorch."""

    def __init__(self, *args: Any, settings: Callable[[], list[click.Option]], **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.settings: Callable[[], list[click.Option]] | None = settings

    def get_params(self, ctx: click.Context) -> list[click.Parameter]:
        if self.settings is not None:
            arguments = sum(isinstance(p, click.Argument) for p in self.params)
            at = next((i for i, p in enumerate(self.params) if p.name == "config_file"), arguments)
            self.params[at:at], self.settings = self.settings(), None
        return super().get_params(ctx)


def settings_configs(
    cls: type[_C],
    config_file: Path | None,
    values: dict[str, Any],
    rules: Callable[[dict[str, Any]], dict[str, Any]] = lambda data: data,
) -> list[_C]:
    """The configs of class ``cls`` that the settings options' ``values`` say: one per combination of the
    several-valued ones (the last varying fastest), each dict rewritten by the command's ``rules`` first.
    Or the one the TOML file ``config_file`` holds, with no settings option given beside it (which holds?)."""
    ctx = click.get_current_context()
    options = [p for p in ctx.command.params if isinstance(p, FieldOption)]
    if config_file is not None:
        given = [o.opts[0] for o in options if ctx.get_parameter_source(str(o.name)) is ParameterSource.COMMANDLINE]
        if given:
            raise ParameterError(f"--config {config_file}: its file holds the settings; give {given[0]} there")
        return [cls.from_toml(config_file)]  # type: ignore[attr-defined]
    several = [o for o in options if o.several]
    configs = []
    for combination in itertools.product(*(values[str(o.name)] for o in several)):
        chosen = {**values, **{str(o.name): v for o, v in zip(several, combination, strict=True)}}
        data: dict[str, Any] = {}
        for option in options:  # a table per nested config
            table = data
            for name in option.path[:-1]:
                table = table.setdefault(name, {})
            table[option.path[-1]] = chosen[str(option.name)]
        try:
            configs.append(config_from_dict(cls, rules(data)))
        except ParameterError as exc:
            raise option_error(exc) from None
    return configs
