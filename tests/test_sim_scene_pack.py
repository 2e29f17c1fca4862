"""Scene packs: every large model array stored once across tasks, and the unpacked cache entries byte-identical to
the packed ones (a small generated scene stands in for LIBERO's, with the sharing threshold lowered to match)."""
import json

import mujoco
import numpy as np
import pytest

from svla_jax.sim import scene_pack
from svla_jax.sim.scene import CACHE_VERSION, load_scene_dir, task_dir

XML = """<mujoco><asset><texture name="t" type="2d" builtin="checker" width="64" height="64"/>
<material name="m" texture="t"/></asset><worldbody><light pos="0 0 2"/>
<geom type="plane" size="1 1 .1" material="m"/><body name="box" pos="{x} 0 .2"><freejoint/>
<geom type="box" size=".05 .05 .05"/></body></worldbody></mujoco>"""


def _entry(cache, task_id: int, x: float):
    model = mujoco.MjModel.from_xml_string(XML.format(x=x))
    entry = task_dir(cache, "spatial", task_id)
    entry.mkdir(parents=True)
    mujoco.mj_saveModel(model, str(entry / "model.mjb"))
    np.save(entry / "init_states.npy", np.zeros((3, 1 + model.nq + model.nv)))
    (entry / "meta.json").write_text(json.dumps({"cache_version": CACHE_VERSION, "suite": "spatial",
                                                 "task_id": task_id, "task_name": f"t{task_id}", "language": "x"}))
    return entry


def test_pack_shares_arrays_and_unpacks_identical_entries(tmp_path):
    cache = tmp_path / "cache"
    entries = [_entry(cache, 0, 0.0), _entry(cache, 3, 0.3)]
    manifest = json.loads(scene_pack.pack("spatial", [0, 3], tmp_path / "pack", cache, part_mb=0.0002,
                                          min_shared_bytes=4096).read_text())
    shared = [set(t["fields"]) for t in manifest["tasks"].values()]
    assert "tex_data" in shared[0] and shared[0] == shared[1]
    # the texture is the same in both tasks: stored once; body_pos differs but is small, so it stays in the model
    assert len(manifest["arrays"]) == len(shared[0])
    assert len(manifest["tasks"]["3"]["model_parts"]) > 1  # cut into parts of 200 bytes
    written = scene_pack.unpack(tmp_path / "pack", tmp_path / "restored")
    for entry, restored in zip(entries, written):
        assert (restored / "model.mjb").read_bytes() == (entry / "model.mjb").read_bytes()
        assert load_scene_dir(restored).meta == load_scene_dir(entry).meta
    (tmp_path / "pack" / manifest["tasks"]["3"]["model_parts"][1]).unlink()
    with pytest.raises(FileNotFoundError, match="copy every part"):
        scene_pack.unpack(tmp_path / "pack", tmp_path / "again")
