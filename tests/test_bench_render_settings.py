"""The benches' setting grids: bench.render_speed's render settings and bench.solver_sweep's solver settings
(shared by bench.sim_speed and bench.sim_fidelity), parsed the way their command lines are."""
import argparse
import re

import pytest

from bench.render_speed import RenderSetting, add_render_setting_args, render_setting_grid
from bench.solver_sweep import add_solver_args, solver_grid
from svla_jax.sim.render import RENDER_BLOCK_DIM, RENDER_MESH_BVH_LEAF_SIZE


def parsed(argv, add, grid):
    parser = argparse.ArgumentParser(prog="bench")
    add(parser)
    return grid(parser, parser.parse_args(argv))


def test_render_grid_defaults_to_the_renderers_own_settings():
    assert parsed([], add_render_setting_args, render_setting_grid) == [RenderSetting()]
    assert RenderSetting() == RenderSetting(None, RENDER_BLOCK_DIM, RENDER_MESH_BVH_LEAF_SIZE) == RenderSetting(None, 32, 1)


def test_render_grid_is_every_combination_with_zero_and_default_for_mujoco_warps():
    grid = parsed(["--mesh-bvh", "default,sah", "--render-block-dim", "0,128", "--mesh-bvh-leaf-size", "0,4"],
                  add_render_setting_args, render_setting_grid)
    assert len(grid) == 8 and len(set(grid)) == 8
    assert grid[0] == RenderSetting(None, None, None)  # mujoco_warp's own: cuBQL, 64, 2 per leaf
    assert RenderSetting("sah", 128, 4) in grid
    assert {s.name() for s in grid} >= {"cached_default_bd64", "cached_sah_bd128_leaf4"}


@pytest.mark.parametrize("argv, message", [
    (["--mesh-bvh", "default,fast"], "mesh_bvh must be one of"),
    (["--render-block-dim", "48"], "multiple of 32"),
    (["--mesh-bvh-leaf-size", "0,65"], r"leaf size must be a whole number of triangles in \[1, 64\], got 65"),
])
def test_bad_render_settings_are_parser_errors(argv, message, capsys):
    with pytest.raises(SystemExit):
        parsed(argv, add_render_setting_args, render_setting_grid)
    assert re.search(message, capsys.readouterr().err)


def test_solver_grid_carries_the_ccd_cap():
    grid = parsed(["--solver", "fast", "--ccd-iterations", "35,12"], add_solver_args, solver_grid)
    assert [g["ccd_iterations"] for g in grid] == [35, 12] and {g["solver"] for g in grid} == {"fast"}
    assert parsed([], add_solver_args, solver_grid)[0]["ccd_iterations"] is None  # the scene's own
