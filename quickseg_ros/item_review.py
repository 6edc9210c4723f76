"""A picture of what the tutor labelled for one item: every stored view with its mask and box,
a row per camera in time order, so a person can judge a teaching turn before trusting it (and
forget the item if it went wrong). Plain Python."""
from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np

from .child_eval import overlay
from .item_store import AnnotatedRecord

TILE = (160, 120)  # width, height of one view in the sheet
CAPTION = 22  # pixels of the title bar


def review_sheet(records: Sequence[AnnotatedRecord], title: str, columns: int = 12) -> np.ndarray:
    """RGB uint8 sheet: a title bar, then the records' views (mask tinted, final box drawn), a
    row (or more, ``columns`` views each) per camera, cameras in name order, views in time
    order. Raises ValueError without records."""
    if not records:
        raise ValueError("no stored view to show")
    if columns < 1:
        raise ValueError(f"columns must be at least 1, got {columns}")
    width, height = TILE
    rows: list[list[np.ndarray]] = []
    for camera in sorted({r.camera for r in records}):
        views = sorted((r for r in records if r.camera == camera), key=lambda r: (r.stamp, r.record_id))
        tiles = [_tile(record) for record in views]
        rows += [tiles[k:k + columns] for k in range(0, len(tiles), columns)]
    sheet = np.full((CAPTION + len(rows) * height, min(columns, max(len(r) for r in rows)) * width, 3), 24, np.uint8)
    cv2.putText(sheet, title, (6, CAPTION - 7), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    for row, tiles in enumerate(rows):
        for column, tile in enumerate(tiles):
            y, x = CAPTION + row * height, column * width
            sheet[y:y + height, x:x + width] = tile
    return sheet


def _tile(record: AnnotatedRecord) -> np.ndarray:
    picture = overlay(record.image, (record.mask > 0).astype(np.uint16), {1: ""}, [(1, tuple(record.final_box))])
    tile = cv2.resize(picture, TILE, interpolation=cv2.INTER_AREA)
    cv2.putText(tile, f"{record.camera} #{record.record_id}", (4, TILE[1] - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.35,
                (255, 255, 255), 1, cv2.LINE_AA)
    return tile
