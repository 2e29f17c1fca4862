"""Sizes of a LIBERO step's vectors (SPEC section 3).

Their own module, without tensorflow: the statistics, the policy's (un)normalisation and evaluation
read them on machines that have no tensorflow-datasets (svla_jax.data.features re-exports them).
"""
STATE_DIM = 8  # eef position 3, axis-angle 3, gripper qpos 2
JOINT_STATE_DIM = 7
ACTION_DIM = 7  # delta eef position 3, delta axis-angle 3, gripper (-1 open, +1 close as stored)
