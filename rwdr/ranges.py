"""What a value may be: range declarations that sit next to the field they bound.

A dataclass field declares its range in its metadata (:func:`ranged`); :func:`range_of` reads
it and :func:`check_fields` checks an instance against every declaration, with one line naming
the field. rwdr's config schemas (:mod:`rwdr.config`), the dual solver's options and the env
params all declare their ranges this way, so each range is written once.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Collection
from dataclasses import dataclass
from typing import Any

from omegaconf import ListConfig

RANGE = "range"  # the field-metadata key of a declaration


def _number_text(x: float) -> str:
    return str(int(x)) if float(x).is_integer() else repr(x)


@dataclass(frozen=True)
class Number:
    """A finite number (an integer where ``integer``) in [low, high], an end open where said;
    None too where ``none`` says what None means. ``why``: the reason, told in the message.

    Examples:
        >>> bins = Number(low=2, integer=True, why="one bin carries no information")
        >>> bins.allows(8), bins.allows(1), bins.describe()
        (True, False, 'an integer >= 2 (one bin carries no information)')
        >>> Number(low=0, high=1, low_open=True).describe()
        'a number in (0, 1]'
        >>> Number(low=0, low_open=True, none="off").allows(float("nan"))
        False
    """

    low: float = -math.inf
    high: float = math.inf
    low_open: bool = False
    high_open: bool = False
    integer: bool = False
    none: str | None = None
    why: str = ""

    def allows(self, value: Any) -> bool:
        if value is None:
            return self.none is not None
        if isinstance(value, bool) or not isinstance(value, int if self.integer else int | float):
            return False
        if not math.isfinite(value):
            return False
        above = value > self.low if self.low_open else value >= self.low
        below = value < self.high if self.high_open else value <= self.high
        return above and below

    def describe(self) -> str:
        kind, article = ("integer", "an") if self.integer else ("number", "a")
        low, high = _number_text(self.low), _number_text(self.high)
        lowest = (self.low, self.low_open)
        if self.high < math.inf:
            left, right = "(" if self.low_open else "[", ")" if self.high_open else "]"
            text = f"{article} {kind} in {left}{low}, {high}{right}"
        elif self.low == -math.inf:
            text = f"a finite {kind}"
        elif lowest == (0, True) or (self.integer and lowest == (1, False)):
            text = "a positive integer" if self.integer else "a positive finite number"
        else:
            sign = ">" if self.low_open else ">="
            text = f"{article} {'' if self.integer else 'finite '}{kind} {sign} {low}"
        if self.none is not None:
            text += f", or null ({self.none})"
        return f"{text} ({self.why})" if self.why else text


@dataclass(frozen=True)
class Items:
    """A list of ``length`` entries (any length but 0 when None), each allowed by ``item``."""

    item: Number
    length: int | None = None
    why: str = ""

    def allows(self, value: Any) -> bool:
        if not isinstance(value, ListConfig | list | tuple):
            return False
        size_ok = len(value) == self.length if self.length is not None else len(value) > 0
        return size_ok and all(self.item.allows(v) for v in value)

    def describe(self) -> str:
        size = f"a list of {self.length} entries" if self.length is not None else "a non-empty list"
        text = f"{size}, each {self.item.describe()}"
        return f"{text} ({self.why})" if self.why else text


@dataclass(frozen=True)
class OneOf:
    """One of ``options`` (compared in lower case where ``any_case``: a bool override of a str
    key arrives as "True")."""

    options: Collection[str]  # a registry's keys are read at each check
    any_case: bool = False

    def allows(self, value: Any) -> bool:
        return (str(value).lower() if self.any_case else value) in self.options

    def describe(self) -> str:
        return f"one of {', '.join(self.options)}"


@dataclass(frozen=True)
class Unranged:
    """A key any value of its type is valid for (Hydra checks the type), and why."""

    reason: str

    def allows(self, value: Any) -> bool:
        return True

    def describe(self) -> str:
        return f"any value ({self.reason})"


Range = Number | Items | OneOf | Unranged

POSITIVE_INTEGER = Number(low=1, integer=True)
COUNT = Number(low=0, integer=True)
POSITIVE = Number(low=0, low_open=True)
NON_NEGATIVE = Number(low=0)
FINITE = Number()
FRACTION = Number(low=0, high=1, low_open=True)
UNIT = Number(low=0, high=1)  # a coordinate of the unit square
SEED = Number(low=0, high=2**32, high_open=True, integer=True, why="NumPy's seed range")
BOOL = Unranged("true or false: Hydra checks the type")
NO_UPDATE = "NaN or inf would skip every update"  # the reason a ridge is finite


def ranged(allowed: Range, default: Any = dataclasses.MISSING, **kwargs) -> Any:
    """A dataclass field whose range is ``allowed`` (``kwargs``: :func:`dataclasses.field`'s).

    Examples:
        >>> @dataclass
        ... class Bins:
        ...     bins: int = ranged(Number(low=2, integer=True), 8)
        >>> range_of(Bins, "bins").describe()
        'an integer >= 2'
        >>> check_fields(Bins(bins=1))
        Traceback (most recent call last):
        ...
        ValueError: bins must be an integer >= 2, got 1
    """
    return dataclasses.field(default=default, metadata={RANGE: allowed}, **kwargs)


def range_of(schema: type, key: str) -> Range:
    """What field ``key`` of dataclass ``schema`` allows; KeyError where it declares nothing."""
    for f in dataclasses.fields(schema):
        if f.name == key and RANGE in f.metadata:
            return f.metadata[RANGE]
    raise KeyError(f"{schema.__name__}.{key} declares no range (rwdr.ranges.ranged)")


def check_value(allowed: Range, name: str, value: Any) -> Any:
    """``value``; ValueError ``"<name> must be <range>, got <value>"`` where ``allowed`` refuses
    it (constructors check their arguments with the declarations their config fields carry).

    Examples:
        >>> check_value(FRACTION, "share", 0.5)
        0.5
        >>> check_value(FRACTION, "share", 0)
        Traceback (most recent call last):
        ...
        ValueError: share must be a number in (0, 1], got 0
    """
    if not allowed.allows(value):
        raise ValueError(f"{name} must be {allowed.describe()}, got {value!r}")
    return value


def check_fields(obj: Any, prefix: str = "") -> None:
    """Every field of dataclass instance ``obj`` with a declared range, in field order."""
    for f in dataclasses.fields(obj):
        if RANGE in f.metadata:
            check_value(f.metadata[RANGE], prefix + f.name, getattr(obj, f.name))
