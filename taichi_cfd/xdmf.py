"""An XDMF 3 index of an episode file, so that ParaView opens its snapshots as a time series.

The XML points into the HDF5 file (no copy of the data): one uniform grid per snapshot, a
``3DCoRectMesh`` one point thick (Dimensions "1 H W", origin and spacing in (z, y, x) order, in
D: XDMF's order, so that VTK's reader - ParaView's - puts it in the x-y plane), with one
scalar attribute per channel, each a hyperslab of ``snapshots`` (N, C, H, W) at (k, c). With
``sim.full_fields`` a second temporal collection does the same for ``fields/u, v, p,
vorticity`` on the whole lattice.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from xml.sax.saxutils import escape

from taichi_cfd.datafile import FULL_FIELDS, open_episode, write_text_atomic


def _slab(ref: str, dims: str, start: list[int], count: list[int], full: str) -> str:
    n = len(start)
    return (f'<DataItem ItemType="HyperSlab" Dimensions="{dims}" Type="HyperSlab">'
            f'<DataItem Dimensions="3 {n}" Format="XML">{" ".join(map(str, start))} {" ".join(["1"] * n)} '
            f'{" ".join(map(str, count))}</DataItem>'
            f'<DataItem Dimensions="{full}" NumberType="Float" Precision="4" Format="HDF">{escape(ref)}</DataItem>'
            '</DataItem>')


def _collection(name: str, times, h: int, w: int, origin_yx, step_yx, attrs) -> list[str]:
    """attrs: [(attribute name, hdf reference, slab start of frame k (a function), count, full dims)]."""
    out = [f'<Grid Name="{name}" GridType="Collection" CollectionType="Temporal">']
    for k, t in enumerate(times):
        out += [f'<Grid Name="{name}_{k}" GridType="Uniform"><Time Value="{float(t):.10g}"/>',
                f'<Topology TopologyType="3DCoRectMesh" Dimensions="1 {h} {w}"/>',
                '<Geometry GeometryType="ORIGIN_DXDYDZ">'
                f'<DataItem Dimensions="3" NumberType="Float" Format="XML">0 {origin_yx[0]:.10g} {origin_yx[1]:.10g}</DataItem>'
                f'<DataItem Dimensions="3" NumberType="Float" Format="XML">1 {step_yx[0]:.10g} {step_yx[1]:.10g}</DataItem>'
                '</Geometry>']
        for label, ref, start, count, full in attrs:
            out.append(f'<Attribute Name="{escape(label)}" AttributeType="Scalar" Center="Node">'
                       f'{_slab(ref, f"1 {h} {w}", start(k), count, full)}</Attribute>')
        out.append("</Grid>")
    return out + ["</Grid>"]


def write_xdmf(path: str | Path, out: str | Path | None = None) -> Path:
    """Write ``F.xdmf`` beside the episode file ``F.h5`` (atomically); returns its path."""
    path = Path(path)
    out = Path(out) if out else path.with_suffix(".xdmf")
    with open_episode(path) as ep:
        n, c, h, w = ep.snapshots.shape
        x0, x1, y0, y1 = (float(v) for v in ep.attrs["grid_extent"])
        ref = f"{os.path.relpath(path.resolve(), out.resolve().parent)}:/snapshots"
        attrs = [(name, ref, (lambda k, ci=ci: [k, ci, 0, 0]), [1, 1, h, w], f"{n} {c} {h} {w}")
                 for ci, name in enumerate(json.loads(ep.attrs["channels"]))]
        body = _collection("observation", ep.t, h, w, (y0, x0), ((y1 - y0) / (h - 1), (x1 - x0) / (w - 1)), attrs)
        if "fields" in ep.file:
            fh, fw = ep.file["fields/u"].shape[1:]
            ox, oy = (float(v) for v in ep.attrs["lattice_origin"])
            dx = float(ep.attrs["lattice_spacing"])
            rel = os.path.relpath(path.resolve(), out.resolve().parent)
            fattrs = [(name, f"{rel}:/fields/{name}", (lambda k: [k, 0, 0]), [1, fh, fw], f"{n} {fh} {fw}")
                      for name in FULL_FIELDS]
            body += _collection("lattice", ep.t, fh, fw, (oy, ox), (dx, dx), fattrs)
    text = '<?xml version="1.0" ?>\n<Xdmf Version="3.0"><Domain>\n' + "\n".join(body) + "\n</Domain></Xdmf>\n"
    return write_text_atomic(out, text)
