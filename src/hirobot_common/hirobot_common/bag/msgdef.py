"""Message definitions and type hashes, read from the ``share/<pkg>/msg`` files of installed packages."""

from __future__ import annotations

import functools
import json
import pathlib
import re

from ament_index_python.packages import PackageNotFoundError, get_package_share_directory

BUILTIN_TYPES = {
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
    "int32", "uint32", "int64", "uint64", "string", "wstring",
}
SEPARATOR = "=" * 80
_FIELD_TYPE = re.compile(r"^([A-Za-z0-9_/]+)")


def _interface_file(type_name: str, suffix: str) -> pathlib.Path:
    pkg, kind, name = type_name.split("/")
    try:
        share = get_package_share_directory(pkg)
    except PackageNotFoundError:
        raise LookupError(f"package {pkg!r} of type {type_name} is not installed or not sourced") from None
    path = pathlib.Path(share, kind, f"{name}.{suffix}")
    if not path.is_file():
        raise LookupError(f"no {suffix} file for {type_name} at {path}")
    return path


def _dependencies(type_name: str, text: str) -> list[str]:
    """Complex field types of a .msg text, as pkg/msg/Type, in order of first use."""
    own_pkg = type_name.split("/")[0]
    deps: list[str] = []
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        field_type = _FIELD_TYPE.match(line).group(1)  # drops array and bound suffixes
        if field_type in BUILTIN_TYPES:  # constants are always of builtin type, so skipped here too
            continue
        parts = field_type.split("/")
        full = {1: f"{own_pkg}/msg/{parts[0]}", 2: f"{parts[0]}/msg/{parts[-1]}", 3: field_type}[len(parts)]
        if full not in deps:
            deps.append(full)
    return deps


@functools.lru_cache(maxsize=None)
def message_definition(type_name: str) -> str:
    """The ``.msg`` text of one type, as installed."""
    return _interface_file(type_name, "msg").read_text()


@functools.lru_cache(maxsize=None)
def full_definition(type_name: str) -> str:
    """The type's .msg text followed by every nested type's, as rosbag2 stores it in ros2msg schemas.

    Each nested block is ``====...==== (80)\\nMSG: pkg/Type\\n<text>``; a type appears once.
    """
    seen: list[str] = []
    pending = _dependencies(type_name, message_definition(type_name))
    while pending:
        dep = pending.pop(0)
        if dep in seen:
            continue
        seen.append(dep)
        pending.extend(_dependencies(dep, message_definition(dep)))
    blocks = [message_definition(type_name).rstrip("\n")]
    for dep in seen:
        pkg, _, name = dep.split("/")
        blocks.append(f"{SEPARATOR}\nMSG: {pkg}/{name}\n{message_definition(dep).rstrip(chr(10))}")
    return "\n".join(blocks) + "\n"


@functools.lru_cache(maxsize=None)
def type_hash(type_name: str) -> str:
    """The RIHS01 type hash (REP 2011) that rosidl generated for the type, '' if unknown."""
    try:
        description = json.loads(_interface_file(type_name, "json").read_text())
    except (LookupError, ValueError):
        return ""
    for entry in description.get("type_hashes", []):
        if entry.get("type_name") == type_name:
            return entry.get("hash_string", "")
    return ""
