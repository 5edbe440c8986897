"""The header check shared by jaxvh's file formats (rigs, sequences, models)."""

from __future__ import annotations


def check_header(header, path, fmt: str, version: int, kind: str, oldest: int = 1) -> None:
    """Raise ValueError unless `header` (a dict) names format `fmt` at a version this
    jaxvh reads (`oldest` ... `version`); `kind` names the file in the message ("model")."""
    if not isinstance(header, dict) or header.get("format") != fmt:
        found = header.get("format") if isinstance(header, dict) else None
        raise ValueError(f"{path} is not a jaxvh {kind} file (format {found!r}, "
                         f"expected {fmt!r})")
    if header.get("version", 0) > version:
        raise ValueError(f"{path} has {kind} format version {header['version']}, newer "
                         f"than this jaxvh reads ({version}); upgrade jaxvh")
    if header.get("version", 0) < oldest:
        reads = f"{version} only" if oldest == version else f"{oldest} to {version}"
        raise ValueError(f"{path} has {kind} format version {header.get('version')}, older "
                         f"than this jaxvh reads ({reads}); make it again with this jaxvh")
