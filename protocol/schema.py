"""One schema layer for every file a person may edit or a program reads back: manifests (and their
score masks), parameter files (TOML), noise models.

A schema is data: ``Bool``, ``Int``, ``Num``, ``Str``, ``List``, ``Table`` and ``Free`` nodes, each
with what it accepts (type, finiteness, range, list shape; ``Table`` the keys it knows and needs).
``check(node, value, where, error)`` walks a parsed document against it and raises ``error`` (the
reader's own class: ManifestError, SettingsError, ...) with one line naming the first bad field by
its path (``accounting.period_usec``, ``[gyro_bias] gm_tau_s``). Nesting is bounded: a document
deeper than ``MAX_DEPTH`` anywhere, in known or free parts, is refused by ``check_depth`` without
recursion, and ``parse`` turns a parser's RecursionError (json and tomllib recurse per level) into
the same one line. Booleans are never numbers (JSON ``true`` is not 1).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field

from protocol.errors import RazorError

MAX_DEPTH = 32  # no file of ours nests deeper than 6
INT64 = (-(2**63), 2**63 - 1)


@dataclass(frozen=True)
class Style:
    """How a message names a field and says what it should be: a manifest's ``key 'a.b' should be
    int >= 0``, a TOML file's ``[section] key must be a number``."""

    toml: bool = False

    def name(self, path: tuple, key: bool = False) -> str:
        """The field whose value is wrong; key: a key that is missing or unknown."""
        if not self.toml:
            return f"key {_dotted(path)!r}"
        if len(path) == 1:
            return f"section [{path[0]}]" if key else f"[{path[0]}]"
        rest = _dotted(path[1:])
        return f"key {rest!r} in [{path[0]}]" if key else f"[{path[0]}] {rest}"

    def should(self, desc: str) -> str:
        if not self.toml:
            return f"should be {desc}"
        if desc.startswith("dict"):
            return "must be a [section], not a value"
        return f"must be {'an' if desc[:1] in 'aeiou' else 'a'} {desc}"


MANIFEST = Style()
TOML = Style(toml=True)


def _dotted(path: tuple) -> str:
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out


class Node(ABC):
    """A schema node: what a value must be (each kind below says it and checks it)."""

    nullable: bool = False

    @abstractmethod
    def desc(self) -> str:
        """What the value must be, in words."""

    def full_desc(self) -> str:
        return self.desc() + (" or null" if self.nullable else "")

    def plural(self) -> str:
        return self.desc() + "s"

    @abstractmethod
    def check(self, value, path: tuple, fail) -> None:
        """Call fail(path, node, value, ...) for what value breaks."""


def _number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


@dataclass(frozen=True)
class Bool(Node):
    nullable: bool = False

    def desc(self) -> str:
        return "bool"

    def check(self, value, path, fail) -> None:
        if not isinstance(value, bool):
            fail(path, self, value)


@dataclass(frozen=True)
class Str(Node):
    nullable: bool = False
    max_len: int = 10_000

    def desc(self) -> str:
        return "str"

    def check(self, value, path, fail) -> None:
        if not isinstance(value, str) or len(value) > self.max_len:
            fail(path, self, value)


def _range(lo, hi, gt) -> str:
    parts = []
    if lo is not None:
        parts.append(f"{'>' if gt else '>='} {lo:g}")
    if hi is not None:
        parts.append(f"<= {hi:g}")
    return " and ".join(parts)


@dataclass(frozen=True)
class Num(Node):
    """A finite number (an int is one too) within [lo, hi] (gt: above lo)."""

    lo: float | None = None
    hi: float | None = None
    gt: bool = False
    nullable: bool = False

    def desc(self) -> str:
        r = _range(self.lo, self.hi, self.gt)
        return f"number {r}" if r else "number"

    def plural(self) -> str:
        r = _range(self.lo, self.hi, self.gt)
        return f"numbers {r}" if r else "numbers"

    def check(self, value, path, fail) -> None:
        if not _number(value):
            fail(path, self, value)
        elif not math.isfinite(value):
            fail(path, self, value, finite=False)
        elif ((self.lo is not None and (value <= self.lo if self.gt else value < self.lo))
              or (self.hi is not None and value > self.hi)):
            fail(path, self, value)


@dataclass(frozen=True)
class Int(Node):
    """An integer (not a float, not a bool) within [lo, hi], by default int64's range."""

    lo: int | None = INT64[0]
    hi: int | None = INT64[1]
    nullable: bool = False

    def desc(self) -> str:
        lo = None if self.lo == INT64[0] else self.lo
        hi = None if self.hi == INT64[1] else self.hi
        r = _range(lo, hi, False)
        return f"int {r}" if r else "int"

    def plural(self) -> str:
        return self.desc().replace("int", "ints", 1)

    def check(self, value, path, fail) -> None:
        if not isinstance(value, int) or isinstance(value, bool):
            fail(path, self, value)
        elif (self.lo is not None and value < self.lo) or (self.hi is not None and value > self.hi):
            fail(path, self, value)


@dataclass(frozen=True)
class List(Node):
    """A list of ``item``: exactly ``length`` of them, or at most ``max_len``."""

    item: Node
    length: int | None = None
    max_len: int = 1_000_000
    nullable: bool = False

    def desc(self) -> str:
        if self.length is not None:
            return f"list of {self.length} {self.item.plural()}"
        return f"list of {self.item.plural()}"

    def plural(self) -> str:
        return "lists" + self.desc()[4:]

    def check(self, value, path, fail) -> None:
        if not isinstance(value, list):
            fail(path, self, value)
            return
        if (self.length is not None and len(value) != self.length) or len(value) > self.max_len:
            fail(path, self, value)
            return
        for i, v in enumerate(value):
            _check(self.item, v, path + (i,), fail)


@dataclass(frozen=True)
class Table(Node):
    """A dict (a JSON object, a TOML table) of known keys, each with its node; ``required`` keys
    must be there; other keys are refused unless ``extra`` (a node every other value must fit)."""

    keys: dict = field(default_factory=dict)
    required: frozenset = frozenset()
    extra: Node | None = None
    nullable: bool = False

    def desc(self) -> str:
        return "dict"

    def check(self, value, path, fail) -> None:
        if not isinstance(value, dict):
            fail(path, self, value)
            return
        for key in value:
            if key not in self.keys and self.extra is None:
                fail(path + (key,), self, value, unknown=list(self.keys))
        for key in self.keys:
            if key in self.required and key not in value:
                fail(path + (key,), self, value, missing=True)
        for key, v in value.items():
            _check(self.keys.get(key, self.extra), v, path + (key,), fail)


@dataclass(frozen=True)
class Free(Node):
    """Any JSON value (bounded in depth by ``check_depth`` like the rest)."""

    nullable: bool = True

    def desc(self) -> str:
        return "anything"

    def check(self, value, path, fail) -> None:
        pass


def _check(node: Node, value, path: tuple, fail) -> None:
    if value is None and node.nullable:
        return
    node.check(value, path, fail)


def check_depth(value, where: str, error: type = RazorError, limit: int = MAX_DEPTH) -> None:
    """Refuse a document nested deeper than ``limit`` lists and dicts (without recursion)."""
    stack = [(value, 1)]
    while stack:
        v, depth = stack.pop()
        if isinstance(v, (list, dict)):
            if depth > limit:
                raise error(f"{where}: nested more than {limit} deep")
            stack.extend((x, depth + 1) for x in (v.values() if isinstance(v, dict) else v))


def check(node: Node, value, where: str, error: type = RazorError, style: Style = MANIFEST):
    """``value`` when it fits ``node``; else ``error`` with one line naming the first bad field."""
    check_depth(value, where, error)

    def fail(path, n, v, finite=True, missing=False, unknown=None):
        if missing:
            raise error(f"{where}: missing {style.name(path, key=True)}")
        if unknown is not None:
            raise error(f"{where}: unknown {style.name(path, key=True)} (known: {', '.join(unknown)})")
        name = style.name(path)
        if not finite:
            raise error(f"{where}: {name} is not a finite number: {v!r}")
        should = style.should(n.full_desc())
        raise error(f"{where}: {name} {should}" + ("" if should.endswith("value") else f", not {_short(v)}"))

    _check(node, value, (), fail)
    return value


def _short(value) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def parse(load, where: str, error: type = RazorError):
    """``load()`` (json.load, tomllib.load on an open file), with the RecursionError of a document
    nested thousands deep as one line; the document is then bounded by ``check_depth``."""
    try:
        doc = load()
    except RecursionError:
        raise error(f"{where}: nested too deep to read (more than {MAX_DEPTH} levels are refused)") from None
    check_depth(doc, where, error)
    return doc
