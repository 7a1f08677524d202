"""The DES MEDS file layout: extension names and table dtypes, shared by writer and reader.

Per-cutout columns have shape ``(N, ncutout_max)``; mcalflow writes one cutout per
object (cutout 0 = coadd), so they are ``(N, 1)``. Note that fitsio reads a
length-1 vector column back as ``(N,)``; readers reshape with :func:`per_cutout`.

Every MEDS writer (the reference ``meds`` maker, GalSim's ``galsim.des.WriteMEDS``,
:func:`mcalflow.io.write_meds`) stores the stamps of a flat pixel array back to back:
each used stamp fills the space up to the start of the next one and the last ends at
the end of the array. :func:`check_layout` tests every stamp against that, so a
``box_size`` or ``start_row`` that disagrees with the stored pixels is found without
reading a pixel.
"""

from __future__ import annotations

import numpy as np

OBJECT_DATA = "object_data"
IMAGE_INFO = "image_info"
METADATA = "metadata"
IMAGE = "image_cutouts"
WEIGHT = "weight_cutouts"
SEG = "seg_cutouts"
BMASK = "bmask_cutouts"
NOISE = "noise_cutouts"
PSF = "psf"

#: extensions a MEDS file must have to be read by mcalflow
REQUIRED_EXTENSIONS = (OBJECT_DATA, IMAGE, WEIGHT, PSF)

#: flat per-pixel extensions that share the ``start_row`` / ``box_size`` layout
CUTOUT_EXTENSIONS = (IMAGE, WEIGHT, SEG, BMASK, NOISE)

#: object_data columns the reader needs (plus one way of giving the PSF size)
REQUIRED_COLUMNS = (
    "id", "ncutout", "box_size", "start_row", "cutout_row", "cutout_col",
    "dudrow", "dudcol", "dvdrow", "dvdcol", "psf_start_row",
)

#: the PSF stamp shape; older MEDS and GalSim's writer give only a square PSF_BOX_SIZE
PSF_SHAPE_COLUMNS = ("psf_row_size", "psf_col_size")
PSF_BOX_SIZE = "psf_box_size"

#: the PSF centre in its stamp; without these columns it is the stamp centre (size-1)/2
PSF_CENTRE_COLUMNS = ("psf_cutout_row", "psf_cutout_col")

JACOBIAN_COLUMNS = (("dudrow", "dudcol"), ("dvdrow", "dvdcol"))

PATH_LEN = 256  # fixed width of the image_info path strings


def object_data_dtype(ncut: int = 1, extra: list[tuple] | None = None) -> np.dtype:
    """DES ``object_data`` dtype with ``ncut`` cutouts per object plus ``extra`` fields."""
    c = (ncut,)
    fields = [
        ("id", "i8"), ("number", "i4"), ("box_size", "i4"), ("ncutout", "i4"),
        ("file_id", "i4", c), ("start_row", "i8", c),
        ("orig_row", "f8", c), ("orig_col", "f8", c),
        ("orig_start_row", "i8", c), ("orig_start_col", "i8", c),
        ("cutout_row", "f8", c), ("cutout_col", "f8", c),
        ("dudrow", "f8", c), ("dudcol", "f8", c), ("dvdrow", "f8", c), ("dvdcol", "f8", c),
        ("ra", "f8"), ("dec", "f8"),
        ("psf_box_size", "i4", c), ("psf_row_size", "i4", c), ("psf_col_size", "i4", c),
        ("psf_cutout_row", "f8", c), ("psf_cutout_col", "f8", c), ("psf_start_row", "i8", c),
    ]
    return np.dtype(fields + list(extra or []))


def image_info_dtype(extra: list[tuple] | None = None) -> np.dtype:
    """DES ``image_info`` dtype (one row per source image; row 0 is the coadd)."""
    s = f"S{PATH_LEN}"
    fields = [
        ("image_path", s), ("image_ext", "i2"), ("weight_path", s), ("weight_ext", "i2"),
        ("seg_path", s), ("seg_ext", "i2"), ("bmask_path", s), ("bmask_ext", "i2"),
        ("bkg_path", s), ("bkg_ext", "i2"), ("image_id", "i8"), ("image_flags", "i8"),
        ("magzp", "f4"), ("scale", "f4"), ("position_offset", "f8"),
    ]
    return np.dtype(fields + list(extra or []))


def per_cutout(column: np.ndarray, n: int) -> np.ndarray:
    """A per-cutout column as ``(n, ncutout_max)`` whatever shape fitsio returned."""
    return np.asarray(column).reshape(n, -1)


def psf_shape_columns(columns) -> tuple[str, str] | None:
    """The ``(rows, cols)`` size columns of the PSF stamps, or None if the file has none.

    ``psf_row_size`` and ``psf_col_size`` when present, as the reference reader does;
    otherwise ``psf_box_size`` for both (a square stamp).
    """
    if all(c in columns for c in PSF_SHAPE_COLUMNS):
        return PSF_SHAPE_COLUMNS
    if PSF_BOX_SIZE in columns:
        return (PSF_BOX_SIZE, PSF_BOX_SIZE)
    return None


def slots(column: np.ndarray, n: int, width: int) -> np.ndarray:
    """A column as ``(n, width)``: per-cutout columns as stored, per-object ones repeated.

    GalSim's writer stores ``psf_box_size`` once per object next to 11-slot
    ``start_row``; the reference reader uses it for every cutout.
    """
    col = per_cutout(column, n)
    if col.shape[1] == width:
        return col
    if col.shape[1] == 1:
        return np.broadcast_to(col, (n, width))
    raise ValueError(f"{col.shape[1]} entries per object where start_row has {width}")


def as_index(values: np.ndarray) -> np.ndarray:
    """Integer pixel counts or offsets as int64; non-integral or non-finite values become -1.

    Values are clipped to +-2**40 first so that sizes and sums of garbage cannot overflow
    (a real MEDS array is far smaller).
    """
    values = np.asarray(values)
    if np.issubdtype(values.dtype, np.integer):
        return np.clip(values, -(2**40), 2**40).astype(np.int64)
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(values) & (values == np.round(values)) & (np.abs(values) <= 2**40)
        return np.where(ok, values, -1).astype(np.int64)


# --- the layout check ------------------------------------------------------------
LAYOUT_OK = 0
START_OUTSIDE = 1  #: start row negative or past the end of the array
SIZE_OUTSIDE = 2  #: size <= 0, or the stamp runs past the end of the array
SIZE_MISFIT = 3  #: the stamp does not fill the space to the next stamp (size disagrees)
START_MISFIT = 4  #: the stamp is not where the stored stamps are: moved, shifted or shared
PIXELS_LEFT = 5  #: after the last stamp, room for a whole stamp that no object describes

_MAX_PASSES = 20  # rounds of removing moved runs; garbage beyond that is refused anyway
_SUBSET_SUM_MAX = 12  # lost stamps up to which a hole is matched by an exact subset sum


def check_layout(start: np.ndarray, size: np.ndarray, naxis: int, key: np.ndarray | None = None,
                 anchors: np.ndarray | None = None, anchor_key: np.ndarray | None = None,
                 anchor_size: np.ndarray | None = None, sides: np.ndarray | None = None,
                 square: bool = False) -> np.ndarray:
    """Which stamps of a back-to-back flat array disagree with the stored layout.

    A stamp is ``[start, start + size)``; the stored stamps tile ``[0, naxis)``. One
    corrupt value must flag only its own object, and anything more tangled must flag
    more, never less (two swapped start rows of equal stamps cannot be told from a
    good file; nothing can). Two readings are made and a stamp either finds wrong is
    flagged.

    In storage order (any order of objects), stamps that follow each other exactly
    form *runs*, and the file is consistent when one run covers everything:

    - a stamp outside the array, or sharing its start with another (which of the two
      is right cannot be told), is lost;
    - a run that sits inside the neighbouring runs (they meet without it) or that is
      shifted in place (a hole on one side, an equal overlap on the other) has moved
      and is lost, the shortest runs first;
    - a hole is explained by lost stamps that fill it exactly, or by a lost stamp or
      unused cutout slot starting there, if they come between its two neighbours in
      ``key`` order (writers store objects in order: a hole before object 0 filled by
      the last object is a shifted file, not a moved object);
    - any other break between two runs is the size of the stamp before it (a wrong
      ``box_size`` is the one single error that leaves both runs in place) if the size
      it implies is possible (a square for a ``box_size``; a multiple of one of the
      two PSF sides), else the start of the stamp after it; an unexplained hole at
      the start (or one at the end that only the first objects would fill) means
      every stamp is shifted, and one at the end that could hold a whole stamp means
      the table lacks rows (``PIXELS_LEFT``).

    In ``key`` order, as every writer stores them, stamp k starts where stamp k-1
    ends, so ``start - cumsum(size)`` is constant; a wrong start is a blip in it, a
    wrong size a lasting step (:func:`_by_key`). This reading is used unless it
    flags half the stamps or more (the file is then not stored in key order).

    Parameters
    ----------
    start, size : ndarray (M,) of int
        Start offset and number of pixels of every used stamp.
    naxis : int
        Pixels in the flat array.
    key : ndarray (M,) of int, optional
        Storage order the writer intended (``object * ncutout_max + cutout``); default
        the order given.
    anchors, anchor_key, anchor_size : ndarray of int, optional
        Start rows, keys and sizes of unused cutout slots (where an object whose
        ``ncutout`` is too small, perhaps by corruption, still has pixels).
    sides : ndarray (M, 2) of int, optional
        ``(rows, cols)`` of every stamp, to tell which sizes a stamp could have.
    square : bool
        The stamps are square with one stored side (``box_size``, ``psf_box_size``).

    Returns
    -------
    ndarray (M,) of int8
        ``LAYOUT_OK`` or one of ``START_OUTSIDE``, ``SIZE_OUTSIDE``, ``SIZE_MISFIT``,
        ``START_MISFIT``, ``PIXELS_LEFT`` per stamp.
    """
    start = np.asarray(start, dtype=np.int64)
    size = np.asarray(size, dtype=np.int64)
    code = np.zeros(start.shape, dtype=np.int8)
    if _tiles(start, size, naxis):  # the usual case, in one sort (stable: O(n) if in order)
        return code
    key = np.arange(len(start), dtype=np.int64) if key is None else np.asarray(key, np.int64)
    none = np.zeros(0, np.int64)
    anchors = none if anchors is None else np.asarray(anchors, np.int64)
    anchor_key = none if anchor_key is None else np.asarray(anchor_key, np.int64)
    anchor_size = none if anchor_size is None else np.asarray(anchor_size, np.int64)
    sides = None if sides is None else np.asarray(sides, np.int64)
    code = _by_storage(start, size, naxis, key, anchors, anchor_key, sides, square)
    by_key = _by_key(start, size, naxis, key, anchors, anchor_key, anchor_size, sides, square)
    if 2 * np.count_nonzero(by_key) < len(start):  # else not stored in key order
        code = np.where(code == LAYOUT_OK, by_key, code)
    return code


def _by_storage(start, size, naxis, key, anchors, anchor_key, sides, square) -> np.ndarray:
    """The storage-order reading of :func:`check_layout` (runs sorted by start)."""
    code = np.zeros(start.shape, dtype=np.int8)
    code[(start < 0) | (start >= naxis)] = START_OUTSIDE
    code[(code == 0) & ((size <= 0) | (size > naxis - start))] = SIZE_OUTSIDE
    end = np.where(code == 0, start + size, -1)
    idx = np.flatnonzero(code == 0)
    order = idx[np.argsort(start[idx], kind="stable")]
    same = start[order][1:] == start[order][:-1]
    code[order[1:][same]] = START_MISFIT
    code[order[:-1][same]] = START_MISFIT

    for _ in range(_MAX_PASSES):
        runs = _Runs(start, end, size, key, code, naxis, anchors, anchor_key)
        if runs.n < 2:
            break
        before = runs.head_start - np.concatenate([[0], runs.tail_end[:-1]])
        after = np.concatenate([runs.head_start[1:], [naxis]]) - runs.tail_end
        moved = (before != 0) & (before == -after)  # shifted in place
        moved[1:-1] |= runs.tail_end[:-2] == runs.head_start[2:]  # inside its neighbours
        if not moved.any():
            break
        # the shortest first: a moved stamp makes the run next to it look shifted too
        length = runs.tail_pos - runs.head_pos
        code[runs.members(moved & (length == length[moved].min()))] = START_MISFIT
    else:
        runs = _Runs(start, end, size, key, code, naxis, anchors, anchor_key)
    if runs.n == 0:
        return code

    big = np.iinfo(np.int64).max
    first = runs.head_start[0]
    if first and not runs.hole_ok(np.array([first]), np.zeros(1, np.int64), np.array([-1]),
                                  runs.head_key[:1])[0]:
        code[code == LAYOUT_OK] = START_MISFIT  # every stamp shifted together
        return code
    # breaks between runs: the stamp before a break has the wrong size (or, where its
    # end is explained, the stamp after it starts wrong)
    gap = runs.head_start[1:] - runs.tail_end[:-1]
    left = runs.tail_end[:-1]
    bad = ~runs.hole_ok(gap, left, runs.tail_key[:-1], runs.head_key[1:])
    blame_after = bad & (gap < 0) & member(left, runs.extra_start)
    if sides is not None:  # a size the stamp before could not have: the one after moved
        before = runs.order[runs.tail_pos[:-1]]
        implied = runs.head_start[1:] - start[before]
        blame_after |= bad & ~_possible_size(implied, sides[before], square)
    code[runs.order[runs.tail_pos[:-1][bad & ~blame_after]]] = SIZE_MISFIT
    code[runs.order[runs.head_pos[1:][blame_after]]] = START_MISFIT
    last = runs.tail_end[-1]
    hole, at = np.array([naxis - last]), np.array([last])
    if last != naxis and not runs.hole_ok(hole, at, runs.tail_key[-1:], np.array([big]))[0]:
        if runs.hole_ok(hole, at, np.array([-1]), runs.head_key[:1])[0]:
            code[code == LAYOUT_OK] = START_MISFIT  # what belongs first is missing at the end
        elif hole[0] >= size.max():  # not a size error: stamps nobody describes
            code[runs.order[runs.tail_pos[-1]]] = PIXELS_LEFT
        else:
            code[runs.order[runs.tail_pos[-1]]] = SIZE_MISFIT
    return code


class _Runs:
    """Maximal runs of the still-good stamps that follow each other exactly, by start."""

    def __init__(self, start, end, size, key, code, naxis, anchors, anchor_key):
        kept = np.flatnonzero(code == LAYOUT_OK)
        self.order = kept[np.argsort(start[kept], kind="stable")]
        s, e = start[self.order], end[self.order]
        breaks = np.flatnonzero(e[:-1] != s[1:])
        self.n = len(breaks) + 1 if len(s) else 0
        self.head_pos = np.concatenate([[0], breaks + 1]).astype(np.int64)[: self.n]
        self.tail_pos = np.concatenate([breaks, [len(s) - 1]]).astype(np.int64)[: self.n]
        self.head_start, self.tail_end = s[self.head_pos], e[self.tail_pos]
        self.head_key = key[self.order[self.head_pos]]
        self.tail_key = key[self.order[self.tail_pos]]
        lost = code != LAYOUT_OK
        # where lost stamps and unused slots start, by start then key
        valid = lost & (code != START_OUTSIDE)
        inside = (anchors >= 0) & (anchors < naxis)
        xs = np.concatenate([start[valid], anchors[inside]])
        xk = np.concatenate([key[valid], anchor_key[inside]])
        o = np.lexsort((xk, xs))
        self.extra_start, self.extra_key = xs[o], xk[o]
        # sizes of the lost stamps that could fill a hole, by key
        usable = lost & (size > 0) & (size <= naxis)
        o = np.argsort(key[usable], kind="stable")
        self.lost_key, self.lost_size = key[usable][o], size[usable][o]
        self.lost_sum = np.concatenate([[0], np.cumsum(self.lost_size)])
        # index where each stretch of equal consecutive sizes begins
        change = np.flatnonzero(np.diff(self.lost_size)) + 1
        self.stretch = np.zeros(len(self.lost_size), dtype=np.int64)
        self.stretch[change] = change
        self.stretch = np.maximum.accumulate(self.stretch) if len(change) else self.stretch

    def hole_ok(self, gap, left, key_lo, key_hi) -> np.ndarray:
        """Holes ``[left, left + gap)`` between stamps of keys ``key_lo`` and ``key_hi``
        explained by lost stamps or unused slots whose keys lie between."""
        i0 = np.searchsorted(self.lost_key, key_lo, side="right")
        i1 = np.maximum(np.searchsorted(self.lost_key, key_hi, side="left"), i0)
        some = (gap > 0) & (i1 > i0)
        total = self.lost_sum[i1] - self.lost_sum[i0]
        some &= gap <= total
        last = np.maximum(i1 - 1, 0)
        first = np.minimum(i0, max(len(self.lost_size) - 1, 0))
        uniform = some & (self.stretch[last] <= i0) if len(self.lost_size) else some
        z0 = self.lost_size[first] if len(self.lost_size) else np.ones_like(gap)
        ok = uniform & (gap % np.maximum(z0, 1) == 0)
        for h in np.flatnonzero(some & ~uniform):  # mixed sizes: rare
            ok[h] = self._fillable(int(gap[h]), self.lost_size[i0[h] : i1[h]])
        j0 = np.searchsorted(self.extra_start, left, side="left")
        j1 = np.searchsorted(self.extra_start, left, side="right")
        for h in np.flatnonzero((gap > 0) & (j1 > j0) & ~ok):
            keys = self.extra_key[j0[h] : j1[h]]
            ok[h] = bool(np.any((keys > key_lo[h]) & (keys < key_hi[h])))
        return ok

    def _fillable(self, gap: int, sizes: np.ndarray) -> bool:
        """Whether some of ``sizes`` add up to ``gap`` pixels."""
        if not len(sizes) or gap > sizes.sum():
            return False
        if sizes.min() == sizes.max():
            return gap % int(sizes[0]) == 0
        if len(sizes) > _SUBSET_SUM_MAX:  # many lost stamps: refused soon anyway
            return gap % int(np.gcd.reduce(sizes)) == 0
        sums = {0}
        for z in sizes.tolist():
            sums |= {t + z for t in sums if t + z <= gap}
        return gap in sums

    def members(self, which: np.ndarray) -> np.ndarray:
        """Stamp indices of the runs selected by the boolean ``which``."""
        pos = [np.arange(h, t + 1) for h, t in zip(self.head_pos[which], self.tail_pos[which],
                                                   strict=True)]
        return self.order[np.concatenate(pos)] if pos else np.zeros(0, dtype=np.int64)


_LOOKAHEAD = 16  # stamps within which a run of wrong starts must rejoin the layout
_MAX_ERRORS = 1000  # key-order errors followed one by one; beyond, the rest is flagged


def _by_key(start, size, naxis, key, anchors, anchor_key, anchor_size, sides,
            square) -> np.ndarray:
    """The key-order reading of :func:`check_layout`.

    Walking in key order with the level ``L`` of ``D = start - cumsum(size)`` that the
    good stamps share (0 at first): where ``D`` leaves ``L``, it is a wrong start if
    it comes back within a few stamps (the shortest explanation for a blip), a wrong
    size of the stamp before if the new level lasts and that size is possible, else
    a wrong start. After a stamp of unknown size (garbage, or running off the end) the
    level is taken again from the next stamp that starts later and is confirmed by the
    one after it. An unused slot that starts exactly where the stamp before it ends
    still takes its space (an ``ncutout`` wrongly 0).
    """
    o = np.argsort(key, kind="stable")
    ghost = np.zeros(0, dtype=np.int64)
    if len(anchors) and len(o):
        # the used stamp just before each unused slot, in key order
        prev = np.searchsorted(key[o], anchor_key) - 1
        p = o[np.maximum(prev, 0)]
        follows = np.where(prev >= 0, start[p] + size[p], 0) == anchors
        ghost = np.flatnonzero(follows & (anchor_size > 0) & (anchor_size <= naxis))
    s = np.concatenate([start[o], anchors[ghost]])
    z = np.concatenate([size[o], anchor_size[ghost]])
    k = np.concatenate([key[o], anchor_key[ghost]])
    real = np.concatenate([o, np.full(len(ghost), -1)])
    sd = None
    if sides is not None:
        sd = np.concatenate([sides[o], np.ones((len(ghost), 2), np.int64)])
    q = np.argsort(k, kind="stable")
    s, z, real = s[q], z[q], real[q]
    sd = None if sd is None else sd[q]
    m = len(s)
    zok = (z > 0) & (z <= naxis)
    zz = np.where(zok, z, 0)
    d = s - np.concatenate([[0], np.cumsum(zz)[:-1]])
    out = np.zeros(m, dtype=np.int8)
    level, j, nerr = 0, 0, 0
    while j < m:
        if level is None:  # after a stamp of unknown size: the next that starts later and
            last = np.flatnonzero(out[:j] == LAYOUT_OK)  # whose level the one after it
            last = s[last[-1]] if last.size else -1  # confirms sets the level again
            k = j
            while k < m and not (s[k] > last and (k + 1 == m or d[k + 1] == d[k])):
                k += 1
            out[j:k] = START_MISFIT
            if k == m:
                break
            level, j = d[k], k
        off = np.flatnonzero(d[j:] != level)
        if not off.size:
            break
        j += int(off[0])
        nerr += 1
        if nerr > _MAX_ERRORS:  # garbage: refused anyway
            out[j:] = START_MISFIT
            break
        if j > 0 and not zok[j - 1]:  # its size is unknown, and so where this one starts
            out[j - 1] = max(out[j - 1], SIZE_MISFIT)
            level = None
            continue
        ahead = np.flatnonzero(d[j + 1 : j + 1 + _LOOKAHEAD] == level)
        back = j + 1 + int(ahead[0]) if ahead.size else None
        step_ok = j > 0 and out[j - 1] == LAYOUT_OK and d[j - 1] == level
        if step_ok:
            implied = np.array([z[j - 1] + d[j] - level])
            step_ok = bool(_possible_size(implied, sd[j - 1 : j] if sd is not None else
                                          np.ones((1, 2), np.int64), square)[0])
        lasts = j + 1 < m and d[j + 1] == d[j]
        if j + 1 == m:  # the last stamp: it must end at the end of the array
            if step_ok and s[j] + zz[j] == naxis:
                out[j - 1], level = SIZE_MISFIT, d[j]
            else:
                out[j] = START_MISFIT
            j += 1
        elif back == j + 1 or (back is not None and not (step_ok and lasts)):
            out[j:back] = START_MISFIT
            j = back
        elif step_ok:
            out[j - 1], level = SIZE_MISFIT, d[j]
        else:
            out[j] = START_MISFIT
            j += 1
    code = np.zeros(start.shape, dtype=np.int8)
    mine = real >= 0
    code[real[mine]] = out[mine]
    return code


def _possible_size(npix: np.ndarray, sides: np.ndarray, square: bool) -> np.ndarray:
    """Whether stamps of stored ``sides`` could hold ``npix`` pixels with one value wrong."""
    if square:
        root = np.round(np.sqrt(np.maximum(npix, 0))).astype(np.int64)
        return (npix > 0) & (root * root == npix)
    rows, cols = np.maximum(sides[:, 0], 1), np.maximum(sides[:, 1], 1)
    return (npix > 0) & ((npix % rows == 0) | (npix % cols == 0))


def _tiles(start: np.ndarray, size: np.ndarray, naxis: int) -> bool:
    """Whether the stamps, in storage order, follow each other exactly from 0 to ``naxis``."""
    if start.size == 0:
        return True
    order = np.argsort(start, kind="stable")
    s, z = start[order], size[order]
    e = s + z
    return bool(s[0] == 0 and e[-1] == naxis and np.all(z > 0) and np.all(s[1:] == e[:-1]))


def member(values: np.ndarray, sorted_set: np.ndarray) -> np.ndarray:
    """``np.isin(values, sorted_set)`` for a sorted ``sorted_set`` (binary search)."""
    values = np.asarray(values)
    if len(sorted_set) == 0:
        return np.zeros(values.shape, dtype=bool)
    pos = np.clip(np.searchsorted(sorted_set, values), 0, len(sorted_set) - 1)
    return sorted_set[pos] == values
