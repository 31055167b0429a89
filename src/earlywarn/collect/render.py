"""What the agentview render costs, and the settings that remove the part the policy cannot use.

A rendered LIBERO step on the CPU (Mesa llvmpipe through EGL) spends most of its time in the
renderer, and the renderer spends it on geometry: the visual meshes of a LIBERO-10 scene have
250k-400k triangles (the living-room shell alone 60k, each mug 8k-17k, each robot link up to
15k) for a 128 x 128 image, and llvmpipe transforms and sets up every one of them on the
calling thread (``benchmarks/results/rollout.md``). Three settings (``env.render``) cut it:

``multisample``
    MuJoCo's ``vis.quality.offsamples`` (LIBERO's models ask for 4). Multisampling smooths
    polygon edges; 0 renders one sample per pixel.
``frustum_cull``
    Geoms whose bounding sphere (``geom_rbound`` around ``geom_xpos``) lies wholly outside the
    camera's view pyramid are left out of each frame (:class:`FrustumCuller`). Exact: the
    image is bit-identical, as long as no light casts shadows and no plane or box reflects
    (checked per model; otherwise the culler stays off, since an off-screen geom could then
    reach the image).
``mesh_cell``
    Vertex-clustering simplification (:func:`simplify_mesh`) of the meshes that only visual
    geoms use (``contype = conaffinity = 0``: they never collide, and inertia was computed from
    the original meshes when the model was compiled, so physics is unchanged). Vertices are
    snapped to a grid of ``mesh_cell`` metres, each cell's vertices merge into their centroid,
    and triangles that collapse or repeat are dropped. At 4 mm (about 0.6 px at the table, 1 m
    from the agentview camera at 128 px) a task-4 scene keeps ~45% of its triangles.

None of them touches the simulation: states, rewards and success are bit-identical with any
setting (``tests/collect/test_render.py``).
"""
from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass
from typing import Mapping

import numpy as np


@dataclass(frozen=True)
class RenderSettings:
    """``env.render`` of the config (defaults: the schema's)."""

    multisample: int = 0
    frustum_cull: bool = True
    mesh_cell: float = 0.0

    @classmethod
    def from_config(cls, ecfg: Mapping) -> "RenderSettings":
        r = dict(ecfg.get("render") or {})
        return cls(multisample=int(r.get("multisample", cls.multisample)),
                   frustum_cull=bool(r.get("frustum_cull", cls.frustum_cull)),
                   mesh_cell=float(r.get("mesh_cell", cls.mesh_cell)))

    def to_dict(self) -> dict:
        return asdict(self)


# ---------------------------------------------------------------------------------------
# mesh simplification (render only)
# ---------------------------------------------------------------------------------------
def simplify_mesh(vert: np.ndarray, face: np.ndarray, cell: float):
    """Vertex clustering on a ``cell``-metre grid.

    Parameters
    ----------
    vert : (V, 3) float vertex positions (mesh frame, metres).
    face : (F, 3) int vertex indices of the triangles.
    cell : grid spacing in metres (> 0).

    Returns
    -------
    keep : (F',) int indices of the faces that survive (in their original order).
    new_face : (F', 3) int vertex indices of the survivors: each corner points at its cell's
        representative (the lowest vertex index in the cell).
    rep : (C,) int representative vertex of each occupied cell.
    centroid : (C, 3) float64 mean position of each cell's vertices (the representative's new
        position).

    A face survives if its three corners fall in three different cells and no earlier face
    joins the same three cells in the same winding.
    """
    vert = np.asarray(vert, dtype=np.float64)
    face = np.asarray(face, dtype=np.int64)
    keys = np.floor(vert / float(cell)).astype(np.int64)
    _, rep, label = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    label = label.reshape(-1)
    counts = np.bincount(label, minlength=len(rep)).astype(np.float64)
    centroid = np.stack([np.bincount(label, weights=vert[:, k], minlength=len(rep)) for k in range(3)], 1)
    centroid /= counts[:, None]
    c = label[face]                                                     # (F, 3) cell ids
    ok = (c[:, 0] != c[:, 1]) & (c[:, 1] != c[:, 2]) & (c[:, 0] != c[:, 2])
    idx = np.flatnonzero(ok)
    ck = c[idx]
    r = np.argmin(ck, axis=1)                                           # rotate: smallest id first
    rows = np.arange(len(ck))
    canon = np.stack([ck[rows, (r + k) % 3] for k in range(3)], 1)
    _, first = np.unique(canon, axis=0, return_index=True)
    keep = idx[np.sort(first)]
    return keep, rep[c[keep]], rep, centroid


#: simplified meshes by (sha256 of the mesh's vertex and face bytes, cell); the model is
#: recompiled at every hard reset, so each rollout process computes each mesh once
_MESH_CACHE: dict = {}


def visual_only_meshes(m) -> list[int]:
    """Ids of meshes whose every geom has ``contype == conaffinity == 0`` (never collides)."""
    import mujoco

    users: dict = {}
    for g in range(m.ngeom):
        if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
            users.setdefault(int(m.geom_dataid[g]), []).append(g)
    return sorted(i for i, gs in users.items()
                  if all(m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0 for g in gs))


def simplify_model_meshes(m, cell: float) -> dict:
    """Simplify every visual-only mesh of the compiled ``mujoco.MjModel`` ``m`` in place
    (before the render context uploads them). Returns ``{"meshes", "faces_before",
    "faces_after"}``."""
    before = after = 0
    ids = visual_only_meshes(m)
    for i in ids:
        va, nv = int(m.mesh_vertadr[i]), int(m.mesh_vertnum[i])
        fa, nf = int(m.mesh_faceadr[i]), int(m.mesh_facenum[i])
        vert = m.mesh_vert[va:va + nv]
        face = m.mesh_face[fa:fa + nf]
        key = (hashlib.sha256(vert.tobytes() + face.tobytes()).hexdigest(), float(cell))
        hit = _MESH_CACHE.get(key)
        if hit is None:
            hit = _MESH_CACHE[key] = simplify_mesh(vert, face, cell)
        keep, new_face, rep, centroid = hit
        k = len(keep)
        m.mesh_facenormal[fa:fa + k] = m.mesh_facenormal[fa + keep]
        if m.mesh_texcoordnum[i] > 0:
            m.mesh_facetexcoord[fa:fa + k] = m.mesh_facetexcoord[fa + keep]
        m.mesh_face[fa:fa + k] = new_face
        m.mesh_vert[va + rep] = centroid
        m.mesh_facenum[i] = k
        before, after = before + nf, after + k
    return {"meshes": len(ids), "faces_before": before, "faces_after": after}


# ---------------------------------------------------------------------------------------
# frustum culling (exact)
# ---------------------------------------------------------------------------------------
def cull_blockers(m) -> list[str]:
    """Why culling could change the image of model ``m``: shadow-casting lights, reflective
    planes or boxes (MuJoCo renders mirror images of those). Empty list: culling is exact."""
    import mujoco

    why = [f"light {i} casts shadows" for i in range(m.nlight) if m.light_active[i] and m.light_castshadow[i]]
    for g in range(m.ngeom):
        mat = m.geom_matid[g]
        if mat >= 0 and m.mat_reflectance[mat] > 0 and m.geom_type[g] in (mujoco.mjtGeom.mjGEOM_PLANE,
                                                                            mujoco.mjtGeom.mjGEOM_BOX):
            why.append(f"geom {g} reflects")
    return why


class FrustumCuller:
    """Hide, for the duration of each ``render`` call of a robosuite render context, the geoms
    whose bounding sphere lies outside the view pyramid of the camera being rendered.

    Installed on one ``MjRenderContextOffscreen`` (:meth:`install`); hidden geoms are moved to a
    geom group the context does not draw and moved back right after the frame. Geoms with
    ``geom_rbound == 0`` (planes, infinite) are never culled; the near and far planes are not
    used (conservative).
    """

    def __init__(self, m, d, vopt):
        self.m, self.d = m, d
        hidden = [k for k in range(len(vopt.geomgroup)) if not vopt.geomgroup[k]]
        shown = [k for k in range(len(vopt.geomgroup)) if vopt.geomgroup[k]]
        self.hidden_group = hidden[0] if hidden else None
        self.geoms = np.flatnonzero(np.isin(m.geom_group, shown) & (m.geom_rbound > 0))
        self.frames = self.culled = 0

    def outside(self, camera_id: int, width: int, height: int) -> np.ndarray:
        """Ids of the candidate geoms wholly outside camera ``camera_id``'s view pyramid."""
        m, d, g = self.m, self.d, self.geoms
        half_y = np.deg2rad(m.cam_fovy[camera_id]) / 2.0
        half_x = np.arctan(np.tan(half_y) * width / height)
        c = (d.geom_xpos[g] - d.cam_xpos[camera_id]) @ d.cam_xmat[camera_id].reshape(3, 3)
        x, y, z = c[:, 0], c[:, 1], -c[:, 2]           # MuJoCo cameras look along -z, y up
        r = m.geom_rbound[g]
        cy, sy, cx, sx = np.cos(half_y), np.sin(half_y), np.cos(half_x), np.sin(half_x)
        out = ((z < -r) | (y * cy - z * sy > r) | (-y * cy - z * sy > r)
               | (x * cx - z * sx > r) | (-x * cx - z * sx > r))
        return g[out]

    def install(self, ctx) -> bool:
        """Wrap ``ctx.render``; False (nothing installed) if there is no hidden group to use."""
        if self.hidden_group is None:
            return False
        render = self.uncull_render = ctx.render      # kept: tests compare against it
        groups = self.m.geom_group

        def culled_render(width, height, camera_id=None, segmentation=False):
            if camera_id is None or camera_id < 0:
                return render(width, height, camera_id=camera_id, segmentation=segmentation)
            ids = self.outside(camera_id, width, height)
            old = groups[ids].copy()
            groups[ids] = self.hidden_group
            try:
                return render(width, height, camera_id=camera_id, segmentation=segmentation)
            finally:
                groups[ids] = old
                self.frames += 1
                self.culled += len(ids)

        ctx.render = culled_render
        return True
