"""The Blender script an OBJ export ships (``<stem>_blender.py``): Blender's OBJ importers read the MTL's
maps wrongly and no MTL option changes that (docs/export.md, "OBJ in Blender"), so the export carries the
step that makes the material what the MTL says. The script is plain bpy, tested in headless Blender
(tests/test_export_blender.py)."""

from __future__ import annotations

from polarface.export.maps import ExportAsset

#: Principled *Specular* (Blender 3.x; *Specular IOR Level* at IOR 1.5 in 4.x) per unit of k_s:
#: F0 = 0.08 · Specular, and polarface's F0 = 0.04 · k_s.
SPECULAR_PER_GAIN = 0.5

_BODY = '''
import os

import bpy


def _folder():
    """The folder of this script: __file__ (blender --python), else the text block's file (Text Editor)."""
    here = globals().get("__file__") or ""
    if os.path.isfile(os.path.join(os.path.dirname(here), OBJ)):
        return os.path.dirname(here)
    for text in bpy.data.texts:
        path = bpy.path.abspath(text.filepath) if text.filepath else ""
        if path and os.path.isfile(os.path.join(os.path.dirname(path), OBJ)):
            return os.path.dirname(path)
    raise RuntimeError(f"{OBJ} not found beside this script: keep the export's files together")


def _materials():
    """The export's materials on the scene's objects; imports the OBJ first when there are none."""
    def found():
        return {slot.material for obj in bpy.context.scene.objects for slot in obj.material_slots
                if slot.material is not None and slot.material.name.startswith(MATERIAL)}

    if not found():
        path = os.path.join(_folder(), OBJ)
        if hasattr(bpy.ops.wm, "obj_import"):  # Blender 3.2+: the C++ importer
            bpy.ops.wm.obj_import(filepath=path)
        else:
            bpy.ops.import_scene.obj(filepath=path)
    return found()


def _link_through(tree, image, socket, node_type, name, into):
    """image.Color -> input `into` of a node of node_type (the one the importer made, else a new one) -> socket."""
    node = tree.nodes.get(name) or next((link.to_node for link in image.outputs["Color"].links
                                         if link.to_node.bl_idname == node_type), None)
    if node is None:
        node = tree.nodes.new(node_type)
        node.location = (image.location[0] + 280, image.location[1])
    node.name = node.label = name
    for end in (socket, node.inputs[into]):
        for link in list(end.links):
            tree.links.remove(link)
    tree.links.new(image.outputs["Color"], node.inputs[into])
    tree.links.new(node.outputs[0], socket)
    return node


def fix(material):
    tree = material.node_tree
    bsdf = next(n for n in tree.nodes if n.type == "BSDF_PRINCIPLED")
    for image in [n for n in tree.nodes if n.type == "TEX_IMAGE" and n.image is not None]:
        name = os.path.basename(bpy.path.abspath(image.image.filepath))
        if name not in COLOUR_SPACE:
            continue
        image.image.colorspace_settings.name = COLOUR_SPACE[name]
        if name == NORMAL:
            node = _link_through(tree, image, bsdf.inputs["Normal"], "ShaderNodeNormalMap", "polarface normal map",
                                 "Color")
            node.space = "TANGENT"
            node.inputs["Strength"].default_value = 1.0
        elif name == SPECULAR:
            socket = bsdf.inputs.get("Specular") or bsdf.inputs.get("Specular IOR Level")
            node = _link_through(tree, image, socket, "ShaderNodeMath", "polarface specular", 0)
            node.operation = "MULTIPLY"
            node.inputs[1].default_value = SPECULAR_PER_TEXEL
            if socket.name == "Specular IOR Level":  # Blender 4.x: F0 from the IOR, scaled by 2 x the level
                bsdf.inputs["IOR"].default_value = 1.5
    bsdf.inputs["Roughness"].default_value = ROUGHNESS
    bsdf.inputs["Metallic"].default_value = 0.0


for _material in _materials():
    fix(_material)
    print(f"polarface: {_material.name}: {NORMAL} and {SPECULAR} Non-Color, {BASE_COLOR} sRGB, normal map "
          f"connected, Specular = {SPECULAR_PER_TEXEL:g} x {SPECULAR}, Roughness {ROUGHNESS:g}")
'''


def blender_script(asset: ExportAsset, obj_name: str, material: str, images: dict[str, str]) -> str:
    """The script's text for the OBJ ``obj_name`` whose material ``material`` uses ``images``
    (key -> file name: base_color, normal, specular)."""
    fit = asset.roughness
    per_texel = SPECULAR_PER_GAIN * asset.specular_scale  # specular.png holds k_s / specular_scale
    head = (
        f'"""polarface export: {obj_name} in Blender with its maps read as written.\n\n'
        "Blender's OBJ importers read the MTL wrongly for this material, and no MTL option changes it: the\n"
        f"default importer (File > Import > Wavefront (.obj)) reads {images['normal']} and {images['specular']} as\n"
        "sRGB colour (a wrongly lit, blocky face); both plug the specular map straight into the Principled\n"
        "Specular (F0 = 0.08 k_s, twice polarface's); the legacy importer also takes the roughness from Ns.\n"
        f"Run this file in Blender (Scripting > Open > Run Script, or `blender --python {obj_name[:-4]}_blender.py`):\n"
        f"it imports {obj_name} from its folder unless the scene already has it, then sets {images['normal']}\n"
        f"and {images['specular']} to Non-Color, {images['base_color']} to sRGB, connects the normal map through a\n"
        f"tangent-space Normal Map node, Specular = {per_texel:.6g} x {images['specular']} (F0 = 0.04 k_s),\n"
        f'Roughness {fit.roughness:.6f}, Metallic 0. See docs/export.md of polarface."""\n\n'
        f"OBJ = {obj_name!r}\nMATERIAL = {material!r}\n"
        f"BASE_COLOR, NORMAL, SPECULAR = {images['base_color']!r}, {images['normal']!r}, {images['specular']!r}\n"
        "COLOUR_SPACE = {BASE_COLOR: 'sRGB', NORMAL: 'Non-Color', SPECULAR: 'Non-Color'}\n"
        f"SPECULAR_PER_TEXEL = {per_texel:.6g}\nROUGHNESS = {fit.roughness:.6f}\n"
    )
    return head + _BODY
