"""Typed YAML loading: dataclasses in, precise errors out.

A config section is a dataclass. Field types (int, float, str, bool, Path, Literal,
fixed-length tuples, lists and nested dataclasses, `X | None`) and metadata
(`min`, `max`, `url`) are checked against the YAML nodes themselves, so every error
names the file, the line, the key path and what was expected. Unknown keys are
errors, not silently ignored: a typo in a threshold must not pass for the default.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import types
import typing
from pathlib import Path
from typing import Any, Literal, get_args, get_origin

import yaml

# A station file or profile is a few KiB; anything this big is a mistake (a wrong file,
# a runaway generator), and refusing it at once beats minutes of parsing.
MAX_CONFIG_BYTES = 1 << 20
# Aliases let a small file stand for a huge tree ("billion laughs"); the walk is capped.
MAX_NODES = 200_000
# libyaml's parser when present (fast, limits nesting itself), else the pure-Python one.
_YAML_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


class ConfigError(ValueError):
    """One or more problems in a config file; `problems` lists them one per line."""

    def __init__(self, problems: list[str]):
        self.problems = problems
        super().__init__("\n".join(problems))


def _describe(tp: Any) -> str:
    origin = get_origin(tp)
    if tp is float:
        return "a number"
    if tp is int:
        return "an integer"
    if tp is bool:
        return "true or false"
    if tp is str:
        return "a string"
    if tp is Path:
        return "a path"
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in get_args(tp))
    if origin is tuple:
        args = get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_describe(args[0])}s"
        return f"a list of {len(args)} {_describe(args[0])}s"
    if origin is list:
        return f"a list of {_describe(get_args(tp)[0])}"
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(a) if a is not type(None) else "null" for a in get_args(tp))
    if dataclasses.is_dataclass(tp):
        return f"a mapping ({tp.__name__})"
    return getattr(tp, "__name__", str(tp))


class _TooBig(Exception):
    """The node walk hit MAX_NODES (aliases expanding beyond any real config)."""


class _Loader:
    def __init__(self, source: str):
        self.source = source
        self.problems: list[str] = []
        self.nodes = 0

    def keys(self, node: yaml.MappingNode, path: str) -> list[tuple[str, yaml.Node, yaml.Node]]:
        """(key, key node, value node) of a mapping; non-scalar and repeated keys are
        problems (YAML would keep only the last of a repeated key, silently)."""
        out, seen = [], {}
        for kn, vn in node.value:
            if not isinstance(kn, yaml.ScalarNode):
                self.err(kn, path, f"expected a plain key, got {_got(kn)}")
                continue
            key = str(kn.value)
            sub = f"{path}.{key}" if path else key
            if key in seen:
                self.err(kn, sub, f"duplicate key (first at line {seen[key]}); keep only one")
                continue
            seen[key] = kn.start_mark.line + 1
            out.append((key, kn, vn))
        return out

    def err(self, node: yaml.Node | None, path: str, msg: str) -> None:
        line = f":{node.start_mark.line + 1}" if node is not None else ""
        text = f"{path or '<top>'}: {msg}"
        # one problem, one line: a key or value with a newline must not forge another
        text = "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)
        self.problems.append(f"{self.source}{line}: {text}")

    def convert(self, node: yaml.Node, tp: Any, path: str, meta: dict) -> Any:
        self.nodes += 1
        if self.nodes > MAX_NODES:
            raise _TooBig()
        origin = get_origin(tp)
        if origin in (typing.Union, types.UnionType):
            args = [a for a in get_args(tp) if a is not type(None)]
            if isinstance(node, yaml.ScalarNode) and node.tag.endswith(":null"):
                return None
            return self.convert(node, args[0], path, meta)
        if dataclasses.is_dataclass(tp):
            return self.dataclass(node, tp, path)
        if origin in (tuple, list):
            if not isinstance(node, yaml.SequenceNode):
                self.err(node, path, f"expected {_describe(tp)}, got {_got(node)}")
                return None
            args = get_args(tp)
            if origin is tuple and not (len(args) == 2 and args[1] is Ellipsis):
                if len(node.value) != len(args):
                    self.err(node, path, f"expected {_describe(tp)}, got {len(node.value)} items")
                    return None
                items = [self.convert(n, a, f"{path}[{i}]", meta) for i, (n, a) in enumerate(zip(node.value, args))]
                return None if None in items else tuple(items)
            inner = args[0]
            items = [self.convert(n, inner, f"{path}[{i}]", meta) for i, n in enumerate(node.value)]
            if any(item is None for item in items):
                return None  # the item's problem is already recorded
            return tuple(items) if origin is tuple else items
        if origin is dict:
            if not isinstance(node, yaml.MappingNode):
                self.err(node, path, f"expected a mapping, got {_got(node)}")
                return None
            kt, vt = get_args(tp)
            out = {}
            for key, kn, vn in self.keys(node, path):
                out[self.convert(kn, kt, path, {})] = self.convert(vn, vt, f"{path}.{key}", meta)
            return out
        return self.scalar(node, tp, path, meta)

    def scalar(self, node: yaml.Node, tp: Any, path: str, meta: dict) -> Any:
        if not isinstance(node, yaml.ScalarNode):
            self.err(node, path, f"expected {_describe(tp)}, got {_got(node)}")
            return None
        try:
            value = _scalar_value(node)
        except (yaml.YAMLError, ValueError, TypeError, OverflowError) as e:
            why = getattr(e, "problem", None) or str(e)
            self.err(node, path, f"expected {_describe(tp)}, got {_short(node.value)} with tag "
                                 f"{_short(node.tag, 40)} ({_short(str(why), 80)})")
            return None
        ok = True
        if get_origin(tp) is Literal:
            ok = value in get_args(tp)
        elif tp is bool:
            ok = isinstance(value, bool)
        elif tp is int:
            ok = isinstance(value, int) and not isinstance(value, bool)
        elif tp is float:
            ok = isinstance(value, (int, float)) and not isinstance(value, bool)
            try:
                value = float(value) if ok else value
            except OverflowError:  # an integer beyond any float
                ok = False
            ok = ok and math.isfinite(value)
        elif tp in (str, Path):
            ok = isinstance(value, str) and value != ""
            value = Path(value) if ok and tp is Path else value
        if not ok:
            self.err(node, path, f"expected {_describe(tp)}, got {_short(value)}")
            return None
        if "min" in meta and value < meta["min"]:
            self.err(node, path, f"expected at least {meta['min']}, got {value!r}")
        if "max" in meta and value > meta["max"]:
            self.err(node, path, f"expected at most {meta['max']}, got {value!r}")
        if meta.get("url"):
            problem = url_problem(value)
            if problem:
                self.err(node, path, f"expected a serial URL ({problem}), got {value!r}")
        if meta.get("check"):  # (what is expected, function -> problem or None), e.g. processing URLs
            expected, check = meta["check"]
            problem = check(value)
            if problem:
                self.err(node, path, f"expected {expected} ({problem}), got {_short(value)}")
        return value

    def dataclass(self, node: yaml.Node, cls: type, path: str) -> Any:
        if not isinstance(node, yaml.MappingNode):
            self.err(node, path, f"expected {_describe(cls)}, got {_got(node)}")
            return None
        hints, fields = _fields(cls)
        given: dict[str, Any] = {}
        for key, kn, vn in self.keys(node, path):
            sub = f"{path}.{key}" if path else key
            if key not in fields:
                where = sub if len(sub) <= 80 else sub[:77] + "..."
                self.err(kn, where, "unknown key (expected one of: " + ", ".join(fields) + ")")
                continue
            given[key] = self.convert(vn, hints[key], sub, dict(fields[key].metadata))
        missing = False
        for name, f in fields.items():
            if name not in given and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                self.err(node, f"{path}.{name}" if path else name, f"missing key: expected {_describe(hints[name])}")
                missing = True
        if missing or any(v is None and not _optional(hints[k]) for k, v in given.items()):
            return None
        try:
            return cls(**given)
        except (TypeError, ValueError) as e:
            self.err(node, path, str(e))
            return None


@functools.lru_cache(maxsize=None)
def _fields(cls: type) -> tuple[dict[str, Any], dict[str, dataclasses.Field]]:
    """Type hints and init fields of a config class, resolved once (get_type_hints
    evaluates string annotations: far too slow to repeat for every list item)."""
    return typing.get_type_hints(cls), {f.name: f for f in dataclasses.fields(cls) if f.init}


def _scalar_value(node: yaml.ScalarNode) -> Any:
    """The value of one scalar as YAML's safe schema reads it (no re-serialising);
    an unknown or unsafe tag (`!!python/...`, `!foo`) raises ConstructorError."""
    if node.tag == "tag:yaml.org,2002:str":
        return node.value
    return yaml.constructor.SafeConstructor().construct_object(node, deep=True)


def _optional(tp: Any) -> bool:
    return get_origin(tp) in (typing.Union, types.UnionType) and type(None) in get_args(tp)


def _got(node: yaml.Node) -> str:
    if isinstance(node, yaml.MappingNode):
        return "a mapping"
    if isinstance(node, yaml.SequenceNode):
        return "a list"
    return _short(node.value)


def _short(value: Any, limit: int = 60) -> str:
    """repr() cut to `limit` characters: a message must not carry a megabyte of value."""
    r = repr(value)
    return r if len(r) <= limit else r[: limit - 5] + "...'" if isinstance(value, str) else r[:limit] + "..."


def url_problem(url: str) -> str | None:
    """Why `url` is not a serial endpoint the station can open, or None."""
    if url.startswith("socket://"):
        hostport = url[len("socket://"):]
        host, _, port = hostport.rpartition(":")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            return "socket://HOST:PORT with a port 1-65535"
        return None
    if url.startswith(("loop://", "rfc2217://", "spy://")):
        return None
    if url.startswith("/"):
        return None
    if "://" in url:
        return "scheme must be socket://, rfc2217://, loop:// or a device path"
    return "a device path such as /dev/ttyUSB0, or socket://HOST:PORT"


def read_config_text(path: str | Path) -> str:
    """The file as text: at most MAX_CONFIG_BYTES, UTF-8, else a ConfigError naming it."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            data = f.read(MAX_CONFIG_BYTES + 1)
    except OSError as e:
        raise ConfigError([f"{path}: cannot read: {e.strerror or e}"]) from None
    if len(data) > MAX_CONFIG_BYTES:
        try:
            st_size = path.stat().st_size
        except OSError:
            st_size = 0
        size = f"{st_size / 1e6:.1f} MB" if st_size > MAX_CONFIG_BYTES else f"over {MAX_CONFIG_BYTES} bytes"
        raise ConfigError([f"{path}: too large ({size}): a station file or profile is at most "
                           f"{MAX_CONFIG_BYTES // 1024} KiB"])
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        line = data.count(b"\n", 0, e.start) + 1
        col = e.start - (data.rfind(b"\n", 0, e.start) + 1) + 1
        raise ConfigError([f"{path}:{line}:{col}: not UTF-8 text (byte 0x{data[e.start]:02x}); "
                           f"save the file as UTF-8"]) from None


def compose_file(path: str | Path) -> yaml.Node | None:
    """Read and parse `path` once into YAML nodes (None for an empty document)."""
    text = read_config_text(path)
    try:
        return yaml.compose(text, Loader=_YAML_LOADER)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        if mark is not None:
            where = f":{mark.line + 1}:{mark.column + 1}"
        elif isinstance(getattr(e, "position", None), int):  # ReaderError: a character YAML refuses
            where = f":{text.count(chr(10), 0, e.position) + 1}"
        else:
            where = ""
        problem = getattr(e, "problem", None) or getattr(e, "reason", None) or str(e).splitlines()[0]
        raise ConfigError([f"{path}{where}: not valid YAML: {problem}"]) from None
    except RecursionError:
        raise ConfigError([f"{path}: not valid YAML: nested too deeply"]) from None


def root_keys(path: str | Path, node: yaml.Node | None) -> dict[str, yaml.Node]:
    """The top-level mapping's {key: value node}; a ConfigError if it is not a mapping
    of plain, unique keys."""
    if node is None:
        raise ConfigError([f"{path}: empty file"])
    if not isinstance(node, yaml.MappingNode):
        raise ConfigError([f"{path}:{node.start_mark.line + 1}: expected a mapping with a top-level key, "
                           f"got {_got(node)[:40]}"])
    loader = _Loader(str(path))
    keys = loader.keys(node, "")
    if loader.problems:
        raise ConfigError(loader.problems)
    return {k: vn for k, _, vn in keys}


def load_node(path: str | Path, node: yaml.Node | None, cls: type, root_key: str | None = None):
    """Convert composed nodes of `path` into dataclass `cls` (under `root_key` if given)."""
    loader = _Loader(str(path))
    if node is None:
        raise ConfigError([f"{path}: empty file"])
    try:
        if root_key is not None:
            keys = root_keys(path, node)
            if set(keys) != {root_key}:
                raise ConfigError([f"{path}:1: expected exactly one top-level key {root_key!r}, "
                                   f"got {sorted(keys)[:10]}"])
            result = loader.dataclass(keys[root_key], cls, root_key)
        else:
            result = loader.dataclass(node, cls, "")
    except _TooBig:
        raise ConfigError([f"{path}: more than {MAX_NODES} YAML nodes (aliases expanding?): "
                           f"not a station file or profile"]) from None
    except RecursionError:
        raise ConfigError([f"{path}: nested too deeply: not a station file or profile"]) from None
    if loader.problems:
        raise ConfigError(loader.problems)
    return result


def load_yaml(path: str | Path, cls: type, root_key: str | None = None):
    """Load `path` as dataclass `cls` (under top-level `root_key` if given)."""
    return load_node(path, compose_file(path), cls, root_key)


def to_plain(obj: Any) -> Any:
    """A dataclass tree as plain YAML/JSON-able data (for copies next to scans)."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_plain(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_plain(v) for k, v in obj.items()}
    if isinstance(obj, Path):
        return str(obj)
    return obj
