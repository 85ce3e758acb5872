"""Finding Gazebo models and files named by ``model://`` and ``file://`` URIs.

Folders are searched in order: the ``model_paths`` given (``--model-path``), then
``GAZEBO_MODEL_PATH``, then ``SDF_PATH`` (both colon-separated, as Gazebo reads them). A model
folder's ``model.config`` says which SDF file to read; the newest SDF version listed wins, as
in Gazebo.
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from collections.abc import Iterable, Mapping
from pathlib import Path

from ..errors import ModelNotFoundError, WorldError

__all__ = ["ModelResolver"]

_ENV_VARS = ("GAZEBO_MODEL_PATH", "SDF_PATH")


def _version_key(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(p) for p in text.strip().split("."))
    except ValueError:
        return (0,)


class ModelResolver:
    """Resolve model names and URIs to files.

    Parameters
    ----------
    model_paths : folders holding model folders, searched first.
    env : environment to read ``GAZEBO_MODEL_PATH`` / ``SDF_PATH`` from (default ``os.environ``).
    """

    def __init__(self, model_paths: Iterable[str | os.PathLike[str]] = (), *,
                 env: Mapping[str, str] | None = None) -> None:
        env = os.environ if env is None else env
        dirs: list[Path] = [Path(p).expanduser() for p in model_paths]
        for var in _ENV_VARS:
            dirs += [Path(p).expanduser() for p in env.get(var, "").split(os.pathsep) if p]
        seen: set[Path] = set()
        self.search_dirs: tuple[Path, ...] = tuple(
            d for d in dirs if not (d in seen or seen.add(d))  # type: ignore[func-returns-value]
        )
        self._cache: dict[str, Path] = {}

    def model_dir(self, name: str, *, referrer: str = "") -> Path:
        """The folder of model ``name``; :class:`ModelNotFoundError` names the folders searched."""
        if name in self._cache:
            return self._cache[name]
        for d in self.search_dirs:
            cand = d / name
            if cand.is_dir():
                self._cache[name] = cand
                return cand
        where = ", ".join(str(d) for d in self.search_dirs) or "none (give --model-path DIR)"
        ref = f" (model://{name}, {referrer})" if referrer else f" (model://{name})"
        raise ModelNotFoundError(f"model {name!r} not found{ref}; searched: {where}")

    @staticmethod
    def model_sdf(folder: Path) -> Path:
        """The SDF file of a model folder, chosen by its ``model.config``."""
        config = folder / "model.config"
        if config.is_file():
            try:
                root = ET.parse(config).getroot()
            except ET.ParseError as exc:
                raise WorldError(f"{config}: malformed XML: {exc}") from exc
            entries = [(e.get("version", "0"), (e.text or "").strip()) for e in root.iter("sdf")]
            entries = [(v, f) for v, f in entries if f]
            if entries:
                _, name = max(entries, key=lambda e: _version_key(e[0]))
                path = folder / name
                if not path.is_file():
                    raise WorldError(f"{config} names {name!r}, which does not exist")
                return path
        path = folder / "model.sdf"
        if path.is_file():
            return path
        raise WorldError(f"model folder {folder} has no model.config naming an SDF file "
                         "and no model.sdf")

    def resolve(self, uri: str, *, base_dir: Path, referrer: str = "") -> Path:
        """The path a URI names: ``model://NAME/rest``, ``file://PATH`` or a (relative) path."""
        uri = uri.strip()
        if uri.startswith("model://"):
            rest = uri[len("model://"):].strip("/")
            name, _, sub = rest.partition("/")
            folder = self.model_dir(name, referrer=referrer or uri)
            return folder / sub if sub else folder
        if uri.startswith("file://"):
            uri = uri[len("file://"):]
        elif "://" in uri:
            raise WorldError(f"unsupported URI scheme in {uri!r}"
                             + (f" ({referrer})" if referrer else ""))
        p = Path(uri).expanduser()
        return p if p.is_absolute() else base_dir / p
