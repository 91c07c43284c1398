"""The JSON side-car of a saved model or detector: reading it back with named errors.

A save is two files: the array leaves (`eqx.tree_serialise_leaves`) and a JSON side-car
with the format name and version, the structure needed to rebuild the pytree, and the
SHA-256 of the leaf file. Both savers write the leaves first, so a side-car exists only
once its leaves do; both readers go through `read_sidecar` and `check_leaves`.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path


class SavedFileNotFoundError(FileNotFoundError):
    """No save at the given place: its folder, leaf file or side-car is missing."""


class SavedFormatError(ValueError):
    """A save this library cannot read: another format, an incompatible format version,
    a leaf file that does not match its side-car, or float64 leaves in a process without
    x64."""


def read_sidecar(leaves: Path, side: Path, *, format_name: str, format_version: int,
                 what: str, where: str, not_found=SavedFileNotFoundError,
                 bad_format=SavedFormatError) -> dict:
    """The parsed side-car `side` of the leaf file `leaves`, checked for presence, JSON,
    format name and version. `what` names the saved thing ("model", "detector") and
    `where` the place the user gave, in the messages."""
    for p, kind in ((leaves, "leaf file"), (side, "JSON side-car")):
        if not p.is_file():
            raise not_found(f"no saved {what} at {where!r}: {kind} {str(p)!r} is missing.")
    try:
        info = json.loads(side.read_text())
    except json.JSONDecodeError as e:
        raise bad_format(f"side-car {str(side)!r} is not valid JSON: {e}") from None
    if not isinstance(info, dict) or info.get("format") != format_name:
        raise bad_format(f"{str(side)!r} is not a {format_name} side-car.")
    version = info.get("format_version")
    if version != format_version:
        raise bad_format(
            f"{where!r} holds {what} format version {version!r}; this library reads version "
            f"{format_version} only. Re-save the {what} with a matching mvem-fdi.")
    return info


def check_leaves(leaves: Path, info: dict, *, bad_format=SavedFormatError) -> bytes:
    """The bytes of the leaf file, checked against the side-car's SHA-256."""
    data = leaves.read_bytes()
    if hashlib.sha256(data).hexdigest() != info.get("leaves_sha256"):
        raise bad_format(
            f"leaf file {str(leaves)!r} does not match its side-car (SHA-256 differs): the "
            "pair was mixed up or one was modified.")
    return data
