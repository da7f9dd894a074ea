"""The console's command table: names, short keys, arguments, help, and the line parser.

A command line is a command word and its arguments, split like a shell line (quotes keep
spaces in paths). The word is a command's short key (`m`), its name (`measure`) or an
unambiguous prefix of the name (`meas`).
"""

from __future__ import annotations

import shlex
from dataclasses import dataclass


@dataclass(frozen=True)
class CommandSpec:
    name: str
    key: str
    usage: str  # arguments, e.g. "[CONFIG.toml] [OUT.h5]"
    summary: str
    max_args: int = 0
    needs_target: bool = False  # refused while no target is connected
    job: bool = False  # runs in the worker thread; refused while another job runs


COMMANDS: tuple[CommandSpec, ...] = (
    CommandSpec("connect", "c", "[URL | N]", "connect to URL or offer N; alone: reconnect",
                max_args=1),
    CommandSpec("discover", "d", "", "look for targets on 127.0.0.1 (zeroconf)", job=True),
    CommandSpec("calibrate", "k", "", "deflection sensitivity on sapphire, thermal spring "
                "constant", needs_target=True, job=True),
    CommandSpec("approach", "a", "", "coarse approach to the normal-load setpoint",
                needs_target=True, job=True),
    CommandSpec("retract", "r", "", "retract the sample (approach.retract_distance)",
                needs_target=True, job=True),
    CommandSpec("swap", "w", "[pdms | sapphire]", "retract and move the stage to the other "
                "site", max_args=1, needs_target=True, job=True),
    CommandSpec("learn", "l", "", "MIIC on the current site: iteration table, s stops",
                needs_target=True, job=True),
    CommandSpec("measure", "m", "[CONFIG.toml] [OUT.h5]", "the whole measurement, record and "
                "analysis", max_args=2, needs_target=True, job=True),
    CommandSpec("map", "x", "SITE NXxNY SIZE [OUT.h5] | resume OUT.h5", "a broadband map "
                "(docs/maps.md), live coarse map of the instantaneous modulus; s stops, "
                "map resume OUT.h5 finishes it", max_args=4, needs_target=True, job=True),
    CommandSpec("stop", "s", "", "stop learn/measure/map at the next safe point, park the "
                "drive"),
    CommandSpec("analyze", "n", "[RECORD.h5]", "Prony table and moduli of the last "
                "measurement or a record", max_args=1, job=True),
    CommandSpec("plot", "p", "[RECORD.h5]", "figures of a record (spmdaq plot)", max_args=1,
                job=True),
    CommandSpec("save", "v", "[DEST]", "show the record path; with DEST copy it there",
                max_args=1),
    CommandSpec("config", "g", "[FILE.toml]", "show or set the measurement config file",
                max_args=1),
    CommandSpec("peek", "e", "", "0.1 s capture at the held drive: refresh the deflection",
                needs_target=True, job=True),
    CommandSpec("status", "t", "", "print the status (for logs without a terminal)"),
    CommandSpec("help", "h", "[COMMAND]", "this help; h COMMAND for one command", max_args=1),
    CommandSpec("quit", "q", "", "stop any job safely, disconnect and leave"),
)

_BY_KEY = {c.key: c for c in COMMANDS} | {"?": next(c for c in COMMANDS if c.name == "help")}
_BY_NAME = {c.name: c for c in COMMANDS} | {"exit": next(c for c in COMMANDS
                                                          if c.name == "quit")}


class CommandError(ValueError):
    """A command line that cannot be run as typed; the message says what to type instead."""


@dataclass(frozen=True)
class ParsedCommand:
    spec: CommandSpec
    args: tuple[str, ...] = ()

    @property
    def name(self) -> str:
        return self.spec.name


def lookup(word: str) -> CommandSpec:
    """The command named by a key, a name or an unambiguous name prefix; CommandError if none."""
    w = word.lower()
    if w in _BY_KEY:
        return _BY_KEY[w]
    if w in _BY_NAME:
        return _BY_NAME[w]
    matches = [c for c in COMMANDS if c.name.startswith(w)]
    if len(matches) == 1:
        return matches[0]
    if matches:
        names = ", ".join(c.name for c in matches)
        raise CommandError(f"'{word}' is ambiguous ({names}): type more letters or the key")
    raise CommandError(f"unknown command '{word}': type h for the list of commands")


def parse(line: str) -> ParsedCommand | None:
    """Parse one command line; None for a blank line, CommandError for a bad one."""
    try:
        words = shlex.split(line)
    except ValueError as exc:  # an unclosed quote
        raise CommandError(f"cannot read the line: {exc}") from None
    if not words:
        return None
    spec = lookup(words[0])
    args = tuple(words[1:])
    if len(args) > spec.max_args:
        usage = f"{spec.name} {spec.usage}".strip()
        raise CommandError(f"{spec.name} takes {_count(spec.max_args)}: {usage}")
    return ParsedCommand(spec, args)


def _count(n: int) -> str:
    return "no arguments" if n == 0 else "one argument" if n == 1 else f"up to {n} arguments"


def help_rows(command: str | None = None) -> list[tuple[str, str, str]]:
    """(key, name and usage, summary) for every command, or for the one named."""
    specs = COMMANDS if command is None else (lookup(command),)
    return [(c.key, f"{c.name} {c.usage}".strip(), c.summary) for c in specs]


def help_text(command: str | None = None) -> str:
    """Plain-text help (the view shows the same rows as a table)."""
    rows = help_rows(command)
    width = max(len(r[1]) for r in rows)
    return "\n".join(f"{key:>2}  {usage:<{width}}  {summary}" for key, usage, summary in rows)
