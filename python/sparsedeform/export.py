"""Skinned rigs out: glTF 2.0 (``pygltflib``) and USD (``usd-core``, ``UsdSkel``).

The large-scale layer of a bone model *is* linear blend skinning, and the detail layer is,
per detailed vertex, linear in per-frame weights over the training examples: so a trained
model maps onto what engines and DCCs run. What is written, and from where (every number
comes from the core, :meth:`Model.rig_frames` and :meth:`Model.blend_shape_rig`):

- **mesh**: without details the model's rest mesh and its skinning weights (exact: LBS in
  the reader reproduces ``synthesize`` to float precision); with details the Loop-subdivided
  rest with the mean detail, the weights carried through the subdivision and cut back to
  8 influences (or the model's limit, if higher; ``influences``), and one blend shape (morph target) per training example:
  its detail offsets along the rest normals. Applied before skinning, as readers do, this
  approximates the synthesis, which displaces along the *posed* normals (measured in
  ``docs/guide/export.md``).
- **skeleton**: one root joint at the origin and one joint per abstract bone under it, at
  the bone's rest centroid (its skinning-weighted vertex centroid), with inverse bind
  matrices (glTF) or bind transforms (USD) to match.
- **animation** (with a track): per frame and joint a rotation and a translation, so that
  joint ``b``'s world transform times its inverse bind matrix is the bone's
  ``pose_from_rest``; with details a blend-shape weight track. Without a track: the rest
  pose, the rig and the blend shapes (weighted as at the rest controls), no animation.

Vertex baselines (``ridge``, ``rbf``) have no bones: their export is the point cache
(``bake=True``, USD only).
"""

from __future__ import annotations

import base64
import dataclasses
import os
import warnings
from pathlib import Path
from typing import Optional, Union

import numpy as np

from .errors import FormatError, InputError
from .formats import Track, atomic_write

__all__ = ["export", "ExportResult", "RIG_EXTENSIONS", "GLTF_JOINT_WARNING", "DETAIL_INFLUENCES", "bone_centroids",
           "rotation_quaternions"]

PathLike = Union[str, "os.PathLike[str]"]

#: Extensions :func:`export` writes: binary and text glTF, USD (crate or text).
RIG_EXTENSIONS = (".glb", ".gltf", ".usd", ".usda", ".usdc")
#: Above this many joints, :func:`export` warns for glTF: engines handle far fewer well
#: (train with ``--bones N``).
GLTF_JOINT_WARNING = 256
#: Influences per detailed vertex by default: two glTF sets of four, what engines take.
DETAIL_INFLUENCES = 8


@dataclasses.dataclass
class ExportResult:
    """What :func:`export` wrote.

    Attributes
    ----------
    path : Path
    format : str
        ``glb``, ``gltf``, ``usd`` or ``usd-bake`` (a point cache).
    n_frames : int
        Animation frames (0: rest pose only).
    n_joints : int
        Joints including the root (0 for a point cache).
    n_vertices : int
    n_blend_shapes : int
    max_influences : int
        Influences per vertex written.
    max_cut_weight : float
        With details: the largest weight share the cut to ``max_influences`` removed.
    bytes : int
        The file's size.
    """

    path: Path
    format: str
    n_frames: int
    n_joints: int
    n_vertices: int
    n_blend_shapes: int
    max_influences: int
    max_cut_weight: float
    bytes: int


def export(model, path: PathLike, track=None, *, details: Optional[bool] = None, fps: Optional[float] = None,
           mode: str = "keyframe", ik=None, capture=None, bake: bool = False,
           detail_mode: str = "predicted", influences: Optional[int] = None, ik_damping: float = 0.02,
           ik_method: Optional[str] = None) -> ExportResult:
    """Write ``model`` (and the frames ``track`` drives) as a skinned rig.

    Parameters
    ----------
    model : Model
    path : ``.glb``, ``.gltf`` (one file, buffer embedded), ``.usd``, ``.usda`` or ``.usdc``
    track : Track or path, optional
        Drives the animation as :meth:`Model.animate` does (keyframe, capture, IK); without
        it the rest pose and the rig only.
    details : bool, optional
        Write the detail layer as blend shapes (default: when the model has one). True for a
        model without details is an error.
    fps : float, optional
        Resample the track to this rate first (cubic, as ``animate --fps``), so the motion
        keeps its speed; default: the track's rate. Without a track: the file's time codes.
    mode : ``keyframe`` or ``capture``
        How the track is treated (capture: lower β, alignment, filling, filtering).
    ik : Skeleton or path, optional
        The track's end effectors drive the controls by IK.
    capture : CaptureSettings, optional
        Capture settings (implies ``mode="capture"``).
    bake : bool
        USD only: the existing time-sampled point cache (``synthesize`` of every frame,
        detailed with details) instead of a rig; needs a track.
    detail_mode : str
        The detail mode whose blend shapes are written (``predicted``, ``static``,
        ``cascaded``).
    influences : int, optional
        With details: influences per detailed vertex after the cut (default
        :data:`DETAIL_INFLUENCES`, or the model's limit when higher). The subdivided weights
        have up to ~20; on the demo hand a cut to 4 adds an error 2-60x the blend-shape
        approximation itself, a cut to 8 little (``docs/guide/export.md``). Without details
        the model's own weights are written as they are.
    ik_damping, ik_method
        With ``ik``: as in :func:`sparsedeform.animation.animate` (default: the pose prior
        when the skeleton has the model's examples).

    Returns
    -------
    ExportResult

    The file is written atomically: on any error nothing is left at ``path``.
    """
    from .animation import CaptureSettings, drive
    from .details import check_detail_mode
    from .skeleton import Skeleton
    from .tracks import load as load_track

    target = Path(path)
    ext = target.suffix.lower()
    if ext not in RIG_EXTENSIONS:
        raise InputError(f"{target}: unknown export format {target.suffix!r} (expected {', '.join(RIG_EXTENSIONS)})")
    if mode not in ("keyframe", "capture"):
        raise InputError(f"mode must be 'keyframe' or 'capture', got {mode!r}")
    if details is None:
        details = model.has_details
    elif details and not model.has_details:
        raise InputError("details were asked for, but this model has no detail layer (train it with --details)")
    details = bool(details)
    if details:
        check_detail_mode(detail_mode)
        if detail_mode == "none":
            details = False
    if fps is not None and not (isinstance(fps, (int, float, np.floating, np.integer)) and not isinstance(fps, bool)
                                and np.isfinite(fps) and fps > 0):
        raise InputError(f"fps must be a positive number, got {fps!r}")
    if influences is not None and (isinstance(influences, bool) or not isinstance(influences, (int, np.integer))
                                   or not 1 <= influences <= 16):
        raise InputError(f"influences must be an integer in 1..16, got {influences!r}")
    if bake and ext not in (".usd", ".usda", ".usdc"):
        raise InputError(f"{target}: --bake writes a USD point cache; use a .usd, .usda or .usdc path")
    if bake and track is None:
        raise InputError("--bake needs a track (the frames to bake)")
    if model.n_bones == 0 and not bake:
        raise InputError(f"the {model.method} method has no bones, so it has no skinned rig; "
                         "export its frames as a point cache with --bake (USD) or train a bone method")
    if not target.parent.is_dir():
        raise FormatError(f"cannot write {target}: folder {target.parent} does not exist")

    # The frames: controls driven by the track (the same steps as `animate`).
    controls, driver, rate = None, model, None
    if track is not None:
        source = str(track) if isinstance(track, (str, os.PathLike)) else "track"
        if isinstance(track, (str, os.PathLike)):
            track = load_track(track)
        if not isinstance(track, Track):
            raise InputError(f"{source}: expected a Track, got {type(track).__name__}")
        if fps is not None and float(fps) != track.fps:
            from .tracks import resample

            track = resample(track, float(fps))
        if isinstance(ik, (str, os.PathLike)):
            ik = Skeleton.load(ik, model)
        if capture is None and mode == "capture":
            capture = CaptureSettings()
        driven = drive(model, track, ik=ik, capture=capture, source=source, ik_damping=ik_damping, ik_method=ik_method)
        controls, driver, rate = driven.controls, driven.model, driven.fps
    rate = float(fps) if fps is not None else (rate if rate is not None else 24.0)

    if bake:
        from .usd import save_usd

        frames = driver.synthesize(controls, details=details, mode=detail_mode)
        faces = model.detailed_faces if details else model.faces
        save_usd(target, frames, faces, rate)
        return ExportResult(target, "usd-bake", len(frames), 0, frames.shape[1], 0, 0, 0.0, target.stat().st_size)

    if influences is None:
        influences = max(DETAIL_INFLUENCES, int(model.options["max_influences"]))
    rig = _Rig.build(model, driver, controls, details, detail_mode, int(influences))
    if ext in (".glb", ".gltf"):
        if rig.n_joints > GLTF_JOINT_WARNING:
            warnings.warn(f"exporting {rig.n_joints} joints to glTF: many engines handle far fewer well "
                          f"(at most {GLTF_JOINT_WARNING} is safe); train with --bones N for engines", stacklevel=2)
        _write_gltf(target, rig, rate, binary=ext == ".glb")
        fmt = ext[1:]
    else:
        _write_usd(target, rig, rate)
        fmt = "usd"
    return ExportResult(target, fmt, rig.n_frames, rig.n_joints, len(rig.rest), len(rig.targets),
                        rig.bones.shape[1], rig.max_cut_weight, target.stat().st_size)


def bone_centroids(rest: np.ndarray, bones: np.ndarray, weights: np.ndarray, n_bones: int) -> np.ndarray:
    """(B, 3) each bone's skinning-weighted centroid of ``rest`` (V, 3) under the padded
    weights ``bones``/``weights`` (V, M); a bone no vertex follows gets the mesh centroid."""
    sums = np.zeros((n_bones, 3))
    mass = np.zeros(n_bones)
    ok = bones >= 0
    b = bones[ok]
    w = weights[ok]
    v = np.broadcast_to(rest[:, None, :], bones.shape + (3,))[ok]
    np.add.at(sums, b, w[:, None] * v)
    np.add.at(mass, b, w)
    out = np.tile(rest.mean(axis=0), (n_bones, 1))
    has = mass > 0
    out[has] = sums[has] / mass[has, None]
    return out


def rotation_quaternions(rotations: np.ndarray) -> np.ndarray:
    """(F, B, 3, 3) rotation matrices -> (F, B, 4) unit quaternions ``(x, y, z, w)``, each
    bone's sign kept in one hemisphere from frame to frame (so readers interpolate the short
    way)."""
    from scipy.spatial.transform import Rotation

    f, b = rotations.shape[:2]
    q = Rotation.from_matrix(rotations.reshape(-1, 3, 3)).as_quat().reshape(f, b, 4)
    for i in range(1, f):
        flip = np.einsum("bk,bk->b", q[i], q[i - 1]) < 0
        q[i, flip] *= -1
    return q


@dataclasses.dataclass
class _Rig:
    """What both writers need, in the model's frame."""

    rest: np.ndarray  # (V, 3)
    normals: Optional[np.ndarray]  # (V, 3)
    faces: np.ndarray  # (T, 3)
    bones: np.ndarray  # (V, M) -1 padded
    weights: np.ndarray  # (V, M)
    centroids: np.ndarray  # (B, 3)
    targets: np.ndarray  # (S, V, 3)
    default_weights: np.ndarray  # (S,)
    rotations: Optional[np.ndarray]  # (F, B, 4) xyzw
    joint_translations: Optional[np.ndarray]  # (F, B, 3): R c + t
    blend_weights: Optional[np.ndarray]  # (F, S)
    max_cut_weight: float

    @property
    def n_joints(self) -> int:
        return len(self.centroids) + 1

    @property
    def n_frames(self) -> int:
        return 0 if self.rotations is None else len(self.rotations)

    @classmethod
    def build(cls, model, driver, controls, details: bool, detail_mode: str, influences: int) -> "_Rig":
        nb = model.n_bones
        rest_controls = np.asarray(model.rest)[np.asarray(model.controls)]
        if details:
            d = model.blend_shape_rig(detail_mode, influences)
            rest, normals, faces = d["rest"], d["normals"], d["faces"]
            bones, weights, targets, cut = d["bones"], d["weights"], d["targets"], float(d["max_cut_weight"])
            default = model.rig_frames(rest_controls, details=detail_mode)["detail_weights"][0]
        else:
            from .geometry import vertex_normals

            rest, faces = np.asarray(model.rest), np.asarray(model.faces)
            normals = vertex_normals(rest, faces)
            bones, weights = model.weights
            targets, cut = np.zeros((0,) + rest.shape), 0.0
            default = np.zeros(0)
        # Centroids from the base mesh and the model's own weights, with or without details.
        base_bones, base_weights = model.weights
        centroids = bone_centroids(np.asarray(model.rest), base_bones, base_weights, nb)
        rotations = translations = blend = None
        if controls is not None:
            frames = driver.rig_frames(controls, details=detail_mode if details else None)
            r, t = frames["rotations"], frames["translations"]
            rotations = rotation_quaternions(r)
            # Joint world = pose_from_rest · translate(c): rotation R, translation R c + t.
            translations = np.einsum("fbij,bj->fbi", r, centroids) + t
            blend = frames["detail_weights"] if details else None
        return cls(np.asarray(rest, dtype=np.float64), normals, np.asarray(faces), np.asarray(bones),
                   np.asarray(weights, dtype=np.float64), centroids, np.asarray(targets), np.asarray(default),
                   rotations, translations, blend, cut)


def _joint_sets(bones: np.ndarray, weights: np.ndarray):
    """Padded (V, M) influences -> glTF sets of 4: [(joints u16 (V, 4), weights f32 (V, 4))].
    Joint 0 is the root, so bone ``b`` is joint ``b + 1``; padding is joint 0 with weight 0."""
    n_sets = max(1, -(-bones.shape[1] // 4))
    if bones.size and int(bones.max()) + 1 > np.iinfo(np.uint16).max:
        raise InputError(f"{int(bones.max()) + 1} bones do not fit glTF's 16-bit joint indices; "
                         "train with fewer bones (train --bones N)")
    j = np.zeros((len(bones), 4 * n_sets), dtype=np.uint16)
    w = np.zeros((len(bones), 4 * n_sets), dtype=np.float32)
    ok = bones >= 0
    j[:, :bones.shape[1]] = np.where(ok, bones + 1, 0)
    w[:, :bones.shape[1]] = np.where(ok, weights, 0.0)
    # Renormalise in float32, as the glTF validator checks the sum of the stored values.
    w /= w.sum(axis=1, keepdims=True)
    return [(j[:, 4 * s:4 * s + 4], w[:, 4 * s:4 * s + 4]) for s in range(n_sets)]


def _write_gltf(target: Path, rig: _Rig, fps: float, *, binary: bool) -> None:
    import pygltflib as g

    blob = bytearray()
    buffer_views, accessors = [], []

    def add(array: np.ndarray, component: int, kind: str, *, target_kind: Optional[int] = None, bounds: bool = False,
            normalized: bool = False) -> int:
        data = np.ascontiguousarray(array)
        while len(blob) % 4:
            blob.append(0)
        view = g.BufferView(buffer=0, byteOffset=len(blob), byteLength=data.nbytes, target=target_kind)
        blob.extend(data.tobytes())
        buffer_views.append(view)
        acc = g.Accessor(bufferView=len(buffer_views) - 1, componentType=component, count=len(data), type=kind,
                         normalized=normalized or None)
        if bounds:
            flat = data.reshape(len(data), -1)
            acc.min = [float(x) for x in flat.min(axis=0)]
            acc.max = [float(x) for x in flat.max(axis=0)]
        accessors.append(acc)
        return len(accessors) - 1

    f32 = np.float32
    attributes = g.Attributes(POSITION=add(rig.rest.astype(f32), g.FLOAT, g.VEC3, target_kind=g.ARRAY_BUFFER, bounds=True))
    if rig.normals is not None:
        attributes.NORMAL = add(rig.normals.astype(f32), g.FLOAT, g.VEC3, target_kind=g.ARRAY_BUFFER)
    for s, (j, w) in enumerate(_joint_sets(rig.bones, rig.weights)):
        setattr(attributes, f"JOINTS_{s}", add(j, g.UNSIGNED_SHORT, g.VEC4, target_kind=g.ARRAY_BUFFER))
        setattr(attributes, f"WEIGHTS_{s}", add(w, g.FLOAT, g.VEC4, target_kind=g.ARRAY_BUFFER))
    indices = add(rig.faces.astype(np.uint32).reshape(-1), g.UNSIGNED_INT, g.SCALAR, target_kind=g.ELEMENT_ARRAY_BUFFER)
    morph = [g.Attributes(POSITION=add(t.astype(f32), g.FLOAT, g.VEC3, target_kind=g.ARRAY_BUFFER, bounds=True))
             for t in rig.targets]
    primitive = g.Primitive(attributes=attributes, indices=indices, mode=g.TRIANGLES, targets=morph or None)
    names = [f"example_{i:03d}" for i in range(len(rig.targets))]
    mesh = g.Mesh(name="sparsedeform", primitives=[primitive],
                  weights=[float(x) for x in rig.default_weights] if len(rig.targets) else None,
                  extras={"targetNames": names} if names else None)

    nb = len(rig.centroids)
    # Nodes: 0 the mesh, 1 the root joint, 2.. one joint per bone (bone b is node b + 2).
    nodes = [g.Node(name="sparsedeform", mesh=0, skin=0),
             g.Node(name="root", children=list(range(2, nb + 2)))]
    nodes += [g.Node(name=f"bone_{b:04d}", translation=[float(x) for x in rig.centroids[b]]) for b in range(nb)]
    ibm = np.tile(np.eye(4, dtype=f32), (nb + 1, 1, 1))
    ibm[1:, :3, 3] = -rig.centroids
    # glTF matrices are column-major: store the transpose of each row-major matrix.
    skin = g.Skin(name="bones", skeleton=1, joints=list(range(1, nb + 2)),
                  inverseBindMatrices=add(np.ascontiguousarray(ibm.transpose(0, 2, 1)), g.FLOAT, g.MAT4))

    animations = []
    if rig.n_frames:
        times = add((np.arange(rig.n_frames) / fps).astype(f32), g.FLOAT, g.SCALAR, bounds=True)
        samplers, channels = [], []
        for b in range(nb):
            for path, values in (("rotation", rig.rotations[:, b]), ("translation", rig.joint_translations[:, b])):
                samplers.append(g.AnimationSampler(input=times, output=add(values.astype(f32), g.FLOAT, g.VEC4 if path == "rotation" else g.VEC3),
                                                   interpolation="LINEAR"))
                channels.append(g.AnimationChannel(sampler=len(samplers) - 1, target=g.AnimationChannelTarget(node=b + 2, path=path)))
        if rig.blend_weights is not None and len(rig.targets):
            samplers.append(g.AnimationSampler(input=times, output=add(rig.blend_weights.astype(f32).reshape(-1), g.FLOAT, g.SCALAR),
                                               interpolation="LINEAR"))
            channels.append(g.AnimationChannel(sampler=len(samplers) - 1, target=g.AnimationChannelTarget(node=0, path="weights")))
        animations.append(g.Animation(name="track", samplers=samplers, channels=channels))

    gltf = g.GLTF2(asset=g.Asset(generator="sparsedeform", version="2.0"), scene=0,
                   scenes=[g.Scene(nodes=[0, 1])], nodes=nodes, meshes=[mesh], skins=[skin],
                   accessors=accessors, bufferViews=buffer_views, animations=animations,
                   buffers=[g.Buffer(byteLength=len(blob))])
    with atomic_write(target) as tmp:
        if binary:
            gltf.set_binary_blob(bytes(blob))
            gltf.save_binary(tmp)
        else:
            gltf.buffers[0].uri = "data:application/octet-stream;base64," + base64.b64encode(bytes(blob)).decode("ascii")
            gltf.save_json(tmp)


def _write_usd(target: Path, rig: _Rig, fps: float) -> None:
    from .usd import _pxr, new_stage

    _, _, UsdGeom, Vt = _pxr()
    from pxr import Gf, UsdSkel  # noqa: PLC0415

    nb = len(rig.centroids)
    joints = ["root"] + [f"root/bone_{b:04d}" for b in range(nb)]
    with atomic_write(target) as tmp:
        layer, stage = new_stage(tmp, target, fps, rig.n_frames)
        root = UsdSkel.Root.Define(stage, "/Rig")
        stage.SetDefaultPrim(root.GetPrim())
        skel = UsdSkel.Skeleton.Define(stage, "/Rig/Skeleton")
        skel.CreateJointsAttr(Vt.TokenArray(joints))
        bind = [Gf.Matrix4d(1.0)] + [Gf.Matrix4d(1.0).SetTranslate(Gf.Vec3d(*map(float, c))) for c in rig.centroids]
        skel.CreateBindTransformsAttr(Vt.Matrix4dArray(bind))
        skel.CreateRestTransformsAttr(Vt.Matrix4dArray(bind))

        mesh = UsdGeom.Mesh.Define(stage, "/Rig/Mesh")
        mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        mesh.CreateFaceVertexCountsAttr(Vt.IntArray([3] * len(rig.faces)))
        mesh.CreateFaceVertexIndicesAttr(Vt.IntArray(rig.faces.reshape(-1).astype(np.int32).tolist()))
        mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(rig.rest.astype(np.float32)))
        if rig.normals is not None:
            mesh.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(rig.normals.astype(np.float32)))
            mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
        binding = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
        binding.CreateSkeletonRel().SetTargets([skel.GetPath()])
        m = rig.bones.shape[1]
        ji = np.where(rig.bones >= 0, rig.bones + 1, 0).astype(np.int32)
        jw = np.where(rig.bones >= 0, rig.weights, 0.0).astype(np.float32)
        binding.CreateJointIndicesPrimvar(False, m).Set(Vt.IntArray.FromNumpy(ji.reshape(-1)))
        binding.CreateJointWeightsPrimvar(False, m).Set(Vt.FloatArray.FromNumpy(jw.reshape(-1)))
        binding.CreateGeomBindTransformAttr(Gf.Matrix4d(1.0))
        names = [f"example_{i:03d}" for i in range(len(rig.targets))]
        if names:
            binding.CreateBlendShapesAttr(Vt.TokenArray(names))
            paths = []
            for name, offsets in zip(names, rig.targets):
                shape = UsdSkel.BlendShape.Define(stage, mesh.GetPath().AppendChild(name))
                shape.CreateOffsetsAttr(Vt.Vec3fArray.FromNumpy(offsets.astype(np.float32)))
                paths.append(shape.GetPath())
            binding.CreateBlendShapeTargetsRel().SetTargets(paths)

        anim = UsdSkel.Animation.Define(stage, "/Rig/Skeleton/Animation")
        anim.CreateJointsAttr(Vt.TokenArray(joints))
        if names:
            anim.CreateBlendShapesAttr(Vt.TokenArray(names))
        translations, rotations = anim.CreateTranslationsAttr(), anim.CreateRotationsAttr()
        scales, shape_weights = anim.CreateScalesAttr(), anim.CreateBlendShapeWeightsAttr() if names else None
        ones = Vt.Vec3hArray.FromNumpy(np.ones((nb + 1, 3), dtype=np.float16))
        if rig.n_frames:
            for f in range(rig.n_frames):
                t = np.vstack([np.zeros(3), rig.joint_translations[f]]).astype(np.float32)
                # GfQuatf's memory layout is (x, y, z, w), as ours.
                q = np.vstack([[0.0, 0.0, 0.0, 1.0], rig.rotations[f]]).astype(np.float32)
                translations.Set(Vt.Vec3fArray.FromNumpy(t), float(f))
                rotations.Set(Vt.QuatfArray.FromNumpy(q), float(f))
                scales.Set(ones, float(f))
                if shape_weights is not None:
                    shape_weights.Set(Vt.FloatArray.FromNumpy(rig.blend_weights[f].astype(np.float32)), float(f))
        else:
            translations.Set(Vt.Vec3fArray.FromNumpy(np.vstack([np.zeros(3), rig.centroids]).astype(np.float32)))
            rotations.Set(Vt.QuatfArray.FromNumpy(np.tile(np.array([0.0, 0, 0, 1.0], dtype=np.float32), (nb + 1, 1))))
            scales.Set(ones)
            if shape_weights is not None:
                shape_weights.Set(Vt.FloatArray.FromNumpy(rig.default_weights.astype(np.float32)))
        UsdSkel.BindingAPI.Apply(skel.GetPrim()).CreateAnimationSourceRel().SetTargets([anim.GetPath()])
        layer.Save()
        del stage, layer
