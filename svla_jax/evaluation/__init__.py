"""Closed-loop LIBERO evaluation as a library: a policy's I/O (policy_io), the jitted rollout over MJX worlds
(rollout), and tasks' trials as one program with their result rows (tasks). `python -m eval.main` is its CLI;
train.main uses it to evaluate during training.
"""
