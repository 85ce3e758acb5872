"""Reading and writing OctoMap files.

Reading goes through OctoMap's own bindings (``octomap-python``): its leaf iterator gives every
leaf at every depth, which we paint into the dense grid by size class with numpy.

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

import os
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
             resolution: float) -> int:
    """Write a pruned ``.bt`` from a dense grid of cell codes.

    Parameters
    ----------
    codes : (nx, ny, nz) uint8, 0 unknown (not written), 1 free, 2 occupied.
    origin_key : (3,) int, octree key of cell (0, 0, 0).
    resolution : float, metres per cell.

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
    header = (
        BT_HEADER
        + b"\n# (feel free to add / change comments, but leave the first line as it is!)\n"
        + b"#\nid OcTree\n"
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
    return n_nodes


def read_octree(path: str | os.PathLike[str]):
    """Read a ``.bt`` or ``.ot`` file into an ``octomap.OcTree`` with clear errors."""
    p = Path(path)
    if not p.exists():
        raise MapFormatError(f"map file not found: {p}")
    if p.is_dir():
        raise MapFormatError(f"map path is a directory, not a file: {p}")
    with open(p, "rb") as fh:
        head = fh.read(4096)
    if not head:
        raise MapFormatError(f"map file is empty: {p}")
    first = head.split(b"\n", 1)[0]
    import octomap  # octomap-python

    if first.startswith(BT_HEADER):
        if b"\ndata\n" not in head:
            raise MapFormatError(f"{p}: truncated .bt header (no 'data' line)")
        _check_bt_body(p)
        tree = octomap.OcTree(0.1)
        ok = tree.readBinary(os.fspath(p).encode())
        if not ok:
            raise MapFormatError(
                f"{p}: OctoMap could not read this .bt file (corrupt or truncated)")
        _check_tree_complete(p, head, tree)
        return tree
    if first.startswith(b"# Octomap OcTree file"):
        tree_id = _header_field(head, b"id")
        if tree_id != b"OcTree":
            raise MapFormatError(
                f"{p}: unsupported octree type {tree_id.decode(errors='replace')!r} "
                "(only OcTree .ot files are supported)"
            )
        try:
            tree = octomap.OcTree.read(os.fspath(p).encode())
        except Exception as exc:  # octomap-python raises plain exceptions
            raise MapFormatError(f"{p}: OctoMap could not read this .ot file: {exc}") from exc
        if tree is None or not isinstance(tree, octomap.OcTree):
            raise MapFormatError(
                f"{p}: OctoMap could not read this .ot file (corrupt or truncated)")
        _check_tree_complete(p, head, tree)
        return tree
    raise MapFormatError(
        f"{p}: not an OctoMap file (expected a '# Octomap OcTree binary file' .bt or "
        "'# Octomap OcTree file' .ot header)"
    )


def _check_bt_body(p: Path) -> None:
    """Refuse a truncated ``.bt``: OctoMap reads past the end of the stream without noticing.

    In depth-first pre-order the tree is complete exactly when the inner nodes announced
    (``11`` child codes, plus the root) equal the 2-byte records present.
    """
    data = p.read_bytes()
    at = data.find(b"\ndata\n")
    body = np.frombuffer(data, dtype=np.uint8, offset=at + 6)
    inner = 1 + sum(int(np.count_nonzero(((body >> (2 * i)) & 3) == 3)) for i in range(4))
    if 2 * inner > len(body):
        raise MapFormatError(
            f"{p}: truncated .bt: the tree announces {inner} inner nodes "
            f"({2 * inner} bytes) but the file holds {len(body)} bytes of tree data"
        )


def _header_field(head: bytes, name: bytes) -> bytes:
    for line in head.split(b"\n"):
        if line.startswith(name + b" "):
            return line[len(name) + 1:].strip()
        if line == b"data":
            break
    return b""


def _check_tree_complete(p: Path, head: bytes, tree) -> None:
    # OctoMap logs but accepts a tree whose node count differs from the header (truncated file):
    # we refuse it, a partial map would silently call walls free.
    size = _header_field(head, b"size")
    try:
        expected = int(size)
    except ValueError:
        raise MapFormatError(f"{p}: malformed header (size {size!r})") from None
    if expected != tree.size():
        raise MapFormatError(
            f"{p}: truncated or corrupt tree: header says {expected} nodes, read {tree.size()}"
        )
