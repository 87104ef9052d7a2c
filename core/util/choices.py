"""A set of choices a user picks from, defined once by the module that owns it.

The command line takes the values (`choices=values(DEVICES)`) and prints the descriptions in its
help; the Blender add-on's enum properties take `items(DEVICES)`, the (identifier, name,
description) tuples an `EnumProperty` wants. Nothing else spells them out.
"""
from __future__ import annotations

from collections.abc import Iterable
from typing import NamedTuple


class Choice(NamedTuple):
    value: str        # what is stored and passed on (`--device cuda`)
    label: str        # what a menu shows ("CUDA")
    description: str  # its tooltip, and its line in the command line's help


def values(choices: Iterable[Choice]) -> tuple[str, ...]:
    return tuple(c.value for c in choices)


def items(choices: Iterable[Choice]) -> list[tuple[str, str, str]]:
    """(value, label, description) as plain tuples (Blender's EnumProperty refuses a tuple subclass)."""
    return [tuple(c) for c in choices]


def help_text(choices: Iterable[Choice]) -> str:
    """"a (what a does), b (what b does)", for argparse help."""
    def phrase(d: str) -> str:  # "Train on the CPU" -> "train on the CPU"; "CUDA when ..." stays
        return d[0].lower() + d[1:] if d[1:2].islower() else d

    return ", ".join(f"{c.value} ({phrase(c.description)})" for c in choices)
