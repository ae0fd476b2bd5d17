"""Open3D geometry for the studio and the viewer (arrays in, legacy o3d geometry out), and the headless
render of such geometry (the legacy Visualizer, which renders through EGL when there is no display).

Texture coordinates: facefit's materials keep v up (OBJ's convention); Open3D's triangle_uvs have v
down (its OBJ reader flips them), so they are flipped here."""
from __future__ import annotations

import numpy as np


def _o3d():
    import open3d as o3d

    return o3d


def triangle_mesh(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray | None = None,
                  colours: np.ndarray | None = None):
    """A legacy o3d TriangleMesh from vertices (n, 3) float, faces (m, 3) int, optional vertex normals
    (n, 3) and vertex colours (n, 3) in [0, 1] (a mesh without normals gets Open3D's)."""
    o3d = _o3d()
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(vertices, np.float64)),
                                     o3d.utility.Vector3iVector(np.asarray(faces, np.int32)))
    if normals is not None:
        mesh.vertex_normals = o3d.utility.Vector3dVector(np.asarray(normals, np.float64))
        mesh.compute_triangle_normals()  # the legacy renderer lights nothing without them
    else:
        mesh.compute_vertex_normals()
    if colours is not None:
        mesh.vertex_colors = o3d.utility.Vector3dVector(np.clip(np.asarray(colours, np.float64), 0, 1))
    return mesh


def textured_mesh(vertices: np.ndarray, faces: np.ndarray, face_uv: np.ndarray, image: np.ndarray,
                  normals: np.ndarray | None = None, v_down: bool = True):
    """A legacy TriangleMesh with one texture: faces (k, 3), face_uv (k, 3, 2) (v up), image (h, w, 3) uint8.
    v_down: flip v for the legacy Visualizer; the gui's Filament scene takes v up as it is."""
    o3d = _o3d()
    mesh = triangle_mesh(vertices, faces, normals)
    uv = np.asarray(face_uv, np.float64).reshape(-1, 2).copy()
    if v_down:
        uv[:, 1] = 1.0 - uv[:, 1]
    image = np.asarray(image, np.uint8)[..., :3]
    if len(uv) and uv[:, 0].max() > 1.0:
        # faces across the cylinder's seam run past u = 1 (the file formats repeat the image there); the
        # renderers clamp, so the image gets a copy of its first columns on the right and u is rescaled
        w = image.shape[1]
        pad = int(np.ceil((uv[:, 0].max() - 1.0) * w)) + 1
        image = np.concatenate([image, image[:, :pad]], axis=1)
        uv[:, 0] *= w / (w + pad)
    mesh.triangle_uvs = o3d.utility.Vector2dVector(uv)
    mesh.triangle_material_ids = o3d.utility.IntVector(np.zeros(len(faces), np.int32))
    mesh.textures = [o3d.geometry.Image(np.ascontiguousarray(image))]
    return mesh


def head_meshes(vertices: np.ndarray, faces: np.ndarray, materials=None, colour=(0.8, 0.68, 0.6),
                v_down: bool = True) -> list:
    """[(name, TriangleMesh)] of a head: one mesh per material (texture.export.Material: its faces, uv and
    image; the ears keep their own textures) sharing the head's vertex normals, or one mesh in `colour`
    (v_down: textured_mesh's)."""
    from ..mesh import vertex_normals

    N = vertex_normals(vertices, faces)
    if not materials:
        return [("head", triangle_mesh(vertices, faces, N, np.tile(np.asarray(colour[:3], np.float64), (len(vertices), 1))))]
    return [(f"head_{m.name}", textured_mesh(vertices, np.asarray(faces)[m.faces], m.face_uv, m.image, N, v_down))
            for m in materials]


def move_vertices(meshes: list, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Give every mesh of head_meshes new vertices (n, 3) in place (normals recomputed on the whole head)."""
    from ..mesh import vertex_normals

    o3d = _o3d()
    V = o3d.utility.Vector3dVector(np.asarray(vertices, np.float64))
    N = o3d.utility.Vector3dVector(vertex_normals(vertices, faces))
    for _name, mesh in meshes:
        mesh.vertices = V
        mesh.vertex_normals = N
        mesh.compute_triangle_normals()


def spheres(points: np.ndarray, radius: float, colour, resolution: int = 8):
    """One TriangleMesh of a sphere of `radius` at each of points (k, 3), in colour (RGB in [0, 1])."""
    o3d = _o3d()
    unit = o3d.geometry.TriangleMesh.create_sphere(radius=radius, resolution=resolution)
    sv, sf = np.asarray(unit.vertices), np.asarray(unit.triangles)
    P = np.asarray(points, np.float64).reshape(-1, 3)
    V = (P[:, None, :] + sv[None]).reshape(-1, 3)
    F = (sf[None] + (np.arange(len(P)) * len(sv))[:, None, None]).reshape(-1, 3)
    return triangle_mesh(V, F, colours=np.tile(np.asarray(colour[:3], np.float64), (len(V), 1)))


def point_cloud(points: np.ndarray, colours: np.ndarray | None = None, normals: np.ndarray | None = None):
    """A legacy o3d PointCloud of points (n, 3) with optional colours (n, 3) in [0, 1] and normals."""
    o3d = _o3d()
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    if colours is not None:
        pc.colors = o3d.utility.Vector3dVector(np.clip(np.asarray(colours, np.float64), 0, 1))
    if normals is not None:
        pc.normals = o3d.utility.Vector3dVector(np.asarray(normals, np.float64))
    return pc


def camera_pose(centre: np.ndarray, frame: np.ndarray, view: str) -> tuple[np.ndarray, np.ndarray]:
    """(front, up) unit vectors in world coordinates for looking at a head from `view` (render.view_direction's
    names: front, three_quarter, left, ...); frame (3, 3) rows the head frame's x, y, z axes in world
    coordinates (x the subject's left, y up, z forward)."""
    from ..render import view_direction

    d = view_direction(view)
    F = np.asarray(frame, np.float64)
    front = d @ F
    return front / np.linalg.norm(front), F[1] / np.linalg.norm(F[1])


def _private_runtime_dir() -> None:
    """Give the process a private XDG_RUNTIME_DIR when it has none (a root shell, CI): the window
    system libraries print "error: XDG_RUNTIME_DIR is invalid" on a render that works."""
    import atexit
    import os
    import shutil
    import tempfile

    d = os.environ.get("XDG_RUNTIME_DIR")
    if not d or not os.path.isdir(d):
        os.environ["XDG_RUNTIME_DIR"] = tmp = tempfile.mkdtemp(prefix="facefit-xdg-")
        atexit.register(shutil.rmtree, tmp, True)


def render_headless(geometries: list, width: int, height: int, centre: np.ndarray, front: np.ndarray,
                    up: np.ndarray, zoom: float, background=(1.0, 1.0, 1.0), point_size: float = 2.0) -> np.ndarray:
    """(height, width, 3) uint8: the legacy o3d geometries rendered offscreen (the legacy Visualizer
    with visible=False: EGL without a display), the camera at `front` of `centre`, `up` its up."""
    from ..errors import FacefitError

    _private_runtime_dir()
    o3d = _o3d()
    # Open3D logs its EGL fallback and GLFW's "no platform" to stdout, where the command's results go
    level = o3d.utility.get_verbosity_level()
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    vis = o3d.visualization.Visualizer()
    if not vis.create_window(window_name="facefit render", width=int(width), height=int(height), visible=False):
        raise FacefitError("Open3D could not open an offscreen render context (EGL): install libegl1 and "
                           "libgl1-mesa-dri (tools/setup.sh)")
    try:
        for g in geometries:
            vis.add_geometry(g)
        opt = vis.get_render_option()
        opt.background_color = np.asarray(background[:3], np.float64)
        opt.mesh_show_back_face = True
        opt.mesh_shade_option = o3d.visualization.MeshShadeOption.Color  # smooth: the vertex normals
        opt.light_on = True
        opt.point_size = float(point_size)
        ctl = vis.get_view_control()
        ctl.set_lookat(np.asarray(centre, np.float64))
        ctl.set_front(np.asarray(front, np.float64))
        ctl.set_up(np.asarray(up, np.float64))
        ctl.set_zoom(float(zoom))
        vis.poll_events()
        vis.update_renderer()
        img = np.asarray(vis.capture_screen_float_buffer(do_render=True))
    finally:
        vis.destroy_window()
        o3d.utility.set_verbosity_level(level)
    return np.clip(np.round(img * 255), 0, 255).astype(np.uint8)

