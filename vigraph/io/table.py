"""Strict readers for the numeric text tables of the ASL and TUM formats.

A fast path parses with ``np.loadtxt``; when it refuses a file, a line-by-line pass finds the
first bad line and raises a :class:`DatasetError` naming ``file:line`` and what is wrong, so
the user never sees a numpy traceback. Nanosecond timestamps must be plain integers: a value
like ``1.40363657975856E+018`` (what Excel writes) has lost its last digits and is refused.
"""

from __future__ import annotations

import io
import re
import warnings
from decimal import Decimal, InvalidOperation
from pathlib import Path

import numpy as np

from ..errors import DatasetError

_INT_RE = re.compile(r"^[+]?\d+$")
_FLOATLIKE_RE = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$")
_INT64_MAX = np.iinfo(np.int64).max


def read_text(path: Path, what: str) -> str:
    """The whole file as text, or a DatasetError saying why it cannot be read."""
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{what} not found", path)
    if not path.is_file():
        raise DatasetError(f"{what} is not a file", path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise DatasetError(f"cannot read {what}: {e.strerror}", path) from None
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = data[: e.start].count(b"\n") + 1
        raise DatasetError("not a text file (invalid UTF-8 byte)", path, line) from None


def _split(line: str, delimiter: str | None) -> list[str]:
    parts = line.split(delimiter) if delimiter else line.split()
    return [p.strip() for p in parts]


def _is_comment_or_blank(s: str) -> bool:
    return not s or s.startswith("#") or s.startswith("%")


def _looks_like_header(fields: list[str]) -> bool:
    return bool(fields) and not _FLOATLIKE_RE.match(fields[0]) and not fields[0].lower() in ("nan", "inf")


def parse_ns(token: str, path: Path, line: int, column_name: str = "timestamp") -> int:
    """Parse an integer-nanosecond timestamp, refusing anything that lost precision."""
    if _INT_RE.match(token):
        v = int(token)
        if v > _INT64_MAX:
            raise DatasetError(f"{column_name} {token} overflows int64 nanoseconds", path, line)
        return v
    if token.startswith("-") and _INT_RE.match(token[1:]):
        raise DatasetError(f"{column_name} {token} is negative", path, line)
    if _FLOATLIKE_RE.match(token):
        if "e" in token.lower():
            raise DatasetError(
                f"{column_name} '{token}' is in scientific notation (as Excel writes it) and "
                f"has lost the nanoseconds; re-export it as integer nanoseconds", path, line)
        hint = ""
        try:
            if 1e5 < float(token) < 1e11:  # 1 day .. 3000 years after 1970 in seconds: not nanoseconds
                hint = " (this looks like seconds: multiply by 1e9 and write integers)"
        except ValueError:
            pass
        raise DatasetError(f"{column_name} '{token}' is not integer nanoseconds{hint}", path, line)
    raise DatasetError(f"{column_name} '{token}' is not a number", path, line)


def parse_seconds_to_ns(token: str, path: Path, line: int) -> int:
    """Parse a timestamp in seconds (TUM files), exactly as written, to int64 ns."""
    try:
        d = Decimal(token)
    except InvalidOperation:
        raise DatasetError(f"timestamp '{token}' is not a number", path, line) from None
    if not d.is_finite():
        raise DatasetError(f"timestamp '{token}' is not finite", path, line)
    if d < 0:
        raise DatasetError(f"timestamp '{token}' is negative", path, line)
    ns = int((d * 1_000_000_000).to_integral_value())
    if ns > _INT64_MAX:
        raise DatasetError(f"timestamp '{token}' overflows int64 nanoseconds", path, line)
    return ns


def _parse_float(token: str, path: Path, line: int, col: int) -> float:
    try:
        v = float(token)
    except ValueError:
        raise DatasetError(f"column {col + 1} ('{token}') is not a number", path, line) from None
    if not np.isfinite(v):
        raise DatasetError(f"column {col + 1} is {token} (NaN/Inf is not allowed)", path, line)
    return v


class Table:
    """Parsed rows: ``ints`` (N, n_int) int64 for the integer columns, ``floats`` (N, n_float),
    and a lazy map from row index to 1-based file line for later error messages."""

    def __init__(self, path: Path, ints: np.ndarray, floats: np.ndarray, text: str,
                 delimiter: str | None, header_line: int | None):
        self.path = path
        self.ints = ints
        self.floats = floats
        self._text = text
        self._delimiter = delimiter
        self._header_line = header_line
        self._lines: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.ints)

    def line_of(self, row: int) -> int:
        """1-based line number of data row ``row``."""
        if self._lines is None:
            nums = []
            text = read_text(self.path, "table") if self._text is None else self._text
            for i, raw in enumerate(text.splitlines(), 1):
                s = raw.strip()
                if _is_comment_or_blank(s) or i == self._header_line:
                    continue
                nums.append(i)
            self._lines = np.array(nums, dtype=np.int64)
        return int(self._lines[row])

    def error(self, row: int, message: str) -> DatasetError:
        """A DatasetError naming the file and the line of data row ``row``."""
        return DatasetError(message, self.path, self.line_of(row))


def read_table(path: Path, n_cols: int | tuple[int, ...], int_cols: tuple[int, ...] = (0,),
               what: str = "table", delimiter: str | None = ",",
               seconds_col: int | None = None, ts_col: int | None = 0,
               strictly_increasing: bool = True, allow_header: bool = False) -> Table:
    """Read a numeric table.

    Parameters
    ----------
    path : the file.
    n_cols : required number of columns (or the allowed numbers).
    int_cols : columns holding integers (timestamps, ids); ``ts_col`` among them is a
        nanosecond timestamp and gets the scientific-notation check.
    delimiter : ',' or None (whitespace).
    seconds_col : a column holding float seconds (TUM): parsed exactly to int64 ns and put
        first among ``ints``.
    ts_col : the timestamp column checked for order (None: no check).
    strictly_increasing : True: each timestamp > the previous (IMU, frames, ground truth);
        False: non-decreasing (tracks.csv has many rows per frame).
    allow_header : accept one header line without '#' (as Kimera's csv has).

    Returns
    -------
    Table with ``ints`` (timestamps, ids; int64) and ``floats`` (the other columns).
    """
    path = Path(path)
    allowed = (n_cols,) if isinstance(n_cols, int) else tuple(n_cols)
    int_set = set(int_cols) | ({seconds_col} if seconds_col is not None else set())
    if seconds_col is None and not allow_header and path.is_file():
        # numpy reads the file itself, in chunks: the text of a 30-minute tracks.csv (232 MB)
        # read whole and parsed from a StringIO peaked at 1.5 GB; the text is read again only
        # for an error's line number, or by the line-by-line pass when this one refuses
        table = _fast_parse(path, path, None, allowed, int_set, delimiter, None)
        if table is not None:
            return _checked(table, what, ts_col, strictly_increasing)
    text = read_text(path, what)

    # Header: a first non-comment line that does not start with a number (Kimera csv).
    header_line = None
    for i, raw in enumerate(text.splitlines() if allow_header else (), 1):
        s = raw.strip()
        if _is_comment_or_blank(s):
            continue
        if _looks_like_header(_split(s, delimiter)):
            header_line = i
        break

    table = None
    if seconds_col is None:
        body = text if header_line is None else "\n".join(text.splitlines()[header_line:])
        table = _fast_parse(path, io.StringIO(body), text, allowed, int_set, delimiter, header_line)
    if table is None:
        table = _slow_parse(path, text, allowed, int_set, delimiter, header_line, ts_col,
                            seconds_col)
    return _checked(table, what, ts_col, strictly_increasing)


def _checked(table: Table, what: str, ts_col, strictly_increasing: bool) -> Table:
    if len(table) == 0:
        raise DatasetError(f"{what} has no data rows", table.path)
    if ts_col is not None:
        _check_order(table, strictly_increasing)
    return table


def _fast_parse(path, source, text, allowed, int_set, delimiter, header_line) -> Table | None:
    """np.loadtxt of ``source`` (the file itself, or its text's StringIO) for well-formed files;
    None when anything is off (the slow pass explains)."""
    if len(allowed) != 1:
        return None
    n = allowed[0]
    dtype = np.dtype([(f"c{k}", np.int64 if k in int_set else np.float64) for k in range(n)])
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "input contained no data": reported below
            arr = np.loadtxt(source, delimiter=delimiter, comments=("#", "%"), dtype=dtype, ndmin=1,
                             encoding="utf-8-sig")
    except Exception:  # any refusal: the line-by-line pass names the line
        return None
    ints = np.column_stack([arr[f"c{k}"] for k in sorted(int_set)]).astype(np.int64) \
        if int_set else np.zeros((len(arr), 0), np.int64)
    fcols = [k for k in range(n) if k not in int_set]
    floats = np.column_stack([arr[f"c{k}"] for k in fcols]) if fcols else np.zeros((len(arr), 0))
    floats = floats.reshape(len(arr), len(fcols))
    ints = ints.reshape(len(arr), len(int_set))
    table = Table(path, ints, floats, text, delimiter, header_line)
    if ints.size and ints.min() < 0:
        row = int(np.argwhere(ints < 0)[0][0])
        raise table.error(row, "negative integer (timestamps and ids must be >= 0)")
    if not np.all(np.isfinite(floats)):
        row, col = np.argwhere(~np.isfinite(floats))[0]
        raise table.error(int(row), f"column {fcols[col] + 1} is {floats[row, col]} "
                                    f"(NaN/Inf is not allowed)")
    return table


def _slow_parse(path, text, allowed, int_set, delimiter, header_line, ts_col,
                seconds_col) -> Table:
    ints, floats = [], []
    want = " or ".join(map(str, allowed))
    width = None  # every row must have the column count of the first one
    for i, raw in enumerate(text.splitlines(), 1):
        s = raw.strip()
        if _is_comment_or_blank(s) or i == header_line:
            continue
        fields = _split(s, delimiter)
        if len(fields) not in allowed or (width is not None and len(fields) != width):
            raise DatasetError(f"expected {width or want} columns, got {len(fields)}", path, i)
        width = len(fields)
        irow, frow = [], []
        for k, tok in enumerate(fields):
            if k == seconds_col:
                irow.insert(0, parse_seconds_to_ns(tok, path, i))
            elif k == ts_col:
                irow.append(parse_ns(tok, path, i))
            elif k in int_set:
                irow.append(parse_ns(tok, path, i, column_name=f"column {k + 1}"))
            else:
                frow.append(_parse_float(tok, path, i, k))
        ints.append(irow)
        floats.append(frow)
    n_float = (width or allowed[0]) - len(int_set)
    return Table(path, np.array(ints, dtype=np.int64).reshape(len(ints), len(int_set)),
                 np.array(floats, dtype=float).reshape(len(floats), n_float), text, delimiter,
                 header_line)


def _check_order(table: Table, strict: bool) -> None:
    t = table.ints[:, 0]
    if len(t) < 2:
        return
    d = np.diff(t)
    bad = d <= 0 if strict else d < 0
    if np.any(bad):
        row = int(np.argmax(bad)) + 1
        if d[row - 1] == 0:
            raise table.error(row, f"duplicate timestamp {t[row]} (same as the previous row)")
        raise table.error(row, f"timestamp {t[row]} is earlier than the previous row's {t[row - 1]} "
                               f"(timestamps must increase)")
