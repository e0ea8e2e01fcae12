"""Jobs config files (jobs/*.toml): a list of entries, each the fields of a job's config dataclass."""

from __future__ import annotations

import tomllib
from pathlib import Path

from zsbr.errors import ZsbrError


def load_entries(path: Path, key: str, config_class) -> tuple[list, dict]:
    """`[[key]]` entries of a TOML file as config objects (a `[defaults]` table fills them in),
    and the whole parsed file for any other settings."""
    try:
        spec = tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ZsbrError(f"jobs config {path}: {exc}") from exc
    entries = spec.get(key, [])
    if not entries:
        raise ZsbrError(f"jobs config {path}: no [[{key}]] entries")
    try:
        return [config_class(**{**spec.get("defaults", {}), **entry}) for entry in entries], spec
    except TypeError as exc:
        raise ZsbrError(f"jobs config {path}: {exc}") from exc
