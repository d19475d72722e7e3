"""Helpers of the glTF tests: write small glTF 2.0 files by hand (JSON + binary), independent of the
reader and writer under test, so each odd case (strides, sparse targets, 8/16-bit indices, skins,
data URIs, external files, VRM extensions, compression flags) can be built exactly."""

from __future__ import annotations

import base64
import json
import struct
from pathlib import Path

import cv2
import numpy as np

_CTYPE = {np.dtype(np.int8): 5120, np.dtype(np.uint8): 5121, np.dtype(np.int16): 5122,
          np.dtype(np.uint16): 5123, np.dtype(np.uint32): 5125, np.dtype(np.float32): 5126}
_TYPE = {1: "SCALAR", 2: "VEC2", 3: "VEC3", 4: "VEC4", 16: "MAT4"}


class GltfBuilder:
    """Accumulates buffer data and a glTF JSON document."""

    def __init__(self):
        self.blob = bytearray()
        self.doc: dict = {"asset": {"version": "2.0"}, "accessors": [], "bufferViews": [], "meshes": [],
                          "nodes": [], "scenes": [{"nodes": []}], "scene": 0}

    def view(self, data: bytes, stride: int | None = None) -> int:
        while len(self.blob) % 4:
            self.blob.append(0)
        bv = {"buffer": 0, "byteOffset": len(self.blob), "byteLength": len(data)}
        if stride:
            bv["byteStride"] = stride
        self.blob.extend(data)
        self.doc["bufferViews"].append(bv)
        return len(self.doc["bufferViews"]) - 1

    def accessor(self, arr, dtype=np.float32, normalized: bool = False, stride_pad: int = 0) -> int:
        """An accessor of ``arr`` (count,) or (count, width); stride_pad adds bytes between elements."""
        a = np.asarray(arr, dtype=dtype)
        a2 = a.reshape(len(a), -1)
        if stride_pad:
            item = a2.dtype.itemsize * a2.shape[1]
            rows = b"".join(r.tobytes() + b"\xee" * stride_pad for r in a2)
            v = self.view(rows, stride=item + stride_pad)
        else:
            v = self.view(a2.tobytes())
        acc = {"bufferView": v, "componentType": _CTYPE[a.dtype], "count": len(a), "type": _TYPE[a2.shape[1]]}
        if normalized:
            acc["normalized"] = True
        if a2.shape[1] == 3 and a.dtype == np.float32:
            acc["min"], acc["max"] = a2.min(axis=0).tolist(), a2.max(axis=0).tolist()
        self.doc["accessors"].append(acc)
        return len(self.doc["accessors"]) - 1

    def sparse(self, count: int, indices, values) -> int:
        """A VEC3 float accessor of ``count`` zeros with ``values`` at ``indices`` (no bufferView)."""
        iv = self.view(np.asarray(indices, np.uint16).tobytes())
        vv = self.view(np.asarray(values, np.float32).tobytes())
        self.doc["accessors"].append({"componentType": 5126, "count": count, "type": "VEC3", "sparse": {
            "count": len(indices), "indices": {"bufferView": iv, "componentType": 5123},
            "values": {"bufferView": vv}}})
        return len(self.doc["accessors"]) - 1

    def image(self, rgb: np.ndarray) -> int:
        ok, png = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
        assert ok
        v = self.view(png.tobytes())
        self.doc.setdefault("images", []).append({"bufferView": v, "mimeType": "image/png"})
        self.doc.setdefault("textures", []).append({"source": len(self.doc["images"]) - 1})
        return len(self.doc["textures"]) - 1

    def material(self, texture: int | None = None, color=(1.0, 1.0, 1.0, 1.0)) -> int:
        pbr = {"baseColorFactor": list(color)}
        if texture is not None:
            pbr["baseColorTexture"] = {"index": texture}
        self.doc.setdefault("materials", []).append({"pbrMetallicRoughness": pbr})
        return len(self.doc["materials"]) - 1

    def primitive(self, positions, faces=None, uv=None, normals=None, targets=(), material=None,
                  index_dtype=np.uint32, mode: int | None = None) -> dict:
        """A primitive dict; targets: accessor indices or (count, 3) arrays of deltas."""
        prim: dict = {"attributes": {"POSITION": self.accessor(positions)}}
        if faces is not None:
            prim["indices"] = self.accessor(np.asarray(faces).reshape(-1), dtype=index_dtype)
        if uv is not None:
            prim["attributes"]["TEXCOORD_0"] = self.accessor(uv)
        if normals is not None:
            prim["attributes"]["NORMAL"] = self.accessor(normals)
        if targets:
            prim["targets"] = [{"POSITION": t if isinstance(t, int) else self.accessor(t)} for t in targets]
        if material is not None:
            prim["material"] = material
        if mode is not None:
            prim["mode"] = mode
        return prim

    def mesh(self, primitives: list[dict], target_names=None, name=None) -> int:
        m: dict = {"primitives": primitives}
        if target_names is not None:
            m["extras"] = {"targetNames": list(target_names)}
        if name:
            m["name"] = name
        self.doc["meshes"].append(m)
        return len(self.doc["meshes"]) - 1

    def node(self, root: bool = True, **fields) -> int:
        self.doc["nodes"].append(dict(fields))
        i = len(self.doc["nodes"]) - 1
        if root:
            self.doc["scenes"][0]["nodes"].append(i)
        return i

    def _json(self, uri: str | None) -> bytes:
        doc = {k: v for k, v in self.doc.items() if v != []}
        doc["buffers"] = [{"byteLength": len(self.blob)}]
        if uri is not None:
            doc["buffers"][0]["uri"] = uri
        return json.dumps(doc).encode()

    def write_glb(self, path: Path) -> Path:
        js = self._json(None)
        js += b" " * (-len(js) % 4)
        blob = bytes(self.blob) + b"\0" * (-len(self.blob) % 4)
        body = struct.pack("<I4s", len(js), b"JSON") + js + struct.pack("<I4s", len(blob), b"BIN\0") + blob
        Path(path).write_bytes(struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body)
        return Path(path)

    def write_gltf(self, path: Path, external: bool = False) -> Path:
        """A .gltf with its buffer as a data URI, or (external) in a .bin file next to it."""
        path = Path(path)
        if external:
            (path.parent / (path.stem + ".bin")).write_bytes(bytes(self.blob))
            path.write_bytes(self._json(path.stem + ".bin"))
        else:
            path.write_bytes(self._json("data:application/octet-stream;base64,"
                                        + base64.b64encode(bytes(self.blob)).decode()))
        return path


def head_like_landmarks(vertices: np.ndarray) -> list[int]:
    """68 vertex indices of a mesh that look like a frontal face to the orientation check: the contour
    ends (0, 16) behind the nose tip (30), the subject's left eye (42-47) on +x."""
    v = np.asarray(vertices)
    out = []
    for p in range(68):
        if p in (0, 16):
            target = np.array([-1.0 if p == 0 else 1.0, 0.0, -1.0])
        elif p == 30:
            target = np.array([0.0, 0.0, 1.0])
        elif 36 <= p <= 41:
            target = np.array([-0.6, 0.5, 0.5])
        elif 42 <= p <= 47:
            target = np.array([0.6, 0.5, 0.5])
        else:
            target = np.array([np.cos(p), np.sin(p) * 0.5, 0.3])
        out.append(int(np.argmin(np.linalg.norm(v / np.abs(v).max() - target, axis=1))))
    return out


def sphere(n_lat: int = 8, n_lon: int = 12, radius: float = 0.1):
    """A UV sphere: vertices (n, 3), faces (f, 3) counter-clockwise from outside, uv (n, 2) as glTF has it."""
    verts, uvs = [], []
    for i in range(n_lat + 1):
        th = np.pi * i / n_lat
        for j in range(n_lon + 1):
            ph = 2 * np.pi * j / n_lon
            s = radius * np.sin(th)
            verts.append([s * np.sin(ph), radius * np.cos(th), s * np.cos(ph)])
            uvs.append([j / n_lon, i / n_lat])
    faces = []
    for i in range(n_lat):
        for j in range(n_lon):
            a, b = i * (n_lon + 1) + j, (i + 1) * (n_lon + 1) + j
            faces += [[a, b, a + 1], [a + 1, b, b + 1]]
    return np.array(verts, np.float32), np.array(faces, np.int64), np.array(uvs, np.float32)
