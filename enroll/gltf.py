"""glTF 2.0 and VRM avatars: read a user's avatar (meshes, textures, morph targets) into a studio-style head
whose action units are made from its morph targets, and write the built-in avatars as ``.glb`` files.

Files are parsed with pygltflib (the JSON, GLB chunks and extension dictionaries); buffers, accessors,
skins and images are decoded here with numpy and OpenCV. Every mesh primitive of the default scene is
merged into one triangle mesh in scene coordinates (skinned meshes in the pose their joints hold), all
base-colour textures into one atlas. The action units are realised by name through
enroll.blendshapes (the unit's own name, ARKit-52, VRM 1.0 and VRM 0.x presets) or by a user
mapping file (see :func:`read_mapping`). The 68 iBUG landmarks come from the mapping file, from the
``facecast`` extras that :func:`write_gltf` writes, or from a real-face localiser on a frontal picture
of the avatar. Triangles of MASK/BLEND materials that are transparent at their centre are left out (the
renderer draws opaque). The head is then cut to the part around the face
(``crop``) and moved into the head frame the renderer expects (face towards +z, origin behind the face).
"""

from __future__ import annotations

import base64
import json
import os
import re
import urllib.parse
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from facecast import atomic
from facecast.errors import DataError, UsageError

GLTF_SUFFIXES = (".glb", ".gltf", ".vrm")
COMPRESSION_EXTENSIONS = {
    "KHR_draco_mesh_compression": "Draco mesh compression",
    "EXT_meshopt_compression": "meshopt compression",
    "KHR_meshopt_compression": "meshopt compression",
    "KHR_texture_basisu": "KTX2 (Basis Universal) textures",
}
# Required extensions that change nothing this reader needs (quantised attributes are read as normalised
# integers; texture transforms and material models are ignored: the avatar is drawn with its base colour).
SUPPORTED_REQUIRED = {"KHR_mesh_quantization", "KHR_texture_transform", "KHR_materials_unlit",
                      "KHR_materials_emissive_strength", "KHR_materials_pbrSpecularGlossiness"}
EXTRAS_KEY = "facecast"
DEFAULT_CROP = 2.5
"""Keep the triangles within this many face sizes (the landmarks' larger extent) of the face centre."""
MAX_ATLAS = 4096
# The head frame of the studio avatars, in units of the eye distance: the landmarks' centroid sits a
# little below the eyes and in front of the origin, so head rotations turn about the middle of the head.
_CENTROID_IN_D_EYE = np.array([0.0, -0.25, 1.15])

_COMPONENTS = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32,
               5126: np.float32}
_NORMALISE = {5120: 127.0, 5121: 255.0, 5122: 32767.0, 5123: 65535.0}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}


class GltfError(DataError):
    """A glTF or VRM file facecast cannot use; the message says why and what to do."""


class CompressedGltfError(GltfError):
    """A glTF file that uses Draco, meshopt or KTX2 compression."""


# ------------------------------------------------------------------------------------------ the scene
@dataclass(frozen=True, eq=False)
class MorphTarget:
    """One morph target of one glTF mesh. deltas: (n_vertices, 3) float64 over the whole merged mesh
    (zero outside the mesh's primitives); mesh, index: where it sits in the file."""

    name: str
    mesh: int
    index: int
    deltas: np.ndarray


@dataclass(frozen=True, eq=False)
class GltfScene:
    """A glTF file's default scene merged into one textured triangle mesh.

    vertices: (n_vertices, 3) float64 scene coordinates (metres, +y up); faces: (n_faces, 3) int64;
    uv: (n_vertices, 2) float32 facecast convention (v = 1 at the texture's top row); texture: (h, w, 3)
    uint8 atlas; normals: (n_vertices, 3) float64 unit normals of the file, NaN rows where a primitive has
    none (facecast recomputes normals as the mesh moves; the file's only tell which seam copies share one);
    targets: the morph targets; expressions: VRM expression name -> ((target index, weight), ...);
    vrm: "0.x", "1.0" or None; landmarks: (vertex triples (68, 3) int64, barycentric (68, 3) float64)
    from the facecast extras, or None; notes: what was skipped.
    """

    source: str
    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    texture: np.ndarray
    normals: np.ndarray
    targets: tuple[MorphTarget, ...]
    expressions: dict[str, tuple[tuple[int, float], ...]]
    vrm: str | None
    landmarks: tuple[np.ndarray, np.ndarray] | None
    notes: tuple[str, ...] = ()


def _fail(source: str, why: str) -> GltfError:
    return GltfError(f"{source}: {why}")


def _load(path: Path):
    import pygltflib

    source = str(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise UsageError(f"avatar file {path} does not exist") from None
    except OSError as exc:
        raise _fail(source, f"cannot be read ({exc.strerror})") from None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            if data[:4] == b"glTF":
                gltf = pygltflib.GLTF2.load_from_bytes(data)
                blob = gltf.binary_blob() if gltf is not None else None
            else:
                gltf = pygltflib.GLTF2.gltf_from_json(data.decode("utf-8"))
                blob = None
    except Exception as exc:  # the parser's errors are of every kind; all mean a broken file
        raise _fail(source, f"is not a readable glTF 2.0 file ({type(exc).__name__}: {exc}); export it "
                            "again as glTF 2.0 (.glb or .gltf) or VRM") from None
    if gltf is None:
        raise _fail(source, "is a GLB file without a JSON chunk; export it again")
    version = str(getattr(gltf.asset, "version", "") or "")
    if not version.startswith("2."):
        raise _fail(source, f"is glTF version {version or 'unknown'}; facecast reads glTF 2.0, re-export it")
    return gltf, blob


def _compressed(source: str, extensions) -> None:
    found = sorted({COMPRESSION_EXTENSIONS[e] for e in extensions if e in COMPRESSION_EXTENSIONS})
    if found:
        raise CompressedGltfError(
            f"{source} uses {' and '.join(found)}, which facecast does not decode; export it again without "
            "compression (uncompressed meshes, PNG or JPEG textures), e.g. untick compression in your "
            "exporter's glTF options")


def check_extensions(gltf, source: str) -> None:
    """Refuse compressed files and required extensions this reader does not know."""
    _compressed(source, set(gltf.extensionsUsed or ()) | set(gltf.extensionsRequired or ()))
    unknown = sorted(set(gltf.extensionsRequired or ()) - SUPPORTED_REQUIRED)
    if unknown:
        raise _fail(source, f"requires the glTF extension(s) {', '.join(unknown)}, which facecast does not "
                            "support; export it again without them")


def _buffers(gltf, blob: bytes | None, base: Path, source: str) -> list[bytes]:
    out = []
    for i, b in enumerate(gltf.buffers):
        uri = b.uri
        if uri is None:
            if blob is None:
                raise _fail(source, f"buffer {i} has no uri and there is no GLB binary chunk")
            data = bytes(blob)
        elif uri.startswith("data:"):
            head, _, payload = uri.partition(",")
            if not head.endswith(";base64"):
                raise _fail(source, f"buffer {i} is a data URI that is not base64")
            try:
                data = base64.b64decode(payload, validate=False)
            except ValueError:
                raise _fail(source, f"buffer {i} has a broken base64 data URI") from None
        else:
            data = _external(base, uri, source, f"buffer {i}")
        if b.byteLength is not None and len(data) < int(b.byteLength):
            raise _fail(source, f"buffer {i} has {len(data)} bytes, the file says {b.byteLength}; the file "
                                "is truncated or its .bin file is the wrong one")
        out.append(data)
    return out


def _external(base: Path, uri: str, source: str, what: str) -> bytes:
    if re.match(r"^[A-Za-z][A-Za-z0-9+.-]*://", uri):
        raise _fail(source, f"{what} refers to {uri}; download it and save the avatar as one .glb file")
    path = base / urllib.parse.unquote(uri)
    try:
        return path.read_bytes()
    except OSError:
        raise _fail(source, f"{what} refers to the file {path.name}, which cannot be read; keep the .gltf "
                            "file next to its .bin and image files, or export one .glb file") from None


def _view(gltf, buffers: list[bytes], index: int, source: str) -> tuple[bytes, int, int, int | None]:
    """(buffer data, start, length, stride) of buffer view ``index``."""
    try:
        bv = gltf.bufferViews[index]
        data = buffers[bv.buffer]
    except (IndexError, TypeError):
        raise _fail(source, f"refers to buffer view {index}, which does not exist") from None
    _compressed(source, bv.extensions or {})
    start, length = int(bv.byteOffset or 0), int(bv.byteLength or 0)
    if start + length > len(data):
        raise _fail(source, f"buffer view {index} runs past the end of its buffer; the file is truncated")
    return data, start, length, (int(bv.byteStride) if bv.byteStride else None)


def _strided(gltf, buffers, view: int, offset: int, count: int, dtype, width: int, source: str) -> np.ndarray:
    data, start, length, stride = _view(gltf, buffers, view, source)
    item = np.dtype(dtype).itemsize * width
    stride = stride or item
    need = offset + (stride * (count - 1) + item if count else 0)
    if need > length:
        raise _fail(source, f"an accessor needs {need} bytes of buffer view {view}, which has {length}")
    if count == 0:
        return np.zeros((0, width), dtype)
    arr = np.ndarray((count, width), dtype=np.dtype(dtype).newbyteorder("<"), buffer=data,
                     offset=start + offset, strides=(stride, np.dtype(dtype).itemsize))
    return np.array(arr)


def accessor(gltf, buffers: list[bytes], index: int, source: str, as_float: bool = True) -> np.ndarray:
    """Accessor ``index`` -> (count, width) float64 (normalised integers scaled) or its integer type."""
    try:
        acc = gltf.accessors[int(index)]
    except (IndexError, TypeError, ValueError):
        raise _fail(source, f"refers to accessor {index}, which does not exist") from None
    ctype, width, count = acc.componentType, _WIDTH.get(acc.type), int(acc.count or 0)
    if ctype not in _COMPONENTS or width is None:
        raise _fail(source, f"accessor {index} has component type {ctype} / type {acc.type}, not glTF 2.0")
    dtype = _COMPONENTS[ctype]
    if acc.bufferView is None:
        out = np.zeros((count, width), dtype)
    else:
        out = _strided(gltf, buffers, acc.bufferView, int(acc.byteOffset or 0), count, dtype, width, source)
    sp = acc.sparse
    if sp is not None and sp.count:
        ic = sp.indices.componentType
        if ic not in (5121, 5123, 5125):
            raise _fail(source, f"accessor {index} has sparse indices of type {ic}")
        idx = _strided(gltf, buffers, sp.indices.bufferView, int(sp.indices.byteOffset or 0), int(sp.count),
                       _COMPONENTS[ic], 1, source)[:, 0].astype(np.int64)
        vals = _strided(gltf, buffers, sp.values.bufferView, int(sp.values.byteOffset or 0), int(sp.count),
                        dtype, width, source)
        if idx.size and (idx.min() < 0 or idx.max() >= count):
            raise _fail(source, f"accessor {index} has sparse indices out of range")
        out[idx] = vals
    if not as_float:
        return out
    if acc.normalized and ctype in _NORMALISE:
        res = np.maximum(out.astype(np.float64) / _NORMALISE[ctype], -1.0)
    else:
        res = out.astype(np.float64)
    if not np.all(np.isfinite(res)):
        raise _fail(source, f"accessor {index} holds non-finite numbers")
    return res


# --------------------------------------------------------------------------------------- the node tree
def _quat_matrix(q) -> np.ndarray:
    x, y, z, w = (float(c) for c in q)
    n = np.sqrt(x * x + y * y + z * z + w * w) or 1.0
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _local(node) -> np.ndarray:
    if node.matrix:
        return np.asarray(node.matrix, dtype=np.float64).reshape(4, 4).T  # glTF matrices are column-major
    M = np.eye(4)
    s = np.asarray(node.scale if node.scale is not None else (1, 1, 1), dtype=np.float64)
    M[:3, :3] = (_quat_matrix(node.rotation) if node.rotation is not None else np.eye(3)) * s
    if node.translation is not None:
        M[:3, 3] = np.asarray(node.translation, dtype=np.float64)
    return M


def _world_matrices(gltf, source: str) -> list[np.ndarray]:
    n = len(gltf.nodes)
    parent = [-1] * n
    for i, node in enumerate(gltf.nodes):
        for c in node.children or ():
            if not 0 <= c < n or parent[c] != -1:
                raise _fail(source, f"node {i} has a bad child {c} (the node tree must be a tree)")
            parent[c] = i
    world: list[np.ndarray | None] = [None] * n

    def get(i: int, depth: int = 0) -> np.ndarray:
        if depth > n:
            raise _fail(source, "the node tree has a cycle")
        if world[i] is None:
            local = _local(gltf.nodes[i])
            world[i] = local if parent[i] < 0 else get(parent[i], depth + 1) @ local
        return world[i]

    return [get(i) for i in range(n)]


def _scene_nodes(gltf) -> list[int]:
    """The nodes of the default scene (all root nodes when the file has no scene), depth first."""
    if gltf.scenes:
        s = gltf.scene if gltf.scene is not None else 0
        roots = list(gltf.scenes[s].nodes or ()) if 0 <= s < len(gltf.scenes) else []
    else:
        children = {c for node in gltf.nodes for c in (node.children or ())}
        roots = [i for i in range(len(gltf.nodes)) if i not in children]
    out, stack = [], list(reversed(roots))
    seen = set()
    while stack:
        i = stack.pop()
        if i in seen or not 0 <= i < len(gltf.nodes):
            continue
        seen.add(i)
        out.append(i)
        stack.extend(reversed(gltf.nodes[i].children or ()))
    return out


def _attr(attrs, name: str):
    return attrs.get(name) if isinstance(attrs, Mapping) else getattr(attrs, name, None)


def _skin_matrices(gltf, buffers, node, prim, world, count: int, source: str) -> np.ndarray:
    """Per-vertex skinning matrices (count, 4, 4): the weighted sum of joint world x inverse bind."""
    skin = gltf.skins[node.skin]
    joints = list(skin.joints or ())
    if skin.inverseBindMatrices is not None:
        ibm = accessor(gltf, buffers, skin.inverseBindMatrices, source).reshape(-1, 4, 4).transpose(0, 2, 1)
    else:
        ibm = np.repeat(np.eye(4)[None], len(joints), axis=0)
    if len(ibm) < len(joints):
        raise _fail(source, f"skin {node.skin} has fewer inverse bind matrices than joints")
    J = np.stack([world[j] @ ibm[k] for k, j in enumerate(joints)]) if joints else np.eye(4)[None]
    M = np.zeros((count, 4, 4))
    total = np.zeros(count)
    s = 0
    while (ja := _attr(prim.attributes, f"JOINTS_{s}")) is not None and (
            wa := _attr(prim.attributes, f"WEIGHTS_{s}")) is not None:
        ji = accessor(gltf, buffers, ja, source, as_float=False)
        wi = accessor(gltf, buffers, wa, source)
        if ji.shape != (count, 4) or wi.shape != (count, 4):
            raise _fail(source, f"JOINTS_{s} / WEIGHTS_{s} must be 4 per vertex")
        if ji.size and (ji.min() < 0 or ji.max() >= len(J)):
            raise _fail(source, f"JOINTS_{s} refers to a joint the skin does not have")
        M += np.einsum("vk,vkij->vij", wi, J[ji.astype(np.int64)])
        total += wi.sum(axis=1)
        s += 1
    bare = total <= 1e-9
    M[bare] = np.eye(4)
    M[~bare] /= total[~bare, None, None]
    return M


def _triangles(prim, count: int, gltf, buffers, source: str) -> np.ndarray | None:
    mode = 4 if prim.mode is None else int(prim.mode)
    if prim.indices is not None:
        idx = accessor(gltf, buffers, prim.indices, source, as_float=False)[:, 0].astype(np.int64)
    else:
        idx = np.arange(count, dtype=np.int64)
    if idx.size and (idx.min() < 0 or idx.max() >= count):
        raise _fail(source, "a primitive's indices refer to vertices it does not have")
    if mode == 4:
        return idx[: len(idx) // 3 * 3].reshape(-1, 3)
    if mode == 5:  # strip: every other triangle flips its winding
        t = np.arange(max(len(idx) - 2, 0))
        tri = np.stack([idx[t], idx[t + 1], idx[t + 2]], axis=1)
        tri[1::2] = tri[1::2][:, [1, 0, 2]]
        return tri
    if mode == 6:
        t = np.arange(1, max(len(idx) - 1, 1))
        return np.stack([np.full(len(t), idx[0]), idx[t], idx[t + 1]], axis=1) if len(idx) >= 3 else None
    return None


# ------------------------------------------------------------------------------------------- textures
def _decode_image(data: bytes, source: str, what: str) -> np.ndarray:
    """Image file bytes -> (h, w, 4) uint8 RGBA (alpha 255 where the file has none)."""
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise _fail(source, f"{what} cannot be decoded; use PNG or JPEG textures")
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2RGBA)
    elif img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGBA)
    else:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGBA)
    return np.ascontiguousarray(img)


def _image(gltf, buffers, base: Path, index: int, source: str, cache: dict) -> np.ndarray:
    if index in cache:
        return cache[index]
    try:
        im = gltf.images[index]
    except (IndexError, TypeError):
        raise _fail(source, f"refers to image {index}, which does not exist") from None
    what = f"image {index}" + (f" ({im.name})" if im.name else "")
    if im.bufferView is not None:
        data, start, length, _ = _view(gltf, buffers, im.bufferView, source)
        raw = data[start:start + length]
    elif im.uri and im.uri.startswith("data:"):
        raw = base64.b64decode(im.uri.partition(",")[2])
    elif im.uri:
        raw = _external(base, im.uri, source, what)
    else:
        raise _fail(source, f"{what} has neither a uri nor a buffer view")
    if im.mimeType == "image/ktx2":
        raise CompressedGltfError(f"{source}: {what} is a KTX2 texture, which facecast does not decode; "
                                  "export the avatar with PNG or JPEG textures")
    cache[index] = _decode_image(raw, source, what)
    return cache[index]


@dataclass(frozen=True, eq=False)
class _Tile:
    """A material's base colour: key (image index, rgb factor); rgb (h, w, 3) uint8; uv_set; alpha
    (h, w) float in [0, 1] and cutoff for a MASK or BLEND material (None for OPAQUE)."""

    key: tuple
    rgb: np.ndarray
    uv_set: int
    alpha: np.ndarray | None
    cutoff: float | None


def _material_tile(gltf, buffers, base, material: int | None, source: str, cache: dict) -> _Tile:
    factor = (1.0, 1.0, 1.0, 1.0)
    tex_index, uv_set, cutoff = None, 0, None
    if material is not None and 0 <= material < len(gltf.materials):
        mat = gltf.materials[material]
        if mat.alphaMode in ("MASK", "BLEND"):
            given = mat.alphaCutoff if mat.alphaMode == "MASK" else None
            cutoff = 0.5 if given is None else float(given)
        pbr = mat.pbrMetallicRoughness
        if pbr is not None:
            if pbr.baseColorFactor:
                factor = tuple(float(np.clip(c, 0, 1)) for c in (list(pbr.baseColorFactor) + [1.0] * 4)[:4])
            if pbr.baseColorTexture is not None and pbr.baseColorTexture.index is not None:
                t = pbr.baseColorTexture.index
                if not 0 <= t < len(gltf.textures):
                    raise _fail(source, f"material {material} uses texture {t}, which does not exist")
                tex = gltf.textures[t]
                src = tex.source
                if src is None and tex.extensions:
                    if "KHR_texture_basisu" in tex.extensions:
                        raise CompressedGltfError(f"{source}: texture {t} is KTX2, which facecast does not "
                                                  "decode; export the avatar with PNG or JPEG textures")
                    src = next((e.get("source") for e in tex.extensions.values()
                                if isinstance(e, Mapping) and "source" in e), None)
                if src is not None:
                    tex_index, uv_set = int(src), int(pbr.baseColorTexture.texCoord or 0)
    key = (tex_index, factor[:3])
    if tex_index is None:
        rgb = np.empty((8, 8, 3), np.uint8)
        rgb[:] = np.round(np.asarray(factor[:3]) * 255).astype(np.uint8)
        alpha = np.full((8, 8), factor[3])
    else:
        img = _image(gltf, buffers, base, tex_index, source, cache)
        rgb = img[..., :3] if factor[:3] == (1.0, 1.0, 1.0) else np.round(
            img[..., :3] * np.asarray(factor[:3])).astype(np.uint8)
        alpha = img[..., 3] / 255.0 * factor[3]
    return _Tile(key=key, rgb=np.ascontiguousarray(rgb), uv_set=uv_set,
                 alpha=alpha if cutoff is not None else None, cutoff=cutoff)


def _transparent(tile: _Tile, uv: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """(n_tri,) bool: triangles of a MASK/BLEND material whose texture is transparent at their centre
    (drawn opaque they would cover the face with the texture's hidden colour)."""
    if tile.alpha is None:
        return np.zeros(len(tri), bool)
    c = np.mod(uv[tri].mean(axis=1), 1.0)
    h, w = tile.alpha.shape
    a = tile.alpha[np.clip(((1.0 - c[:, 1]) * (h - 1)).round().astype(int), 0, h - 1),
                   np.clip((c[:, 0] * (w - 1)).round().astype(int), 0, w - 1)]
    return a < tile.cutoff


def _atlas(tiles: list[np.ndarray], tile_of_vertex: np.ndarray,
           uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pack the tiles into one texture and map each vertex's tile-local uv into it."""
    uv = np.where((uv < 0) | (uv > 1), np.mod(uv, 1.0), uv)
    if len(tiles) == 1:
        tex = tiles[0]
        if max(tex.shape[:2]) > MAX_ATLAS:
            f = MAX_ATLAS / max(tex.shape[:2])
            tex = cv2.resize(tex, (max(1, int(tex.shape[1] * f)), max(1, int(tex.shape[0] * f))),
                             interpolation=cv2.INTER_AREA)
        return np.ascontiguousarray(tex), uv.astype(np.float32)
    cols = int(np.ceil(np.sqrt(len(tiles))))
    rows = int(np.ceil(len(tiles) / cols))
    size = int(min(1024, MAX_ATLAS // cols, max(max(t.shape[:2]) for t in tiles)))
    atlas = np.zeros((rows * size, cols * size, 3), np.uint8)
    for i, t in enumerate(tiles):
        r, c = divmod(i, cols)
        atlas[r * size:(r + 1) * size, c * size:(c + 1) * size] = cv2.resize(
            t, (size, size), interpolation=cv2.INTER_AREA if max(t.shape[:2]) > size else cv2.INTER_LINEAR)
    inset = 0.5 / size  # half a texel: bilinear filtering stays inside the tile
    r, c = np.divmod(tile_of_vertex, cols)
    u = (c + inset + uv[:, 0] * (1 - 2 * inset)) / cols
    y = (r + inset + (1.0 - uv[:, 1]) * (1 - 2 * inset)) / rows  # from the top
    return atlas, np.stack([u, 1.0 - y], axis=1).astype(np.float32)


# ------------------------------------------------------------------------------------------ VRM
def _vrm(gltf, targets: list[MorphTarget], source: str):
    """(version, VRM expression name -> ((target index, weight), ...))."""
    ext = gltf.extensions or {}
    by_id = {(t.mesh, t.index): i for i, t in enumerate(targets)}
    out: dict[str, tuple[tuple[int, float], ...]] = {}

    def add(name, binds):
        if name:
            out[str(name)] = tuple((by_id[(m, i)], float(w)) for m, i, w in binds if (m, i) in by_id)

    try:
        if "VRMC_vrm" in ext:
            node_mesh = {i: n.mesh for i, n in enumerate(gltf.nodes)}
            exprs = ext["VRMC_vrm"].get("expressions", {}) or {}
            for group in ("preset", "custom"):
                for name, e in (exprs.get(group) or {}).items():
                    add(name, [(node_mesh.get(int(b["node"])), int(b["index"]), float(b.get("weight", 1.0)))
                               for b in (e.get("morphTargetBinds") or ())])
            return "1.0", out
        if "VRM" in ext:
            groups = (ext["VRM"].get("blendShapeMaster") or {}).get("blendShapeGroups") or ()
            for g in groups:
                binds = [(int(b["mesh"]), int(b["index"]), float(b.get("weight", 100.0)) / 100.0)
                         for b in (g.get("binds") or ())]
                preset = g.get("presetName")
                if preset and preset != "unknown":
                    add(preset, binds)
                add(g.get("name"), binds)
            return "0.x", out
    except (AttributeError, KeyError, TypeError, ValueError) as exc:
        raise _fail(source, f"has a malformed VRM expression list ({type(exc).__name__}: {exc}); export "
                            "it again from your VRM tool") from None
    return None, out


def _extras_landmarks(gltf, offsets: dict[tuple[int, int], int], source: str):
    ex = (gltf.extras or {}).get(EXTRAS_KEY) if isinstance(gltf.extras, Mapping) else None
    if not isinstance(ex, Mapping) or "landmarks" not in ex:
        return None
    lm = ex["landmarks"]
    try:
        off = offsets[(int(lm.get("mesh", 0)), int(lm.get("primitive", 0)))]
        tri = np.asarray(lm["vertices"], dtype=np.int64) + off
        bary = np.asarray(lm["bary"], dtype=np.float64)
    except (KeyError, TypeError, ValueError):
        raise _fail(source, "has broken facecast landmark extras; remove them or give landmarks in the "
                            "mapping file") from None
    if tri.shape != (68, 3) or bary.shape != (68, 3):
        raise _fail(source, "facecast landmark extras must hold 68 vertex triples and 68 weights")
    return tri, bary


def read_gltf(path: str | os.PathLike) -> GltfScene:
    """Read a .glb, .gltf or .vrm file into one merged mesh with its morph targets (see GltfScene)."""
    path = Path(path)
    source = str(path)
    gltf, blob = _load(path)
    check_extensions(gltf, source)
    buffers = _buffers(gltf, blob, path.parent, source)
    world = _world_matrices(gltf, source)
    notes: list[str] = []
    verts, faces, uvs, tiles_of, normals = [], [], [], [], []
    tile_keys: dict = {}
    tiles: list[np.ndarray] = []
    image_cache: dict = {}
    deltas: dict[tuple[int, int], list[tuple[int, np.ndarray]]] = {}
    names: dict[tuple[int, int], str] = {}
    offsets: dict[tuple[int, int], int] = {}
    n = 0
    for ni in _scene_nodes(gltf):
        node = gltf.nodes[ni]
        if node.mesh is None:
            continue
        if not 0 <= node.mesh < len(gltf.meshes):
            raise _fail(source, f"node {ni} uses mesh {node.mesh}, which does not exist")
        mesh = gltf.meshes[node.mesh]
        mesh_names = (mesh.extras or {}).get("targetNames") if isinstance(mesh.extras, Mapping) else None
        label = mesh.name or f"mesh{node.mesh}"
        for pi, prim in enumerate(mesh.primitives):
            _compressed(source, prim.extensions or {})
            pos_acc = _attr(prim.attributes, "POSITION")
            if pos_acc is None:
                notes.append(f"{label} primitive {pi}: no positions, skipped")
                continue
            pos = accessor(gltf, buffers, pos_acc, source)
            count = len(pos)
            tri = _triangles(prim, count, gltf, buffers, source)
            if tri is None or not len(tri):
                notes.append(f"{label} primitive {pi}: not triangles, skipped")
                continue
            nrm_acc = _attr(prim.attributes, "NORMAL")
            nrm = (accessor(gltf, buffers, nrm_acc, source) if nrm_acc is not None
                   else np.full((count, 3), np.nan))
            if nrm.shape != (count, 3):
                raise _fail(source, f"{label} primitive {pi} has {len(nrm)} normals for {count} vertices")
            prim_names = (prim.extras or {}).get("targetNames") if isinstance(prim.extras, Mapping) else None
            tnames = mesh_names or prim_names or []
            prim_deltas = []
            defaults = list(mesh.weights or ())
            for ti, t in enumerate(prim.targets or ()):
                acc = t.get("POSITION") if isinstance(t, Mapping) else _attr(t, "POSITION")
                d = accessor(gltf, buffers, acc, source) if acc is not None else np.zeros((count, 3))
                if d.shape != (count, 3):
                    raise _fail(source, f"{label} morph target {ti} has {len(d)} positions for {count} "
                                        "vertices")
                prim_deltas.append(d)
                names.setdefault((node.mesh, ti), str(tnames[ti]) if ti < len(tnames) else f"{label}:{ti}")
            for ti, d in enumerate(prim_deltas):
                if ti < len(defaults) and defaults[ti]:
                    pos = pos + float(defaults[ti]) * d
            if node.skin is not None:
                if not 0 <= node.skin < len(gltf.skins):
                    raise _fail(source, f"node {ni} uses skin {node.skin}, which does not exist")
                M = _skin_matrices(gltf, buffers, node, prim, world, count, source)
                pos = np.einsum("vij,vj->vi", M[:, :3, :3], pos) + M[:, :3, 3]
                nrm = np.einsum("vij,vj->vi", np.linalg.inv(M[:, :3, :3]).transpose(0, 2, 1), nrm)
                prim_deltas = [np.einsum("vij,vj->vi", M[:, :3, :3], d) for d in prim_deltas]
            else:
                W = world[ni]
                pos = pos @ W[:3, :3].T + W[:3, 3]
                nrm = nrm @ np.linalg.inv(W[:3, :3])
                prim_deltas = [d @ W[:3, :3].T for d in prim_deltas]
                if np.linalg.det(W[:3, :3]) < 0:  # a mirroring node turns the winding over
                    tri = tri[:, [0, 2, 1]]
            tile = _material_tile(gltf, buffers, path.parent, prim.material, source, image_cache)
            key = tile.key
            if key not in tile_keys:
                tile_keys[key] = len(tiles)
                tiles.append(tile.rgb)
            uv_acc = _attr(prim.attributes, f"TEXCOORD_{tile.uv_set}")
            if uv_acc is not None:
                uv = accessor(gltf, buffers, uv_acc, source)[:, :2]
                uv = np.stack([uv[:, 0], 1.0 - uv[:, 1]], axis=1)
            else:
                uv = np.full((count, 2), 0.5)
            hidden = _transparent(tile, uv, tri)
            if hidden.any():
                notes.append(f"{label} primitive {pi}: {int(hidden.sum())} of {len(tri)} triangles "
                             "transparent (alpha below the material's cutoff), left out")
                tri = tri[~hidden]
            offsets.setdefault((node.mesh, pi), n)
            for ti, d in enumerate(prim_deltas):
                deltas.setdefault((node.mesh, ti), []).append((n, d))
            verts.append(pos)
            with np.errstate(invalid="ignore"):
                normals.append(nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12))
            faces.append(tri + n)
            uvs.append(uv)
            tiles_of.append(np.full(count, tile_keys[key]))
            n += count
    if not verts:
        raise _fail(source, "has no triangle meshes in its scene; export the avatar's meshes with it")
    V = np.concatenate(verts)
    if not np.all(np.isfinite(V)):
        raise _fail(source, "vertex positions are not finite")
    texture, uv = _atlas(tiles, np.concatenate(tiles_of), np.concatenate(uvs))
    targets = []
    for key in sorted(deltas):
        D = np.zeros_like(V)
        for start, d in deltas[key]:
            D[start:start + len(d)] = d
        targets.append(MorphTarget(name=names[key], mesh=key[0], index=key[1], deltas=D))
    vrm, expressions = _vrm(gltf, targets, source)
    return GltfScene(source=source, vertices=V, faces=np.concatenate(faces), uv=uv, texture=texture,
                     normals=np.concatenate(normals), targets=tuple(targets), expressions=expressions,
                     vrm=vrm, landmarks=_extras_landmarks(gltf, offsets, source), notes=tuple(notes))


# ------------------------------------------------------------------------------------------ mapping
@dataclass(frozen=True)
class AvatarMapping:
    """What a user's mapping file says.

    units: action unit -> {morph target or VRM expression name: weight}, replacing the built-in table for
    those units ({} leaves a unit unmade); landmarks: 68 entries, each a vertex index, a {"vertices":
    [i, j, k], "bary": [a, b, c]} surface point or an [x, y, z] scene point (snapped to the nearest vertex);
    front: "+z" or "-z", the direction the face looks in the file (default: -z for VRM 0.x, else +z);
    crop: keep what lies within this many face sizes of the face (0: keep everything).
    """

    units: dict[str, dict[str, float]] = field(default_factory=dict)
    landmarks: tuple | None = None
    front: str | None = None
    crop: float = DEFAULT_CROP


def read_mapping(path: str | os.PathLike | None) -> AvatarMapping:
    """Parse a mapping JSON file (see AvatarMapping); None -> the defaults."""
    if path is None:
        return AvatarMapping()
    from facecast.studio.expressions import ACTION_UNITS

    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise UsageError(f"mapping file {path} does not exist") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataError(f"mapping file {path} is not readable JSON ({exc})") from None
    if not isinstance(doc, Mapping):
        raise DataError(f"mapping file {path} must hold a JSON object with 'units' and/or 'landmarks'")
    unknown = sorted(set(doc) - {"units", "landmarks", "front", "crop"})
    if unknown:
        raise DataError(f"mapping file {path} has unknown keys {unknown}; use units, landmarks, front, crop")
    units = {}
    for unit, spec in (doc.get("units") or {}).items():
        if unit not in ACTION_UNITS:
            raise DataError(f"mapping file {path}: unknown action unit {unit!r}; known units: "
                            f"{', '.join(ACTION_UNITS)}")
        if not isinstance(spec, Mapping) or not all(isinstance(v, (int, float)) for v in spec.values()):
            raise DataError(f"mapping file {path}: unit {unit!r} needs an object {{name: weight}}")
        units[unit] = {str(k): float(v) for k, v in spec.items()}
    lms = doc.get("landmarks")
    if lms is not None and (not isinstance(lms, list) or len(lms) != 68):
        raise DataError(f"mapping file {path}: 'landmarks' must be a list of the 68 iBUG landmarks")
    front = doc.get("front")
    if front not in (None, "+z", "-z"):
        raise DataError(f"mapping file {path}: 'front' must be \"+z\" or \"-z\", got {front!r}")
    crop = doc.get("crop", DEFAULT_CROP)
    if not isinstance(crop, (int, float)) or crop < 0:
        raise DataError(f"mapping file {path}: 'crop' must be a number >= 0 (0 keeps everything)")
    return AvatarMapping(units=units, landmarks=tuple(lms) if lms is not None else None, front=front,
                         crop=float(crop))


def normalise_name(name: str) -> str:
    """Names compare without case, separators or a 'blendShape1.'-style prefix: 'Jaw_Open' == 'jawOpen'."""
    return re.sub(r"[^a-z0-9]", "", str(name).rsplit(".", 1)[-1].lower())


@dataclass(frozen=True, eq=False)
class UnitRealisation:
    """How the action units are made on an avatar. matrix: (n_aus, n_targets) morph weight per unit
    weight; how: unit -> the names used; missing: the units that cannot be made."""

    matrix: np.ndarray
    how: dict[str, dict[str, float]]
    missing: tuple[str, ...]


def realise_units(scene: GltfScene, mapping: AvatarMapping,
                  usable: np.ndarray | None = None) -> UnitRealisation:
    """Resolve every action unit to morph-target weights (user mapping first, then the name tables).

    usable: (n_targets,) bool, targets that move something (default: every target with a non-zero delta).
    """
    from facecast.studio.expressions import ACTION_UNITS

    from .blendshapes import unit_alternatives

    nt = len(scene.targets)
    if usable is None:
        usable = np.array([bool(np.any(t.deltas)) for t in scene.targets], dtype=bool)
    morph: dict[str, list[tuple[int, float]]] = {}
    for i, t in enumerate(scene.targets):
        morph.setdefault(normalise_name(t.name), []).append((i, 1.0))
    vrm = {normalise_name(k): list(v) for k, v in scene.expressions.items()}

    def channel(name: str) -> list[tuple[int, float]]:
        key = normalise_name(name)
        binds = vrm.get(key) or morph.get(key) or []
        return [(i, w) for i, w in binds if usable[i]]

    M = np.zeros((len(ACTION_UNITS), nt))
    how, missing = {}, []
    for u, unit in enumerate(ACTION_UNITS):
        if unit in mapping.units:
            alts = [mapping.units[unit]] if mapping.units[unit] else []
            for name in mapping.units[unit]:
                if not channel(name):
                    known = sorted({t.name for t in scene.targets} | set(scene.expressions))
                    raise DataError(f"{scene.source}: the mapping makes {unit} from {name!r}, which is "
                                    "neither a morph target that moves the mesh nor a VRM expression of this "
                                    "avatar; "
                                    f"it has: {', '.join(known[:40]) or 'none'}")
        else:
            alts = unit_alternatives(unit)
        for alt in alts:
            if all(channel(name) for name in alt):
                for name, weight in alt.items():
                    for i, w in channel(name):
                        M[u, i] += weight * w
                how[unit] = dict(alt)
                break
        else:
            missing.append(unit)
    return UnitRealisation(matrix=M, how=how, missing=tuple(missing))


# ------------------------------------------------------------------------------------------ the head
@dataclass(frozen=True, eq=False)
class ImportedAvatar:
    """A glTF avatar as a studio head. head: facecast.studio.head.HeadModel in the head frame;
    realisation: how its units are made; kept: (n_vertices,) indices of the scene vertices kept;
    rotation (3, 3) and offset (3,): head frame = rotation @ scene + offset; target_deltas:
    (n_targets, n_vertices, 3) head-frame morph deltas of the kept vertices; scene: what was read."""

    head: object
    realisation: UnitRealisation
    kept: np.ndarray
    rotation: np.ndarray
    offset: np.ndarray
    target_deltas: np.ndarray
    scene: GltfScene

    def morph_vertices(self, morph_weights: np.ndarray) -> np.ndarray:
        """The head-frame mesh with morph weights (n_targets,) applied directly -> (n_vertices, 3)."""
        w = np.asarray(morph_weights, dtype=np.float64)
        return np.asarray(self.head.neutral) + np.tensordot(w, self.target_deltas, axes=1)

    def describe(self) -> str:
        r = self.realisation
        made = len(r.how)
        vrm = f" (VRM {self.scene.vrm})" if self.scene.vrm else ""
        out = (f"{Path(self.scene.source).name}{vrm}: {len(self.kept)} vertices, {len(self.scene.targets)} "
               f"morph targets; {made} of {made + len(r.missing)} action units made")
        if r.missing:
            out += f"; cannot be made (no matching morph target): {', '.join(r.missing)}"
        return "\n".join([out, *self.scene.notes])


def _bind_landmarks(entries, scene: GltfScene, source: str) -> tuple[np.ndarray, np.ndarray]:
    """68 mapping entries -> (vertex triples (68, 3), barycentric (68, 3))."""
    V = scene.vertices
    tri = np.empty((68, 3), np.int64)
    bary = np.empty((68, 3))
    for p, e in enumerate(entries):
        try:
            if isinstance(e, Mapping):
                tri[p] = np.asarray(e["vertices"], dtype=np.int64)
                bary[p] = np.asarray(e["bary"], dtype=np.float64)
            elif isinstance(e, (int, np.integer)) and not isinstance(e, bool):
                tri[p], bary[p] = int(e), (1.0, 0.0, 0.0)
            else:
                x = np.asarray(e, dtype=np.float64)
                if x.shape != (3,):
                    raise ValueError
                tri[p], bary[p] = int(np.argmin(np.linalg.norm(V - x, axis=1))), (1.0, 0.0, 0.0)
        except (KeyError, TypeError, ValueError):
            raise DataError(f"{source}: landmark {p} must be a vertex index, {{\"vertices\": [i, j, k], "
                            f"\"bary\": [a, b, c]}} or [x, y, z]; got {e!r}") from None
    if tri.min() < 0 or tri.max() >= len(V):
        raise DataError(f"{source}: a landmark refers to a vertex the avatar does not have (it has {len(V)})")
    return tri, bary


def _faces_of(tri: np.ndarray, bary: np.ndarray, faces: np.ndarray,
              source: str) -> tuple[np.ndarray, np.ndarray]:
    """Vertex triples -> (face index (68,), barycentric weights in that face's corner order (68, 3))."""
    lf = np.empty(68, np.int64)
    lb = np.empty((68, 3))
    for p in range(68):
        weights = {}
        for v, w in zip(tri[p], bary[p], strict=True):
            weights[int(v)] = weights.get(int(v), 0.0) + float(w)
        used = [v for v, w in weights.items() if w != 0.0] or [int(tri[p][0])]
        cand = np.nonzero(np.isin(faces, used).sum(axis=1) == len(used))[0] if len(used) <= 3 else []
        if not len(cand):
            raise DataError(f"{source}: landmark {p} is not on one triangle of the mesh; give a vertex index "
                            "or the three vertices of one triangle")
        f = int(cand[0])
        lf[p] = f
        lb[p] = [weights.get(int(v), 0.0) for v in faces[f]]
        s = lb[p].sum()
        if s <= 0:
            raise DataError(f"{source}: landmark {p} has barycentric weights that do not add up to 1")
        lb[p] /= s
    return lf, lb


DETECT_SIZE = 512
DETECT_BACKENDS = ("mediapipe", "dlib")
"""Real-face localisers tried, in order, on a frontal picture of an avatar that comes without landmarks
(MediaPipe found the three studio avatars' faces at 4-9 % NME, dlib at 8-18 %)."""
_NO_LANDMARKS = ("list the 68 iBUG face landmarks under 'landmarks' in a mapping file (--map mapping.json: "
                 "vertex indices or [x, y, z] points on the face, in iBUG order)")


def detect_landmarks(scene: GltfScene, rotation: np.ndarray, localiser=None) -> tuple[np.ndarray, np.ndarray]:
    """The 68 landmarks of an avatar found by a real-face localiser on a frontal picture of it.

    rotation: (3, 3) turning the scene so the face looks towards +z. The picture frames the top 0.3 m of a
    mesh taller than 0.6 m (a body), else the whole mesh; each point found is lifted onto the surface
    through the rendered depth and snapped to the nearest vertex. -> (vertex triples (68, 3), bary (68, 3)).
    """
    from facecast.gl.render import render
    from facecast.locate import BackendMissingError, get_localiser
    from facecast.mesh import Mesh

    from .database import STUDIO_LIGHT, frontal_camera

    source = scene.source
    if localiser is None:
        for backend in DETECT_BACKENDS:
            try:
                localiser = get_localiser(backend)
                break
            except BackendMissingError:
                continue
        else:
            raise DataError(f"{source} has no landmarks and no face localiser is installed to find them; "
                            f"install mediapipe or {_NO_LANDMARKS}")
    V = scene.vertices @ np.asarray(rotation).T
    top = V[:, 1].max()
    region = V[:, 1] >= top - 0.3 if np.ptp(V[:, 1]) > 0.6 else np.ones(len(V), bool)
    cam = frontal_camera(V[region], DETECT_SIZE, fill=0.8)
    res = render(Mesh(V, scene.faces, scene.uv, scene.texture), cam, STUDIO_LIGHT, background=(128, 128, 128))
    found = localiser.locate(res.rgb)
    if not found:
        raise DataError(f"{source}: no face was found on a frontal picture of the avatar; {_NO_LANDMARKS}")
    pts = max(found, key=lambda f: f.area).points
    z = np.array([_depth_near(res.depth, p, source) for p in pts])
    rays = np.linalg.solve(cam.K, np.vstack([pts.T, np.ones(68)]))  # camera frame at z = 1, (3, 68)
    world = (cam.R.T @ (rays * z - cam.t[:, None])).T
    idx = np.argmin(np.linalg.norm(V[None] - world[:, None], axis=2), axis=1)
    return np.repeat(idx[:, None], 3, axis=1), np.tile([1.0, 0.0, 0.0], (68, 1))


def _depth_near(depth: np.ndarray, point: np.ndarray, source: str, reach: int = 16) -> float:
    """The rendered depth at a pixel or, for contour points just off the silhouette, at the nearest covered
    pixel within ``reach``."""
    h, w = depth.shape
    x, y = int(round(float(np.clip(point[0], 0, w - 1)))), int(round(float(np.clip(point[1], 0, h - 1))))
    y0, x0 = max(y - reach, 0), max(x - reach, 0)
    win = depth[y0:y + reach + 1, x0:x + reach + 1]
    ys, xs = np.nonzero(np.isfinite(win))
    if not len(xs):
        raise DataError(f"{source}: a landmark found on the avatar's picture is off the mesh; "
                        f"{_NO_LANDMARKS}")
    k = int(np.argmin((xs + x0 - x) ** 2 + (ys + y0 - y) ** 2))
    return float(win[ys[k], xs[k]])


def import_avatar(path: str | os.PathLike, name: str, mapping: AvatarMapping | None = None,
                  localiser=None) -> ImportedAvatar:
    """Read a glTF/VRM avatar and make it a studio head whose action units drive its morph targets.

    The landmarks come from the mapping, else from the file's facecast extras, else from ``localiser``
    (a facecast.locate Localiser; default: the first of DETECT_BACKENDS installed) on a frontal picture.
    """
    from facecast.metrics import d_eye
    from facecast.studio.head import HeadModel

    mapping = mapping or AvatarMapping()
    scene = read_gltf(path)
    source = scene.source
    front = mapping.front or ("-z" if scene.vrm == "0.x" else "+z")
    R = np.diag([-1.0, 1.0, -1.0]) if front == "-z" else np.eye(3)
    if mapping.landmarks is not None:
        tri, bary = _bind_landmarks(mapping.landmarks, scene, source)
    elif scene.landmarks is not None:
        tri, bary = scene.landmarks
    else:
        tri, bary = detect_landmarks(scene, R, localiser)
    faces = np.asarray(scene.faces, dtype=np.int64)
    lf, lb = _faces_of(tri, bary, faces, source)
    V = scene.vertices
    L = np.einsum("pk,pkd->pd", lb, V[faces[lf]])
    # Cut to the head: every triangle whose corners lie near the face, and the landmark triangles.
    keep_faces = np.ones(len(faces), bool)
    if mapping.crop > 0:
        centre = L.mean(axis=0)
        size = float(max(np.ptp(L[:, 0]), np.ptp(L[:, 1]), 1e-6))
        near = np.linalg.norm(V - centre, axis=1) <= mapping.crop * size
        keep_faces = near[faces].all(axis=1)
        keep_faces[lf] = True
    kept = np.unique(faces[keep_faces])
    remap = np.full(len(V), -1, np.int64)
    remap[kept] = np.arange(len(kept))
    new_index = np.cumsum(keep_faces) - 1
    faces_k = remap[faces[keep_faces]]
    lf_k = new_index[lf]
    # Into the head frame: face towards +z, the landmark centroid where the studio avatars have theirs.
    de = float(d_eye(L @ R.T))
    if not de > 1e-6:
        raise DataError(f"{source}: the landmarks' eye centres coincide; check the landmark order (iBUG 68)")
    offset = _CENTROID_IN_D_EYE * de - (L @ R.T).mean(axis=0)
    neutral = V[kept] @ R.T + offset
    Lh = L @ R.T + offset
    contour_z = Lh[[0, 16], 2].mean()
    if not (Lh[30, 2] > contour_z and Lh[42:48, 0].mean() > Lh[36:42, 0].mean()):
        raise DataError(f"{source}: with these landmarks the face does not look towards {front} with its "
                        "left eye (iBUG 42-47) on +x; check the landmark order, or set \"front\" in the "
                        "mapping file to the direction the face looks")
    real = realise_units(scene, mapping, usable=np.array(
        [bool(np.any(t.deltas[kept])) for t in scene.targets], dtype=bool))
    if len(real.how) == 0:
        names = ", ".join(t.name for t in scene.targets[:40]) or "none"
        raise DataError(f"{source}: none of the expressions can be made on this avatar: no morph target is "
                        f"named like an ARKit blendshape or a VRM preset (it has: {names}); units that "
                        f"cannot be made: {', '.join(real.missing)}. Map them to its morph targets with "
                        "--map mapping.json ({\"units\": {\"jaw_open\": {\"MouthOpen\": 1.0}, ...}})")
    TD = np.stack([t.deltas[kept] @ R.T for t in scene.targets])  # a unit was made: there are targets
    au_deltas = np.tensordot(real.matrix, TD, axes=1)
    # Seam copies (one position, several uv) share one normal, as the studio heads' welds do; coincident
    # vertices whose normals in the file differ (a crease, lips that touch) keep their own.
    fn = scene.normals[kept]
    key = np.concatenate([np.round(neutral, 7), np.nan_to_num(np.round(fn, 4), nan=9.0)], axis=1)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    weld = first[inverse.reshape(-1)]
    head = HeadModel(name=name, faces=faces_k.astype(np.int32), uv=scene.uv[kept], texture=scene.texture,
                     neutral=neutral, au_deltas=au_deltas, landmark_faces=lf_k, landmark_bary=lb,
                     parts=np.zeros(len(kept), np.int8), weld=weld)
    return ImportedAvatar(head=head, realisation=real, kept=kept, rotation=R, offset=offset, target_deltas=TD,
                          scene=scene)


# ------------------------------------------------------------------------------------------ writing
def _pad4(b: bytes) -> bytes:
    return b + b"\0" * (-len(b) % 4)


def gltf_bytes(head, name: str, landmarks: bool = True) -> bytes:
    """A studio head (facecast.studio.head.HeadModel) as GLB bytes: one mesh with a morph target per action
    unit (named like the unit), the texture as PNG, and (landmarks) the landmarks in the root's
    ``facecast`` extras."""
    import pygltflib
    from pygltflib import (
        Accessor,
        Asset,
        Attributes,
        Buffer,
        BufferView,
        Image,
        Material,
        Node,
        PbrMetallicRoughness,
        Primitive,
        Scene,
        Texture,
        TextureInfo,
    )
    from pygltflib import Mesh as GMesh

    from facecast.studio.expressions import ACTION_UNITS

    neutral = np.asarray(head.neutral, dtype=np.float32)
    n = len(neutral)
    blob = bytearray()
    views, accessors = [], []

    def add(arr: np.ndarray, ctype: int, kind: str, target: int | None, minmax: bool = False) -> int:
        data = np.ascontiguousarray(arr).tobytes()
        views.append(BufferView(buffer=0, byteOffset=len(blob), byteLength=len(data), target=target))
        blob.extend(_pad4(data))
        a = Accessor(bufferView=len(views) - 1, componentType=ctype, count=int(arr.shape[0]), type=kind)
        if minmax:
            a.min = [float(x) for x in arr.min(axis=0)]
            a.max = [float(x) for x in arr.max(axis=0)]
        accessors.append(a)
        return len(accessors) - 1

    pos = add(neutral, 5126, "VEC3", 34962, minmax=True)
    nrm = add(np.asarray(head.normals(head.neutral), dtype=np.float32), 5126, "VEC3", 34962)
    uv = np.asarray(head.uv, dtype=np.float32)
    tex = add(np.stack([uv[:, 0], 1.0 - uv[:, 1]], axis=1).astype(np.float32), 5126, "VEC2", 34962)
    faces = np.asarray(head.faces)
    index_type, ctype = (np.uint16, 5123) if n < 65536 else (np.uint32, 5125)
    idx = add(faces.reshape(-1).astype(index_type), ctype, "SCALAR", 34963)
    targets = [{"POSITION": add(np.asarray(d, dtype=np.float32), 5126, "VEC3", 34962, minmax=True)}
               for d in head.au_deltas]
    ok, png = cv2.imencode(".png", np.ascontiguousarray(np.asarray(head.texture)[..., ::-1]))
    if not ok:
        raise DataError("the avatar's texture could not be encoded as PNG")
    views.append(BufferView(buffer=0, byteOffset=len(blob), byteLength=len(png)))
    blob.extend(_pad4(png.tobytes()))
    lm_tri = faces[np.asarray(head.landmark_faces)]
    gltf = pygltflib.GLTF2(
        asset=Asset(generator="facecast", version="2.0"),
        scene=0, scenes=[Scene(nodes=[0])], nodes=[Node(mesh=0, name=name)],
        meshes=[GMesh(name=name, primitives=[Primitive(
            attributes=Attributes(POSITION=pos, NORMAL=nrm, TEXCOORD_0=tex), indices=idx, material=0,
            targets=targets)], weights=[0.0] * len(targets), extras={"targetNames": list(ACTION_UNITS)})],
        materials=[Material(name=name, pbrMetallicRoughness=PbrMetallicRoughness(
            baseColorTexture=TextureInfo(index=0), metallicFactor=0.0, roughnessFactor=1.0))],
        textures=[Texture(source=0)], images=[Image(bufferView=len(views) - 1, mimeType="image/png")],
        accessors=accessors, bufferViews=views, buffers=[Buffer(byteLength=len(blob))],
        extras=({EXTRAS_KEY: {"landmarks": {"mesh": 0, "primitive": 0, "vertices": lm_tri.tolist(),
                                            "bary": np.asarray(head.landmark_bary).tolist()}}}
                if landmarks else {}))
    gltf.set_binary_blob(bytes(blob))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return b"".join(gltf.save_to_bytes())


def write_gltf(path: str | os.PathLike, head, name: str, landmarks: bool = True) -> Path:
    """Write :func:`gltf_bytes` to ``path`` (atomically); returns the path."""
    path = Path(path)
    if path.suffix.lower() not in (".glb", ".vrm"):
        raise UsageError(f"--export-gltf writes a binary glTF file; name it something.glb, got {path.name}")
    data = gltf_bytes(head, name, landmarks)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic.write_bytes(path, data)
    except OSError as exc:
        raise UsageError(f"cannot write {path}: {exc.strerror}") from None
    return path
