"""A contact sheet: one picture per trial in a grid, captioned, as one PNG.

``hgrasp eval --sheet`` writes one with a row per object and a column per pose, each tile
the scene as the rollout left it (:func:`hgrasp_torch.sim.render.render_grasp`) under a
caption: the object and pose, the chosen grasp type and the outcome, green for a success
and red otherwise.

The layout is exact in pixels (no automatic margins), so a tile's place in the PNG is known
(:meth:`SheetLayout.tile_box`): every tile is ``tile_size`` pixels under a caption band of
``caption_height`` pixels, columns are ``gutter`` pixels apart, and a title band of
``title_height`` pixels (the title wrapped to the sheet's width) heads the sheet.
Images of another size are scaled to the tile; a missing image (``None``: a trial that ended
before anything could be rendered) is a grey tile. A caption wider than its tile is cut at
the tile's edges.
"""

from __future__ import annotations

import os
import pathlib
import textwrap
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from hgrasp_torch.exceptions import InputError

__all__ = ["SheetTile", "SheetLayout", "write_contact_sheet", "SUCCESS_COLOR", "FAILURE_COLOR"]

#: Caption colours (RGB in [0, 1]).
SUCCESS_COLOR = (0.0, 0.55, 0.0)
FAILURE_COLOR = (0.8, 0.0, 0.0)
_MISSING = (0.85, 0.85, 0.85)


@dataclass(frozen=True)
class SheetTile:
    """One tile of a contact sheet.

    Attributes:
        image: ``H x W x 3`` (uint8, or float in [0, 1]) picture, or ``None`` for none.
        caption: text under the picture (``\\n`` starts a second line).
        success: green caption when true, red otherwise.
    """

    image: np.ndarray | None
    caption: str
    success: bool = False


@dataclass(frozen=True)
class SheetLayout:
    """Where things are in a contact sheet written by :func:`write_contact_sheet`.

    Attributes:
        path: the PNG.
        rows: tile rows.
        cols: tile columns.
        tile_size: ``(width, height)`` of a picture (pixels).
        caption_height: caption band above each picture (pixels).
        title_height: title band at the top of the sheet (pixels; 0 without a title).
        gutter: white space between columns (pixels).
    """

    path: pathlib.Path
    rows: int
    cols: int
    tile_size: tuple[int, int]
    caption_height: int
    title_height: int
    gutter: int = 0

    @property
    def size(self) -> tuple[int, int]:
        """``(width, height)`` of the whole sheet (pixels)."""
        w, h = self.tile_size
        return (self.cols * w + (self.cols - 1) * self.gutter,
                self.title_height + self.rows * (h + self.caption_height))

    def tile_box(self, row: int, col: int) -> tuple[int, int, int, int]:
        """Pixel box ``(top, bottom, left, right)`` (bottom and right exclusive) of the
        picture of tile ``(row, col)``."""
        w, h = self.tile_size
        top = self.title_height + row * (h + self.caption_height) + self.caption_height
        left = col * (w + self.gutter)
        return top, top + h, left, left + w

    def caption_box(self, row: int, col: int) -> tuple[int, int, int, int]:
        """Pixel box ``(top, bottom, left, right)`` of the caption of tile ``(row, col)``."""
        top, _, left, right = self.tile_box(row, col)
        return top - self.caption_height, top, left, right


def write_contact_sheet(tiles: Sequence[Sequence[SheetTile]], path: str | os.PathLike[str], *,
                        title: str = "", tile_size: tuple[int, int] = (320, 240),
                        caption_height: int = 36, gutter: int = 4,
                        font_size: float = 9.0) -> SheetLayout:
    """Writes a grid of captioned pictures as one PNG.

    Args:
        tiles: rows of tiles (rows may be shorter than the longest; the rest stays white).
        path: the PNG to write (its folder is created).
        title: a line above the grid ("" for none).
        tile_size: ``(width, height)`` of each picture (pixels).
        caption_height: caption band above each picture (pixels).
        gutter: white space between columns (pixels).
        font_size: caption font size (points at 100 dpi; the title's is 1.2 times it).

    Returns:
        The sheet's layout.

    Raises:
        InputError: no tiles, a tile size under 16 pixels, an image that is not
            ``H x W x 3`` (or ``x 4``), or a path that cannot be written.
    """
    from matplotlib.figure import Figure  # no pyplot: no global figure or backend state

    rows = len(tiles)
    cols = max((len(r) for r in tiles), default=0)
    if rows == 0 or cols == 0:
        raise InputError("contact sheet: no tiles to draw")
    tw, th = (int(v) for v in tile_size)
    if tw < 16 or th < 16:
        raise InputError(f"contact sheet: tile size must be at least 16 x 16, got {tile_size}")
    ch, gap = int(caption_height), max(0, int(gutter))
    dpi = 100
    title_pt = 1.2 * font_size
    line_px = 1.4 * title_pt * dpi / 72
    sheet_w = cols * tw + (cols - 1) * gap
    # wrap the title to the sheet's width (a bold character is about 0.65 em wide)
    per_line = max(10, int(sheet_w / (0.65 * title_pt * dpi / 72)))
    title_lines = textwrap.wrap(title, per_line) if title else []
    title_h = int(round(len(title_lines) * line_px)) + 8 if title_lines else 0
    layout = SheetLayout(pathlib.Path(path), rows, cols, (tw, th), ch, title_h, gap)
    width, height = layout.size
    fig = Figure(figsize=(width / dpi, height / dpi), dpi=dpi, facecolor="white")
    if title_lines:
        fig.text(0.5, 1 - (title_h / 2) / height, "\n".join(title_lines), ha="center",
                 va="center", fontsize=title_pt, weight="bold", linespacing=1.2)
    for r, row in enumerate(tiles):
        for c, tile in enumerate(row):
            top, bottom, left, right = layout.tile_box(r, c)
            ax = fig.add_axes((left / width, 1 - bottom / height, tw / width, th / height))
            ax.set_axis_off()
            ax.imshow(_as_rgb(tile.image, th, tw, r, c), interpolation="nearest",
                      extent=(0, tw, th, 0), aspect="auto")
            ax.set_xlim(0, tw)
            ax.set_ylim(th, 0)
            if ch > 0:  # the caption in an axes of its own band, clipped to it
                cap = fig.add_axes((left / width, 1 - top / height, tw / width, ch / height))
                cap.set_axis_off()
                cap.text(0.5, 0.5, tile.caption, transform=cap.transAxes, ha="center",
                         va="center", fontsize=font_size, weight="bold", linespacing=1.15,
                         color=SUCCESS_COLOR if tile.success else FAILURE_COLOR, clip_on=True)
    try:
        layout.path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(layout.path, dpi=dpi, facecolor="white")
    except OSError as exc:
        raise InputError(f"contact sheet {str(layout.path)!r} cannot be written: "
                         f"{exc.strerror or exc}") from None
    return layout


def _as_rgb(image: np.ndarray | None, h: int, w: int, r: int, c: int) -> np.ndarray:
    """``h x w x 3`` float picture in [0, 1]: ``image`` resampled (nearest), or grey."""
    if image is None:
        return np.broadcast_to(np.asarray(_MISSING), (h, w, 3)).copy()
    a = np.asarray(image)
    if a.ndim != 3 or a.shape[2] not in (3, 4) or a.shape[0] < 1 or a.shape[1] < 1:
        raise InputError(f"contact sheet: tile ({r}, {c}) image must be H x W x 3, got shape "
                         f"{a.shape}")
    a = a[..., :3]
    a = a.astype(np.float64) / 255.0 if a.dtype == np.uint8 else np.clip(
        a.astype(np.float64), 0.0, 1.0)
    if a.shape[:2] != (h, w):
        rows = np.minimum((np.arange(h) + 0.5) * a.shape[0] / h, a.shape[0] - 1).astype(int)
        cols = np.minimum((np.arange(w) + 0.5) * a.shape[1] / w, a.shape[1] - 1).astype(int)
        a = a[rows][:, cols]
    return a
