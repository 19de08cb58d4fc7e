"""Open SRIF Studio's exports in Blender (background mode) and report what Blender made of them.
Usage: blender -b --factory-startup --python blender_check.py -- MESH.obj MORPH.glb T OUT.json
Imports the OBJ (with its MTL and texture) and the morph GLB into an empty scene, plays the GLB's
action to the frame of morph time T, and writes OUT.json: each object's vertex and face counts,
UV layers, the OBJ material's image, the GLB's shape keys and action frame range, and the vertex
positions of both (the GLB's as evaluated at T) in Blender's Z-up world."""
import json
import os
import sys

import bpy
import numpy

# Debian 12's Blender 3.4.1 ships a glTF importer that still uses numpy.bool, which NumPy 1.24
# (Debian 12's) removed; restore the alias so the importer runs. Our files are not involved.
if not hasattr(numpy, "bool"):
    numpy.bool = bool

obj_path, glb_path, t, out_path = sys.argv[sys.argv.index("--") + 1:]
t = float(t)
bpy.ops.wm.read_factory_settings(use_empty=True)
scene = bpy.context.scene


def imported(op, **kw):
    before = set(bpy.data.objects)
    op(**kw)
    meshes = [o for o in bpy.data.objects if o not in before and o.type == "MESH"]
    if len(meshes) != 1:
        raise SystemExit(f"expected one mesh object from {kw}, got {len(meshes)}")
    return meshes[0]


def world_positions(obj, evaluated):
    depsgraph = bpy.context.evaluated_depsgraph_get()
    o = obj.evaluated_get(depsgraph) if evaluated else obj
    mesh = o.to_mesh()
    m = o.matrix_world
    pts = [list(m @ v.co) for v in mesh.vertices]
    o.to_mesh_clear()
    return pts


report = {"blender": bpy.app.version_string}

obj = imported(bpy.ops.wm.obj_import, filepath=obj_path)
images = []
for slot in obj.material_slots:
    if slot.material and slot.material.use_nodes:
        for node in slot.material.node_tree.nodes:
            if node.type == "TEX_IMAGE" and node.image:
                img = node.image
                # Reading the pixels makes Blender load the file; a missing one gives none.
                pixels = len(img.pixels)
                images.append({"name": img.name, "file": os.path.basename(img.filepath), "size": list(img.size), "pixels": pixels})
report["obj"] = {
    "vertices": len(obj.data.vertices),
    "faces": len(obj.data.polygons),
    "uv_layers": [uv.name for uv in obj.data.uv_layers],
    "materials": [s.material.name for s in obj.material_slots if s.material],
    "images": images,
    "positions": world_positions(obj, False),
}

glb = imported(bpy.ops.import_scene.gltf, filepath=glb_path)
keys = glb.data.shape_keys
action = keys.animation_data.action if keys and keys.animation_data else None
fps = scene.render.fps / scene.render.fps_base
report["glb"] = {
    "vertices": len(glb.data.vertices),
    "faces": len(glb.data.polygons),
    "uv_layers": [uv.name for uv in glb.data.uv_layers],
    "shape_keys": [k.name for k in keys.key_blocks] if keys else [],
    "action": action.name if action else None,
    "frame_range": list(action.frame_range) if action else None,
    "fps": fps,
}
if action:
    # Morph time t is t of the action's length, counted from its first frame.
    start, end = action.frame_range
    frame = start + t * (end - start)
    scene.frame_set(int(frame), subframe=frame - int(frame))
    report["glb"]["frame"] = frame
    report["glb"]["key_values"] = [k.value for k in keys.key_blocks[1:]]
report["glb"]["positions"] = world_positions(glb, True)

with open(out_path + ".tmp", "w") as f:
    json.dump(report, f)
os.replace(out_path + ".tmp", out_path)
print("wrote", out_path)
