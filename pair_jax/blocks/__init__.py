"""Pure in-graph pieces of the algorithms: rollout, PPO (GAE, losses, update), the
intrinsic reward, episode stores, relabeling, CEM and task reduction, augmentation,
AW-BC and SIL's loss, AWAC's updates and replay buffer, the curriculum, warm start,
evaluation, sharding. Nothing here imports a trainer or the host loop.
"""
