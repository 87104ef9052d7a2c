"""File › External Data entries for neural volumes: what Blender's Pack Resources, Find Missing
Files and Report Missing Files do for images and caches, for the assets and sources
(`addon/scene/storage.py`)."""
from __future__ import annotations

import bpy

from ..scene import storage


class NEUVOL_OT_find_missing_files(bpy.types.Operator):
    """Search a folder and its subfolders for the neural volumes' missing assets and sources, by file name"""

    bl_idname = "neuvol.find_missing_files"
    bl_label = "Find Missing Neural Volume Files"
    bl_options = {"REGISTER", "UNDO"}

    directory: bpy.props.StringProperty(name="Folder", subtype="DIR_PATH",
                                        description="Folder searched (with its subfolders) for the missing files")

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        found, missing = storage.find_missing(bpy.path.abspath(self.directory))
        self.report({"WARNING"} if missing else {"INFO"},
                    f"Found {found} neural volume file(s)" + (f"; {missing} still missing" if missing else ""))
        return {"FINISHED"}


class NEUVOL_OT_report_missing_files(bpy.types.Operator):
    """Report every neural volume asset and source file that cannot be found"""

    bl_idname = "neuvol.report_missing_files"
    bl_label = "Report Missing Neural Volume Files"

    def execute(self, context):
        missing = storage.missing_files()
        for obj, prop, path in missing:
            self.report({"WARNING"}, f"{obj.name}: {'asset' if prop == 'asset_path' else 'source'} {path} not found")
        if not missing:
            self.report({"INFO"}, "No neural volume file is missing")
        return {"FINISHED"}


class NEUVOL_OT_pack_assets(bpy.types.Operator):
    """Embed every neural volume's asset in the .blend, whatever its size, so the file alone is enough (Automatically Pack Resources does it at each save)"""

    bl_idname = "neuvol.pack_assets"
    bl_label = "Pack Neural Volume Assets"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        packed, missing = storage.pack_assets()
        self.report({"WARNING"} if missing else {"INFO"},
                    f"Packed {packed} neural volume asset(s)" + (f"; {missing} not found" if missing else ""))
        return {"FINISHED"}


def menu_external_data(self, context) -> None:
    self.layout.separator()
    self.layout.operator(NEUVOL_OT_pack_assets.bl_idname)
    self.layout.operator(NEUVOL_OT_find_missing_files.bl_idname)
    self.layout.operator(NEUVOL_OT_report_missing_files.bl_idname)


CLASSES = (NEUVOL_OT_pack_assets, NEUVOL_OT_find_missing_files, NEUVOL_OT_report_missing_files)


def register() -> None:
    bpy.types.TOPBAR_MT_file_external_data.append(menu_external_data)


def unregister() -> None:
    bpy.types.TOPBAR_MT_file_external_data.remove(menu_external_data)
