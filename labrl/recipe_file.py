"""Reading a recipe file: a regular file of bounded size, YAML within budgets.

What is refused before anything is parsed or expanded (docs/design.md, "Recipe"):
files that are not regular (a FIFO, a directory, a device: checked with
``os.stat`` before opening, opened non-blocking), files over
:data:`MAX_RECIPE_BYTES`, text that is not UTF-8; YAML nested deeper than
:data:`MAX_DEPTH`, with more than :data:`MAX_VALUES` values once aliases are
expanded (an alias bomb is refused from its node graph), recursive aliases,
duplicate keys at any depth and keys that are not text. Every refusal is a
:class:`~labrl.errors.RecipeError` of one line, naming the file (or ``--set K``).
"""

from __future__ import annotations

import os
import re
import stat
from collections.abc import Callable
from pathlib import Path
from typing import Any

import yaml

from labrl.errors import RecipeError

#: Largest recipe file read, bytes (a recipe is a few hundred).
MAX_RECIPE_BYTES = 1 << 20
#: Deepest nesting of mappings and lists, aliases expanded (a recipe needs 4).
MAX_DEPTH = 32
#: Most values (mappings, lists, scalars) in a recipe, aliases expanded.
MAX_VALUES = 100_000


# -- messages --------------------------------------------------------------------
def _printable(text: str, limit: int) -> str:
    """``text`` on one line: control and line-break characters escaped, cut to ``limit``."""
    if not text.isprintable():
        text = "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def recipe_error(source: str, key: str, message: str) -> RecipeError:
    """A :class:`RecipeError` whose text is one line, whatever the file name, key or value."""
    return RecipeError(
        _printable(source, 400), _printable(key, 120), _printable(" ".join(message.split()), 400)
    )


def dotted(path: tuple[Any, ...]) -> str:
    """A key path as the recipe's dotted key, e.g. ``backend.dde.delay_ns``."""
    return ".".join(str(p) for p in path)


# -- YAML ------------------------------------------------------------------------
class RecipeLoader(yaml.SafeLoader):
    """PyYAML's SafeLoader that also reads ``1e-5`` and ``4E4`` as floats (YAML 1.2), and
    reports a scalar its tag's constructor refuses (``2024-13-45``, ``!!int x``) with its
    line as a YAML error."""

    def construct_object(self, node: yaml.Node, deep: bool = False) -> Any:
        try:
            return super().construct_object(node, deep=deep)
        except (ValueError, TypeError, AttributeError, OverflowError) as exc:
            shown = (
                _printable(repr(node.value), 40) if isinstance(node, yaml.ScalarNode) else "a value"
            )
            tag = node.tag.replace("tag:yaml.org,2002:", "!!")
            raise yaml.constructor.ConstructorError(
                None, None, f"cannot read {shown} as {tag} ({exc})", node.start_mark
            ) from None


class RecipeDumper(yaml.SafeDumper):
    """PyYAML's SafeDumper that quotes text RecipeLoader would read as a float (``'1e5'``)."""


for _cls in (RecipeLoader, RecipeDumper):
    _cls.add_implicit_resolver(
        "tag:yaml.org,2002:float",
        re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9][0-9_]*)[eE][-+]?[0-9]+$"),
        list("-+0123456789."),
    )

_MERGE_TAG = "tag:yaml.org,2002:merge"
_STR_TAG = "tag:yaml.org,2002:str"


def _yaml_problem(exc: yaml.YAMLError) -> str:
    mark = getattr(exc, "problem_mark", None)
    line = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
    problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
    return f"malformed YAML{line}: {problem}"


def _check_nesting(text: str, source: str, key: str) -> None:
    """Refuse nesting deeper than MAX_DEPTH from the event stream (PyYAML's parser does not
    recurse; its composer does, so this runs first)."""
    depth = 0
    for event in yaml.parse(text, Loader=RecipeLoader):
        if isinstance(event, yaml.CollectionStartEvent):
            depth += 1
            if depth > MAX_DEPTH:
                line = event.start_mark.line + 1
                raise recipe_error(
                    source, key, f"nesting deeper than {MAX_DEPTH} levels (line {line})"
                )
        elif isinstance(event, yaml.CollectionEndEvent):
            depth -= 1


def _children(node: yaml.Node) -> list[yaml.Node]:
    if isinstance(node, yaml.MappingNode):
        return [n for pair in node.value for n in pair]
    if isinstance(node, yaml.SequenceNode):
        return list(node.value)
    return []


def _check_graph(root: yaml.Node, source: str, prefix: tuple[str, ...]) -> None:
    """Budgets and keys on the composed node graph, where an alias is one shared node.

    The expanded size and depth are computed once per node (memoised), so an alias bomb
    is measured without being expanded; a node that contains itself is refused. Then each
    mapping is checked once: keys are text and none is given twice.
    """
    key = dotted(prefix)
    measured: dict[int, tuple[int, int]] = {}  # id(node) -> (values, depth) aliases expanded
    open_: set[int] = set()  # nodes whose children are being measured: the current path
    stack: list[tuple[yaml.Node, bool]] = [(root, False)]
    while stack:
        node, children_done = stack.pop()
        nid = id(node)
        if children_done:
            kids = [measured[id(c)] for c in _children(node)]
            values = 1 + sum(k[0] for k in kids)
            depth = (0 if isinstance(node, yaml.ScalarNode) else 1) + max(
                (k[1] for k in kids), default=0
            )
            if values > MAX_VALUES:
                raise recipe_error(
                    source, key, f"more than {MAX_VALUES} values once aliases are expanded"
                )
            if depth > MAX_DEPTH:
                raise recipe_error(
                    source, key, f"nesting deeper than {MAX_DEPTH} levels once aliases are expanded"
                )
            measured[nid] = (values, depth)
            open_.discard(nid)
            continue
        if nid in measured:
            continue
        if nid in open_:
            line = node.start_mark.line + 1
            raise recipe_error(
                source, key, f"an alias at line {line} refers to a value that contains it"
            )
        open_.add(nid)
        stack.append((node, True))
        stack.extend((c, False) for c in _children(node) if id(c) not in measured)

    seen_nodes: set[int] = set()
    todo: list[tuple[yaml.Node, tuple[str, ...]]] = [(root, prefix)]
    while todo:
        node, path = todo.pop()
        if id(node) in seen_nodes:
            continue
        seen_nodes.add(id(node))
        if isinstance(node, yaml.SequenceNode):
            todo.extend((c, (*path, str(i))) for i, c in enumerate(node.value))
        elif isinstance(node, yaml.MappingNode):
            lines: dict[str, int] = {}
            for k, v in node.value:
                line = k.start_mark.line + 1
                if k.tag == _MERGE_TAG:
                    todo.append((v, path))
                    continue
                if not isinstance(k, yaml.ScalarNode) or k.tag != _STR_TAG:
                    shown = f"the key {k.value!r}" if isinstance(k, yaml.ScalarNode) else "a key"
                    raise recipe_error(
                        source,
                        dotted(path),
                        f"{shown} at line {line} is not text; quote it if a name is meant",
                    )
                if k.value in lines:
                    first = lines[k.value]
                    where = f"line {line}, twice" if first == line else f"lines {first} and {line}"
                    raise recipe_error(source, dotted((*path, k.value)), f"duplicate key ({where})")
                lines[k.value] = line
                todo.append((v, (*path, k.value)))


def parse_yaml(text: str, source: str, prefix: tuple[str, ...] = ()) -> Any:
    """One YAML document read safely within the budgets (MAX_DEPTH, MAX_VALUES).

    Duplicate keys, keys that are not text, recursive aliases and malformed YAML raise
    :class:`RecipeError` naming ``source`` and the dotted key (below ``prefix``).
    """
    key = dotted(prefix)
    try:
        _check_nesting(text, source, key)
        loader = RecipeLoader(text)
        try:
            node = loader.get_single_node()
            if node is None:
                return None
            _check_graph(node, source, prefix)
            return loader.construct_document(node)
        finally:
            loader.dispose()
    except yaml.YAMLError as exc:
        raise recipe_error(source, key, _yaml_problem(exc)) from None
    except RecursionError:  # the budgets above keep PyYAML's recursion shallow; never reached
        raise recipe_error(source, key, f"nesting deeper than {MAX_DEPTH} levels") from None


def read_recipe_file(path: str | Path) -> dict[str, Any]:
    """Read a recipe YAML file into a mapping; errors name the file.

    Only a regular file of at most MAX_RECIPE_BYTES is read: its type and size are
    checked with ``os.stat`` first, and it is opened non-blocking, so a FIFO, a
    directory or a device is refused at once.
    """
    path = Path(path)
    name = str(path)

    def refuse(message: str) -> RecipeError:
        return recipe_error(name, "", message)

    try:
        info = os.stat(path)
    except (FileNotFoundError, NotADirectoryError):
        raise refuse("recipe file not found") from None
    except (OSError, ValueError) as exc:  # ValueError: a NUL in the path
        raise refuse(f"cannot read recipe: {getattr(exc, 'strerror', None) or exc}") from None
    _check_regular(info, refuse)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_NOCTTY", 0))
    except OSError as exc:
        raise refuse(f"cannot read recipe: {exc.strerror or exc}") from None
    try:
        with os.fdopen(fd, "rb") as f:
            _check_regular(os.fstat(f.fileno()), refuse)  # the file stat'ed is the one opened
            raw = f.read(MAX_RECIPE_BYTES + 1)
    except OSError as exc:
        raise refuse(f"cannot read recipe: {exc.strerror or exc}") from None
    if len(raw) > MAX_RECIPE_BYTES:
        raise refuse(f"recipe is larger than {MAX_RECIPE_BYTES} bytes (1 MiB)")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise refuse(f"not UTF-8 text (byte {exc.start})") from None
    data = parse_yaml(text, name)
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise refuse(f"a recipe must be a mapping of sections, got {type(data).__name__}")
    return data


_NOT_REGULAR = (
    (stat.S_ISDIR, "a directory"),
    (stat.S_ISFIFO, "a FIFO"),
    (stat.S_ISSOCK, "a socket"),
    (stat.S_ISCHR, "a device"),
    (stat.S_ISBLK, "a device"),
)


def _check_regular(info: os.stat_result, refuse: Callable[[str], RecipeError]) -> None:
    """Refuse what is not a regular file, or one over MAX_RECIPE_BYTES."""
    if stat.S_ISREG(info.st_mode):
        if info.st_size > MAX_RECIPE_BYTES:
            raise refuse(f"recipe is {info.st_size} bytes; at most {MAX_RECIPE_BYTES} (1 MiB)")
        return
    kind = next((k for test, k in _NOT_REGULAR if test(info.st_mode)), "not a regular file")
    raise refuse(f"{kind}, not a recipe file; give a YAML file")
