"""Expert demonstrations: OpenVLA's no-op filter, the scripted expert in MJX on LIBERO-Spatial task 0 through the
demos CLI (RLDS datasets with and without no-ops, episode metadata, resuming), and the recorded actions replayed in
robosuite's LIBERO (C MuJoCo) reaching the goal there too."""
import json

import numpy as np
import pytest

from svla_jax.sim import demos


def test_noop_filter_is_openvlas_rule():
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (40, 7)).astype(np.float32)
    actions[:, 6] = np.where(rng.random(40) < 0.5, -1.0, 1.0)
    still = rng.random(40) < 0.5
    actions[still, :6] *= 1e-6  # arm commands far below the 1e-4 threshold
    keep = demos.keep_mask(actions)
    # OpenVLA: a no-op has |arm| < 1e-4 and, past the first step, the previous step's gripper command
    arm_still = np.linalg.norm(actions[:, :6], axis=1) < 1e-4
    same_gripper = np.concatenate([[True], actions[1:, 6] == actions[:-1, 6]])
    np.testing.assert_array_equal(keep, ~(arm_still & same_gripper))
    assert keep.sum() < 40 and (~keep).sum() > 0


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos")
    report = demos.generate("spatial", [0], episodes_per_task=1, out=out, image_size=32, keep_noops=True,
                            progress=False)
    return out, report


def test_expert_succeeds_in_mjx_and_is_written_as_rlds(generated):
    from svla_jax.data.rlds import locate_dataset, read_episodes
    from svla_jax.data.image_transforms import decode_image

    out, report = generated
    row = report["tasks"]["0"]
    assert (row["attempts"], row["successes"]) == (1, 1), row
    assert json.loads((out / "demos_spatial.json").read_text())["tasks"]["0"]["successes"] == 1
    full = read_episodes(locate_dataset(out, "libero_spatial"))
    filtered = read_episodes(locate_dataset(out, "libero_spatial_no_noops"))
    assert full.num_episodes == filtered.num_episodes == 1
    assert full.episode_lengths[0] == row["length_min"] <= 220
    np.testing.assert_array_equal(full.episode_metadata["task_index"], [0])
    np.testing.assert_array_equal(full.episode_metadata["init_state_index"], [0])
    keep = demos.keep_mask(full.actions)
    np.testing.assert_array_equal(filtered.actions, full.actions[keep])
    assert decode_image(full.images[0]).shape == (32, 32, 3)
    assert full.instructions == ("pick up the black bowl between the plate and the ramekin and place it on the plate",)
    assert full.actions[0, 6] < 0 and (full.actions[:, 6] > 0).any()  # the gripper starts open and closes


def test_rerun_resumes_without_rolling_out_again(generated, capsys):
    out, report = generated
    again = demos.generate("spatial", [0], episodes_per_task=1, out=out, image_size=32, keep_noops=True,
                           progress=False)
    assert "done before" in capsys.readouterr().out
    assert again["tasks"] == report["tasks"]
    with pytest.raises(ValueError, match="made with"):
        demos.generate("spatial", [0], episodes_per_task=2, out=out, image_size=32, keep_noops=True, progress=False)


def test_robosuite_reaches_the_goal_with_the_recorded_actions(generated):
    from svla_jax.data.rlds import locate_dataset, read_episodes
    from svla_jax.sim.fidelity import robosuite_replay
    from svla_jax.sim.scene import load_scene
    from svla_jax.sim.tasks import get_task

    out, _ = generated
    full = read_episodes(locate_dataset(out, "libero_spatial"), with_images=False)
    scene = load_scene("spatial", 0)
    result = robosuite_replay(get_task("spatial", 0), scene.init_states[0], full.actions, hold_steps=10)
    assert result["success"], result
    assert abs(result["success_step"] - full.num_steps) <= 10
