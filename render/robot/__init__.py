"""pvbench.render.robot: the robot scene (``pvbench render --scene robot``).

* :mod:`~pvbench.render.robot.scene`: :class:`~pvbench.render.robot.scene.RobotScene`, one image per call;
* :mod:`~pvbench.render.robot.config`: what the scene accepts (:func:`~pvbench.render.robot.config.check_config`, no GL);
* :mod:`~pvbench.render.robot.model`: the MuJoCo world (robot, environments, props);
* :mod:`~pvbench.render.robot.physics` and :mod:`~pvbench.render.robot.motion`: the robot's
  hydrodynamics, gait and jets, and the seeded episode it acts per image;
* :mod:`~pvbench.render.robot.frame`: the camera's pose in the world;
* :mod:`~pvbench.render.robot.targets`, :mod:`~pvbench.render.robot.surroundings`,
  :mod:`~pvbench.render.robot.occluders`: targets, light, waves and natural scatter, 3D occluders;
* :mod:`~pvbench.render.robot.mujoco_engine`: MuJoCo's offscreen passes with an exact K;
* :mod:`~pvbench.render.robot.underwater`: the underwater image model.

Importing the package imports none of them.
"""
