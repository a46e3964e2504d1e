"""Blender as an independent reader of our glTF export (run *inside* Blender).

    blender -b --factory-startup --python -m sparsedeform.blender_check -- ...

is not how Blender takes modules, so :func:`run_blender` runs this file as a script:

    blender -b --factory-startup --python blender_check.py -- IN.glb OUT.npz FPS FRAMES [PNG]

It imports ``IN.glb`` with Blender's own glTF importer, evaluates the depsgraph (armature
and shape keys) at each frame of ``FRAMES`` (comma separated Blender frames, may be empty)
and writes ``OUT.npz``: ``vertices`` (F, V, 3) in glTF's axes (Blender's importer turns Y-up
into Z-up; this undoes it), ``frames``, and ``frame_start``/``frame_end`` of the imported
action. With ``PNG`` it also renders the middle frame with Cycles on the CPU (small, few
samples). Blender's Python is its own, so everything travels through files.

Blender 3.4's glTF importer still uses ``numpy.bool``, removed in numpy 1.24: set back first.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Optional, Sequence

__all__ = ["run_blender", "blender_path"]


def blender_path() -> Optional[str]:
    """The ``blender`` executable on PATH, or None."""
    return shutil.which("blender")


def run_blender(glb, out, fps: float, frames: Sequence[int], png=None, timeout: float = 300.0) -> None:
    """Run this file in headless Blender on ``glb``; results in ``out`` (see the module)."""
    frames = [int(f) for f in frames]
    if not frames:
        raise ValueError("run_blender needs at least one frame to read back")
    exe = blender_path()
    if exe is None:
        raise FileNotFoundError("blender is not on PATH")
    args = [exe, "-b", "--factory-startup", "--python-exit-code", "1", "--python", str(Path(__file__).resolve()), "--",
            str(glb), str(out), repr(float(fps)), ",".join(str(int(f)) for f in frames)] + ([str(png)] if png else [])
    env = dict(os.environ)
    # Blender must use its own Python packages, not this environment's.
    env.pop("PYTHONPATH", None)
    env.pop("PYTHONHOME", None)
    # Blender's embedded Python finds its standard library from the first `python3` on PATH;
    # under pyenv (or any Python whose bin folder leads PATH) that is this interpreter's, whose
    # stdlib has none of the system's dist-packages (numpy): leave this Python's folders out.
    own = {os.path.realpath(os.path.join(p, "bin")) for p in (sys.prefix, sys.base_prefix, sys.exec_prefix)}
    env["PATH"] = os.pathsep.join(d for d in env.get("PATH", "").split(os.pathsep) if d and os.path.realpath(d) not in own)
    r = subprocess.run(args, capture_output=True, text=True, timeout=timeout, env=env)
    if r.returncode != 0 or not Path(out).exists() or (png and not Path(png).exists()):
        raise RuntimeError(f"blender failed ({r.returncode}):\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}")


def _inside_blender(argv: Sequence[str]) -> None:
    import numpy

    if not hasattr(numpy, "bool"):
        numpy.bool = bool  # Blender 3.4's glTF importer needs it (removed in numpy 1.24)
    import bpy  # noqa: PLC0415

    glb, out, fps, frames = argv[0], argv[1], float(argv[2]), [int(f) for f in argv[3].split(",") if f]
    png = argv[4] if len(argv) > 4 else None
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.render.fps = int(round(fps))
    scene.render.fps_base = scene.render.fps / fps
    bpy.ops.import_scene.gltf(filepath=glb)
    meshes = [o for o in scene.objects if o.type == "MESH"]
    if len(meshes) != 1:
        raise SystemExit(f"expected one mesh object, found {len(meshes)}")
    obj = meshes[0]
    if obj.data.shape_keys is not None:
        # Blender 3.4's importer widens a shape key's slider range to its *first* animated
        # weight only (`min(coords[1:2])` in gltf2_blender_animation_weight.py), so later
        # weights outside [0, 1] are clamped. glTF morph weights are unbounded: undo the clamp.
        for kb in obj.data.shape_keys.key_blocks:
            kb.slider_min, kb.slider_max = -10.0, 10.0
    start, end = scene.frame_start, scene.frame_end
    for o in scene.objects:
        ad = o.animation_data
        if ad is not None and ad.action is not None:
            start, end = ad.action.frame_range
    out_v = []
    for f in frames:
        scene.frame_set(f)
        dg = bpy.context.evaluated_depsgraph_get()
        ev = obj.evaluated_get(dg)
        me = ev.to_mesh()
        co = numpy.empty(len(me.vertices) * 3)
        me.vertices.foreach_get("co", co)
        co = co.reshape(-1, 3)
        m = numpy.array(ev.matrix_world)
        co = co @ m[:3, :3].T + m[:3, 3]
        ev.to_mesh_clear()
        # Blender (x, y, z) = glTF (x, -z, y).
        out_v.append(numpy.stack([co[:, 0], co[:, 2], -co[:, 1]], axis=1))
    numpy.savez(out, vertices=numpy.array(out_v).reshape(len(frames), -1, 3), frames=numpy.array(frames),
                frame_start=start, frame_end=end, n_vertices=len(obj.data.vertices))
    if png:
        _render(scene, obj, png, frames[len(frames) // 2] if frames else start)


def _render(scene, obj, png: str, frame) -> None:
    import bpy  # noqa: PLC0415
    import mathutils  # noqa: PLC0415

    scene.frame_set(int(frame))
    dg = bpy.context.evaluated_depsgraph_get()
    ev = obj.evaluated_get(dg)
    corners = [ev.matrix_world @ mathutils.Vector(c) for c in ev.bound_box]
    lo = mathutils.Vector([min(c[i] for c in corners) for i in range(3)])
    hi = mathutils.Vector([max(c[i] for c in corners) for i in range(3)])
    centre, size = (lo + hi) / 2, (hi - lo).length
    cam_data = bpy.data.cameras.new("camera")
    cam = bpy.data.objects.new("camera", cam_data)
    scene.collection.objects.link(cam)
    cam.location = centre + mathutils.Vector((0.9, -1.6, 0.8)) * size
    cam.rotation_euler = (centre - cam.location).to_track_quat("-Z", "Y").to_euler()
    scene.camera = cam
    sun = bpy.data.objects.new("sun", bpy.data.lights.new("sun", type="SUN"))
    sun.rotation_euler = (0.7, 0.2, 0.6)
    sun.data.energy = 4.0
    scene.collection.objects.link(sun)
    world = bpy.data.worlds.new("world")
    world.color = (0.25, 0.27, 0.3)
    scene.world = world
    material = bpy.data.materials.new("skin")
    material.diffuse_color = (0.8, 0.62, 0.5, 1.0)
    material.use_nodes = True
    material.node_tree.nodes["Principled BSDF"].inputs["Base Color"].default_value = (0.8, 0.62, 0.5, 1.0)
    obj.data.materials.clear()
    obj.data.materials.append(material)
    for poly in obj.data.polygons:
        poly.use_smooth = True
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = 24
    scene.cycles.use_denoising = False  # Debian's Blender is built without OpenImageDenoise
    scene.render.resolution_x, scene.render.resolution_y = 480, 360
    scene.render.resolution_percentage = 100
    scene.render.film_transparent = False
    scene.render.image_settings.file_format = "PNG"
    scene.render.filepath = png
    bpy.ops.render.render(write_still=True)


if __name__ == "__main__" and "--" in sys.argv:
    try:
        import bpy  # noqa: F401, PLC0415
    except ImportError:
        pass
    else:
        _inside_blender(sys.argv[sys.argv.index("--") + 1:])
