"""Offscreen MuJoCo rendering: choosing a working ``MUJOCO_GL`` backend.

MuJoCo picks its OpenGL backend from the ``MUJOCO_GL`` environment variable the first time
a rendering context is made (and PyOpenGL fixes its platform at its first import), so the
choice has to happen before anything renders. On a headless Linux machine the usual choices
are EGL (``libegl1`` and ``libgl1-mesa-dri`` give software rendering through Mesa when there
is no GPU) and OSMesa (``libosmesa6``).
"""

from __future__ import annotations

import os
import sys

import numpy as np

# backend -> Debian/Ubuntu packages that provide it
GL_SYSTEM_PACKAGES = {
    "egl": ("libegl1", "libgl1-mesa-dri"),
    "osmesa": ("libosmesa6",),
    "glfw": ("libglfw3", "a running X server or xvfb"),
}

_PROBED: dict[str, str | None] = {}  # backend -> None if it works, else the error text

# Default to EGL unless the user chose a backend, and only while nothing has fixed the
# OpenGL platform yet: a later change would be silently ignored by PyOpenGL.
if "MUJOCO_GL" not in os.environ and "OpenGL" not in sys.modules:
    os.environ["MUJOCO_GL"] = "egl"
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")


def _probe(backend: str) -> str | None:
    """Renders one tiny frame with ``backend``; returns None on success, else the error."""
    if backend in _PROBED:
        return _PROBED[backend]
    try:
        import mujoco

        model = mujoco.MjModel.from_xml_string(
            "<mujoco><worldbody><geom type='sphere' size='.1'/></worldbody></mujoco>"
        )
        data = mujoco.MjData(model)
        if backend == "egl":
            from mujoco.egl import GLContext
        elif backend == "osmesa":
            from mujoco.osmesa import GLContext
        elif backend == "glfw":
            from mujoco.glfw import GLContext
        else:
            raise ValueError(f"unknown MUJOCO_GL backend {backend!r}")
        ctx = GLContext(8, 8)
        ctx.make_current()
        scene = mujoco.MjvScene(model, maxgeom=10)
        con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjv_updateScene(
            model, data, mujoco.MjvOption(), None, mujoco.MjvCamera(),
            mujoco.mjtCatBit.mjCAT_ALL, scene,
        )
        viewport = mujoco.MjrRect(0, 0, 8, 8)
        mujoco.mjr_render(viewport, scene, con)
        rgb = np.zeros((8, 8, 3), dtype=np.uint8)
        mujoco.mjr_readPixels(rgb, None, viewport, con)
        con.free()
        ctx.free()
        error = None
    except Exception as err:  # any failure means "this backend does not work here"
        error = f"{type(err).__name__}: {err}"
    _PROBED[backend] = error
    return error


def ensure_rendering() -> str:
    """Checks that offscreen MuJoCo rendering works and returns the ``MUJOCO_GL`` backend.

    Returns:
        The working backend name (``"egl"``, ``"osmesa"`` or ``"glfw"``).

    Raises:
        RuntimeError: no backend works; the message names the system packages to install.

    Example:
        >>> backend = ensure_rendering()  # doctest: +SKIP
    """
    backend = os.environ.get("MUJOCO_GL", "egl").lower()
    error = _probe(backend)
    if error is None:
        return backend
    packages = " ".join(GL_SYSTEM_PACKAGES.get(backend, ()))
    raise RuntimeError(
        f"offscreen MuJoCo rendering with MUJOCO_GL={backend!r} failed ({error}). "
        f"Install the system packages it needs (Debian/Ubuntu: apt-get install -y {packages}), "
        "or set MUJOCO_GL to another backend before importing orca_torch "
        "(egl: libegl1 libgl1-mesa-dri; osmesa: libosmesa6), or run without pixels."
    )


def rendering_available() -> tuple[bool, str]:
    """``(True, backend)`` when offscreen rendering works, else ``(False, reason)``."""
    try:
        return True, ensure_rendering()
    except RuntimeError as err:
        return False, str(err)


def camera_is_upside_down(model, data, camera: str) -> bool:
    """Whether ``camera``'s image "up" axis points down in the world.

    Metaworld's corner cameras were declared for a renderer that returned images bottom-up;
    with gymnasium's renderer they come out rotated by 180 degrees, which this detects from
    the camera's orientation so the frame can be turned back (``frame[::-1, ::-1]``).
    """
    import mujoco

    cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    if cam_id < 0:
        return False
    up_world_z = data.cam_xmat[cam_id].reshape(3, 3)[2, 1]  # z of the camera's y axis
    return bool(up_world_z < 0)


#: meshes with more faces than this are simplified by :func:`simplify_meshes`
SIMPLE_MESH_FACES = 800


def simplify_meshes(model, max_faces: int = SIMPLE_MESH_FACES) -> tuple[int, int]:
    """Simplifies, in place, the meshes of ``model`` (a ``mujoco.MjModel``) that have more
    than ``max_faces`` triangles, for cheaper software rendering: vertex clustering on the
    coarsest-needed of a few grids (each vertex snaps to the first vertex of its cell,
    degenerate and repeated triangles dropped) until at most ``max_faces`` remain. Only the
    triangle lists change (their vertex, normal and texture indices); the vertices stay,
    and so do the convex hulls MuJoCo collides meshes by (``mesh_graph``, made when the
    model was compiled), so a simulation is the same bit for bit (tested over scripted
    expert episodes with contacts). Ray casting (``mj_ray``), which reads the triangles, is
    not used by the tasks. At 64 px the frames differ from the full meshes' by a pixel at
    some edges (Metaworld's Sawyer: 68.5k triangles become about 8.8k). Call it before the
    first render (a renderer uploads meshes when it makes its context).

    Returns:
        ``(faces before, faces after)`` over the simplified meshes.
    """
    before = after = 0
    for i in range(model.nmesh):
        nf = int(model.mesh_facenum[i])
        if nf <= max_faces:
            continue
        va, vn, fa = int(model.mesh_vertadr[i]), int(model.mesh_vertnum[i]), int(
            model.mesh_faceadr[i])
        verts = np.asarray(model.mesh_vert[va:va + vn], dtype=np.float64)
        faces = np.array(model.mesh_face[fa:fa + nf])
        lo, span = verts.min(0), np.maximum(verts.max(0) - verts.min(0), 1e-12)
        for res in (32, 24, 16, 12, 10, 8, 6, 5, 4, 3, 2):
            cell = np.minimum((verts - lo) / span * res, res - 1).astype(np.int64)
            key = (cell[:, 0] * res + cell[:, 1]) * res + cell[:, 2]
            _, first, inverse = np.unique(key, return_index=True, return_inverse=True)
            snapped = first[inverse][faces]  # (nf, 3) vertex indices after snapping
            ok = ((snapped[:, 0] != snapped[:, 1]) & (snapped[:, 1] != snapped[:, 2])
                  & (snapped[:, 0] != snapped[:, 2]))
            candidates = np.nonzero(ok)[0]
            _, unique = np.unique(np.sort(snapped[candidates], 1), axis=0, return_index=True)
            keep = candidates[np.sort(unique)]
            if len(keep) <= max_faces:
                break
        k = len(keep)
        model.mesh_face[fa:fa + k] = snapped[keep]
        model.mesh_facenormal[fa:fa + k] = np.array(model.mesh_facenormal[fa:fa + nf])[keep]
        if model.mesh_texcoordnum[i] > 0:
            model.mesh_facetexcoord[fa:fa + k] = np.array(
                model.mesh_facetexcoord[fa:fa + nf])[keep]
        model.mesh_facenum[i] = k
        before, after = before + nf, after + k
    return before, after

