"""One artist's session with the release zip, in an environment that has only `bpy` and numpy.

    <blender-env>/bin/python tests/install/release_session.py --zip Z --training-python T --data D --out O

Run by test_release_install.py in each supported Blender (tools/release_envs.py): install the
zip the way Blender does, set a torch-only Training Python and check it, import a raw volume and
a VDB, train both, save with the asset external and embedded, reload, render to EXR, decode, a
sequence, and draw every panel and the preferences along the way. Nothing from the development
tree is imported except the drawing stand-in (tests/support/drawing.py, stdlib + bpy): the
extension runs from where Blender installed it. Prints one JSON object per step
(`{"step": ..., "seconds": ..., facts}`), ending with `{"step": "end"}`; a failed check prints
`{"step": ..., "error": ...}` and exits 1.
"""
from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
import time
import traceback
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "support"))

REPO = "neuvol_release"
MODULE = f"bl_ext.{REPO}.neuvol"
NOT_IN_BLENDER = ("numba", "llvmlite", "torch", "scipy", "skimage", "OpenEXR", "PIL")


class Check(AssertionError):
    pass


def check(condition, message: str) -> None:
    if not condition:
        raise Check(message)


def importable(name: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(name) is not None


class Session:
    def __init__(self, args):
        self.args = args
        self.out = Path(args.out).resolve()
        self.data = Path(args.data).resolve()
        self.bpy = None
        self.step_name = "start"

    def emit(self, **facts) -> None:
        print(json.dumps({"step": self.step_name, **facts}), flush=True)

    def ext(self, name: str):
        return importlib.import_module(f"{MODULE}.{name}")

    def draw_everything(self) -> dict[str, list[str]]:
        """Every panel of the extension (what its poll allows now) and the preferences."""
        import drawing

        bpy, context = self.bpy, self.bpy.context
        drawn = {}
        ui = self.ext("addon.ui.panels")
        for cls in ui.CLASSES:
            layout = drawing.draw(bpy, cls, context)
            if layout is not None:
                drawn[cls.__name__] = layout.texts()
        prefs = self.ext("addon.preferences")
        drawn["preferences"] = drawing.draw(bpy, prefs.NeuvolPreferences, context, self.ext("addon.package").preferences()).texts()
        return drawn

    # -------------------------------------------------------------------------------- steps
    def start(self):
        os.environ["BLENDER_USER_RESOURCES"] = str(self.out / "user")
        missing_before = [m for m in NOT_IN_BLENDER if not importable(m)]
        check(missing_before == list(NOT_IN_BLENDER),
              f"the environment is not bare: {sorted(set(NOT_IN_BLENDER) - set(missing_before))} importable")
        import bpy
        import numpy

        self.bpy = bpy
        return {"blender": bpy.app.version_string, "numpy": numpy.__version__, "python": sys.version.split()[0]}

    def install(self):
        bpy = self.bpy
        repo_dir = self.out / "extensions"
        repo_dir.mkdir()
        bpy.context.preferences.extensions.repos.new(name=REPO, module=REPO, custom_directory=str(repo_dir),
                                                      source="USER")
        result = bpy.ops.extensions.package_install_files(filepath=self.args.zip, repo=REPO, enable_on_install=True)
        check(result == {"FINISHED"}, f"install returned {result}")
        check(MODULE in bpy.context.preferences.addons, "the extension is not enabled after install")
        installed = Path(sys.modules[MODULE].__file__).resolve().parent
        check(installed.parent == repo_dir.resolve(), f"installed at {installed}, not in the repository folder")
        import numba
        import OpenEXR

        check(Path(numba.__file__).resolve().parents[1].name == "site-packages"
              and repo_dir.resolve() not in Path(numba.__file__).resolve().parents
              and "extensions" in Path(numba.__file__).parts, f"numba came from {numba.__file__}")
        check(not importable("torch"), "torch is importable in Blender: the Training Python test would prove nothing")
        for op in ("import_volume", "compress", "cancel_compress", "render", "decode_to_volume", "from_volume_object",
                   "from_fluid_domain", "check_training_python"):
            getattr(bpy.ops.neuvol, op).get_rna_type()  # KeyError when not registered
        return {"numba": numba.__version__, "openexr": OpenEXR.__version__,
                "openvdb": self.ext("addon.compat").openvdb_status()[0], "notes": self.ext("addon.compat").notes()}

    def preferences(self):
        prefs = self.ext("addon.package").preferences()
        tp = self.ext("addon.jobs.training_python")
        first = self.draw_everything()["preferences"]
        check(any("Not checked yet" in t for t in first), f"preferences before a check: {first}")

        results = {}
        for label, path in (("blender", ""), ("missing", str(self.out / "no-such-python")),
                            ("train", self.args.training_python)):
            prefs.python_path = path
            started = time.monotonic()
            check(self.bpy.ops.neuvol.check_training_python() == {"FINISHED"}, "check operator failed")
            tp._checks[tp.interpreter()].join(timeout=300)
            report = tp.last_report(tp.interpreter())
            check(report is not None, f"no report for {label}")
            shown = self.draw_everything()["preferences"]
            check(report.summary() in shown, f"{label}: the preferences do not show {report.summary()!r}: {shown}")
            results[label] = {"summary": report.summary(), "seconds": round(time.monotonic() - started, 1)}
        check("No module named 'torch'" in results["blender"]["summary"], results["blender"])
        check("no such program" in results["missing"]["summary"], results["missing"])
        train = tp.last_report(tp.interpreter())
        check(train.can_train and train.numba == "0.68.1" and train.torch.startswith("2.13.0"),
              f"the torch-only Training Python cannot train: {train}")
        return results

    def _compress(self, obj, epochs: int, **kwargs):
        """Train by epochs, never by time: the same asset however busy the machine is."""
        bpy = self.bpy
        result = bpy.ops.neuvol.compress(epochs=epochs, device="cpu", **kwargs)
        s = obj.neuvol
        check(result == {"FINISHED"} and s.status.startswith("done"), f"compress: {result} {s.status!r}")
        return {"status": s.status, "psnr_db": round(s.psnr_db, 2), "ratio": round(s.achieved_ratio, 1),
                "asset_bytes": s.asset_bytes}

    def raw(self):
        bpy = self.bpy
        bpy.ops.wm.read_homefile(app_template="", use_empty=True)
        bpy.ops.wm.save_as_mainfile(filepath=str(self.out / "scene.blend"))
        path = self.data / "volumes" / "fuel_64x33x32_uint8.raw"
        check(bpy.ops.neuvol.import_volume(filepath=str(path), size=2.0) == {"FINISHED"}, "raw import failed")
        obj = bpy.context.active_object
        check(tuple(obj.neuvol.source_dims) == (64, 33, 32), f"dims {tuple(obj.neuvol.source_dims)}")
        drawn = self.draw_everything()
        check({"NEUVOL_PT_main", "NEUVOL_PT_compress", "NEUVOL_PT_look", "NEUVOL_PT_output"} <= set(drawn),
              f"panels drawn: {sorted(drawn)}")
        facts = self._compress(obj, epochs=15, ratio=4)  # 37.5 dB, 2 s
        asset = self.out / "fuel.nvol"
        check(obj.neuvol.asset_path == "//fuel.nvol" and asset.is_file(), f"asset at {obj.neuvol.asset_path}")
        check(facts["psnr_db"] > 25, f"fuel trained to only {facts['psnr_db']} dB")
        obj.neuvol.embed = True
        check(len(self.ext("addon.scene.storage").embedded_bytes(obj)) == asset.stat().st_size, "embedded copy differs")
        bpy.ops.wm.save_mainfile()
        return {**facts, "original_shown": obj.neuvol.original is not None}

    def vdb(self):
        bpy = self.bpy
        frame = self.data / "sequences" / "smoke_plume" / "vdb" / "smoke_0030_64x96x64.vdb"
        if not self.ext("addon.compat").openvdb_status()[0]:
            try:
                bpy.ops.neuvol.import_volume(filepath=str(frame), use_sequence=False)
            except RuntimeError as err:
                check(f"{frame}: reading/writing .vdb needs OpenVDB" in str(err) and "Traceback" not in str(err),
                      f"VDB without OpenVDB: {err}")
                return {"skipped": "no OpenVDB module in this Blender", "message": str(err).strip()}
            raise Check("a VDB imported without an OpenVDB module")
        check(bpy.ops.neuvol.import_volume(filepath=str(frame), use_sequence=False) == {"FINISHED"}, "VDB import")
        obj = bpy.context.active_object
        check(obj.neuvol.source_grid == "density", f"grid {obj.neuvol.source_grid!r}")
        facts = self._compress(obj, epochs=10, ratio=20)  # 24.0 dB, 2 s
        asset = self.ext("addon.scene.storage").load_object_asset(obj)
        check(asset.header["source"]["name"] == frame.name, f"the asset names {asset.header['source']['name']}")
        check(not any((self.out / "user").rglob("*.npz")), "hand-over files were left behind")
        bpy.ops.wm.save_mainfile()
        return facts

    def reload(self):
        bpy = self.bpy
        bpy.ops.wm.read_homefile(app_template="", use_empty=True)
        bpy.ops.wm.open_mainfile(filepath=str(self.out / "scene.blend"))
        obj = bpy.data.objects["fuel"]
        storage = self.ext("addon.scene.storage")
        from_file = storage.load_object_asset(obj)
        moved = self.out / "fuel.nvol.moved"
        os.replace(self.out / "fuel.nvol", moved)
        try:
            storage.forget_cached(obj)
            embedded = storage.load_object_asset(obj)
        finally:
            os.replace(moved, self.out / "fuel.nvol")
        check(embedded.dims == from_file.dims == (64, 33, 32), "embedded asset differs from the file")
        return {"objects": sorted(o.name for o in bpy.data.objects if o.neuvol.is_neural)}

    def render(self):
        bpy = self.bpy
        from mathutils import Vector

        scene = bpy.context.scene
        obj = bpy.data.objects["fuel"]
        bpy.context.view_layer.objects.active = obj
        cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
        scene.collection.objects.link(cam)
        cam.location = obj.location + Vector((3.0, -3.0, 2.0))
        cam.rotation_euler = (obj.location - cam.location).to_track_quat("-Z", "Y").to_euler()
        scene.camera = cam
        scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = 64, 48, 100
        obj.neuvol.density_scale = 4.0
        exr = self.out / "neural.exr"
        check(bpy.ops.neuvol.render(filepath=str(exr)) == {"FINISHED"}, "render failed")
        rgba, depth = self.ext("core.render.image_files").load_exr(exr)
        check(rgba.shape == (48, 64, 4) and depth is not None, f"EXR shape {rgba.shape}, depth {depth is not None}")
        check(rgba[..., 3].max() > 0.05, f"the render is empty (alpha max {rgba[..., 3].max():.3f})")
        return {"alpha_max": round(float(rgba[..., 3].max()), 3), "covered": round(float((rgba[..., 3] > 0.01).mean()), 3)}

    def decode(self):
        bpy = self.bpy
        if not self.ext("addon.compat").openvdb_status()[0]:
            try:
                bpy.ops.neuvol.decode_to_volume(resolution=(16, 8, 8))
            except RuntimeError as err:
                check("OpenVDB" in str(err), f"decode without OpenVDB: {err}")
                return {"skipped": "no OpenVDB module in this Blender", "message": str(err).strip()}
            raise Check("decoded to a VDB without an OpenVDB module")
        check(bpy.ops.neuvol.decode_to_volume(resolution=(16, 8, 8)) == {"FINISHED"}, "decode failed")
        obj = bpy.data.objects["fuel"]
        path = bpy.path.abspath(obj.neuvol.decoded.data.filepath)
        back = self.ext("core.volume.files").read_volume(path)
        check(back.dims == (16, 8, 8) and 0.1 < back.data.max() <= 1.0, f"decoded {back.dims}, max {back.data.max()}")
        return {"file": Path(path).name}

    def sequence(self):
        bpy = self.bpy
        openvdb = self.ext("addon.compat").openvdb_status()[0]
        if openvdb:
            pattern, frames, count = self.data / "sequences/smoke_plume/vdb/smoke_####_64x96x64.vdb", "10-13", 4
        else:
            pattern, frames, count = self.data / "sequences/smoke_plume/raw/smoke_####_64x96x64_float32.raw", "9-39:10", 4
        check(bpy.ops.neuvol.import_volume(filepath=str(pattern), frames=frames) == {"FINISHED"}, "sequence import")
        obj = bpy.context.active_object
        check(obj.neuvol.source_frame_count == count, f"{obj.neuvol.source_frame_count} frames")
        self.draw_everything()
        obj.neuvol.keyframe_every = 3
        facts = self._compress(obj, epochs=2, ratio=8)
        check(f"over {count} frames" in facts["status"], facts["status"])
        if openvdb:
            check(bpy.ops.neuvol.decode_to_volume(resolution=(8, 12, 8)) == {"FINISHED"}, "sequence decode")
            files = sorted(Path(bpy.path.abspath(obj.neuvol.decoded.data.filepath)).parent.glob("*.vdb"))
            check(len(files) == count, f"decoded {len(files)} frames")
            facts["decoded_frames"] = len(files)
        bpy.ops.wm.save_mainfile()
        return {**facts, "source": pattern.suffix}

    def production(self):
        """The volume as a production scene holds it: inside a collection that only a collection
        instance shows, rendered with F12 (Cycles) as much as where it stands itself."""
        bpy = self.bpy
        scene = bpy.context.scene
        obj = bpy.data.objects["fuel"]
        obj.neuvol.final_render = "neural"
        smoke = bpy.data.collections.new("Smoke")
        scene.collection.children.link(smoke)
        for collection in list(obj.users_collection):
            collection.objects.unlink(obj)
        smoke.objects.link(obj)
        for other in [o for o in scene.objects if o.neuvol.is_neural and o is not obj] + [obj.neuvol.decoded]:
            if other is not None:
                other.hide_render = True
        scene.render.engine = "CYCLES"
        scene.cycles.samples = 1
        scene.render.film_transparent = True
        scene.render.resolution_x, scene.render.resolution_y = 64, 48

        def f12(name):
            scene.render.filepath = str(self.out / f"{name}.exr")
            scene.render.image_settings.file_format = "OPEN_EXR"
            check(bpy.ops.render.render(write_still=True) == {"FINISHED"}, f"F12 {name} failed")
            return self.ext("core.render.image_files").load_exr(self.out / f"{name}.exr")[0][..., 3]

        direct = f12("direct")
        instancer = bpy.data.objects.new("Smoke instance", None)
        instancer.instance_type, instancer.instance_collection = "COLLECTION", smoke
        scene.collection.objects.link(instancer)
        bpy.context.view_layer.layer_collection.children["Smoke"].exclude = True
        instanced = f12("instanced")
        check(direct.max() > 0.05 and abs(float(instanced.mean()) - float(direct.mean())) < 1e-3,
              f"through the instance {instanced.mean():.4f}, directly {direct.mean():.4f}")
        return {"alpha_direct": round(float(direct.mean()), 4), "alpha_instanced": round(float(instanced.mean()), 4)}

    def run(self) -> int:
        for name in ("start", "install", "preferences", "raw", "vdb", "reload", "render", "decode", "sequence",
                     "production"):
            self.step_name = name
            started = time.monotonic()
            try:
                facts = getattr(self, name)()
            except Exception as exc:  # noqa: BLE001 - reported to the test with its traceback
                self.emit(error=f"{type(exc).__name__}: {exc}", traceback=traceback.format_exc()[-3000:])
                return 1
            self.emit(seconds=round(time.monotonic() - started, 1), **(facts or {}))
        self.step_name = "end"
        self.emit()
        return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--zip", required=True)
    parser.add_argument("--training-python", required=True)
    parser.add_argument("--data", required=True, help="../shared/data")
    parser.add_argument("--out", required=True, help="an empty folder for the session's files")
    return Session(parser.parse_args()).run()


if __name__ == "__main__":
    code = main()
    sys.stdout.flush()
    os._exit(code)  # skip bpy's atexit teardown: it can crash after a session that loaded the GPU module
