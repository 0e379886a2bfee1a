"""Layer 1: read a YAML spec into a :class:`System` (symbols and sympy expressions).

Nothing here solves anything. The YAML is composed node by node so that every key keeps its
line number for error messages; all problems found in one file are reported together.
See ``docs/spec.md`` for the format.
"""

from __future__ import annotations

import hashlib
import keyword
import os
import re
import stat
from dataclasses import dataclass, field
from pathlib import Path

import sympy as sp
import yaml

from .errors import Collector, Problem, SpecError
from .expressions import CONSTANTS, FUNCTIONS, ExpressionError, parse_condition, parse_equation, parse_expression

KINDS = ("real", "angle", "positive", "quaternion")
IDENTITY = {"real": 0, "angle": 0, "positive": 1}
QUATERNION_PARTS = ("w", "x", "y", "z")  # a quaternion named q has components q_w, q_x, q_y, q_z
_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")

TOP_KEYS = {"name", "description", "reference", "state", "control", "constraints", "group", "action",
            "cross_section", "blocks"}
ATOMIC_REQUIRED = ("name", "description", "state", "group", "action", "cross_section")
COMPOSITE_REQUIRED = ("name", "description", "blocks")
GROUP_KEYS = {"name", "params", "law"}
ACTION_KEYS = {"state", "control", "rotate"}
SECTION_KEYS = {"normalize", "where"}
BLOCK_KEYS = {"name", "spec", "group"}


@dataclass(frozen=True)
class Param:
    name: str
    kind: str
    symbol: sp.Symbol


def quaternion_groups(params) -> list[tuple[int, int, int, int]]:
    """Indices (w, x, y, z) of each quaternion parameter's four components: a quaternion
    parameter is four consecutive Params of kind "quaternion" (renaming keeps them together)."""
    index = [k for k, p in enumerate(params) if p.kind == "quaternion"]
    return [tuple(index[i:i + 4]) for i in range(0, len(index), 4)]


def identity_values(params) -> tuple:
    """The identity element's parameter values: 0, 1 for positive, (1, 0, 0, 0) for a quaternion."""
    values = [sp.Integer(IDENTITY.get(p.kind, 0)) for p in params]
    for w, *_ in quaternion_groups(params):
        values[w] = sp.Integer(1)
    return tuple(values)


def quaternion_product(a, b) -> tuple:
    """The Hamilton product a * b of quaternions given as (w, x, y, z)."""
    (aw, ax, ay, az), (bw, bx, by, bz) = a, b
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def rotation_matrix(q) -> sp.Matrix:
    """R(q) of a unit quaternion q = (w, x, y, z) (Hamilton convention), as in docs/spec.md."""
    w, x, y, z = q
    return sp.Matrix([[1 - 2 * (y**2 + z**2), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                      [2 * (x * y + w * z), 1 - 2 * (x**2 + z**2), 2 * (y * z - w * x)],
                      [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x**2 + y**2)]])


def param_symbol(name: str, kind: str) -> sp.Symbol:
    return sp.Symbol(name, positive=True) if kind == "positive" else sp.Symbol(name, real=True)


def state_symbol(name: str) -> sp.Symbol:
    return sp.Symbol(name, real=True)


def law_symbols(params) -> tuple[tuple[sp.Symbol, ...], tuple[sp.Symbol, ...]]:
    """The symbols p_1 (of g1) and p_2 (of g2) that a composition law is written in.

    They are plain symbols, printed by name in the generated ``compose``: a law's text and its
    expressions contain nothing else (the solver works on Dummy copies), and the names of
    distinct parameters never coincide (``<param>_<digit>``).
    """
    return tuple(tuple(param_symbol(f"{p.name}_{k}", p.kind) for p in params) for k in (1, 2))


@dataclass
class Block:
    """One block of a composite spec: a sub-system renamed with a prefix."""

    name: str
    system: "System"
    leader: str | None  # the block whose group moves this one; None: its own group
    rename: dict  # sub-system symbol -> composite symbol
    own_params: tuple = ()  # the composite's Params that act on this block


@dataclass
class System:
    """A parsed spec: everything a person declared, as sympy objects, nothing derived."""

    file: str
    stem: str
    name: str
    description: str
    reference: str
    group_name: str
    state: tuple
    control: tuple
    params: tuple  # of Param
    constraints: tuple  # expressions equal to zero
    action_state: tuple  # phi_g(x), one expression per state component
    action_control: tuple  # psi_g(u)
    law: tuple | None  # g1 * g2 in law_symbols(params), or None to derive it
    normalize: dict  # state symbol -> constant, in state order
    where: tuple  # expressions that must be > 0 on the normalized state
    lines: dict = field(default_factory=dict)
    blocks: tuple = ()  # of Block, for composite specs
    source: str = ""  # the spec relative to its project root (see source_name): same from any folder
    digest: str = ""  # sha256 of the spec's bytes and, for composites, of its blocks' digests
    angles: tuple = ()  # state symbols declared {name: ..., kind: angle} (radians, modulo 2 pi)

    @property
    def state_names(self):
        return tuple(s.name for s in self.state)

    @property
    def control_names(self):
        return tuple(s.name for s in self.control)

    @property
    def param_names(self):
        return tuple(p.name for p in self.params)

    def collector(self) -> Collector:
        return Collector(self.file, self.lines)


# --------------------------------------------------------------------------- YAML with lines

PROJECT_MARKERS = ("pyproject.toml", "setup.cfg", "setup.py", ".git")


def source_name(path: Path) -> str:
    """The spec's path relative to the nearest enclosing project folder (one holding
    pyproject.toml, setup.cfg, setup.py or .git), else its file name: the same wherever the
    command runs, so generated headers are deterministic and hold no absolute path."""
    path = Path(path).resolve()
    for folder in path.parents:
        if any((folder / marker).exists() for marker in PROJECT_MARKERS):
            return path.relative_to(folder).as_posix()
    return path.name


MAX_BYTES = 256 * 1024  # one spec file (100 times the largest spec in specs/)
MAX_YAML_DEPTH = 32  # nesting of YAML mappings and lists
MAX_INCLUDE_DEPTH = 16  # blocks including blocks
MAX_COMPONENTS = 1000  # states, controls and parameters of one system, blocks included


def _refuse(shown, message, line=None, key=""):
    raise SpecError([Problem(shown, key, message, line)])


def _read_bytes(path: Path, shown: str) -> bytes:
    """The file's bytes; anything but a regular file of at most MAX_BYTES is refused unopened."""
    expected = "expected a YAML spec file"
    try:
        info = os.stat(path)
    except FileNotFoundError:
        _refuse(shown, f"file not found; {expected}")
    except OSError as exc:
        _refuse(shown, f"cannot read the file ({exc.strerror or exc}); {expected}")
    if stat.S_ISDIR(info.st_mode):
        _refuse(shown, f"is a folder; {expected}")
    if not stat.S_ISREG(info.st_mode):
        _refuse(shown, f"is not a regular file (a pipe, device or socket); {expected}")
    if info.st_size > MAX_BYTES:
        _refuse(shown, f"the file has {info.st_size} bytes; a spec may have at most {MAX_BYTES}")
    try:
        # O_NONBLOCK: should the path turn into a pipe after the check, opening it cannot block.
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
        try:
            if not stat.S_ISREG(os.fstat(fd).st_mode):
                _refuse(shown, f"is not a regular file; {expected}")
            with os.fdopen(fd, "rb", closefd=False) as fh:
                raw = fh.read(MAX_BYTES + 1)
        finally:
            os.close(fd)
    except OSError as exc:
        _refuse(shown, f"cannot read the file ({exc.strerror or exc}); {expected}")
    if len(raw) > MAX_BYTES:
        _refuse(shown, f"the file has more than {MAX_BYTES} bytes; a spec may have at most {MAX_BYTES}")
    return raw


# --------------------------------------------------------------------------- YAML 1.2 numbers
#
# PyYAML resolves plain scalars by YAML 1.1, whose numbers differ from YAML 1.2's (the current
# standard, and what most editors and other YAML libraries read): 1.1 reads ``017`` as octal 15,
# ``1:30`` as base 60 (90), ``yes``/``on``/``off`` as booleans and ``2024-01-01`` as a date. The
# spec loader resolves plain scalars by the YAML 1.2 core schema instead: null, true/false,
# decimal, 0o octal and 0x hex integers, decimal floats, everything else text. Two forms that a
# 1.1 reader takes for numbers are refused, with the file, key and line, since the writer may
# have meant either reading: integers with a leading zero (1.1: octal; 1.2: decimal) and base-60
# numbers (1.1: 90; 1.2: the text "1:30"). A float keeps its text, so that expressions read it
# exactly (``0.1`` is 1/10; cartan.expressions.exact_decimal).

class YamlFloat(float):
    """A YAML 1.2 float that remembers its text (``1.00000000000000000001``, ``1e-400``)."""

    text: str

    def __new__(cls, text: str):
        body = text.lower().replace("_", "")
        value = float("nan") if body.endswith(".nan") else float(body.replace(".inf", "inf"))
        out = super().__new__(cls, value)
        out.text = text
        return out

    def __repr__(self) -> str:
        return self.text

    __str__ = __repr__


class YamlNumberError(ValueError):
    """A plain scalar that YAML 1.1 and YAML 1.2 read differently; the message says how."""


_YAML11_SEXAGESIMAL = "tag:cartan,2026:yaml11-sexagesimal"


class _Resolver12(yaml.resolver.BaseResolver):
    """Implicit tags of plain scalars by the YAML 1.2 core schema (plus the 1.1 base-60 form,
    tagged to be refused)."""


for _tag, _pattern, _first in (
        ("tag:yaml.org,2002:null", r"^(?:~|null|Null|NULL|)$", ["~", "n", "N", ""]),
        ("tag:yaml.org,2002:bool", r"^(?:true|True|TRUE|false|False|FALSE)$", list("tTfF")),
        ("tag:yaml.org,2002:int", r"^(?:[-+]?[0-9]+|0o[0-7]+|0x[0-9a-fA-F]+)$", list("-+0123456789")),
        ("tag:yaml.org,2002:float", r"^(?:[-+]?(?:\.[0-9]+|[0-9]+(?:\.[0-9]*)?)(?:[eE][-+]?[0-9]+)?"
                                    r"|[-+]?\.(?:inf|Inf|INF)|\.(?:nan|NaN|NAN))$", list("-+0123456789.")),
        (_YAML11_SEXAGESIMAL, r"^[-+]?[0-9][0-9_]*(?::[0-5]?[0-9])+(?:\.[0-9_]*)?$", list("-+0123456789"))):
    _Resolver12.add_implicit_resolver(_tag, re.compile(_pattern), _first)


class _Constructor12(yaml.constructor.SafeConstructor):
    """SafeConstructor with YAML 1.2 integers and text-keeping floats."""

    def construct_yaml_int(self, node):
        text = self.construct_scalar(node)
        sign, body = (text[0], text[1:]) if text[0] in "+-" else ("", text)
        if body.startswith(("0o", "0x")):
            value = int(body[2:], 8 if body[1] == "o" else 16)
        elif len(body) > 1 and body[0] == "0":
            decimal = f"{sign}{int(body)}"
            if set(body) <= set("01234567"):
                raise YamlNumberError(f"{text} has a leading zero: YAML 1.1 reads it as the octal number "
                                      f"{sign}{int(body, 8)}, YAML 1.2 as {decimal}; write {decimal}, or "
                                      f"{sign}0o{body.lstrip('0')} for the octal number")
            raise YamlNumberError(f"{text} has a leading zero, which YAML 1.1 reads as text and YAML 1.2 as "
                                  f"{decimal}; write {decimal}")
        else:
            value = int(body)
        return -value if sign == "-" else value

    def construct_yaml_float(self, node):
        return YamlFloat(self.construct_scalar(node))

    def construct_sexagesimal(self, node):
        text = self.construct_scalar(node)
        raise YamlNumberError(f"{text} is a base-60 number in YAML 1.1 and the text {text!r} in YAML 1.2; write "
                              f"the number in decimal (1:30 is 90), or quote the text")


_Constructor12.add_constructor("tag:yaml.org,2002:int", _Constructor12.construct_yaml_int)
_Constructor12.add_constructor("tag:yaml.org,2002:float", _Constructor12.construct_yaml_float)
_Constructor12.add_constructor(_YAML11_SEXAGESIMAL, _Constructor12.construct_sexagesimal)


class _StrictLoader(yaml.reader.Reader, yaml.scanner.Scanner, yaml.parser.Parser, yaml.composer.Composer,
                    _Constructor12, _Resolver12):
    """PyYAML's safe loader with YAML 1.2 plain scalars (see above), refusing anchors, aliases
    and nesting deeper than MAX_YAML_DEPTH while the document is composed (so an alias bomb is
    never expanded)."""

    def __init__(self, text):
        yaml.reader.Reader.__init__(self, text)
        yaml.scanner.Scanner.__init__(self)
        yaml.parser.Parser.__init__(self)
        yaml.composer.Composer.__init__(self)
        _Constructor12.__init__(self)
        _Resolver12.__init__(self)
        self.depth = 0

    def compose_node(self, parent, index):
        event = self.peek_event()
        if isinstance(event, yaml.AliasEvent) or getattr(event, "anchor", None) is not None:
            raise yaml.composer.ComposerError(None, None, "YAML anchors and aliases (&name, *name) are not "
                                              "allowed in a spec; write the value out", event.start_mark)
        self.depth += 1
        try:
            if self.depth > MAX_YAML_DEPTH:
                raise yaml.composer.ComposerError(None, None, f"the document is nested more than {MAX_YAML_DEPTH} "
                                                  f"levels deep", event.start_mark)
            return super().compose_node(parent, index)
        finally:
            self.depth -= 1


def _read_yaml(path: Path, shown: str):
    raw = _read_bytes(path, shown)
    if b"\0" in raw:
        _refuse(shown, "the file contains a NUL byte; expected a UTF-8 text file", raw[:raw.index(b"\0")].count(b"\n") + 1)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        _refuse(shown, f"the file is not UTF-8 text ({exc.reason} at byte {exc.start}); expected a UTF-8 YAML file",
                raw[:exc.start].count(b"\n") + 1)
    try:
        loader = _StrictLoader(text)
    except yaml.reader.ReaderError as exc:
        _refuse(shown, f"invalid YAML: {exc.reason} (character U+{exc.character:04X})", text[:exc.position].count("\n") + 1)
    try:
        node = loader.get_single_node()
        if node is None:
            _refuse(shown, "the file is empty; expected a mapping of spec keys")
        lines: dict[tuple, int] = {}
        problems: list[Problem] = []
        data = _construct(loader, node, (), lines, lambda path, msg, line: problems.append(
            Problem(shown, ".".join(map(str, path)), msg, line)))
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None) or getattr(exc, "context_mark", None)
        line = mark.line + 1 if mark is not None else None
        what = getattr(exc, "problem", None) or str(exc)
        _refuse(shown, f"invalid YAML: {what}", line)
    finally:
        loader.dispose()
    if problems:
        raise SpecError(problems)
    return data, lines, hashlib.sha256(raw).hexdigest()


def _construct(loader, node, path, lines, problem):
    lines[path] = node.start_mark.line + 1
    if isinstance(node, yaml.MappingNode):
        out = {}
        for key_node, value_node in node.value:
            key = str(_scalar(loader, key_node, path, problem))
            line = key_node.start_mark.line + 1
            if key in out:
                problem(path + (key,), f"duplicate key {key!r} (first at line {lines[path + (key,)]}); "
                                       f"each key may appear once", line)
                continue
            out[key] = _construct(loader, value_node, path + (key,), lines, problem)
            lines[path + (key,)] = line
        return out
    if isinstance(node, yaml.SequenceNode):
        return [_construct(loader, item, path + (i,), lines, problem) for i, item in enumerate(node.value)]
    return _scalar(loader, node, path, problem)


def _scalar(loader, node, path, problem):
    try:
        return loader.construct_object(node, deep=True)
    except YamlNumberError as exc:  # 017, 1:30: YAML 1.1 and 1.2 read them differently
        problem(path, str(exc), node.start_mark.line + 1)
        return None
    except ValueError as exc:  # e.g. an integer of more than 4300 digits
        problem(path, f"cannot read the value ({str(exc).split(';')[0]})", node.start_mark.line + 1)
        return None


# --------------------------------------------------------------------------- validation helpers

def _check_keys(c: Collector, data: dict, path: tuple, allowed: set, required=()):
    for key in data:
        if key not in allowed:
            c.add(path + (key,), f"unknown key {key!r}; expected one of: {', '.join(sorted(allowed))}")
    for key in required:
        if key not in data:
            where = ".".join(map(str, path)) or "the top level"
            c.add(path, f"missing key {key!r} in {where}")


def _text(c: Collector, data: dict, key: str, default=None) -> str:
    value = data.get(key, default)
    if value is None:
        return ""
    if not isinstance(value, (str, int, float)):
        c.add((key,), f"expected text, got {type(value).__name__}")
        return ""
    return str(value).strip()


def _names(c: Collector, value, path: tuple, what: str, taken: dict, quaternions=None) -> list[str]:
    if value is None:
        return []
    if not isinstance(value, list):
        c.add(path, f"expected a list of {what} names, got {type(value).__name__}")
        return []
    if len(value) > MAX_COMPONENTS:
        c.add(path, f"{len(value)} {what} names; at most {MAX_COMPONENTS} components are allowed")
        return []
    out = []
    for i, name in enumerate(value):
        if isinstance(name, dict) and quaternions is not None:
            _check_keys(c, name, path + (i,), {"name", "kind"}, ("name", "kind"))
            out += _quaternion_names(c, name, path + (i,), what, taken, quaternions)
        elif _valid_name(c, name, path + (i,), what, taken):
            out.append(name)
    return out


def _quaternion_names(c: Collector, entry: dict, path, what, taken, quaternions: list) -> list[str]:
    """The components <name>_w, _x, _y, _z of a {name, kind: quaternion} entry (its keys checked
    by the caller), appended as a tuple to ``quaternions`` too; [] after a problem."""
    name, kind = entry.get("name"), entry.get("kind")
    if "kind" in entry and kind != "quaternion":
        c.add(path + ("kind",), f"unknown {what} kind {kind!r}; expected quaternion (or write the name alone)")
        return []
    if "name" not in entry or not _valid_name(c, name, path + ("name",), what, taken):
        return []
    names = [f"{name}_{part}" for part in QUATERNION_PARTS]
    if not all([_valid_name(c, n, path + ("name",), f"{what} (component of quaternion {name!r})", taken) for n in names]):
        return []
    quaternions.append(tuple(names))
    return names


def _valid_name(c: Collector, name, path, what, taken) -> bool:
    if not isinstance(name, str) or not _NAME.match(name):
        c.add(path, f"{name!r} is not a valid {what} name; expected a Python identifier starting with a letter")
        return False
    # Names of the generated code (arguments, outputs, numpy/torch, ...) need no refusal: codegen
    # renames its locals around them.
    if keyword.iskeyword(name) or name in FUNCTIONS or name in CONSTANTS:
        c.add(path, f"{name!r} is a reserved word (a Python keyword or a function or constant of the "
                    f"expression language); rename it")
        return False
    if name in taken:
        c.add(path, f"{name!r} is already used as a {taken[name]} name; names must be distinct")
        return False
    taken[name] = what
    return True


def _expr(c: Collector, text, symbols, path, parser=parse_expression):
    try:
        return parser(text, symbols)
    except ExpressionError as exc:
        c.add(path, str(exc))
    except (TypeError, ValueError, ZeroDivisionError) as exc:  # sympy refusing e.g. 1/0
        c.add(path, f"cannot build the expression {text!r}: {exc}")
    return None


def _mapping(c: Collector, value, path, what) -> dict:
    if value is None:
        return {}
    if not isinstance(value, dict):
        c.add(path, f"expected a mapping of {what}, got {type(value).__name__}")
        return {}
    return value


def _expand_rotations(c: Collector, entries, params, state_names, control_names, astate: dict, acontrol: dict):
    """``action.rotate``: ``{by: q, vector: [a, b, c]}`` (state or control components moved by
    the rotation matrix R(q)) and ``{by: q, quaternion: p}`` (a quaternion state moved by q * p),
    written out into ``astate`` / ``acontrol`` as the expressions a spec would state."""
    path = ("action", "rotate")
    if not isinstance(entries, list):
        c.add(path, "expected a list of {by: <quaternion parameter>, vector: [a, b, c]} or "
                    "{by: <quaternion parameter>, quaternion: <quaternion state>} entries")
        return
    quaternions = {p.name[:-2] for p in params if p.kind == "quaternion" and p.name.endswith("_w")}
    for i, entry in enumerate(entries):
        p = path + (i,)
        if not isinstance(entry, dict):
            c.add(p, "expected a mapping {by: q, vector: [a, b, c]} or {by: q, quaternion: p}")
            continue
        _check_keys(c, entry, p, {"by", "vector", "quaternion"}, ("by",))
        by = entry.get("by")
        if by not in quaternions:
            c.add(p + ("by",), f"{by!r} is not a quaternion group parameter; expected one of: "
                               f"{', '.join(sorted(quaternions)) or '(none: declare {name: q, kind: quaternion})'}")
            continue
        if ("vector" in entry) == ("quaternion" in entry):
            c.add(p, "expected exactly one of vector: [a, b, c] and quaternion: <name>")
            continue
        if "vector" in entry:
            v = entry["vector"]
            if not (isinstance(v, list) and len(v) == 3 and all(isinstance(n, str) for n in v)):
                c.add(p + ("vector",), f"expected three component names [a, b, c], got {v!r}")
                continue
            if all(n in state_names for n in v):
                target, what = astate, "state"
            elif all(n in control_names for n in v):
                target, what = acontrol, "control"
            else:
                c.add(p + ("vector",), f"{v} are not three state components or three control components")
                continue
            q = [sp.Symbol(f"{by}_{k}") for k in "wxyz"]
            rows = [sp.sstr(e) for e in rotation_matrix(q) * sp.Matrix([sp.Symbol(n) for n in v])]
            names = v
        else:
            name = entry["quaternion"]
            names = [f"{name}_{k}" for k in "wxyz"] if isinstance(name, str) else []
            if not names or not all(n in state_names for n in names):
                c.add(p + ("quaternion",), f"{name!r} is not a quaternion-valued state; expected the name of a "
                                           f"state declared as {{name: ..., kind: quaternion}}")
                continue
            target, what = astate, "state"
            rows = [sp.sstr(e) for e in quaternion_product([sp.Symbol(f"{by}_{k}") for k in "wxyz"],
                                                          [sp.Symbol(n) for n in names])]
        for n, text in zip(names, rows):
            if n in target:
                c.add(p, f"{n!r} is moved here and also under action.{what}; expected one of the two")
            target[n] = text


def _component_map(c: Collector, value: dict, path, names: list[str], what: str, complete: bool):
    """Check that a mapping's keys are exactly (or a subset of) the given component names."""
    for key in value:
        if key not in names:
            c.add(path + (key,), f"{key!r} is not a {what} component; expected one of: {', '.join(names)}")
    if complete:
        missing = [n for n in names if n not in value]
        if missing:
            c.add(path, f"missing {what} component(s) {', '.join(missing)}: every {what} component needs an "
                        f"expression (write the name itself for a component the group does not move)")


# --------------------------------------------------------------------------- loading

def load(path: str | os.PathLike) -> System:
    """Read and validate one spec file (atomic or composite). Raises SpecError.

    Each file is read once per call, however often blocks include it; include cycles, include
    chains deeper than MAX_INCLUDE_DEPTH and systems of more than MAX_COMPONENTS components are
    refused.
    """
    return _load(Path(path), (), {})


def _load(path: Path, stack: tuple, cache: dict) -> System:
    key = path.resolve()
    if key not in cache:
        try:
            cache[key] = _load_file(path, stack, cache)
        except SpecError as exc:
            cache[key] = exc
    if isinstance(cache[key], SpecError):
        raise cache[key]
    return cache[key]


def _load_file(path: Path, stack: tuple, cache: dict) -> System:
    shown = shown_path(path)
    data, lines, digest = _read_yaml(path, shown)
    c = Collector(shown, lines)
    if not isinstance(data, dict):
        c.add((), f"the document is a {type(data).__name__}; expected a mapping with keys "
                   f"{', '.join(ATOMIC_REQUIRED)}")
        c.raise_if_any()
    if "blocks" in data:
        system = _load_composite(path, shown, data, lines, c, stack, cache)
        digest = hashlib.sha256((digest + "".join(b.system.digest for b in system.blocks)).encode()).hexdigest()
    else:
        system = _load_atomic(path, shown, data, lines, c)
    system.source, system.digest = source_name(path), digest
    return system


def _check_size(c: Collector, path: tuple, count: int):
    if count > MAX_COMPONENTS:
        c.add(path, f"the system has {count} state, control and parameter components; at most "
                    f"{MAX_COMPONENTS} are allowed")
        c.raise_if_any()


def shown_path(path: Path) -> str:
    """The path as people should see it: relative to the working directory when inside it."""
    try:
        rel = os.path.relpath(path)
    except ValueError:
        return path.name
    return path.name if rel.startswith("..") else rel.replace(os.sep, "/")


def _load_atomic(path: Path, shown: str, data: dict, lines: dict, c: Collector) -> System:
    _check_keys(c, data, (), TOP_KEYS - {"blocks"}, ATOMIC_REQUIRED)
    taken: dict[str, str] = {}
    raw_state, angle_names = _state_entries(c, data.get("state"))
    unit_states: list[tuple] = []
    state_names = _names(c, raw_state, ("state",), "state", taken, unit_states)
    if "state" in data and not state_names and isinstance(data.get("state"), list):
        c.add(("state",), "the state is empty; expected at least one component")
    control_names = _names(c, data.get("control"), ("control",), "control", taken)
    state = tuple(state_symbol(n) for n in state_names)
    control = tuple(state_symbol(n) for n in control_names)
    xsyms = {s.name: s for s in state}
    usyms = {s.name: s for s in control}

    constraints = []
    raw = data.get("constraints") or []
    if not isinstance(raw, list):
        c.add(("constraints",), "expected a list of equations like 'h_y**2 + h_z**2 = 1'")
        raw = []
    for i, text in enumerate(raw):
        e = _expr(c, text, xsyms, ("constraints", i), parse_equation)
        if e is not None:
            constraints.append(e)
    constraints += [sum(xsyms[n] ** 2 for n in names) - 1 for names in unit_states]  # |p| = 1

    group = _mapping(c, data.get("group"), ("group",), "group keys")
    _check_keys(c, group, ("group",), GROUP_KEYS, ("params",) if "group" in data else ())
    params = []
    raw_params = group.get("params")
    if raw_params is not None and not isinstance(raw_params, list):
        c.add(("group", "params"), "expected a list of {name, kind} entries")
        raw_params = []
    for i, entry in enumerate(raw_params or []):
        p = ("group", "params", i)
        if isinstance(entry, dict):
            _check_keys(c, entry, p, {"name", "kind"}, ("name", "kind"))
            name, kind = entry.get("name"), entry.get("kind")
        else:
            c.add(p, "expected a mapping {name: ..., kind: real|angle|positive|quaternion}")
            continue
        if kind is not None and kind not in KINDS:
            c.add(p + ("kind",), f"unknown parameter kind {kind!r}; expected one of: {', '.join(KINDS)}")
            continue
        if kind == "quaternion":
            params += [Param(n, kind, param_symbol(n, kind))
                       for n in _quaternion_names(c, entry, p, "group parameter", taken, [])]
        elif name is not None and kind is not None and _valid_name(c, name, p + ("name",), "group parameter", taken):
            params.append(Param(name, kind, param_symbol(name, kind)))
    if "group" in data and not params and not c.problems:
        c.add(("group", "params"), "the group has no parameters; expected at least one")
    _check_size(c, (), len(state_names) + len(control_names) + len(params))
    psyms = {p.name: p.symbol for p in params}

    action = _mapping(c, data.get("action"), ("action",), "action keys")
    _check_keys(c, action, ("action",), ACTION_KEYS, ("state",) if "action" in data and "rotate" not in action else ())
    astate = _mapping(c, action.get("state"), ("action", "state"), "state components to expressions")
    acontrol = _mapping(c, action.get("control"), ("action", "control"), "control components to expressions")
    if "rotate" in action:
        astate, acontrol = dict(astate), dict(acontrol)
        _expand_rotations(c, action["rotate"], params, state_names, control_names, astate, acontrol)
    _component_map(c, astate, ("action", "state"), state_names, "state",
                   complete="state" in action or "rotate" in action)
    syms = {**xsyms, **psyms}
    action_state = [_expr(c, astate.get(n), syms, ("action", "state", n)) if n in astate else None
                    for n in state_names]
    if acontrol:
        _component_map(c, acontrol, ("action", "control"), control_names, "control", complete=True)
    usyms_all = {**usyms, **psyms}
    action_control = [(_expr(c, acontrol[n], usyms_all, ("action", "control", n)) if n in acontrol else usyms[n])
                      for n in control_names]

    law = None
    stated = [p.name for p in params if p.kind != "quaternion"]  # a quaternion's law is built in
    if "law" in group:
        law_map = _mapping(c, group["law"], ("group", "law"), "parameters to expressions")
        g1, g2 = law_symbols(params)
        lsyms = {s.name: s for s in g1 + g2}
        quaternion = {p.name for p in params if p.kind == "quaternion"}
        quaternion |= {n[:-2] for n in quaternion if n.endswith("_w")}
        for key in law_map:
            if key in quaternion:
                c.add(("group", "law", key), f"{key!r} is (a component of) a quaternion parameter, whose law "
                      f"(the quaternion product) is built in; state the law of the other parameters only")
        _component_map(c, {k: v for k, v in law_map.items() if k not in quaternion},
                       ("group", "law"), stated, "group parameter", complete=True)
        law = [_expr(c, law_map.get(p.name), lsyms, ("group", "law", p.name)) if p.name in law_map else None
               for p in params]
    if (law is not None or not stated) and params:
        law = _with_quaternion_law(params, law or [None] * len(params))

    section = _mapping(c, data.get("cross_section"), ("cross_section",), "cross-section keys")
    _check_keys(c, section, ("cross_section",), SECTION_KEYS, ("normalize",) if "cross_section" in data else ())
    norm_raw = _mapping(c, section.get("normalize"), ("cross_section", "normalize"), "state components to numbers")
    _component_map(c, norm_raw, ("cross_section", "normalize"), state_names, "state", complete=False)
    normalize = {}
    for s in state:
        if s.name in norm_raw:
            value = _expr(c, norm_raw[s.name], {}, ("cross_section", "normalize", s.name))
            if value is not None and not value.is_real:
                c.add(("cross_section", "normalize", s.name), f"expected a real number, got {norm_raw[s.name]!r}")
            elif value is not None:
                normalize[s] = value
    where = []
    raw_where = section.get("where") or []
    if not isinstance(raw_where, list):
        c.add(("cross_section", "where"), "expected a list of conditions like 'x2 > 0'")
        raw_where = []
    for i, text in enumerate(raw_where):
        e = _expr(c, text, xsyms, ("cross_section", "where", i), parse_condition)
        if e is not None:
            where.append(e)

    dimension = len(params) - len(quaternion_groups(params))  # a unit quaternion has 3 degrees of freedom
    if params and norm_raw and len(norm_raw) < dimension and not c.problems:
        c.add(("cross_section", "normalize"),
              f"normalizes {len(norm_raw)} component(s) but the group has dimension {dimension}; "
              f"expected at least {dimension} so that the frame is unique")
    c.raise_if_any()
    return System(
        file=shown, stem=path.stem, name=_text(c, data, "name"), description=_text(c, data, "description"),
        reference=_text(c, data, "reference"), group_name=str(group.get("name", "") or ""),
        state=state, control=control, params=tuple(params), constraints=tuple(constraints),
        action_state=tuple(action_state), action_control=tuple(action_control),
        law=None if law is None else tuple(law), normalize=normalize, where=tuple(where), lines=lines,
        angles=tuple(xsyms[n] for n in angle_names if n in xsyms),
    )


STATE_KINDS = ("real", "angle", "quaternion")


def _state_entries(c: Collector, value):
    """The state list with ``{name: theta, kind: angle|real}`` entries replaced by their names,
    and the names declared as angles. Other entries (plain names, ``{name: p, kind: quaternion}``)
    pass through for ``_names`` to check and expand."""
    if not isinstance(value, list):
        return value, []
    names, angles = [], []
    for i, entry in enumerate(value):
        if not isinstance(entry, dict) or entry.get("kind") == "quaternion":
            names.append(entry)
            continue
        p = ("state", i)
        _check_keys(c, entry, p, {"name", "kind"}, ("name", "kind"))
        kind = entry.get("kind")
        if "kind" in entry and kind not in STATE_KINDS:
            c.add(p + ("kind",), f"unknown state kind {kind!r}; expected one of: {', '.join(STATE_KINDS)} "
                                 f"(angle: radians, theta and theta + 2 pi are the same state; quaternion: a unit quaternion p_w, p_x, p_y, p_z)")
        if "name" not in entry:
            continue
        names.append(entry["name"])
        if kind == "angle":
            angles.append(entry.get("name"))
    return names, angles


def _with_quaternion_law(params, law: list) -> list:
    """``law`` with the quaternion product filled in for every quaternion parameter."""
    g1, g2 = law_symbols(params)
    law = list(law)
    for group in quaternion_groups(params):
        product = quaternion_product([g1[k] for k in group], [g2[k] for k in group])
        for k, value in zip(group, product):
            law[k] = value
    return law


def _load_composite(path: Path, shown: str, data: dict, lines: dict, c: Collector, stack: tuple,
                    cache: dict) -> System:
    _check_keys(c, data, (), {"name", "description", "reference", "blocks"}, COMPOSITE_REQUIRED)
    raw = data.get("blocks")
    if not isinstance(raw, list) or not raw:
        c.add(("blocks",), "expected a non-empty list of {name, spec[, group]} entries")
        c.raise_if_any()
    stack = stack + (path.resolve(),)
    if len(stack) > MAX_INCLUDE_DEPTH:
        c.add(("blocks",), f"blocks are included more than {MAX_INCLUDE_DEPTH} levels deep")
        c.raise_if_any()
    blocks: list[Block] = []
    names: dict[str, str] = {}
    for i, entry in enumerate(raw):
        p = ("blocks", i)
        if not isinstance(entry, dict):
            c.add(p, "expected a mapping {name: ..., spec: other.yaml}")
            continue
        _check_keys(c, entry, p, BLOCK_KEYS, ("name", "spec"))
        name, spec, leader = entry.get("name"), entry.get("spec"), entry.get("group")
        ok = "name" in entry and "spec" in entry
        if "spec" in entry and (not isinstance(spec, str) or not spec.strip()):
            c.add(p + ("spec",), f"expected the path of a spec file as text, got {_kind(spec)}")
            ok = False
        if leader is not None and not isinstance(leader, str):
            c.add(p + ("group",), f"expected the name of an earlier block as text, got {_kind(leader)}")
            ok = False
        if "name" in entry and name is None:
            c.add(p + ("name",), "the block has no name; expected a name such as car1")
            ok = False
        elif "name" in entry and not _valid_name(c, name, p + ("name",), "block", names):
            ok = False
        if not ok:
            continue
        if leader is not None and leader not in {b.name for b in blocks}:
            c.add(p + ("group",), f"{leader!r} is not an earlier block; expected the name of a block listed above")
            continue
        sub_path = path.parent / spec
        if sub_path.resolve() in stack:
            c.add(p + ("spec",), f"{spec!r} includes itself (a cycle of blocks)")
            continue
        try:
            sub = _load(sub_path, stack, cache)
        except SpecError as exc:
            # The block's own file is named in each problem; say where it was included from.
            c.add(p + ("spec",), f"block {name!r} ({spec}) is not a valid spec:")
            c.problems.extend(exc.problems)
            continue
        if leader is not None:
            lead = next(b for b in blocks if b.name == leader)
            if lead.leader is not None:
                c.add(p + ("group",), f"{leader!r} is itself moved by {lead.leader!r}; name {lead.leader!r} instead")
                continue
            if tuple(q.kind for q in lead.system.params) != tuple(q.kind for q in sub.params):
                c.add(p + ("group",), f"the group of {spec} (kinds {[q.kind for q in sub.params]}) is not the group "
                                      f"of block {leader!r} (kinds {[q.kind for q in lead.system.params]})")
                continue
        blocks.append(Block(name, sub, leader, {}))
    c.raise_if_any()
    _check_size(c, ("blocks",), sum(len(b.system.state) + len(b.system.control)
                                    + (len(b.system.params) if b.leader is None else 0) for b in blocks))
    _check_renaming(c, blocks)
    return _merge(path, shown, data, lines, c, blocks)


def _kind(value) -> str:
    return "nothing (null)" if value is None else f"{type(value).__name__} {value!r}"[:80]


def _check_renaming(c: Collector, blocks):
    """Refuse two components that the <block>_<name> renaming would give the same name."""
    seen: dict[str, tuple] = {}
    for i, b in enumerate(blocks):
        own = [("parameter", q.name) for q in b.system.params] if b.leader is None else []
        for what, local in [("state", x) for x in b.system.state_names] + \
                [("control", u) for u in b.system.control_names] + own:
            new = f"{b.name}_{local}"
            if new in seen:
                j, other, other_what, other_local = seen[new]
                c.add(("blocks", i, "name"), f"block {b.name!r} {what} {local!r} and block {other!r} {other_what} "
                      f"{other_local!r} would both be named {new!r}; rename one of the blocks")
            else:
                seen[new] = (i, b.name, what, local)
    c.raise_if_any()


def _merge(path, shown, data, lines, c, blocks) -> System:
    state, control, params, constraints, a_state, a_control = [], [], [], [], [], []
    law: list | None = []
    normalize, where = {}, []
    by_name = {}
    for b in blocks:
        sub = b.system
        ren = {}
        for s in sub.state + sub.control:
            ren[s] = state_symbol(f"{b.name}_{s.name}")
        if b.leader is None:
            own = tuple(Param(f"{b.name}_{q.name}", q.kind, param_symbol(f"{b.name}_{q.name}", q.kind))
                        for q in sub.params)
            params.extend(own)
        else:
            own = by_name[b.leader].own_params
        for q, new in zip(sub.params, own):
            ren[q.symbol] = new.symbol
        b.rename = ren
        b.own_params = own
        by_name[b.name] = b
        state.extend(ren[s] for s in sub.state)
        control.extend(ren[s] for s in sub.control)
        constraints.extend(e.xreplace(ren) for e in sub.constraints)
        a_state.extend(e.xreplace(ren) for e in sub.action_state)
        a_control.extend(e.xreplace(ren) for e in sub.action_control)
        if b.leader is None:
            normalize.update({ren[s]: v for s, v in sub.normalize.items()})
            where.extend(e.xreplace(ren) for e in sub.where)
    # Laws: product of the leaders' laws, each renamed (None as soon as one must be derived).
    g1, g2 = law_symbols(params)
    law_map = {}
    for b in blocks:
        if b.leader is not None:
            continue
        if b.system.law is None:
            law = None
            break
        s1, s2 = law_symbols(b.system.params)
        own = [params.index(q) for q in b.own_params]
        sub_ren = {**{a: g1[k] for a, k in zip(s1, own)}, **{a: g2[k] for a, k in zip(s2, own)}}
        law_map.update({params[k].symbol: e.xreplace(sub_ren) for k, e in zip(own, b.system.law)})
    if law is not None:
        law = [law_map[p.symbol] for p in params]
    return System(
        file=shown, stem=path.stem, name=_text(c, data, "name"), description=_text(c, data, "description"),
        reference=_text(c, data, "reference"),
        group_name=" x ".join(b.system.group_name or b.system.name for b in blocks if b.leader is None),
        state=tuple(state), control=tuple(control), params=tuple(params), constraints=tuple(constraints),
        action_state=tuple(a_state), action_control=tuple(a_control), law=None if law is None else tuple(law),
        normalize={s: normalize[s] for s in state if s in normalize}, where=tuple(where), lines=lines,
        blocks=tuple(blocks), angles=tuple(b.rename[a] for b in blocks for a in b.system.angles),
    )
