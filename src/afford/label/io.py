"""Reading view tables and writing label tables (CSV or Parquet, by extension).

Views are checked row by row before anything is labelled: every problem is
collected and reported in one line naming the file and the first bad line, so a
user fixes the input once, not one error at a time.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from afford._errors import DataNotFoundError, InputError
from afford._io import atomic_path, check_out_file, job_lock, remove_stale_temps, sha256_file

REQUIRED_VIEW_COLUMNS = ("view_id", "lat", "lon", "heading_deg")
OPTIONAL_VIEW_COLUMNS = ("travel_heading_deg",)
TABLE_SUFFIXES = (".csv", ".parquet")


def _suffix(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix not in TABLE_SUFFIXES:
        raise InputError("unknown table format: use .csv or .parquet", path=path)
    return suffix


def check_table_path(path: str | Path, *, option: str = "--out", inputs: Iterable[str | Path] = ()) -> Path:
    """``path`` as a Path if a label table can be written there, else :class:`InputError`.

    Cheap (no writing), so a command checks its output before any work: a ``.csv`` or
    ``.parquet`` name, not an existing folder, in a folder that exists or can be created, and none
    of the command's ``inputs`` (its views table, its map).
    """
    path = Path(path)
    _suffix(path)
    return check_out_file(path, option=option, give="a .csv or .parquet file", inputs=inputs)


def read_view_table(path: str | Path) -> pd.DataFrame:
    """Read and check a views table; return columns ``view_id`` (str), ``lat``, ``lon``,
    ``heading_deg`` and ``travel_heading_deg`` (float, NaN where absent).

    Raises
    ------
    DataNotFoundError
        The file does not exist.
    InputError
        Missing columns, unreadable file, or any bad value (text where a number
        belongs, NaN or out-of-range coordinates, duplicate ids): one line with
        the file, the first bad line and the count of problems.
    """
    path = Path(path)
    if path.is_dir():
        raise InputError("is a folder, not a views table (.csv or .parquet)", path=path)
    if not path.is_file():
        raise DataNotFoundError("no such views file", path=path)
    suffix = _suffix(path)
    problems: list[tuple[int, str]] = []
    if suffix == ".csv":
        raw, lines, problems = _read_csv_strings(path)
    else:
        try:
            raw = pd.read_parquet(path)
        except (OSError, pa.ArrowException, ValueError) as exc:
            raise InputError(f"cannot read Parquet table: {exc}", path=path) from None
        lines = np.arange(1, len(raw) + 1)  # Parquet has no lines: report 1-based rows
    raw.columns = [str(c).strip() for c in raw.columns]
    twice = sorted(set(raw.columns[raw.columns.duplicated()]))
    if twice:  # raw[col] would be a table, not a column
        raise InputError(f"column(s) {', '.join(twice)} appear more than once in the header", path=path)
    missing = [c for c in REQUIRED_VIEW_COLUMNS if c not in raw.columns]
    if missing:
        raise InputError(
            f"missing column(s) {', '.join(missing)}; need {', '.join(REQUIRED_VIEW_COLUMNS)} "
            f"(optional {', '.join(OPTIONAL_VIEW_COLUMNS)}), found {', '.join(raw.columns) or 'none'}",
            path=path,
        )
    # a null id (Parquet) stays null through astype(str) in pandas 3: mark it empty like a blank CSV cell
    out = pd.DataFrame({"view_id": raw["view_id"].astype(str).str.strip().where(raw["view_id"].notna(), "")})
    limits = {"lat": 90.0, "lon": 180.0}
    for col in ("lat", "lon", "heading_deg", "travel_heading_deg"):
        if col not in raw.columns:
            out[col] = math.nan
            continue
        text = raw[col]
        numbers = pd.to_numeric(text, errors="coerce").astype(float)
        if pd.api.types.is_numeric_dtype(text):
            blank = numbers.isna()
        else:
            blank = text.astype(str).str.strip().str.lower().isin(["", "nan", "none", "null"])
        for i in text.index[numbers.isna() & ~blank]:
            problems.append((i, f"{col} {text[i]!r} is not a number"))
        for i in text.index[blank & (col != "travel_heading_deg")]:
            problems.append((i, f"{col} is empty or NaN"))
        finite = numbers.notna()
        for i in text.index[finite & ~numbers.abs().lt(math.inf)]:
            problems.append((i, f"{col} {text[i]!r} is not finite"))
        if col in limits:
            for i in text.index[finite & (numbers.abs() > limits[col])]:
                problems.append((i, f"{col} {numbers[i]} is out of range [-{limits[col]:g}, {limits[col]:g}]"))
        out[col] = numbers
    for i in out.index[out["view_id"].isin(["", "nan"])]:
        problems.append((i, "view_id is empty"))
    dup = out["view_id"].duplicated(keep="first") & ~out["view_id"].isin(["", "nan"])
    for i in out.index[dup]:
        problems.append((i, f"view_id {out['view_id'][i]!r} appears more than once"))
    if problems:
        problems.sort()
        row, what = problems[0]
        more = f" ({len(problems) - 1} more problem(s) in this file)" if len(problems) > 1 else ""
        raise InputError(what + more, path=path, line=int(lines[row]))
    if out.empty:
        raise InputError("no views in file", path=path)
    return out


def _read_csv_strings(path: Path) -> tuple[pd.DataFrame, np.ndarray, list[tuple[int, str]]]:
    """All cells as stripped strings, the file line of each row, and ragged-row problems.

    The csv module rather than pandas: pandas silently drops extra fields, and
    we want every row's true line number (quoted fields may span lines).
    """
    problems: list[tuple[int, str]] = []
    rows: list[list[str]] = []
    lines: list[int] = []
    try:
        with open(path, newline="", encoding="utf-8-sig") as f:
            reader = csv.reader(f)
            header = next(reader, None)
            if header is None:
                raise InputError("file is empty; expected a header with " + ", ".join(REQUIRED_VIEW_COLUMNS), path=path)
            header = [h.strip() for h in header]
            for row in reader:
                if not any(cell.strip() for cell in row):
                    continue
                if len(row) != len(header):
                    problems.append((len(rows), f"row has {len(row)} fields, the header has {len(header)}"))
                    row = (row + [""] * len(header))[: len(header)]
                rows.append([cell.strip() for cell in row])
                lines.append(reader.line_num)
    except (UnicodeDecodeError, csv.Error) as exc:
        raise InputError(f"cannot parse CSV: {exc}", path=path) from None
    return pd.DataFrame(rows, columns=header, dtype=object), np.asarray(lines, dtype=np.int64), problems


def write_label_table(labels: pd.DataFrame, path: str | Path, *, config: dict | None = None) -> Path:
    """Write labels atomically: CSV with 2-decimal numbers and empty cells for unknown, or Parquet.

    ``config`` (the label and road configs) is written beside a CSV as ``<name>.config.json``, with
    the CSV's ``labels_sha256``, and into a Parquet file's schema metadata. The config is renamed into
    place just before the CSV: a kill between the two renames leaves a config whose hash the old CSV
    does not have, which :func:`read_label_config` refuses.
    """
    path = check_table_path(path, option="the labels file")
    suffix = _suffix(path)
    path.parent.mkdir(parents=True, exist_ok=True)  # check_table_path allows a folder still to be made
    # another job writing this file would delete this one's temporaries (a kill's are removed below)
    with job_lock(path.parent / f".{path.name}.lock", "another job is writing this labels file; wait for it or use another --out"):
        remove_stale_temps(path.parent, (path.name, path.name + ".config.json"))  # of writes a kill cut short
        if suffix == ".csv":
            with atomic_path(path) as tmp:
                labels.to_csv(tmp, index=False, float_format="%.2f", na_rep="")
                if config is not None:
                    with atomic_path(_config_path(path)) as ctmp:
                        stamped = {**config, "labels_sha256": sha256_file(tmp)}
                        ctmp.write_text(json.dumps(stamped, indent=2, sort_keys=True) + "\n", encoding="utf-8")
        else:
            table = pa.Table.from_pandas(labels, preserve_index=False)
            if config is not None:
                meta = dict(table.schema.metadata or {})
                meta[b"afford.label"] = json.dumps(config, sort_keys=True).encode()
                table = table.replace_schema_metadata(meta)
            with atomic_path(path) as tmp:
                pq.write_table(table, tmp)
    return path


def read_label_config(path: str | Path) -> dict:
    """The config a labels file was written with (:func:`write_label_table`).

    Raises
    ------
    DataNotFoundError
        No labels file, or a CSV without its ``.config.json``.
    InputError
        A CSV whose config names another CSV (``labels_sha256`` differs: the file was replaced or its
        write was cut short), or a Parquet file without afford's label metadata.
    """
    path = Path(path)
    if not path.is_file():
        raise DataNotFoundError("no such labels file", path=path)
    if _suffix(path) == ".parquet":
        try:
            raw = (pq.read_schema(path).metadata or {}).get(b"afford.label")
        except (OSError, pa.ArrowException) as exc:
            raise InputError(f"not a readable Parquet file ({str(exc).splitlines()[0]})", path=path) from None
        if raw is None:
            raise InputError("has no afford label config in its metadata (not written by afford label?)", path=path)
        return _config_object(raw, path)
    config_path = _config_path(path)
    if not config_path.is_file():
        raise DataNotFoundError(f"no {config_path.name} beside the labels", path=path)
    config = _config_object(config_path.read_bytes(), config_path)
    if config.get("labels_sha256") != sha256_file(path):
        raise InputError(f"does not match {config_path.name} (another write, or one cut short): "
                         "run afford label again", path=path)
    return config


def _config_object(raw: bytes, path: Path) -> dict:
    try:
        config = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"label config is not valid JSON ({exc})", path=path) from None
    if not isinstance(config, dict):
        raise InputError(f"label config is a JSON {type(config).__name__}, not an object", path=path)
    return config


def _config_path(path: Path) -> Path:
    return path.with_name(path.name + ".config.json")
