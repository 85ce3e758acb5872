"""Reading and writing OctoMap files.

Reading goes through OctoMap's own bindings (``octomap-python``): its leaf iterator gives every
leaf at every depth, which we paint into the dense grid by size class with numpy. Each file is
checked here first, by OctoMap's own header rules and a pass over the tree data, so that a bad
file is one clear :class:`~octopilot.errors.MapFormatError` rather than the library's lines on
stderr (or a partial tree read past the end of a truncated file).

Writing ``.bt`` is done here directly rather than through octomap-python: building the tree node
by node with ``updateNode`` costs about 1 us per cell (13 s for the study's 12.6 M-cell extent),
while the pyramid below writes the same pruned tree in well under a second. The byte layout is
``OccupancyOcTreeBase::writeBinaryNode`` of OctoMap 1.9/1.10: an ASCII header, then for each inner
node in depth-first pre-order two bytes holding 2 bits per child (child i at bits 2i, 2i+1 of byte
i // 4: 00 unknown, 01 free leaf, 10 occupied leaf, 11 inner node). Child index is
``x + 2 y + 4 z`` of the key bits at that depth. Tests read the result back with octomap-python
and with Debian's ``octomap-tools`` (``convert_octree``, ``compare_octrees``).
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import struct
import sys
import tempfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import MapFormatError

TREE_DEPTH = 16
KEY_CENTER = 1 << (TREE_DEPTH - 1)  # 32768: key of coordinate 0
BT_HEADER = b"# Octomap OcTree binary file"

# 2-bit child codes of the binary format
_UNKNOWN, _FREE, _OCC, _INNER = 0, 1, 2, 3


def _spread_bits(v: np.ndarray) -> np.ndarray:
    """Spread the 16 low bits of v so bit b lands at bit 3b (for Morton codes)."""
    v = v.astype(np.uint64) & np.uint64(0xFFFF)
    v = (v | (v << np.uint64(16))) & np.uint64(0x0000FF0000FF)
    v = (v | (v << np.uint64(8))) & np.uint64(0x00F00F00F00F)
    v = (v | (v << np.uint64(4))) & np.uint64(0x0C30C30C30C3)
    v = (v | (v << np.uint64(2))) & np.uint64(0x249249249249)
    return v


def write_bt(path: str | os.PathLike[str], codes: np.ndarray, origin_key: np.ndarray,
             resolution: float, comments: Sequence[str] = ()) -> int:
    """Write a pruned ``.bt`` from a dense grid of cell codes.

    Parameters
    ----------
    codes : (nx, ny, nz) uint8, 0 unknown (not written), 1 free, 2 occupied.
    origin_key : (3,) int, octree key of cell (0, 0, 0).
    resolution : float, metres per cell.
    comments : extra header lines, each starting with ``#`` (OctoMap skips them).

    Returns
    -------
    int, number of tree nodes written.
    """
    codes = np.asarray(codes, dtype=np.uint8)
    okey = np.asarray(origin_key, dtype=np.int64)
    if np.any(okey < 0) or np.any(okey + np.array(codes.shape) > (1 << TREE_DEPTH)):
        raise MapFormatError("map extends beyond the octree's key range (65536 cells per axis)")
    # Levels bottom-up: level l has cells of 2**l keys; lo[l] is the key/2**l of cell 0.
    levels: list[np.ndarray] = []  # per level >= 1: parent code array (0,1,2 collapsed, 3 inner)
    child_bytes: list[np.ndarray] = []  # per level >= 1: (nx,ny,nz,2) uint8 bytes for inner nodes
    lows: list[np.ndarray] = []
    cur = codes
    lo = okey.copy()
    for _level in range(1, TREE_DEPTH + 1):
        # pad so the array starts and ends on even keys at this level
        pad_lo = (lo % 2).astype(np.int64)
        hi = lo + np.array(cur.shape)
        pad_hi = (hi % 2).astype(np.int64)
        if np.any(pad_lo) or np.any(pad_hi):
            cur = np.pad(cur, [(int(a), int(b)) for a, b in zip(pad_lo, pad_hi, strict=True)])
        lo = lo - pad_lo
        nx, ny, nz = (s // 2 for s in cur.shape)
        # children ordered by index dx + 2 dy + 4 dz
        blk = cur.reshape(nx, 2, ny, 2, nz, 2).transpose(0, 2, 4, 5, 3, 1).reshape(nx, ny, nz, 8)
        mn = blk.min(axis=3)
        mx = blk.max(axis=3)
        uniform_leaf = (mn == mx) & ((mn == _FREE) | (mn == _OCC))
        parent = np.where(uniform_leaf, mn, np.where(mx == 0, 0, _INNER)).astype(np.uint8)
        inner = parent == _INNER
        bits = blk[inner].astype(np.uint16)  # (m, 8)
        shifts = (2 * np.arange(4, dtype=np.uint16))
        b0 = (bits[:, :4] << shifts).sum(axis=1).astype(np.uint8)
        b1 = (bits[:, 4:] << shifts).sum(axis=1).astype(np.uint8)
        levels.append(parent)
        child_bytes.append(np.stack([b0, b1], axis=1))
        lows.append(lo // 2)
        cur = parent
        lo = lo // 2
    # cur is the root (1,1,1) array; the root is written as an inner node even if uniform
    if cur.shape != (1, 1, 1):  # pragma: no cover - guarded by the key-range check
        raise MapFormatError("internal error: octree pyramid did not reach a single root")
    root = levels[-1]
    if root[0, 0, 0] != _INNER:
        raise MapFormatError("cannot write a map with no known cell (every cell unknown)")
    mortons = []
    depths = []
    payload = []
    for li, (par, cb, lo_l) in enumerate(zip(levels, child_bytes, lows, strict=True)):
        level = li + 1  # node size 2**level keys; depth = 16 - level
        idx = np.nonzero(par == _INNER)
        keys = [((idx[a].astype(np.int64) + lo_l[a]) << level) for a in range(3)]
        m = _spread_bits(keys[0]) | (_spread_bits(keys[1]) << np.uint64(1)) | (
            _spread_bits(keys[2]) << np.uint64(2))
        mortons.append(m)
        depths.append(np.full(len(m), TREE_DEPTH - level, dtype=np.int8))
        payload.append(cb)
    morton = np.concatenate(mortons)
    depth = np.concatenate(depths)
    data = np.concatenate(payload)
    order = np.lexsort((depth, morton))  # pre-order: by Morton code, ancestors first
    body = data[order].tobytes()
    # node count: root + every existing child (non-zero 2-bit code) of every inner node
    pairs = np.unpackbits(data.reshape(-1, 1), axis=1, bitorder="little").reshape(-1, 8, 2)
    n_nodes = 1 + int(pairs.any(axis=2).sum())
    _write_file(path, body, n_nodes, resolution, comments)
    return n_nodes


def write_bt_columns(path: str | os.PathLike[str], tops: np.ndarray, nz: int,
                     origin_key: np.ndarray, resolution: float, point_codes: np.ndarray,
                     comments: Sequence[str] = ()) -> int:
    """Write a ``.bt`` of a grid described by columns and points, with no dense grid
    (:mod:`octopilot._octree_write`).

    Parameters
    ----------
    tops : (nx, ny) int32: column (i, j) is occupied in cells ``k < tops[i, j]``, free above;
        -1 marks a column unknown (but for its points).
    nz : cells per column.
    origin_key : (3,) int, octree key of cell (0, 0, 0).
    point_codes : sorted unique uint64 Morton codes of the keys of further occupied cells
        (:func:`~octopilot._octree_write.morton_keys`), all inside the grid.

    Returns
    -------
    int, number of tree nodes written.
    """
    from ._octree_write import column_tree_nb, mip_maps

    okey = np.asarray(origin_key, dtype=np.int64)
    tops = np.ascontiguousarray(tops, dtype=np.int32)
    nx, ny = tops.shape
    if np.any(okey < 0) or np.any(okey + np.array([nx, ny, nz]) > (1 << TREE_DEPTH)):
        raise MapFormatError("map extends beyond the octree's key range (65536 cells per axis)")
    mins, maxs, offsets, dims, top_level = mip_maps(tops, okey[:2])
    body, n_nodes = column_tree_nb(okey, nx, ny, int(nz), mins, maxs, offsets, dims, top_level,
                                   np.ascontiguousarray(point_codes, np.uint64))
    if n_nodes == 0:
        raise MapFormatError("cannot write a map with no known cell (every cell unknown)")
    _write_file(path, body.tobytes(), int(n_nodes), resolution, comments)
    return int(n_nodes)


def _write_file(path: str | os.PathLike[str], body: bytes, n_nodes: int, resolution: float,
                comments: Sequence[str]) -> None:
    """The header and the tree data, atomically (a reader never sees half a file)."""
    header = (
        BT_HEADER
        + b"\n# (feel free to add / change comments, but leave the first line as it is!)\n"
        + b"#\n"
        + b"".join(_comment_line(c) for c in comments)
        + b"id OcTree\n"
        + f"size {n_nodes}\nres {float(resolution)!r}\ndata\n".encode()
    )
    tmp = Path(f"{os.fspath(path)}.part")
    try:
        with open(tmp, "wb") as fh:
            fh.write(header)
            fh.write(body)
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise MapFormatError(f"cannot write {os.fspath(path)}: {exc.strerror or exc}") from exc


def _comment_line(text: str) -> bytes:
    if not text.startswith("#") or "\n" in text or "\r" in text:
        raise MapFormatError(f"a .bt header comment must be one line starting with '#': {text!r}")
    return text.encode() + b"\n"


# ---------------------------------------------------------------------------------------------
# Reading
#
# The header rules below are those of OctoMap 1.9/1.10 (``AbstractOcTree::readHeader``,
# ``AbstractOccupancyOcTree::readBinary``, ``AbstractOcTree::read``): after the first line, the
# header is whitespace-separated tokens; a token starting with '#' or an unknown keyword skips
# the rest of its line; ``id``, ``size`` and ``res`` take the next token (the last one given
# wins); ``data`` ends the header and the tree starts after the end of its line. Beyond that the
# library checks little (``res > 0``, and for ``.bt`` the node count after reading; no tree type
# for ``.bt``, whose tree data is occupancy only whatever the type), it reads past the end of a
# truncated file, and it says what it found wrong on stderr. So every file is checked here
# first, by the same rules, and the library only reads files it will accept. Refused here
# though OctoMap would take them, because they give an empty or meaningless map: a missing or
# zero ``size`` (an empty tree), a number with junk after it (``res 0.1abc``), and an
# old-format binary header with a NaN or infinite resolution.

OT_HEADER = b"# Octomap OcTree file"
_LEGACY_BT_TYPE = (3).to_bytes(4, "little")  # pre-1.0 .bt: int32 3, float64 res, uint32 size
_WHITESPACE = frozenset(b" \t\n\v\f\r")  # what C++ ``operator>>`` skips
_UINT = re.compile(rb"\+?[0-9]+")
_DECIMAL = re.compile(rb"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")
_OT_RECORD = 5  # .ot OcTree node: float32 log-odds, then one byte of child-exists bits
# per byte value: of its four 2-bit .bt child codes, how many exist / are inner; its set bits
_BYTE_CODES = (np.arange(256)[:, None] >> np.array([0, 2, 4, 6])) & 3
_BT_CHILDREN = np.count_nonzero(_BYTE_CODES, axis=1).astype(np.uint8)
_BT_INNER = np.count_nonzero(_BYTE_CODES == _INNER, axis=1).astype(np.uint8)
_POPCOUNT = np.unpackbits(np.arange(256, dtype=np.uint8)[:, None], axis=1).sum(
    axis=1).astype(np.uint8)


@dataclass(frozen=True)
class _Header:
    """What an OctoMap file's header announces."""

    kind: str  # ".bt" or ".ot"
    tree_id: str
    size: int  # number of nodes
    resolution: float
    data_at: int  # offset of the first byte of tree data
    comments: tuple[str, ...] = ()  # header lines after the first that start with '#'


def read_octree(path: str | os.PathLike[str]):
    """Read a ``.bt`` or ``.ot`` file into an ``octomap.OcTree`` with clear errors.

    The file is checked before OctoMap sees it: header line, ``id``, ``size``, ``res``, and a
    tree data section that is complete and holds ``size`` nodes. Every problem is one
    :class:`MapFormatError` naming it; nothing is left on stderr.
    """
    p, _, header, _ = _read_checked(path)
    return _read_with_octomap(p, header)


def _read_checked(path: str | os.PathLike[str]) -> tuple[Path, bytes, _Header, int]:
    """The file's bytes, checked: ``(path, bytes, header, records of tree data)``."""
    p = Path(path)
    if not p.exists():
        raise MapFormatError(f"map file not found: {p}")
    if p.is_dir():
        raise MapFormatError(f"map path is a directory, not a file: {p}")
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise MapFormatError(f"cannot read {p}: {exc.strerror or exc}") from exc
    if not data:
        raise MapFormatError(f"map file is empty: {p}")
    header = _parse_header(p, data)
    return p, data, header, _check_tree_data(p, data, header)


@dataclass(frozen=True)
class TreeData:
    """An OctoMap file's tree, decoded for :func:`paint_tree`."""

    path: Path
    kind: int  # 0 .bt, 1 .ot
    resolution: float
    codes: np.ndarray
    values: np.ndarray
    leaves: int
    key_min: np.ndarray  # (3,) int64, lowest key of a leaf
    key_max: np.ndarray  # (3,) int64, one past the highest key of a leaf
    #: (n, 6) int64, the subtrees at :data:`~._octree_read.SPLIT_DEPTH` (see
    #: :func:`~._octree_read.walk_nb`): what the sparse map's painting shares out
    subtrees: np.ndarray
    comments: tuple[str, ...] = ()  # the header's comment lines (after the first line)

    @property
    def metric_bounds(self) -> np.ndarray:
        """(2, 3) the leaves' bounding box in metres (OctoMap's ``getMetricMin/Max``)."""
        b = np.stack([(self.key_min - KEY_CENTER) * self.resolution,
                      (self.key_max - KEY_CENTER) * self.resolution]).astype(np.float64)
        return np.round(b, 9)  # 6 * 0.1 is 0.6000000000000001; OctoMap's figure is 0.6


def read_tree(path: str | os.PathLike[str]) -> TreeData:
    """Read and check a ``.bt``/``.ot`` file and decode its tree from its bytes (compiled;
    octomap-python is not used): one clear :class:`MapFormatError` for anything wrong."""
    from ._octree_read import bt_records, ot_records, walk_nb

    p, data, h, n = _read_checked(path)
    body = np.frombuffer(data, dtype=np.uint8, offset=h.data_at)
    kind = 0 if h.kind == ".bt" else 1
    codes, values = (bt_records if kind == 0 else ot_records)(body, n)
    if kind == 1:
        values = np.ascontiguousarray(values)
    dummy = np.zeros((1, 1, 1), dtype=np.uint8)
    used, leaves, kmin, kmax, subs, nsub = walk_nb(kind, codes, values, dummy,
                                                   np.zeros(3, np.int64), False)
    if used != n or leaves == 0:
        raise MapFormatError(f"{p}: corrupt {h.kind}: its tree data does not decode to a tree "
                             f"({n} records, {max(used, 0)} read, {leaves} leaves)")
    return TreeData(p, kind, h.resolution, codes, values, int(leaves), kmin, kmax,
                    subs[:nsub].copy(), h.comments)


def paint_tree(tree: TreeData, state: np.ndarray, origin_key: np.ndarray) -> None:
    """Paint the tree's leaves (free 0, occupied 1) into ``state``, whose cell (0, 0, 0) is key
    ``origin_key``; cells no leaf covers keep what they held."""
    from ._octree_read import walk_nb

    walk_nb(tree.kind, tree.codes, tree.values, state,
            np.asarray(origin_key, dtype=np.int64), True)


def _parse_header(p: Path, data: bytes) -> _Header:
    nl = data.find(b"\n")
    first = data if nl < 0 else data[:nl]
    if first.startswith(BT_HEADER):
        kind = ".bt"
    elif first.startswith(OT_HEADER):
        kind = ".ot"
    elif data[:4] == _LEGACY_BT_TYPE:
        return _parse_legacy_header(p, data)
    else:
        raise MapFormatError(
            f"{p}: not an OctoMap file (expected a '# Octomap OcTree binary file' .bt or "
            "'# Octomap OcTree file' .ot header)"
        )
    fields, data_at = _header_fields(p, data, len(data) if nl < 0 else nl + 1, kind)
    tree_id = fields.get(b"id", b"").decode(errors="replace")
    if not tree_id:
        raise MapFormatError(f"{p}: malformed {kind} header: no 'id' line (tree type)")
    if tree_id == "1":  # deprecated id of OcTree, still accepted by OctoMap
        tree_id = "OcTree"
    if kind == ".ot" and tree_id != "OcTree":
        # .ot node records depend on the tree type; .bt holds occupancy only, for every type
        raise MapFormatError(
            f"{p}: unsupported octree type {tree_id!r} in an .ot file (octopilot reads OcTree "
            ".ot files only; OctoMap's convert_octree turns this one into a .bt it can read)"
        )
    if b"size" not in fields:
        raise MapFormatError(f"{p}: malformed {kind} header: no 'size' line (node count)")
    text = fields[b"size"]
    if not _UINT.fullmatch(text) or int(text) >= 1 << 32:
        raise MapFormatError(f"{p}: malformed {kind} header: size {_show(text)} is not a "
                             "node count (a whole number below 2**32)")
    if b"res" not in fields:
        raise MapFormatError(f"{p}: malformed {kind} header: no 'res' line (resolution)")
    text = fields[b"res"]
    res = float(text) if _DECIMAL.fullmatch(text) else math.nan
    if not (math.isfinite(res) and res > 0):
        raise MapFormatError(f"{p}: malformed {kind} header: res {_show(text)} is not a "
                             "resolution (expected a finite number of metres > 0)")
    return _Header(kind, tree_id, int(fields[b"size"]), res, data_at,
                   _comments(data, len(data) if nl < 0 else nl + 1, data_at))


def _comments(data: bytes, start: int, end: int) -> tuple[str, ...]:
    """The header's lines between the first line and the tree data that start with '#'."""
    lines = data[start:end].split(b"\n")
    return tuple(ln.rstrip(b"\r").decode(errors="replace") for ln in lines
                 if ln.lstrip().startswith(b"#"))


def _header_fields(p: Path, data: bytes, pos: int, kind: str) -> tuple[dict[bytes, bytes], int]:
    """The ``id``/``size``/``res`` tokens and the offset after the ``data`` line."""
    fields: dict[bytes, bytes] = {}
    while True:
        token, pos = _next_token(data, pos)
        if token is None:
            raise MapFormatError(f"{p}: truncated {kind} header (no 'data' line)")
        if token == b"data":
            return fields, _after_line(data, pos)
        if token in (b"id", b"size", b"res"):
            value, pos = _next_token(data, pos)
            if value is None:
                raise MapFormatError(f"{p}: truncated {kind} header (no 'data' line)")
            fields[token] = value
        else:  # comment or unknown keyword: OctoMap skips the rest of the line
            pos = _after_line(data, pos)


def _next_token(data: bytes, pos: int) -> tuple[bytes | None, int]:
    n = len(data)
    while pos < n and data[pos] in _WHITESPACE:
        pos += 1
    if pos == n:
        return None, pos
    end = pos
    while end < n and data[end] not in _WHITESPACE:
        end += 1
    return data[pos:end], end


def _after_line(data: bytes, pos: int) -> int:
    nl = data.find(b"\n", pos)
    return len(data) if nl < 0 else nl + 1


def _show(token: bytes) -> str:
    text = token[:40].decode(errors="replace")
    return repr(text + ("..." if len(token) > 40 else ""))


def _parse_legacy_header(p: Path, data: bytes) -> _Header:
    """The binary header of pre-1.0 ``.bt`` files, which OctoMap still reads."""
    if len(data) < 16:
        raise MapFormatError(f"{p}: truncated .bt (old binary format): header cut short")
    (res,) = struct.unpack_from("<d", data, 4)
    (size,) = struct.unpack_from("<I", data, 12)
    if not (math.isfinite(res) and res > 0):
        raise MapFormatError(f"{p}: corrupt .bt (old binary format): resolution {res!r} "
                             "(expected a finite number of metres > 0)")
    return _Header(".bt", "OcTree", size, res, 16)


def _check_tree_data(p: Path, data: bytes, h: _Header) -> int:
    """Refuse tree data that ends before the tree does, or holds another number of nodes.

    OctoMap reads past the end of a truncated stream without noticing. The tree is written
    depth-first in pre-order, one record per node that has children (``.bt``) or per node
    (``.ot``); it is complete after the first ``n`` records exactly when the root plus the
    children announced by them as having records of their own is ``n``. Returns ``n``.
    """
    from ._octree_read import tree_extent_nb

    if h.size == 0:
        raise MapFormatError(f"{p}: the octree is empty (header size 0)")
    body = np.frombuffer(data, dtype=np.uint8, offset=h.data_at)
    if h.kind == ".bt":
        n, nodes, pending = tree_extent_nb(body, 0, _BT_CHILDREN, _BT_INNER)
        unit = 2
    else:
        n, nodes, pending = tree_extent_nb(body, 1, _POPCOUNT, _POPCOUNT)
        unit = _OT_RECORD
    if n < 0:
        raise MapFormatError(
            f"{p}: truncated {h.kind}: the tree data stops after {body.size} bytes with at "
            f"least {pending * unit} more bytes of the tree still to come"
        )
    if nodes != h.size:
        raise MapFormatError(
            f"{p}: corrupt {h.kind}: the header says {h.size} nodes, the tree data holds {nodes}"
        )
    return int(n)


def _read_with_octomap(p: Path, h: _Header):
    import octomap  # octomap-python

    name = os.fsencode(p)
    tree = None
    failure = ""
    with _native_stderr() as said:
        if h.kind == ".bt":
            tree = octomap.OcTree(h.resolution)
            if not tree.readBinary(name):
                tree = None
        else:
            try:
                tree = octomap.OcTree.read(name)
            except Exception as exc:  # octomap-python raises plain exceptions
                failure = str(exc)
    if tree is None or not isinstance(tree, octomap.OcTree):
        why = "; ".join(s for s in (_one_line(said[0] if said else ""), failure) if s)
        raise MapFormatError(
            f"{p}: OctoMap could not read this {h.kind} file" + (f" ({why})" if why else ""))
    if tree.size() != h.size:  # guarded by _check_tree_data; a partial map calls walls free
        raise MapFormatError(
            f"{p}: truncated or corrupt tree: header says {h.size} nodes, read {tree.size()}")
    return tree


def _one_line(text: str, limit: int = 300) -> str:
    """What OctoMap printed, as one line without its ``ERROR:`` / ``WARNING:`` prefixes."""
    parts = [ln.strip() for ln in text.splitlines()]
    parts = [re.sub(r"^(ERROR|WARNING|DEBUG):\s*", "", ln) for ln in parts if ln]
    out = "; ".join(parts)
    return out if len(out) <= limit else out[: limit - 3] + "..."


@contextlib.contextmanager
def _native_stderr() -> Iterator[list[str]]:
    """Divert file descriptor 2, where OctoMap's C++ code logs, to a temporary file.

    Yields a list that holds, once the block is left, the text written there. fd 2 is put back
    on every exit path, so only output made inside the block is diverted; the caller decides
    whether to show it. fd 2 belongs to the whole process, so keep the block to the C++ call:
    what another thread writes meanwhile (a Python warning, say) lands there too. Without an
    fd 2 (a process started with ``2>&-``) nothing is diverted.
    """
    said: list[str] = []
    try:
        saved = os.dup(2)
    except OSError:
        yield said
        return
    try:
        with tempfile.TemporaryFile() as tmp:
            _flush_python_stderr()  # what Python wrote before the block goes where it was going
            os.dup2(tmp.fileno(), 2)
            try:
                yield said
            finally:
                _flush_python_stderr()
                os.dup2(saved, 2)
                tmp.seek(0)
                said.append(tmp.read().decode(errors="replace"))
    finally:
        os.close(saved)


def _flush_python_stderr() -> None:
    for stream in (sys.stderr, sys.__stderr__):
        if stream is not None:
            try:
                stream.flush()
            except (OSError, ValueError):  # closed or broken stream: nothing to keep
                pass
