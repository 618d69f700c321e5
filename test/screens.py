"""Reading a watch frame back, independent of the renderer's code: its sensor squares, the marks in them,
and where a spot must land (from the cell edges, numpy)."""

import re

import numpy as np

from dual_psd_calib.cli.watch import UNICODE


def squares(lines, glyphs=UNICODE):
    """Every sensor square of a frame, left to right then top to bottom: its inside as a list of rows."""
    tl, v = glyphs.corners[0], glyphs.vertical
    found = []
    for r0, line in enumerate(lines):
        for c0 in (m.start() for m in re.finditer(re.escape(tl + glyphs.horizontal), line)):
            end = line.index(glyphs.corners[1], c0 + 1)
            rows = []
            r = r0 + 1
            while r < len(lines) and len(lines[r]) > end and lines[r][c0] == v and lines[r][end] == v:
                rows.append(lines[r][c0 + 1:end])
                r += 1
            found.append(rows)
    return found


def marks(square, chars):
    """(column, row, char) of every cell of ``square`` holding one of ``chars``."""
    return [(c, r, ch) for r, row in enumerate(square) for c, ch in enumerate(row) if ch in chars]


def expected_cell(x, y, half_width, columns, rows):
    """The cell holding (x, y): the grid edges split the square evenly, y up (row 0 at the top)."""
    cx = np.linspace(-half_width, half_width, columns + 1)
    cy = np.linspace(half_width, -half_width, rows + 1)
    col = int(np.searchsorted(cx, x, side="right")) - 1
    row = int(np.searchsorted(-cy, -y, side="right")) - 1
    return col, row
