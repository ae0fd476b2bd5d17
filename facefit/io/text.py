"""Text formats' shared pieces: a fast fixed-point number formatter (numpy character tables) and the
`# units: mm` header comment.

The formatter is why the OBJ writer beats the libraries (io/obj.py's figures): Python's
%-formatting of 100k rows takes ~0.3 s a column set.
"""
from __future__ import annotations

import math
import re

import numpy as np

from .units import UNIT_SCALE_MM

_UNITS_COMMENT = re.compile(rb"^(?:#|comment)\s*(?:facefit\s+)?units[:=\s]\s*(mm|cm|m)\s*$", re.M)


def declared_units(head: bytes) -> str | None:
    m = _UNITS_COMMENT.search(head)
    return m.group(1).decode() if m else None


# Text rows are built as one uint8 character table with numpy: each number becomes a fixed-width
# block of digit bytes padded with 0 bytes, a row joins prefix, blocks and separators, and dropping
# the 0 bytes leaves '%.Nf' / '%d' text (Python's %-formatting of 100k rows takes ~0.3 s a column set).
_MAX_FAST = 2.0**53  # beyond this a fixed-point integer loses digits: use %-formatting


_LUT3 = np.array([list(f"{i:03d}".encode("ascii")) for i in range(1000)], np.uint8)  # (1000, 3) digit bytes


def _digit_block(x: np.ndarray, decimals: int | None) -> np.ndarray | None:
    """(n, w) uint8 text of x (n,) as '%.{decimals}f' (or '%d' for decimals None), 0-padded on the left.

    Rounds half to even on the binary value times 10**decimals (%-formatting rounds the exact binary
    value: the two can differ by one in the last digit for values within 1e-16 of a tie).
    Returns None for values this cannot write (non-finite, too large): the caller falls back.
    """
    x = np.asarray(x)
    if decimals is None:
        q = np.abs(x.astype(np.int64))
        neg = x < 0
        d = 0
    else:
        d = int(decimals)
        xf = np.asarray(x, np.float64)
        if not np.isfinite(xf).all():
            return None
        scaled = np.abs(xf) * 10.0**d
        if len(scaled) and scaled.max() >= _MAX_FAST:
            return None
        q = np.rint(scaled).astype(np.int64)
        neg = np.signbit(xf)  # as %.Nf: -0.00 for a small negative value
    n = len(q)
    top = int(q.max()) if n else 0
    n_dig = max(len(str(top)), d + 1)  # digits written at most, the integer part's last one always
    # three digits at a time from a lookup table (integer division is the slow part)
    n_chunks = -(-n_dig // 3)
    chunks = np.empty((n, n_chunks), np.int64)
    rest = q
    for j in range(n_chunks - 1, -1, -1):
        rest, chunks[:, j] = np.divmod(rest, 1000)
    digits = np.take(_LUT3, chunks, axis=0).reshape(n, 3 * n_chunks)[:, 3 * n_chunks - n_dig:]
    # leading zeros before the first significant digit (or the units digit) are padding
    n_sig = np.ones(n, np.int64) * (d + 1)
    for k in range(d + 1, n_dig):
        n_sig += q >= 10**k
    digits = digits * (np.arange(n_dig, dtype=np.int64)[None, :] >= (n_dig - n_sig)[:, None])
    # a sign column only when some value needs it (uv and face indices never do)
    parts = [np.where(neg, ord("-"), 0).astype(np.uint8)[:, None]] if neg.any() else []
    parts.append(digits[:, : n_dig - d])
    if d > 0:
        parts += [np.full((n, 1), ord("."), np.uint8), digits[:, n_dig - d:]]
    return np.concatenate(parts, 1)


def _join_blocks(prefix: str, blocks: list[np.ndarray], seps: list[str]) -> bytes:
    """Rows 'prefix b0 sep0 b1 ... \n' from (n, w_i) 0-padded uint8 blocks, with the 0 bytes dropped."""
    n = len(blocks[0])

    def const(text: str) -> np.ndarray:
        return np.broadcast_to(np.frombuffer(text.encode("ascii"), np.uint8), (n, len(text)))

    parts = [const(prefix)] if prefix else []
    for i, b in enumerate(blocks):
        parts.append(b)
        if i < len(seps):
            parts.append(const(seps[i]))
    parts.append(const("\n"))
    table = np.concatenate(parts, 1).ravel()
    return table[table != 0].tobytes()


def text_table(prefix: str, columns: list[tuple[np.ndarray, int | None]], seps: list[str] | None = None) -> bytes:
    """ASCII rows 'prefix c0 sep0 c1 sep1 ... c(k-1)\n' for k columns of n values each.

    columns: [(values (n,), decimals or None for integers)]; seps: k - 1 separators (default spaces).
    Vectorised: no per-row Python work (falls back to %-formatting for non-finite or huge values).
    """
    n = len(columns[0][0]) if columns else 0
    if n == 0:
        return b""
    seps = seps if seps is not None else [" "] * (len(columns) - 1)
    blocks = [_digit_block(v, d) for v, d in columns]
    if any(b is None for b in blocks):
        row = prefix + "".join(("%d" if d is None else f"%.{d}f") + (seps[i] if i < len(seps) else "")
                               for i, (_, d) in enumerate(columns)) + "\n"
        vals = np.stack([np.asarray(v, np.float64 if d is not None else np.int64) for v, d in columns], 1)
        return ((row * n) % tuple(vals.ravel().tolist())).encode("ascii")
    return _join_blocks(prefix, blocks, seps)


def format_rows(prefix: str, arr: np.ndarray, fmt: str) -> str:
    """'prefix a b c\n' rows for a (n, k) array with fmt '%d' or '%.Nf' (vectorised, see _text_table)."""
    return format_rows_bytes(prefix, arr, fmt).decode("ascii")


def format_rows_bytes(prefix: str, arr: np.ndarray, fmt: str) -> bytes:
    arr = np.asarray(arr)
    n, k = arr.shape
    if n == 0:
        return b""
    m = re.fullmatch(r"%\.(\d+)f", fmt)
    if fmt != "%d" and m is None:
        row = prefix + " ".join([fmt] * k) + "\n"
        return ((row * n) % tuple(arr.ravel().tolist())).encode("ascii")
    d = None if fmt == "%d" else int(m.group(1))
    return text_table(prefix, [(arr[:, j], d) for j in range(k)])


def coordinate_decimals(units: str, decimals_mm: int) -> int:
    """Decimals of coordinates written in `units` that resolve what decimals_mm resolve in mm."""
    return decimals_mm + int(round(math.log10(UNIT_SCALE_MM[units])))


def format_rows_pairs(f1: np.ndarray) -> bytes:
    """'f a/a b/b c/c' rows: vertex and texture indices are the same (one uv per vertex)."""
    if len(f1) == 0:
        return b""
    blocks = [_digit_block(f1[:, j], None) for j in range(3)]  # each index written twice, formatted once
    return _join_blocks("f ", [blocks[j // 2] for j in range(6)], ["/", " ", "/", " ", "/"])
