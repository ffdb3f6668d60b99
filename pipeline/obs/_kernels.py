"""numba kernel for the one-pass grid extractor (compiled once, cached on disk with ``cache=True``).

Hand-written because no library histograms several keyed fields on a block grid in one pass (numpy's
``bincount`` needs one pass and temporaries per field). Each pixel row is read once: its depth is summed
per refinement cell, then its category and colour name are counted. Speed notes, measured on 640x480:

- indices are unsigned (``U``): numba adds negative-index wrap-around code for signed indices, which
  more than doubled the per-pixel cost;
- a run of pixels inside one cell with a single category id (the common case) is counted with one
  addition after a vectorised equality test;
- the histograms are kept in four interleaved copies (pixel x mod 4), because neighbouring pixels
  usually fall into the same bin and a single copy serialises on store-to-load forwarding;
- when W is a multiple of 4 the RGB bytes are read as uint32 words, three words per four pixels, and
  the colour key is the little-endian packed ``r | g << 8 | b << 16`` the lookup table is indexed by;
- the depth sum of a run of pixels inside one refinement cell is a register reduction that LLVM
  vectorises (``fastmath={"reassoc"}`` only: comparisons keep their NaN semantics).
"""

from __future__ import annotations

import numba as nb
import numpy as np

U = np.uint64
COPIES = 4
_M8 = np.uint32(0xFF)
_M16 = np.uint32(0xFFFF)
_M24 = np.uint32(0xFFFFFF)


@nb.njit(cache=True, nogil=True, fastmath={"reassoc"})
def one_pass(rgb, words, depth, semantic, lut, rowbin, colstart, big, k, nc, res, dmean, scode, ccode):  # noqa: ANN001
    """Histogram every pixel on the big x big refinement, then reduce to each resolution in ``res``.

    ``words``: the RGB bytes as uint32 (empty to read bytes instead; needs W % 4 == 0);
    ``rowbin[y]``: refinement row of pixel row y; ``colstart[b]``: first column of refinement column b.
    Outputs are the concatenated n*n row-major cells of every resolution in order: depth mean
    (float32 of a float64 mean; 0 without a valid pixel), winning semantic code (``k`` = unknown;
    ties -> lowest) and winning colour index (ties -> first in table order).
    """
    h, w = depth.shape
    ncell = big * big
    k1 = U(k + 1)
    ncu = U(nc)
    ku = U(k)
    ss = U(ncell) * k1
    cs = U(ncell) * ncu
    dsum = np.zeros(ncell, dtype=np.float64)
    dcnt = np.zeros(ncell, dtype=np.int64)
    shist = np.zeros(COPIES * ncell * (k + 1), dtype=np.int32)
    chist = np.zeros(COPIES * ncell * nc, dtype=np.int32)
    cidx = np.empty(w, dtype=np.uint64)  # per column: colour histogram offset of its cell in this band
    flat = rgb.ravel()
    aligned = words.size > 0
    band = -1
    for y in range(h):
        drow = depth[y]
        srow = semantic[y]
        if rowbin[y] != band:
            band = rowbin[y]
            for cb in range(big):
                c = U(band) * U(big) + U(cb)
                for x in range(colstart[cb], colstart[cb + 1]):
                    cidx[x] = c * ncu
        for cb in range(big):
            tot = 0.0
            cnt = 0
            for x in range(U(colstart[cb]), U(colstart[cb + 1])):
                d = drow[x]
                ok = (d > 0) & (d < np.inf)
                tot += np.float64(d) if ok else 0.0
                cnt += ok
            c = band * big + cb
            dsum[c] += tot
            dcnt[c] += cnt
            # Categories are piecewise constant in rendered frames: a run inside one cell that has a
            # single id (checked by a vectorised comparison) is counted with one addition.
            x0 = U(colstart[cb])
            x1 = U(colstart[cb + 1])
            first = srow[x0]
            differ = 0
            for x in range(x0, x1):
                differ += srow[x] != first
            sb = U(c) * k1
            if differ == 0:
                s = U(np.int64(first))
                s = ku if s >= ku else s  # negative ids wrap to huge unsigned values: one test for both
                shist[sb + s] += np.int32(x1 - x0)
            else:
                for x in range(x0, x1):
                    s = U(np.int64(srow[x]))
                    s = ku if s >= ku else s
                    shist[(x & U(COPIES - 1)) * ss + sb + s] += 1
        if aligned:
            wrow = U(y) * U(w // 4 * 3)
            for g in range(U(w // 4)):
                x = g * U(4)
                wi = wrow + g * U(3)
                a = words[wi]
                b = words[wi + U(1)]
                e = words[wi + U(2)]
                q0 = U(lut[a & _M24])
                q1 = U(lut[(a >> np.uint32(24)) | ((b & _M16) << np.uint32(8))])
                q2 = U(lut[(b >> np.uint32(16)) | ((e & _M8) << np.uint32(16))])
                q3 = U(lut[e >> np.uint32(8)])
                chist[cidx[x] + q0] += 1
                chist[cs + cidx[x + U(1)] + q1] += 1
                chist[U(2) * cs + cidx[x + U(2)] + q2] += 1
                chist[U(3) * cs + cidx[x + U(3)] + q3] += 1
        else:
            prow = U(y) * U(w) * U(3)
            for x in range(U(w)):
                lane = x & U(COPIES - 1)
                i3 = prow + x * U(3)
                key = U(flat[i3]) | (U(flat[i3 + U(1)]) << U(8)) | (U(flat[i3 + U(2)]) << U(16))
                chist[lane * cs + cidx[x] + U(lut[key])] += 1
    o = 0
    ssum = np.zeros(k + 1, dtype=np.int64)
    csum = np.zeros(nc, dtype=np.int64)
    for r in range(res.shape[0]):
        n = res[r]
        f = big // n
        for i in range(n):
            for j in range(n):
                tot = 0.0
                cnt = 0
                ssum[:] = 0
                csum[:] = 0
                for a in range(i * f, (i + 1) * f):
                    for b in range(j * f, (j + 1) * f):
                        c = a * big + b
                        tot += dsum[c]
                        cnt += dcnt[c]
                        for lane in range(COPIES):
                            so = lane * ncell * (k + 1) + c * (k + 1)
                            for q in range(k + 1):
                                ssum[q] += shist[so + q]
                            co = lane * ncell * nc + c * nc
                            for q in range(nc):
                                csum[q] += chist[co + q]
                dmean[o] = np.float32(tot / cnt) if cnt > 0 else np.float32(0.0)
                best = 0
                for q in range(1, k + 1):
                    if ssum[q] > ssum[best]:
                        best = q
                scode[o] = best
                best = 0
                for q in range(1, nc):
                    if csum[q] > csum[best]:
                        best = q
                ccode[o] = best
                o += 1
