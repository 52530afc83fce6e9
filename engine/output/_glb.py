"""Binary glTF 2.0 (``.glb``) of a fitted face, written directly (no exporter dependency).

Why not ``trimesh.exchange.gltf``: it writes vertex colours as sRGB bytes in ``COLOR_0`` (glTF
defines ``COLOR_0`` as *linear*), has no normals unless asked and no ``bufferView.target``;
writing the few structures ourselves keeps every unit and colour-space decision explicit:

* positions: model coordinates (mm; x to the subject's left, y up, z out of the face) scaled to
  **metres**, glTF's unit; the axes already are glTF's (+Y up, the front faces +Z);
* ``NORMAL``: area-weighted unit vertex normals of the fitted mesh;
* with a texture (the model has UVs): ``TEXCOORD_0`` and a baked ``baseColorTexture`` (JPEG or
  PNG, sRGB as glTF specifies) and no ``COLOR_0``, because glTF multiplies ``COLOR_0`` into the
  base colour and the face would be coloured twice;
* without UVs (or ``texture=False``): ``COLOR_0`` = per-vertex colours converted sRGB → linear.
* ``photos`` given: the texture is the photo's own (``_texture.bake_photo_texture``), and a model
  without UVs gets ``_texture.disc_uv`` of its mean shape, so ``TEXCOORD_0`` is always written then.
* morph targets (``_morph``; a model with an expression space): the base ``POSITION``/``NORMAL`` are the
  identity's, each expression component a target (``POSITION`` and ``NORMAL`` deltas, float32, dense),
  ``mesh.weights`` the fitted coefficients, so the default pose is the fitted face.

Triangles are counter-clockwise seen from outside, glTF's front face; the material is
``doubleSided`` so the open back of the face mask shows too.
"""

from __future__ import annotations

import json
import os
import struct
from typing import IO

import numpy as np

MM_TO_METRES = 1e-3

# glTF constants
_FLOAT, _UINT16, _UINT32 = 5126, 5123, 5125
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_TRIANGLES = 4
_LINEAR, _LINEAR_MIPMAP_LINEAR, _CLAMP_TO_EDGE = 9729, 9987, 33071


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """sRGB-encoded values in [0, 1] → linear (IEC 61966-2-1)."""
    c = np.clip(np.asarray(c, dtype=np.float64), 0.0, 1.0)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def _vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    v = vertices.astype(np.float64)
    fn = np.cross(v[triangles[:, 1]] - v[triangles[:, 0]], v[triangles[:, 2]] - v[triangles[:, 0]])
    vn = np.zeros_like(v)
    for corner in range(3):
        np.add.at(vn, triangles[:, corner], fn)
    norm = np.linalg.norm(vn, axis=1, keepdims=True)
    # Vertices in no (or only degenerate) triangles get +z, so every normal is unit length as glTF requires.
    vn = np.where(norm > 1e-20, vn / np.maximum(norm, 1e-30), np.array([0.0, 0.0, 1.0]))
    return vn


def _many_vertex_normals(meshes: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """:func:`_vertex_normals` of ``(T, N, 3)`` meshes of one topology, summed by one sparse product
    (``np.add.at`` per mesh takes 10 ms each)."""
    from scipy.sparse import csr_matrix

    t, n, _ = meshes.shape
    f = len(triangles)
    corners = meshes[:, triangles]                                            # (T, F, 3 corners, 3)
    fn = np.cross(corners[:, :, 1] - corners[:, :, 0], corners[:, :, 2] - corners[:, :, 0])   # (T, F, 3)
    incidence = csr_matrix((np.ones(3 * f), (triangles.T.reshape(-1), np.tile(np.arange(f), 3))), shape=(n, f))
    vn = (incidence @ fn.transpose(1, 0, 2).reshape(f, -1)).reshape(n, t, 3).transpose(1, 0, 2)
    norm = np.linalg.norm(vn, axis=2, keepdims=True)
    return np.where(norm > 1e-20, vn / np.maximum(norm, 1e-30), np.array([0.0, 0.0, 1.0]))


def bake_texture(uv: np.ndarray, colours: np.ndarray, triangles: np.ndarray, size: int = 512,
                 dilate: int = 8) -> np.ndarray:
    """Bake per-vertex colours into a ``(size, size, 3)`` uint8 sRGB texture through the UVs.

    Every texel centre inside a triangle's UV footprint gets the barycentric blend of the
    triangle's vertex colours (Gouraud in texture space, rasterised with
    :func:`engine.render.rasterise`). The filled region is then grown by ``dilate`` texels so
    bilinear filtering and mipmaps at chart borders do not pull in the empty background.

    ``uv`` follows the OpenGL/OBJ convention (v up, origin bottom-left); texture row 0 is v = 1.
    """
    from ._texture import _grow_charts, _texel_surface

    chart, tri_ids, bary = _texel_surface(uv, triangles, size)
    texture = np.zeros((size, size, 3), np.float32)
    corners = np.asarray(triangles)[tri_ids]
    texture[chart] = np.einsum("mk,mkc->mc", bary, np.asarray(colours, np.float64)[corners])
    return _grow_charts(texture, chart, dilate)


class _BinaryBuffer:
    """Accumulates buffer views (4-byte aligned) and accessors for one glb BIN chunk."""

    def __init__(self) -> None:
        self.chunks: list[bytes] = []
        self.length = 0
        self.buffer_views: list[dict] = []
        self.accessors: list[dict] = []

    def view(self, data: bytes, target: int | None = None) -> int:
        pad = (-self.length) % 4
        if pad:
            self.chunks.append(b"\x00" * pad)
            self.length += pad
        view = {"buffer": 0, "byteOffset": self.length, "byteLength": len(data)}
        if target is not None:
            view["target"] = target
        self.chunks.append(data)
        self.length += len(data)
        self.buffer_views.append(view)
        return len(self.buffer_views) - 1

    def accessor(self, array: np.ndarray, component_type: int, kind: str, target: int,
                 with_bounds: bool = False) -> int:
        view = self.view(np.ascontiguousarray(array).tobytes(), target)
        accessor = {"bufferView": view, "componentType": component_type, "count": int(len(array)), "type": kind}
        if with_bounds:
            accessor["min"] = [float(x) for x in array.min(axis=0)]
            accessor["max"] = [float(x) for x in array.max(axis=0)]
        self.accessors.append(accessor)
        return len(self.accessors) - 1

    def data(self) -> bytes:
        blob = b"".join(self.chunks)
        return blob + b"\x00" * ((-len(blob)) % 4)


def _morph_attributes(buf: _BinaryBuffer, vertices: np.ndarray, tri: np.ndarray, morph) -> tuple[np.ndarray, list]:
    """The base positions (mm) and the ``targets`` of a primitive whose default weights give ``vertices``.

    ``NORMAL`` deltas are each target's normal change at +1 from the base, plus the least-norm correction
    (spread over the targets in proportion to their default weights) that makes the default weights give the
    normals of ``vertices`` exactly: normals are not linear in the positions, and the lips' would be off by
    up to 8° (99th percentile over the vertices; median 0.06°) without it.
    """
    base = np.asarray(morph.base, np.float64)
    deltas = np.asarray(morph.deltas, np.float64)
    weights = np.asarray(morph.weights, np.float64)
    t = len(morph.names)
    if base.shape != vertices.shape or deltas.shape != (t,) + vertices.shape or weights.shape != (t,):
        raise ValueError(f"morph targets: base {base.shape}, deltas {deltas.shape} and weights {weights.shape} do "
                         f"not fit {t} targets of {vertices.shape} vertices")
    if len(set(morph.names)) != t or t == 0:
        raise ValueError("morph targets need unique names, one per target")
    shown = base + np.tensordot(weights, deltas, axes=1)
    gap = float(np.abs(shown - vertices).max())
    if gap > 1e-4 * max(1.0, float(np.abs(vertices).max())):
        raise ValueError(f"the morph targets at their default weights are {gap:.3g} mm from the vertices")
    normal0 = _vertex_normals(base, tri)
    normal_deltas = _many_vertex_normals(base[None] + deltas, tri) - normal0
    norm2 = float(weights @ weights)
    if norm2 > 1e-12:
        residual = _vertex_normals(vertices, tri) - normal0 - np.tensordot(weights, normal_deltas, axes=1)
        normal_deltas += weights[:, None, None] * (residual / norm2)[None]
    targets = []
    for d, nd in zip(deltas, normal_deltas):
        targets.append({"POSITION": buf.accessor((d * MM_TO_METRES).astype(np.float32), _FLOAT, "VEC3", _ARRAY_BUFFER,
                                                 with_bounds=True),
                        "NORMAL": buf.accessor(nd.astype(np.float32), _FLOAT, "VEC3", _ARRAY_BUFFER)})
    return base, targets


def write_glb(vertices_mm: np.ndarray, triangles: np.ndarray, colours: np.ndarray, *,
              uv: np.ndarray | None = None, texture: bool | None = None, texture_size: int = 512,
              texture_format: str = "jpeg", name: str = "face", extras: dict | None = None,
              texture_image: np.ndarray | None = None, morph_targets=None) -> bytes:
    """Encode a coloured triangle mesh as binary glTF 2.0.

    Parameters
    ----------
    vertices_mm : (N, 3)
        Vertex positions in mm (written in metres).
    triangles : (F, 3) int
        Counter-clockwise seen from outside.
    colours : (N, 3)
        sRGB vertex colours in [0, 1] (clipped).
    uv : (N, 2), optional
        Texture coordinates (v up); needed for a texture.
    texture : bool, optional
        Bake a texture (default: when ``uv`` is given) instead of writing ``COLOR_0``.
    texture_size : int
        Texture width and height in texels.
    texture_format : "jpeg" | "png"
    name : str
        Mesh and node name.
    extras : dict, optional
        JSON-serialisable application data stored in the asset's ``extras``.
    texture_image : (S, S, 3) uint8, optional
        A texture baked already (e.g. :func:`bake_photo_texture`) to store instead of baking
        ``colours``; needs ``uv``.
    morph_targets : MorphTargets, optional
        Store ``morph_targets.base`` as the positions, its deltas as morph targets (``POSITION`` and
        ``NORMAL``), its weights as ``mesh.weights`` and its names as ``mesh.extras.targetNames``; the
        default weights must give ``vertices_mm``.
    """
    import cv2

    vertices = np.asarray(vertices_mm, dtype=np.float64)
    tri = np.asarray(triangles, dtype=np.int64)
    col = np.clip(np.asarray(colours, dtype=np.float64), 0.0, 1.0)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or not np.isfinite(vertices).all():
        raise ValueError(f"vertices must be a finite (N, 3) array, got {vertices.shape}")
    if col.shape != vertices.shape:
        raise ValueError(f"colours must be {vertices.shape} like the vertices, got {col.shape}")
    if tri.ndim != 2 or tri.shape[1] != 3 or len(tri) == 0 or tri.min() < 0 or tri.max() >= len(vertices):
        raise ValueError("triangles must be a non-empty (F, 3) array of vertex ids")
    if texture is None:
        texture = uv is not None
    if texture_image is not None:
        texture_image = np.asarray(texture_image)
        if texture_image.ndim != 3 or texture_image.shape[2] != 3 or texture_image.dtype != np.uint8:
            raise ValueError(f"texture_image must be (S, S, 3) uint8, got {texture_image.shape} {texture_image.dtype}")
        texture = True
    if texture and uv is None:
        raise ValueError("a texture needs UV coordinates (the model has none); use texture=False")
    if texture_format not in ("jpeg", "png"):
        raise ValueError(f"texture_format must be 'jpeg' or 'png', not {texture_format!r}")

    buf = _BinaryBuffer()
    base, targets = vertices, None
    if morph_targets is not None:
        base, targets = _morph_attributes(buf, vertices, tri, morph_targets)
    positions = (base * MM_TO_METRES).astype(np.float32)
    attributes = {
        "POSITION": buf.accessor(positions, _FLOAT, "VEC3", _ARRAY_BUFFER, with_bounds=True),
        "NORMAL": buf.accessor(_vertex_normals(base, tri).astype(np.float32), _FLOAT, "VEC3", _ARRAY_BUFFER),
    }
    material: dict = {"name": f"{name}-skin", "doubleSided": True,
                      "pbrMetallicRoughness": {"baseColorFactor": [1.0, 1.0, 1.0, 1.0], "metallicFactor": 0.0,
                                               "roughnessFactor": 0.8}}
    gltf: dict = {"asset": {"version": "2.0", "generator": _generator()}}
    if texture:
        uv = np.asarray(uv, dtype=np.float64)
        if uv.shape != (len(vertices), 2) or not np.isfinite(uv).all():
            raise ValueError(f"uv must be a finite ({len(vertices)}, 2) array, got {uv.shape}")
        texcoord = np.column_stack([uv[:, 0], 1.0 - uv[:, 1]]).astype(np.float32)  # glTF: v down
        attributes["TEXCOORD_0"] = buf.accessor(texcoord, _FLOAT, "VEC2", _ARRAY_BUFFER)
        image = bake_texture(uv, col, tri, texture_size) if texture_image is None else texture_image
        ext, mime, params = ((".jpg", "image/jpeg", [cv2.IMWRITE_JPEG_QUALITY, 92]) if texture_format == "jpeg"
                             else (".png", "image/png", []))
        ok, encoded = cv2.imencode(ext, np.ascontiguousarray(image[..., ::-1]), params)
        if not ok:  # pragma: no cover - OpenCV encodes any uint8 image
            raise RuntimeError("texture encoding failed")
        image_view = buf.view(encoded.tobytes())
        gltf["images"] = [{"bufferView": image_view, "mimeType": mime, "name": f"{name}-albedo"}]
        gltf["samplers"] = [{"magFilter": _LINEAR, "minFilter": _LINEAR_MIPMAP_LINEAR,
                             "wrapS": _CLAMP_TO_EDGE, "wrapT": _CLAMP_TO_EDGE}]
        gltf["textures"] = [{"sampler": 0, "source": 0}]
        material["pbrMetallicRoughness"]["baseColorTexture"] = {"index": 0, "texCoord": 0}
    else:
        attributes["COLOR_0"] = buf.accessor(srgb_to_linear(col).astype(np.float32), _FLOAT, "VEC3", _ARRAY_BUFFER)
    if len(vertices) <= 65535:
        indices = buf.accessor(tri.astype(np.uint16).reshape(-1), _UINT16, "SCALAR", _ELEMENT_ARRAY_BUFFER)
    else:
        indices = buf.accessor(tri.astype(np.uint32).reshape(-1), _UINT32, "SCALAR", _ELEMENT_ARRAY_BUFFER)
    primitive = {"attributes": attributes, "indices": indices, "material": 0, "mode": _TRIANGLES}
    mesh: dict = {"name": name, "primitives": [primitive]}
    if targets is not None:
        primitive["targets"] = targets
        mesh["weights"] = [float(w) for w in morph_targets.weights]
        mesh["extras"] = {"targetNames": list(morph_targets.names), **morph_targets.extras}
    gltf.update({
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0, "name": name}],
        "meshes": [mesh],
        "materials": [material],
        "accessors": buf.accessors,
        "bufferViews": buf.buffer_views,
    })
    binary = buf.data()
    gltf["buffers"] = [{"byteLength": len(binary)}]
    if extras:
        gltf["asset"]["extras"] = extras
    json_bytes = json.dumps(gltf, separators=(",", ":"), allow_nan=False).encode("utf-8")
    json_bytes += b" " * ((-len(json_bytes)) % 4)
    total = 12 + 8 + len(json_bytes) + 8 + len(binary)
    return b"".join([struct.pack("<4sII", b"glTF", 2, total),
                     struct.pack("<I4s", len(json_bytes), b"JSON"), json_bytes,
                     struct.pack("<I4s", len(binary), b"BIN\x00"), binary])


def _generator() -> str:
    from ._report import facefit_version

    return f"facefit {facefit_version()}"


def export_glb(result, model, file_obj: str | os.PathLike | IO[bytes] | None = None, *,
               texture: bool | None = None, texture_size: int = 512, texture_format: str = "jpeg",
               photos=None, baked=None, morph_targets: bool | None = None) -> bytes:
    """The fitted face of ``result`` as binary glTF 2.0; also written to ``file_obj`` if given.

    Parameters
    ----------
    result : FitResult
        Uses ``result.vertices`` (mm, model coordinates) and ``result.colours`` (sRGB, [0, 1]).
    model : MorphableModel
        Supplies the triangles and, when present, the UVs for the texture.
    file_obj : path or binary file object, optional
    texture : bool, optional
        Default: a baked UV texture when ``model.uv`` is not None, else vertex colours ``COLOR_0``.
    texture_size, texture_format
        Texture resolution (texels per side) and encoding ("jpeg" or "png").
    photos : sequence of PhotoView or (image, camera, light), optional
        Bake these photos into the texture (:func:`bake_photo_texture`: albedo where they see the
        face, the model colour elsewhere) instead of the vertex colours. A model without UVs gets
        :func:`disc_uv` of its mean shape.
    baked : PhotoTexture, optional
        That texture already baked for these photos on this topology (e.g. for ``mesh.glb``, reused
        for ``neutral.glb``: the texture lives in UV space, so it is the same for both meshes).
    morph_targets : bool, optional
        Store the expression components as morph targets with the fitted coefficients as their
        weights (:func:`engine.output._morph.expression_morph_targets`; default: when the model has an
        expression space). ``result.vertices`` must be ``model.shape(result.alpha, result.expression)``.

    Returns
    -------
    bytes
        The ``.glb`` file. Positions are in metres (glTF's unit): 1 mm of the model = 0.001.
    """
    from ._morph import expression_morph_targets
    from ._texture import bake_photo_texture, model_uv

    uv = getattr(model, "uv", None)
    extras = {"model": getattr(model, "name", "model"), "units": "metres", "method": getattr(result, "method", None)}
    texture_image = None
    if photos is not None:
        if texture is False:
            raise ValueError("photos are baked into a texture; texture=False writes vertex colours only")
        if uv is None:
            uv = model_uv(model)
        if baked is None:
            baked = bake_photo_texture(result.vertices, result.colours, model.triangles, uv, photos, size=texture_size)
        texture_image, texture = baked.image, True
        extras.update(texture="photo", photos=len(photos), photo_fraction=round(baked.photo_fraction, 4))
    else:
        texture = texture if uv is not None else False if texture is None else texture
        extras["texture"] = "model"
    morph = expression_morph_targets(result, model) if morph_targets is not False else None
    if morph_targets and morph is None:
        raise ValueError("morph targets need a model with an expression space")
    data = write_glb(result.vertices, model.triangles, result.colours, uv=uv, texture=texture,
                     texture_size=texture_size, texture_format=texture_format, name="face", extras=extras,
                     texture_image=texture_image, morph_targets=morph)
    if file_obj is not None:
        if isinstance(file_obj, (str, os.PathLike)):
            with open(file_obj, "wb") as fh:
                fh.write(data)
        else:
            file_obj.write(data)
    return data


__all__ = ["export_glb", "write_glb", "bake_texture", "srgb_to_linear", "MM_TO_METRES"]
