"""A simulated grasping world in Bullet (pybullet): scenes, grasp annotation by physical trials,
writers for the Jacquard and Grasp-Anything layouts, and ``sim eval`` (the paper's robot protocol).

Modules (import them directly; pybullet is only needed once a :class:`~graspsam.sim.world.World` is
created): ``objects``, ``world``, ``gripper``, ``scenes``, ``annotate``, ``writers``, ``generate``,
``evaluate``. See ``docs/sim.md``.
"""
