import json

import numpy as np
import pytest

from neuvol.core.errors import NeuvolError
from neuvol.core.render.transfer import (TransferFunction, load_tf, lookup, max_alpha_over, presets,
                                  resolve_tf, save_tf)

POINTS = [[0.0, 0, 0, 0, 0], [0.25, 0.5, 0.1, 0.2, 0.0], [0.6, 1, 0.5, 0, 0.3], [1.0, 1, 1, 1, 1]]


def test_json_round_trip(tmp_path):
    tf = TransferFunction(np.array(POINTS), opacity_scale=2.5)
    path = tmp_path / "tf.json"
    save_tf(path, tf)
    back = load_tf(path)
    assert np.array_equal(back.points, tf.points) and back.opacity_scale == 2.5
    assert json.loads(path.read_text())["format"] == "neuvol-tf"
    assert [p.name for p in tmp_path.iterdir()] == ["tf.json"]  # no temp file left behind


def test_presets_load_and_resolve_by_name():
    names = presets()
    assert {"grayscale", "bone", "smoke", "fire"} <= set(names)
    for name in names:
        tf = resolve_tf(name)
        assert tf.points[0, 4] == 0.0  # every preset leaves the lowest densities empty


def test_texture_holds_the_curve_at_texel_centres_and_filters_linearly():
    tf = TransferFunction(np.array(POINTS), resolution=64)
    tex = tf.texture()
    centres = (np.arange(64) + 0.5) / 64
    assert np.allclose(tex, tf.evaluate(centres))
    v = np.array([centres[10], 0.5 * (centres[20] + centres[21]), 0.0, 1.0], dtype=np.float32)
    got = lookup(tex, v)
    assert np.allclose(got[0], tex[10], atol=1e-6)
    assert np.allclose(got[1], 0.5 * (tex[20] + tex[21]), atol=1e-6)
    assert np.allclose(got[2], tex[0]) and np.allclose(got[3], tex[-1])  # clamp addressing


def test_max_alpha_over_bounds_every_lookup_in_the_interval():
    tf = TransferFunction(np.array([[0, 0, 0, 0, 0], [0.3, 0, 0, 0, 0], [0.31, 1, 1, 1, 0.5], [1, 1, 1, 1, 0.5]]))
    tex = tf.texture()
    rng = np.random.default_rng(0)
    lo = rng.random(200).astype(np.float32) * 0.5
    hi = np.minimum(lo + rng.random(200).astype(np.float32) * 0.1, 1)
    bound = max_alpha_over(tex, lo, hi)
    for a, b, m in zip(lo, hi, bound):
        inside = lookup(tex, np.linspace(a, b, 50, dtype=np.float32))[:, 3].max()
        assert inside <= m + 1e-7
    assert max_alpha_over(tex, np.array([0.0]), np.array([0.29]))[0] == 0.0


@pytest.mark.parametrize("doc, message", [
    ({"format": "other", "version": 1, "points": POINTS}, "format"),
    ({"format": "neuvol-tf", "version": 2, "points": POINTS}, "version"),
    ({"format": "neuvol-tf", "version": 1}, "points"),
    ({"format": "neuvol-tf", "version": 1, "points": [[0, 0, 0, 0, 0]]}, "at least 2"),
    ({"format": "neuvol-tf", "version": 1, "points": [[0.5, 0, 0, 0, 0], [0.5, 1, 1, 1, 1]]}, "increasing"),
    ({"format": "neuvol-tf", "version": 1, "points": [[0, 0, 0, 0, 0], [1, 2, 1, 1, 1]]}, "[0, 1]"),
    ({"format": "neuvol-tf", "version": 1, "points": [[0, "a", 0, 0, 0], [1, 1, 1, 1, 1]]}, "points"),
    ({"format": "neuvol-tf", "version": 1, "points": POINTS, "opacity_scale": -1}, "opacity_scale"),
    ({"format": "neuvol-tf", "version": 1, "points": POINTS, "colour": 1}, "unknown"),
])
def test_bad_files_name_the_file_and_the_problem(tmp_path, doc, message):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(NeuvolError) as e:
        load_tf(path)
    assert str(path) in str(e.value) and message in str(e.value)
    assert "\n" not in str(e.value)


def test_unreadable_inputs_are_user_errors(tmp_path):
    path = tmp_path / "broken.json"
    path.write_text("{not json")
    with pytest.raises(NeuvolError, match="invalid JSON"):
        load_tf(path)
    with pytest.raises(NeuvolError, match="no such transfer function"):
        resolve_tf(str(tmp_path / "missing.json"))
