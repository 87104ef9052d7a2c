"""What the add-on runs at render/decode/preview time works with only what Blender's own Python
has: numpy (Blender) and numba + llvmlite (bundled wheels), not scipy, scikit-image, OpenEXR,
Pillow or torch. Checked in a subprocess whose import system refuses those modules."""
from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest

from support.blender import ROOT, require_openvdb

pytestmark = pytest.mark.blender

NOT_IN_BLENDER = ("scipy", "skimage", "OpenEXR", "Imath", "PIL", "torch")

PROBE = textwrap.dedent("""
    import importlib.abc, json, sys
    refused = set(sys.argv[2].split(","))

    class Refuse(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in refused:
                raise ImportError(f"{name} is not in Blender's Python")

    sys.meta_path.insert(0, Refuse())
    import numpy as np
    from neuvol.core.asset.format import load_asset
    from neuvol.core.render.camera import Camera
    from neuvol.core.evaluation.evaluator import AssetField, decode_normalised
    from neuvol.core.render.cpu_renderer import RenderSettings, render
    from neuvol.core.render.transfer import TransferFunction
    from neuvol.core.volume.volume import Volume
    from neuvol.core.volume.files import write_volume

    asset = load_asset(sys.argv[1])
    field = AssetField(asset)
    tf = TransferFunction(np.array([[0.0, 0, 0, 0, 0], [0.3, 1, 0.5, 0.2, 0], [1.0, 1, 1, 1, 1]]), opacity_scale=4.0)
    camera = Camera.orbit(30, 20, 3.0, 40, 24, 16, target=(0.5, 0.5, 0.5))
    image = render(field, camera, tf, RenderSettings())
    data = decode_normalised(asset, (8, 6, 4))
    write_volume(sys.argv[3], Volume(data, grid_name="density"), grid_name="density")
    print(json.dumps({"alpha": float(image.rgba[..., 3].max()), "skipping": field.bricks is not None,
                      "loaded": sorted(m for m in refused if m in sys.modules)}))
""")


def test_render_decode_and_vdb_export_need_only_numpy_and_numba(addon, fuel_asset, tmp_path):
    require_openvdb()
    run = subprocess.run([sys.executable, "-c", PROBE, str(fuel_asset), ",".join(NOT_IN_BLENDER),
                          str(tmp_path / "d.vdb")], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr.strip().splitlines()[-1]
    result = json.loads(run.stdout.strip().splitlines()[-1])
    assert result["skipping"] and result["alpha"] > 0.05 and result["loaded"] == []
    assert (tmp_path / "d.vdb").is_file()
