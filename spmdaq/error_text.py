"""One readable line for any exception: what the CLI's verbs and the console print.

`one_line(exc)` is the message an operator reads: the exception's own text on one line,
with Python's vocabulary taken out: no exception class names (`ValueError: ...`,
`(KeyError: 'x')`), a `KeyError`'s key without its quotes, an `OSError` as its reason and
file, a message-less exception described in words. It imports nothing of spmdaq, so every
layer that talks to a person (the CLI, the console) can use it.
"""

from __future__ import annotations

import errno
import re

_DISK_FULL = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)

#: How message-less exceptions read (by class name); others become their name in words.
_BARE = {
    "KeyboardInterrupt": "interrupted",
    "MemoryError": "out of memory",
    "TimeoutError": "timed out",
    "ConnectionResetError": "connection reset by the peer",
    "ConnectionRefusedError": "connection refused",
    "BrokenPipeError": "the output was closed",
    "EOFError": "unexpected end of input",
    "StopIteration": "nothing left to read",
    "RecursionError": "nesting too deep",
    "ZeroDivisionError": "division by zero",
}


def exception_names() -> set[str]:
    """Names of every exception class loaded in this process (built-in and library)."""
    seen: set[str] = set()
    todo = [BaseException]
    while todo:
        cls = todo.pop()
        try:
            subs = cls.__subclasses__()
        except TypeError:  # `type.__subclasses__` needs an instance
            subs = []
        for sub in subs:
            if sub.__name__ not in seen:
                seen.add(sub.__name__)
                todo.append(sub)
    seen.add("BaseException")
    return {n for n in seen if n[:1].isupper() and not n.startswith("_")} - _WORDS


#: Class names that are also plain English words at the start of a sentence.
_WORDS = {"Error", "Warning", "Exception"}
#: A CamelCase word that reads as an exception class (loaded or not), followed by a colon.
_CLASS_PREFIX = re.compile(r"(?<![\w.])(?:[a-z_][\w]*\.)*[A-Z]\w*(?:Error|Exception|Warning|"
                           r"Fault|Lost|Timeout)\b:\s*")


def words(name: str) -> str:
    """A CamelCase class name in plain words: `TargetLost` -> "target lost",
    `RuntimeError` -> "runtime error"."""
    spaced = re.sub(r"(?<=[a-z0-9])(?=[A-Z])|(?<=[A-Z])(?=[A-Z][a-z])", " ", name)
    return spaced.lower()


#: Where a library writes a formatted traceback into an exception's or a log record's text
#: (python-can's socketcand: "Failed to receive: ... Traceback (most recent call last): ...").
TRACEBACK = "Traceback (most recent call last)"


def scrub(text: str, names: set[str] | None = None) -> str:
    """`text` without exception class names: a `Name: ` prefix is dropped, a bare name
    (`(KeyError)`) becomes words; a traceback written into the text is cut off (TRACEBACK);
    whitespace collapsed to single spaces."""
    text = text.split(TRACEBACK)[0]
    names = exception_names() if names is None else names
    if names:
        alternatives = "|".join(sorted((re.escape(n) for n in names), key=len, reverse=True))
        pattern = re.compile(rf"(?<![\w.])(?:[A-Za-z_][\w]*\.)*({alternatives})\b(:\s*)?")

        def sub(m: re.Match) -> str:
            return "" if m.group(2) else words(m.group(1))

        text = pattern.sub(sub, text)
    text = _CLASS_PREFIX.sub("", text)
    text = re.sub(r"\(\s*\)", "", text)
    return " ".join(text.split()).strip(" :;")


def one_line(exc: BaseException) -> str:
    """The one-line message for `exc` (see the module docstring); never empty."""
    name = type(exc).__name__
    if isinstance(exc, KeyError) and exc.args and isinstance(exc.args[0], str):
        text = exc.args[0]
    elif isinstance(exc, OSError) and exc.strerror:
        text = exc.strerror
        if exc.filename is not None:
            text = f"{exc.strerror}: {exc.filename}"
    else:
        text = str(exc)
    text = scrub(text)
    if isinstance(exc, OSError) and exc.errno in _DISK_FULL and "disk full" not in text:
        text += " (disk full or file size limit)"
    if not text:
        text = _BARE.get(name, words(name))
    return text


__all__ = ["TRACEBACK", "exception_names", "one_line", "scrub", "words"]
