"""Square and rectangular holes of a STEP/IGES solid (the B-rep counterpart of detect_prism.py).

Method (``read_step`` calls it once the solids are tessellated):

1. The planar faces of each solid, exact from the B-rep: the outward normal (face orientation
   applied) at the face's middle, the points of its edges (17 samples each), its area and its
   name in the file.
2. The walls, rectangles and entries of ``detect_prism`` (steps 2-4) over those faces: two pairs
   of facing planar walls at right angles that meet at the corners; the open end facing
   ``approach`` on the tessellated (watertight) mesh is the entry.
3. Each hole as a raw hole dict in the kernel's units, like the round ones of ``step.py``, with
   ``size`` (w >= h) and ``x_axis`` (along w) added, and its four walls as its faces.

OCP is imported inside the functions (the ``cad`` extra stays optional).
"""

from __future__ import annotations

import numpy as np
import trimesh

from peghole.cad.detect_prism import prismatic_holes_of


def planar_faces(solid, m_per_unit: float) -> list[dict]:
    """Step 1: {n, v (k, 3) metres, area m², face} of every planar face of ``solid``."""
    from OCP.BRepAdaptor import BRepAdaptor_Surface
    from OCP.BRepGProp import BRepGProp
    from OCP.BRepTools import BRepTools
    from OCP.GeomAbs import GeomAbs_Plane
    from OCP.GProp import GProp_GProps
    from OCP.TopAbs import TopAbs_EDGE, TopAbs_FACE
    from OCP.TopExp import TopExp_Explorer
    from OCP.TopoDS import TopoDS

    from peghole.cad.step import _edge_samples, _face_normal

    out = []
    ex = TopExp_Explorer(solid, TopAbs_FACE)
    while ex.More():
        face = TopoDS.Face(ex.Current())
        ex.Next()
        if BRepAdaptor_Surface(face).GetType() != GeomAbs_Plane:
            continue
        u0, u1, v0, v1 = BRepTools.UVBounds_s(face)
        n = _face_normal(face, 0.5 * (u0 + u1), 0.5 * (v0 + v1))
        if n is None:
            continue
        pts, ed = [], TopExp_Explorer(face, TopAbs_EDGE)
        while ed.More():
            pts.append(_edge_samples(TopoDS.Edge(ed.Current())))
            ed.Next()
        if not pts:
            continue
        props = GProp_GProps()
        BRepGProp.SurfaceProperties_s(face, props)
        out.append({"n": n, "v": np.vstack(pts) * m_per_unit, "area": props.Mass() * m_per_unit**2, "face": face})
    return out


def step_prismatic_holes(solid, mesh_m: trimesh.Trimesh, m_per_unit: float, approach: np.ndarray,
                         min_width_m: float, max_width_m: float) -> list[dict]:
    """Steps 2-3: the square/rect holes of ``solid`` as raw hole dicts (kernel units; ``mesh_m`` is
    the tessellated solid in metres, watertight), both sides of each within the width range."""
    faces = planar_faces(solid, m_per_unit)
    out = []
    for (c, a, (w, h), depth, through, x), walls in prismatic_holes_of(mesh_m, faces, approach, min_width_m,
                                                                      max_width_m):
        out.append({"centre": c / m_per_unit, "axis": a, "diameter": float(np.hypot(w, h)) / m_per_unit,
                    "depth": depth / m_per_unit, "through": through, "chamfer": 0.0, "chamfer_angle": 0.0,
                    "size": (w / m_per_unit, h / m_per_unit), "x_axis": x / np.linalg.norm(x),
                    "faces": [faces[i]["face"] for i in walls]})
    return out
