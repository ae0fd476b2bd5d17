"""glTF binary (GLB): a small reader and writer with numpy and json (positions, indices, vertex
colours, uv, one embedded PNG texture, the units in asset.extras).

Own code: Open3D 0.20's GLB writer makes files its own reader rejects, and its reader is slow and
drops per-vertex uv. The 158k-vertex scan as GLB (6.9 MB, `python tools/bench_io.py DB`): read
0.034 s (Open3D 0.47 s; trimesh 0.095 s, uv dropped without a texture; pygltflib parses the file in
0.010 s but leaves decoding the accessors to the caller, which is most of our 0.034 s: not worth a
dependency); write 0.026 s (Open3D 0.045 s; trimesh needs Pillow).
"""
from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np

from .. import __version__
from ..errors import FacefitError
from ..mesh import Mesh
from .images import encode_png
from .units import UNIT_SCALE_MM


class GlbBuffer:
    """The binary chunk of a GLB being built: buffer views and accessors appended in order, then
    `pack(doc)` gives the whole file (header, JSON chunk, BIN chunk). Every facefit GLB writer uses it."""

    def __init__(self) -> None:
        self.blobs: list[bytes] = []
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def add_view(self, data: bytes, target: int | None = None) -> int:
        offset = sum(len(b) for b in self.blobs)
        self.blobs.append(data + b"\0" * (-len(data) % 4))
        view = {"buffer": 0, "byteOffset": offset, "byteLength": len(data)}
        if target:
            view["target"] = target
        self.views.append(view)
        return len(self.views) - 1

    def add_accessor(self, arr: np.ndarray, ctype: int, kind: str, target: int, bounds: bool = False) -> int:
        acc = {"bufferView": self.add_view(arr.tobytes(), target), "componentType": ctype, "count": len(arr),
               "type": kind}
        if bounds:
            acc["min"], acc["max"] = arr.min(0).tolist(), arr.max(0).tolist()
        self.accessors.append(acc)
        return len(self.accessors) - 1

    def pack(self, doc: dict) -> bytes:
        """The GLB file of glTF document `doc` (its accessors, bufferViews and buffers are set here)."""
        binary = b"".join(self.blobs)
        doc = {**doc, "accessors": self.accessors, "bufferViews": self.views, "buffers": [{"byteLength": len(binary)}]}
        js = json.dumps(doc, separators=(",", ":")).encode()
        js += b" " * (-len(js) % 4)
        total = 12 + 8 + len(js) + 8 + len(binary)
        return (struct.pack("<III", 0x46546C67, 2, total) + struct.pack("<II", len(js), 0x4E4F534A) + js
                + struct.pack("<II", len(binary), 0x004E4942) + binary)


def glb_bytes(mesh: Mesh, units: str) -> bytes:
    """A glTF 2.0 binary: float32 positions, uint32 indices, COLOR_0, TEXCOORD_0 and the embedded PNG.

    (Open3D 0.20 writes GLB files its own reader rejects, so facefit writes them itself.)
    """
    buf = GlbBuffer()
    add_view, add_accessor = buf.add_view, buf.add_accessor
    attrs = {"POSITION": add_accessor(mesh.vertices.astype("<f4"), 5126, "VEC3", 34962, bounds=True)}
    if mesh.vertex_colors is not None:
        attrs["COLOR_0"] = add_accessor(np.clip(mesh.vertex_colors, 0, 1).astype("<f4"), 5126, "VEC3", 34962)
    if mesh.uv is not None:
        tc = np.column_stack([mesh.uv[:, 0], 1.0 - mesh.uv[:, 1]]).astype("<f4")  # glTF: v down
        attrs["TEXCOORD_0"] = add_accessor(tc, 5126, "VEC2", 34962)
    prim = {"attributes": attrs, "mode": 4 if len(mesh.faces) else 0}
    if len(mesh.faces):
        prim["indices"] = add_accessor(mesh.faces.astype("<u4").ravel(), 5125, "SCALAR", 34963)
    doc = {
        "asset": {"version": "2.0", "generator": f"facefit {__version__}", "extras": {"units": units}},
        "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}], "meshes": [{"primitives": [prim]}],
    }
    if mesh.uv is not None and mesh.texture is not None and len(mesh.faces):
        img_view = add_view(encode_png(mesh.texture))
        doc["images"] = [{"bufferView": img_view, "mimeType": "image/png"}]
        doc["samplers"] = [{"magFilter": 9729, "minFilter": 9729}]
        doc["textures"] = [{"source": 0, "sampler": 0}]
        doc["materials"] = [{"pbrMetallicRoughness": {"baseColorTexture": {"index": 0}, "metallicFactor": 0.0}}]
        prim["material"] = 0
    return buf.pack(doc)


_GLTF_DTYPES = {5120: "i1", 5121: "u1", 5122: "<i2", 5123: "<u2", 5125: "<u4", 5126: "<f4"}


_GLTF_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}


def read_glb(path: Path) -> tuple[Mesh, dict] | None:
    """A GLB of untransformed triangle primitives (what facefit writes) with numpy; None when the
    file uses what this reader does not (node transforms, strides, sparse accessors): Open3D reads it."""

    data = path.read_bytes()
    if len(data) < 20 or data[:4] != b"glTF":
        raise FacefitError(f"{path} is not a GLB file (no glTF header): check or re-export it")
    n_js = struct.unpack("<I", data[12:16])[0]
    doc = json.loads(data[20:20 + n_js])
    bin_start = 20 + n_js + 8
    binary = data[bin_start:]
    if any(k in node for node in doc.get("nodes", []) for k in ("matrix", "translation", "rotation", "scale")):
        return None

    def accessor(i: int) -> np.ndarray:
        acc = doc["accessors"][i]
        view = doc["bufferViews"][acc["bufferView"]]
        if "sparse" in acc or view.get("byteStride") or view.get("buffer", 0) != 0:
            raise LookupError
        width = _GLTF_WIDTH[acc["type"]]
        dt = np.dtype(_GLTF_DTYPES[acc["componentType"]])
        start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
        arr = np.frombuffer(binary, dtype=dt, count=acc["count"] * width, offset=start).reshape(-1, width)
        if acc.get("normalized") and dt.kind == "u":
            arr = arr / float(np.iinfo(dt).max)
        return arr

    try:
        parts = []
        for m in doc.get("meshes", []):
            for prim in m["primitives"]:
                if prim.get("mode", 4) != 4:
                    return None
                a = prim["attributes"]
                v = accessor(a["POSITION"]).astype(np.float64)
                f = accessor(prim["indices"]).reshape(-1, 3).astype(np.int64) if "indices" in prim else np.arange(len(v)).reshape(-1, 3)
                col = accessor(a["COLOR_0"])[:, :3].astype(np.float64) if "COLOR_0" in a else None
                uv = accessor(a["TEXCOORD_0"]).astype(np.float64) if "TEXCOORD_0" in a else None
                if uv is not None:
                    uv = np.column_stack([uv[:, 0], 1.0 - uv[:, 1]])
                parts.append((v, f, col, uv, prim.get("material")))
    except (LookupError, KeyError):
        return None
    if not parts:
        raise FacefitError(f"{path} has no meshes: check or re-export it")
    offsets = np.cumsum([0] + [len(p[0]) for p in parts])
    V = np.concatenate([p[0] for p in parts])
    F = np.concatenate([p[1] + o for p, o in zip(parts, offsets)])
    col = np.concatenate([p[2] for p in parts]) if all(p[2] is not None for p in parts) else None
    uv = np.concatenate([p[3] for p in parts]) if all(p[3] is not None for p in parts) else None
    texture = None
    mat = parts[0][4]
    if uv is not None and mat is not None:
        try:
            tex_i = doc["materials"][mat]["pbrMetallicRoughness"]["baseColorTexture"]["index"]
            img = doc["images"][doc["textures"][tex_i]["source"]]
            view = doc["bufferViews"][img["bufferView"]]
            import cv2

            raw = np.frombuffer(binary, np.uint8, count=view["byteLength"], offset=view.get("byteOffset", 0))
            bgr = cv2.imdecode(raw, cv2.IMREAD_COLOR)
            texture = None if bgr is None else np.ascontiguousarray(bgr[..., ::-1])
        except (KeyError, IndexError):
            texture = None
    units = doc.get("asset", {}).get("extras", {}).get("units")
    meta = {"format": "glb", "units": units if units in UNIT_SCALE_MM else None, "warnings": []}
    return Mesh(V, F, uv=uv, vertex_colors=col, texture=texture), meta


def glb_units(path: Path) -> str | None:
    """The units a facefit-written GLB declares in asset.extras, or None."""

    with open(path, "rb") as fh:
        head = fh.read(20)
        if len(head) < 20 or head[:4] != b"glTF":
            return None
        n = struct.unpack("<I", head[12:16])[0]
        try:
            doc = json.loads(fh.read(n))
        except ValueError:
            return None
    units = doc.get("asset", {}).get("extras", {}).get("units")
    return units if units in UNIT_SCALE_MM else None
