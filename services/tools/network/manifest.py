"""``network.yaml``: the lines of a generated network and which daemon serves which.

The manifest sits at the root of a network directory (``lubtwin network generate``): every
line's config file (relative to the directory), its route length and tracks, and the
daemons the lines are shared between (balanced by track length: a daemon's work grows with
the metres it serves). Paths are relative so the directory can be moved as a whole.
"""

from pathlib import Path
from typing import Self

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

MANIFEST = "network.yaml"
"""The manifest's file name in a network directory."""

MAX_LINES = 1000
"""Most lines a manifest may list (a bound on what a network directory makes us load)."""

MAX_MANIFEST_BYTES = 4 * 2**20
"""Largest manifest read (bytes): 1000 lines take about 200 KiB."""


class NetworkError(ValueError):
    """A network that cannot be generated, read or run; the message says what and why."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class NetworkLine(_Strict):
    """One line of the network."""

    id: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_-]+$")
    file: str = Field(min_length=1, max_length=256, description="Line config, relative path.")
    length_km: float = Field(gt=0.0, le=1000.0, description="Route length (km).")
    tracks: tuple[str, ...] = Field(min_length=1, max_length=64)
    track_km: float = Field(gt=0.0, le=64_000.0, description="Sum of its tracks' lengths (km).")
    lubricators: int = Field(ge=0, description="Lubricators seed 000's rule places (count).")
    daemon: str = Field(min_length=1, max_length=64, description="The daemon serving it.")

    @field_validator("file")
    @classmethod
    def _inside(cls, value: str) -> str:
        parts = Path(value).parts
        if Path(value).is_absolute() or ".." in parts:
            raise ValueError(f"file {value!r} must be a path inside the network directory "
                             "(relative, without '..')")
        return value


class NetworkDaemon(_Strict):
    """A daemon and the lines it serves (for a deployment over several daemons)."""

    id: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_-]+$")
    lines: tuple[str, ...] = Field(min_length=1, max_length=MAX_LINES)
    track_km: float = Field(ge=0.0, description="Track length it serves (km).")


class NetworkManifest(_Strict):
    """The manifest: lines, daemons and how the network was made."""

    network: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_-]+$")
    seed: int
    generator: str
    description: str = ""
    route_km: float = Field(ge=0.0, description="Sum of the lines' route lengths (km).")
    track_km: float = Field(ge=0.0, description="Sum of every track's length (km).")
    lines: tuple[NetworkLine, ...] = Field(min_length=1, max_length=MAX_LINES)
    daemons: tuple[NetworkDaemon, ...] = Field(min_length=1, max_length=MAX_LINES)

    @model_validator(mode="after")
    def _consistent(self) -> Self:
        ids = [line.id for line in self.lines]
        if len(set(ids)) != len(ids):
            raise ValueError("line ids must be unique")
        served = [name for daemon in self.daemons for name in daemon.lines]
        if sorted(served) != sorted(ids):
            raise ValueError("every line must be served by exactly one daemon")
        by_daemon = {d.id: set(d.lines) for d in self.daemons}
        for line in self.lines:
            if line.id not in by_daemon.get(line.daemon, set()):
                raise ValueError(f"line {line.id} names daemon {line.daemon}, which does not list it")
        return self

    def line_path(self, root: Path, line_id: str) -> Path:
        """The config file of a line, under the network directory ``root``."""
        for line in self.lines:
            if line.id == line_id:
                return root / line.file
        raise KeyError(line_id)


def dump_manifest(manifest: NetworkManifest) -> str:
    """The manifest as YAML text (keys in the models' order: stable bytes for a seed)."""
    return yaml.safe_dump(manifest.model_dump(mode="json"), sort_keys=False, width=100)


def read_manifest(root: Path) -> NetworkManifest:
    """Read ``root/network.yaml``; NetworkError says what is wrong."""
    path = Path(root) / MANIFEST
    try:
        size = path.stat().st_size
        if size > MAX_MANIFEST_BYTES:
            raise NetworkError(f"{path} holds {size} bytes: a manifest is at most "
                               f"{MAX_MANIFEST_BYTES} bytes")
        raw = yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise NetworkError(f"cannot read the network manifest {path}: {exc}") from None
    except yaml.YAMLError as exc:
        raise NetworkError(f"{path} is not YAML: {exc}") from None
    try:
        return NetworkManifest.model_validate(raw)
    except ValidationError as exc:
        problem = exc.errors()[0]
        where = ".".join(str(p) for p in problem["loc"])
        raise NetworkError(f"{path}: {where or 'manifest'}: {problem['msg']}") from None
