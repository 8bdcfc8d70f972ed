"""Blender (headless) check of a polarface glTF or OBJ export: import, inspect the Principled BSDF, render.

    blender -b --factory-startup --python tools/blender/render_gltf.py -- JOB.json

JOB.json: {"glbs": [{"path": ... (.glb/.gltf, or .obj: Blender's default OBJ importer), "out": ...EXR,
"script": optional, a python file run instead of the import, as `blender --python` would (the OBJ
export's <stem>_blender.py)}], "camera": {"transform_matrix": 4x4 camera-to-world
(OpenGL axes, the capture's world = the glTF's coordinates), "fl_x", "w", "h"}, "light_position": [x,y,z]
(glTF coordinates), "samples": N, "report": ...json}

The glTF importer turns glTF's +Y-up into Blender's +Z-up ((x, y, z) -> (x, -z, y)); the camera and the
light are mapped the same way. Cycles on the CPU, direct light only (max_bounces 0), a point light of
zero radius, a black world, film transparent (alpha = the head's mask), linear 32-bit EXR out.
"""

import json
import sys

import numpy as np

np.bool = bool  # Blender 3.4's glTF importer uses np.bool, which numpy >= 1.24 removed

import bpy
from mathutils import Matrix

GLTF_TO_BLENDER = Matrix(((1, 0, 0, 0), (0, 0, -1, 0), (0, 1, 0, 0), (0, 0, 0, 1)))


def linked_from(socket):
    """(node, socket name) feeding `socket`, or None."""
    if not socket.is_linked:
        return None
    link = socket.links[0]
    return link.from_node, link.from_socket.name


def upstream_images(socket, depth=0):
    """Image texture nodes anywhere upstream of `socket` (through math/separate/normal-map nodes)."""
    out = []
    if depth > 6 or not socket.is_linked:
        return out
    node = socket.links[0].from_node
    if node.type == "TEX_IMAGE":
        out.append({"image": node.image.name if node.image else None,
                    "colorspace": node.image.colorspace_settings.name if node.image else None,
                    "output": socket.links[0].from_socket.name})
    for s in node.inputs:
        out.extend(upstream_images(s, depth + 1))
    return out


def inspect_material(obj):
    mat = obj.active_material
    nodes = mat.node_tree.nodes
    bsdf = next(n for n in nodes if n.type == "BSDF_PRINCIPLED")
    info = {"material": mat.name, "inputs": {}}
    for name in ("Base Color", "Normal", "Specular", "Roughness", "Metallic", "Specular Tint"):
        sock = bsdf.inputs.get(name)
        if sock is None:
            continue
        src = linked_from(sock)
        entry = {"linked": src is not None}
        if src is not None:
            entry["from_node"] = src[0].type
            entry["images"] = upstream_images(sock)
            if src[0].type == "MATH":
                entry["math"] = {"operation": src[0].operation, "value": src[0].inputs[1].default_value}
            if src[0].type == "NORMAL_MAP":
                entry["normal_map_space"] = src[0].space
                entry["normal_map_strength"] = src[0].inputs["Strength"].default_value
        else:
            v = sock.default_value
            entry["value"] = float(v) if isinstance(v, float) else list(v)
        info["inputs"][name] = entry
    info["distribution"] = bsdf.distribution
    # The importer's "glTF Material Output" group node keeps the glTF values it does not convert
    # (e.g. KHR_materials_specular's specularTexture) for a re-export; it does not render.
    info["gltf_output"] = {}
    for node in nodes:
        if node.type == "GROUP" and node.node_tree and node.node_tree.name.startswith("glTF"):
            for sock in node.inputs:
                entry = {"linked": sock.is_linked}
                if sock.is_linked:
                    entry["images"] = upstream_images(sock)
                info["gltf_output"][sock.name] = entry
    return info


def setup_scene(job):
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = int(job.get("samples", 16))
    scene.cycles.use_denoising = False
    scene.cycles.max_bounces = 0
    scene.cycles.use_adaptive_sampling = False
    scene.cycles.filter_width = 0.01  # one ray through each pixel's area, no reconstruction blur
    scene.cycles.seed = 0
    scene.render.threads_mode = "FIXED"
    scene.render.threads = int(job.get("threads", 2))
    scene.render.film_transparent = True
    cam = job["camera"]
    scene.render.resolution_x = int(cam["w"])
    scene.render.resolution_y = int(cam["h"])
    scene.render.resolution_percentage = 100
    scene.render.image_settings.file_format = "OPEN_EXR"
    scene.render.image_settings.color_depth = "32"
    scene.render.image_settings.color_mode = "RGBA"
    scene.view_settings.view_transform = "Standard"
    world = bpy.data.worlds.new("black")
    world.use_nodes = True
    world.node_tree.nodes["Background"].inputs["Strength"].default_value = 0.0
    scene.world = world

    cam_data = bpy.data.cameras.new("camera")
    cam_data.sensor_fit = "HORIZONTAL"
    cam_data.sensor_width = 36.0
    cam_data.lens = float(cam["fl_x"]) * 36.0 / float(cam["w"])
    cam_data.clip_start = 1e-3
    cam_obj = bpy.data.objects.new("camera", cam_data)
    scene.collection.objects.link(cam_obj)
    cam_obj.matrix_world = GLTF_TO_BLENDER @ Matrix(cam["transform_matrix"])
    scene.camera = cam_obj

    light = bpy.data.lights.new("flash", type="POINT")
    light.energy = float(job.get("light_watts", 100.0))
    light.shadow_soft_size = 0.0
    light_obj = bpy.data.objects.new("flash", light)
    scene.collection.objects.link(light_obj)
    light_obj.location = (GLTF_TO_BLENDER @ Matrix.Translation(job["light_position"])).to_translation()
    return scene


def main():
    with open(sys.argv[sys.argv.index("--") + 1]) as fh:
        job = json.load(fh)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = setup_scene(job)
    report = {"blender": bpy.app.version_string, "renders": []}
    for item in job["glbs"]:
        before = set(bpy.data.objects)
        if item.get("script"):
            with open(item["script"]) as fh:
                exec(compile(fh.read(), item["script"], "exec"), {"__file__": item["script"], "__name__": "__main__"})
        elif item["path"].lower().endswith(".obj"):
            bpy.ops.wm.obj_import(filepath=item["path"])
        else:
            bpy.ops.import_scene.gltf(filepath=item["path"])
        new = [o for o in bpy.data.objects if o not in before]
        meshes = [o for o in new if o.type == "MESH"]
        entry = {"path": item["path"], "meshes": len(meshes)}
        if meshes:
            obj = meshes[0]
            entry.update(inspect_material(obj))
            corners = np.array([obj.matrix_world @ v.co for v in obj.data.vertices])
            entry["bbox_blender"] = [corners.min(0).tolist(), corners.max(0).tolist()]
            entry["uv_layers"] = [layer.name for layer in obj.data.uv_layers]
        scene.render.filepath = item["out"]
        bpy.ops.render.render(write_still=True)
        for o in new:
            bpy.data.objects.remove(o, do_unlink=True)
        report["renders"].append(entry)
    with open(job["report"], "w") as fh:
        json.dump(report, fh, indent=1)


main()
