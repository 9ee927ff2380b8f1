"""
The sweep table: CSV, a header and one row per point in index order, streamed as batches end.

CSV rather than Parquet: rows can be appended and flushed one batch at a time, so an
interrupted or killed sweep leaves a readable table of the rows done (a Parquet file is
unreadable until its footer is written); the bytes depend on the values alone (no writer
metadata, no row-group layout that depends on how the rows arrived), so the same grid gives
the same file; and it needs no extra dependency.

Cells: floats as Python's ``repr`` (the shortest text that reads back to the same double, so a
value survives the round trip exactly), ``inf``/``-inf`` as such, NaN and missing values as an
empty cell, integers and strings as they are (quoted by the csv module where needed).
"""

import csv
import math
from typing import Dict, IO, Iterable, List, Sequence, Tuple

import numpy as np


def format_cell(value) -> str:
    """Return the CSV text of one value (see the module docstring)."""
    if value is None:
        return ''
    if isinstance(value, (bool, np.bool_)):
        return 'true' if value else 'false'
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        value = float(value)
        return '' if math.isnan(value) else repr(value)
    return str(value)


class TableWriter:
    """
    Write the table to ``path``, rows in index order, flushed after every ``write``.

    Parameters
    ----------
    path : str
        The CSV file (created or truncated).
    columns : sequence of str
        Header; the first column must be the point index.

    """

    def __init__(self, path: str, columns: Sequence[str]):
        self.path = path
        self.columns = tuple(columns)
        self.rows_written = 0
        self._stream: IO[str] = open(path, 'w', newline='', encoding='utf-8')
        self._writer = csv.writer(self._stream, lineterminator='\n')
        self._writer.writerow(self.columns)
        self._stream.flush()

    def write(self, rows: Iterable[Sequence]) -> None:
        """Append ``rows``; each must be the next point (index ``rows_written``)."""
        for row in rows:
            if len(row) != len(self.columns):
                raise ValueError(f'row of {len(row)} cells for {len(self.columns)} columns')
            if row[0] != self.rows_written:
                raise ValueError(f'row of point {row[0]} out of order: expected point '
                                 f'{self.rows_written}')
            self._writer.writerow([format_cell(value) for value in row])
            self.rows_written += 1
        self._stream.flush()

    def close(self) -> None:
        if not self._stream.closed:
            self._stream.close()

    def __enter__(self) -> 'TableWriter':
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()


def read_table(path: str) -> Tuple[List[str], List[Dict[str, str]]]:
    """Return the header and the rows (column -> cell text) of a sweep table."""
    with open(path, newline='', encoding='utf-8') as stream:
        reader = csv.reader(stream)
        header = next(reader)
        rows = [dict(zip(header, row)) for row in reader]
    return header, rows
