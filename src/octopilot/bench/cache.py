"""A cache of converted worlds, so a study or the demo converts a Gazebo world only once.

A converted map is stored as ``<cache>/maps/<world stem>-<resolution>-<digest>.bt``, the digest
being a SHA-256 over everything the conversion depends on: the world file's bytes, the bytes of
every model it includes (``model://`` URIs, followed through nested includes), the resolution,
and the converter's own source files (so a fixed converter does not serve stale maps). The
cache folder is ``$OCTOPILOT_CACHE`` or ``~/.cache/octopilot``.

Writes go to a temporary file renamed into place, so two processes converting the same world at
once both end with a complete file and a reader never sees half a map.
"""

from __future__ import annotations

import hashlib
import os
import re
import sys
import time
from collections.abc import Iterable
from pathlib import Path

from ..errors import WorldError

__all__ = ["cache_dir", "world_digest", "cached_map_path", "converted_map", "model_search_dirs"]

_URI = re.compile(rb"model://([^/<\s\"']+)")
#: every <uri> element's text (meshes and heightmap images may live beside the world)
_ANY_URI = re.compile(rb"<uri>\s*([^<]*?)\s*</uri>")


def cache_dir() -> Path:
    """``$OCTOPILOT_CACHE`` if set, else ``~/.cache/octopilot`` (not created here)."""
    env = os.environ.get("OCTOPILOT_CACHE")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "octopilot"


def model_search_dirs(world: Path,
                      model_paths: Iterable[str | os.PathLike[str]] = ()) -> list[Path]:
    """Folders searched for ``model://`` models of ``world``: the given ones, then ``models/``
    beside the world (where the embedded test zone keeps its cafe table)."""
    dirs = [Path(p) for p in model_paths]
    beside = world.parent / "models"
    if beside.is_dir():
        dirs.append(beside)
    return dirs


def _converter_sources() -> list[Path]:
    pkg = Path(__file__).resolve().parent.parent
    files = sorted((pkg / "world").glob("*.py"))
    files += [pkg / "occupancy.py", pkg / "_octree_io.py"]
    return [f for f in files if f.is_file()]


def world_digest(world: str | os.PathLike[str], *, resolution: float,
                 model_paths: Iterable[str | os.PathLike[str]] = (),
                 bounds: object = None) -> str:
    """Hex SHA-256 of the world, the models it includes (recursively), the files its own
    ``<uri>`` elements name (meshes, heightmap images beside it), resolution, bounds and the
    converter's sources.

    A model that cannot be found is hashed by its name (the conversion will then report it).
    """
    from ..world.models import ModelResolver

    wpath = Path(world)
    try:
        data = wpath.read_bytes()
    except OSError as exc:
        raise WorldError(f"cannot read world {wpath}: {exc.strerror}") from None
    h = hashlib.sha256()
    h.update(b"resolution:%r\n" % float(resolution))
    h.update(b"bounds:%r\n" % (_bounds_tuple(bounds),))
    h.update(b"world:" + data)
    resolver = ModelResolver(model_search_dirs(wpath, model_paths))
    # files the world names directly (file://, absolute or relative paths), not in a model
    for raw in sorted(set(_ANY_URI.findall(data))):
        uri = raw.decode(errors="replace")
        if uri.startswith("model://") or ("://" in uri and not uri.startswith("file://")):
            continue
        try:
            f = resolver.resolve(uri, base_dir=wpath.parent)
            content = f.read_bytes() if f.is_file() else b":missing"
        except (WorldError, OSError):
            content = b":missing"
        h.update(b"\nuri:" + raw + b":" + content)
    seen: set[str] = set()
    pending = sorted({m.decode() for m in _URI.findall(data)})
    while pending:
        name = pending.pop()
        if name in seen:
            continue
        seen.add(name)
        h.update(b"\nmodel:" + name.encode())
        try:
            folder = resolver.model_dir(name)
        except WorldError:
            h.update(b":missing")
            continue
        for f in sorted(p for p in folder.rglob("*") if p.is_file()):
            content = f.read_bytes()
            h.update(b"\nfile:" + f.relative_to(folder).as_posix().encode() + b":" + content)
            if f.suffix in (".sdf", ".world", ".urdf"):
                pending += [m.decode() for m in _URI.findall(content) if m.decode() not in seen]
    for src in _converter_sources():
        h.update(b"\nconverter:" + src.name.encode() + b":" + src.read_bytes())
    return h.hexdigest()


def _bounds_tuple(bounds: object) -> tuple[float, ...] | None:
    if bounds is None:
        return None
    from .._validate import as_bounds

    return tuple(float(v) for v in as_bounds(bounds).ravel())


def cached_map_path(world: str | os.PathLike[str], *, resolution: float,
                    model_paths: Iterable[str | os.PathLike[str]] = (),
                    bounds: object = None) -> Path:
    """Where the converted map of ``world`` at ``resolution`` is (or will be) cached."""
    w = Path(world)
    digest = world_digest(w, resolution=resolution, model_paths=model_paths, bounds=bounds)
    return cache_dir() / "maps" / f"{w.stem}-{resolution:g}m-{digest[:16]}.bt"


def converted_map(world: str | os.PathLike[str], *, resolution: float,
                  model_paths: Iterable[str | os.PathLike[str]] = (),
                  bounds: object = None, progress: bool = False) -> Path:
    """The ``.bt`` of ``world`` converted at ``resolution``: from the cache, or converted now.

    Parameters
    ----------
    world : path of a Gazebo ``.world``/``.sdf``.
    resolution : float, metres per voxel.
    model_paths : extra folders holding ``model://`` models.
    bounds : 6 numbers or ``(2, 3)``, optional: the converted volume (every cell in it is
        known, free or occupied); default the scene's extent plus the converter's margin.
    progress : bool, say on stderr when a conversion is needed and how long it took.
    """
    w = Path(world).resolve()
    dirs = model_search_dirs(w, model_paths)
    target = cached_map_path(w, resolution=resolution, model_paths=model_paths, bounds=bounds)
    if target.is_file() and target.stat().st_size > 0:
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f"{target.stem}.{os.getpid()}.part.bt")
    t0 = time.perf_counter()
    if progress:
        print(f"octopilot: converting {w.name} at {resolution:g} m (cached in {target.parent})",
              file=sys.stderr, flush=True)
    try:
        _convert(w, tmp, resolution=resolution, model_paths=dirs, bounds=bounds)
        os.replace(tmp, target)
    finally:
        if tmp.exists():
            tmp.unlink()
    if progress:
        print(f"octopilot: converted in {time.perf_counter() - t0:.1f} s", file=sys.stderr,
              flush=True)
    return target


def _convert(world: Path, out: Path, *, resolution: float, model_paths: list[Path],
             bounds: object) -> None:
    """Convert with octopilot's world converter and write the ``.bt`` to ``out``."""
    from ..world.convert import convert_world

    convert_world(world, out, resolution=resolution, model_paths=model_paths, bounds=bounds)
